//! Simulated sensors: a ray-cast depth camera with a Kinect-like noise model, a stereo
//! rig, and the thesis's ray sensor (N rays per second as point clouds).

use crate::rng::Rng;
use crate::scene::Scene;
use glam::Vec3;
use occlude_core::{DepthData, DepthFrame, Intrinsics, PointCloud, Pose};
use rayon::prelude::*;

/// Depth noise.
#[derive(Copy, Clone, Debug, PartialEq)]
pub enum NoiseModel {
    /// Exact depth.
    None,
    /// Kinect-like axial noise σ(z) = 0.0012 + 0.0019·(z − 0.4)² m, plus random
    /// dropouts with the given probability.
    Kinect {
        /// Probability that a pixel reads invalid.
        dropout: f32,
    },
}

impl NoiseModel {
    /// Axial standard deviation at depth z, metres.
    pub fn sigma(z: f32) -> f32 {
        0.0012 + 0.0019 * (z - 0.4) * (z - 0.4)
    }
}

/// A pinhole depth camera. Pixel `(u, v)` samples the ray through its centre at integer
/// coordinates `(u, v)`: the core's [`occlude_core::PixelCentre::Integer`] convention, so
/// renders fuse with the intrinsics they were made with. Writing them for a system with
/// another convention (a Replica-layout folder, Open3D) restates the principal point
/// (`datasets::write_replica_cam_params`).
#[derive(Copy, Clone, Debug, PartialEq)]
pub struct DepthCamera {
    /// Intrinsics of the rendered image.
    pub intrinsics: Intrinsics,
    /// Noise applied to renders.
    pub noise: NoiseModel,
    /// Rays that hit nothing within this range read invalid, metres.
    pub max_range_m: f32,
}

impl DepthCamera {
    /// 640×480, 585 px focal length (the 7-Scenes Kinect), no noise.
    pub fn kinect() -> Self {
        DepthCamera {
            intrinsics: Intrinsics { width: 640, height: 480, fx: 585.0, fy: 585.0, cx: 319.5, cy: 239.5 },
            noise: NoiseModel::None,
            max_range_m: 10.0,
        }
    }

    /// Noise-free z-depth image (metres, 0 = no hit).
    pub fn render_clean(&self, scene: &dyn Scene, pose: &Pose) -> Vec<f32> {
        let w = self.intrinsics.width as usize;
        let mut out = vec![0.0f32; self.intrinsics.pixels()];
        out.par_chunks_mut(w).enumerate().for_each(|(v, row)| {
            for (u, px) in row.iter_mut().enumerate() {
                *px = self.render_pixel(scene, pose, u as u32, v as u32);
            }
        });
        out
    }

    /// Noise-free z-depth of pixel (column `u`, row `v`) of [`DepthCamera::render_clean`]'s
    /// image, metres (0 = no hit).
    pub fn render_pixel(&self, scene: &dyn Scene, pose: &Pose, u: u32, v: u32) -> f32 {
        let ray_c = self.intrinsics.unproject(u as f32, v as f32);
        let len = ray_c.length();
        let dir = pose.rotation * (ray_c / len);
        scene.raycast(pose.translation, dir, self.max_range_m).map_or(0.0, |t| t / len)
    }

    /// Apply the noise model to a clean image (deterministic for a seed).
    pub fn add_noise(&self, clean: &[f32], seed: u64) -> Vec<f32> {
        match self.noise {
            NoiseModel::None => clean.to_vec(),
            NoiseModel::Kinect { dropout } => {
                let w = self.intrinsics.width as usize;
                let mut out = clean.to_vec();
                out.par_chunks_mut(w).enumerate().for_each(|(v, row)| {
                    let mut rng = Rng::new(seed.wrapping_mul(1_000_003).wrapping_add(v as u64));
                    for px in row.iter_mut() {
                        let n = rng.normal();
                        if *px > 0.0 {
                            *px =
                                if rng.uniform() < dropout { 0.0 } else { (*px + n * NoiseModel::sigma(*px)).max(0.0) };
                        }
                    }
                });
                out
            }
        }
    }

    /// Render a frame; returns it with the clean depth (for coverage bookkeeping).
    pub fn capture(
        &self,
        scene: &dyn Scene,
        pose: Pose,
        timestamp_s: f64,
        camera_id: u32,
        seed: u64,
    ) -> (DepthFrame, Vec<f32>) {
        let clean = self.render_clean(scene, &pose);
        let noisy = self.add_noise(&clean, seed);
        let frame = DepthFrame {
            intrinsics: self.intrinsics,
            depth: DepthData::F32(noisy),
            world_from_camera: pose,
            timestamp_s,
            camera_id,
        };
        (frame, clean)
    }
}

/// Two cameras side by side (x axis of the rig pose), as on a headset.
#[derive(Copy, Clone, Debug, PartialEq)]
pub struct StereoRig {
    /// Camera model of both eyes.
    pub camera: DepthCamera,
    /// Distance between the two optical centres, metres. Default 0.064.
    pub baseline_m: f32,
}

impl StereoRig {
    /// Default rig: two Kinect-like cameras 64 mm apart.
    pub fn new(camera: DepthCamera) -> Self {
        StereoRig { camera, baseline_m: 0.064 }
    }
    /// Poses of the left and right cameras for a rig (head) pose.
    pub fn eye_poses(&self, head: &Pose) -> [Pose; 2] {
        let off = head.rotation * Vec3::new(self.baseline_m * 0.5, 0.0, 0.0);
        [
            Pose { rotation: head.rotation, translation: head.translation - off },
            Pose { rotation: head.rotation, translation: head.translation + off },
        ]
    }
}

/// The thesis's ray sensor: `rays_per_second` rays cast through random pixels of a
/// camera, delivered as one point cloud per frame.
#[derive(Copy, Clone, Debug, PartialEq)]
pub struct RaySensor {
    /// Camera whose field of view the rays sample.
    pub camera: DepthCamera,
    /// Rays per second.
    pub rays_per_second: f32,
    /// Frames per second (point clouds per second).
    pub rate_hz: f32,
}

impl RaySensor {
    /// One frame's point cloud from a pose (deterministic for a seed).
    pub fn capture(&self, scene: &dyn Scene, pose: &Pose, timestamp_s: f64, seed: u64) -> PointCloud {
        let n = (self.rays_per_second / self.rate_hz).round() as usize;
        let k = self.camera.intrinsics;
        let chunk = 4096;
        let points: Vec<Vec3> = (0..n.div_ceil(chunk))
            .into_par_iter()
            .flat_map_iter(|c| {
                let mut rng = Rng::new(seed ^ ((c as u64) << 32));
                let count = chunk.min(n - c * chunk);
                let mut out = Vec::with_capacity(count);
                for _ in 0..count {
                    // Uniform over the image, which spans [-0.5, width - 0.5] with integer centres.
                    let u = rng.uniform() * k.width as f32 - 0.5;
                    let v = rng.uniform() * k.height as f32 - 0.5;
                    let ray_c = k.unproject(u, v);
                    let len = ray_c.length();
                    let dir = pose.rotation * (ray_c / len);
                    if let Some(mut t) = scene.raycast(pose.translation, dir, self.camera.max_range_m) {
                        if let NoiseModel::Kinect { dropout } = self.camera.noise {
                            if rng.uniform() < dropout {
                                continue;
                            }
                            t += rng.normal() * NoiseModel::sigma(t / len) * len;
                        }
                        out.push(pose.translation + dir * t);
                    }
                }
                out
            })
            .collect();
        PointCloud { points, origin: pose.translation, timestamp_s }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::scene::ShapeScene;

    #[test]
    fn rendered_depth_backprojects_onto_surface() {
        let scene = ShapeScene::room();
        let cam = DepthCamera { intrinsics: DepthCamera::kinect().intrinsics.downscaled(8), ..DepthCamera::kinect() };
        let pose = Pose::look_at(Vec3::new(0.0, 1.6, -1.5), Vec3::new(0.8, 0.8, 0.6), Vec3::Y);
        let d = cam.render_clean(&scene, &pose);
        let k = cam.intrinsics;
        let mut hits = 0;
        for v in 0..k.height as usize {
            for u in 0..k.width as usize {
                let z = d[v * k.width as usize + u];
                if z > 0.0 {
                    hits += 1;
                    let p = pose.transform_point(k.unproject(u as f32, v as f32) * z);
                    assert!(scene.distance(p) < 2e-3);
                }
            }
        }
        assert_eq!(hits, k.pixels(), "a closed room has no holes");
    }

    #[test]
    fn stereo_eyes_are_baseline_apart() {
        let rig = StereoRig::new(DepthCamera::kinect());
        let [l, r] = rig.eye_poses(&Pose::look_at(Vec3::ZERO, Vec3::Z, Vec3::Y));
        assert!(((l.translation - r.translation).length() - 0.064).abs() < 1e-6);
    }

    #[test]
    fn ray_sensor_delivers_requested_rays() {
        let scene = ShapeScene::room();
        let s = RaySensor { camera: DepthCamera::kinect(), rays_per_second: 30_000.0, rate_hz: 30.0 };
        let pc = s.capture(&scene, &Pose::look_at(Vec3::new(0.0, 1.5, 0.0), Vec3::new(1.0, 1.0, 1.0), Vec3::Y), 0.0, 1);
        assert_eq!(pc.points.len(), 1000);
    }
}

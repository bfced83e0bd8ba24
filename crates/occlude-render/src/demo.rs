//! The built-in AR scenario for the synthetic room: a short scan, holograms placed behind
//! and in front of furniture, stereo views, and a helper that writes AR composites.

use crate::camera::Camera;
use crate::cpu::CpuRenderer;
use crate::hologram::Hologram;
use crate::image::{synthetic_colour, write_png};
use crate::view::{DebugView, Occluder, RenderSettings, SeeThrough, ViewInput};
use crate::{RenderError, Result};
use glam::Vec3;
use occlude_core::{FusionConfig, Intrinsics, MapConfig, Mesh, Pose, Reconstruction};
use occlude_sim::scene::ShapeScene;
use occlude_sim::sensor::{DepthCamera, NoiseModel, StereoRig};
use std::path::{Path, PathBuf};

/// Head poses (eye height 1.5–1.7 m) the AR views are rendered from: one looking down at the
/// table, one at the turned cabinet in the corner.
pub fn room_heads() -> Vec<Pose> {
    vec![
        Pose::look_at(Vec3::new(0.3, 1.5, 2.1), Vec3::new(0.7, 0.6, 0.4), Vec3::Y),
        Pose::look_at(Vec3::new(-0.4, 1.7, 0.5), Vec3::new(-2.2, 0.7, -1.6), Vec3::Y),
    ]
}

/// Holograms for the room: a sphere half below the table top, a box behind the cabinet (its top above the cabinet's),
/// a sphere in front of the low box, a box partly behind the cylinder, and a column
/// piercing the table top at its far right corner.
pub fn room_holograms() -> Vec<Hologram> {
    vec![
        Hologram::sphere(Vec3::new(0.55, 0.72, 0.45), 0.22, Vec3::new(0.2, 0.6, 1.0)),
        Hologram::box_yaw(Vec3::new(-2.7, 1.1, -2.2), Vec3::new(0.14, 0.25, 0.1), 0.5, Vec3::new(1.0, 0.45, 0.1)),
        Hologram::sphere(Vec3::new(-1.0, 0.75, 1.0), 0.15, Vec3::new(0.9, 0.2, 0.8)),
        Hologram::box_yaw(Vec3::new(1.9, 0.6, -1.9), Vec3::new(0.15, 0.3, 0.15), 0.0, Vec3::new(0.3, 0.95, 0.3)),
        Hologram::box_yaw(Vec3::new(1.3, 0.55, 0.3), Vec3::new(0.06, 0.55, 0.06), 0.2, Vec3::new(1.0, 0.9, 0.2)),
    ]
}

/// Scan trajectory: `frames` poses gliding from the first AR head pose to the second
/// (with a small sway), so everything the AR views see has been observed.
pub fn room_scan_poses(frames: usize) -> Vec<Pose> {
    let heads = room_heads();
    let (e0, e1) = (heads[0].translation, heads[1].translation);
    let (t0, t1) = (Vec3::new(0.7, 0.6, 0.4), Vec3::new(-2.2, 0.7, -1.6));
    (0..frames)
        .map(|i| {
            let s = i as f32 / (frames.max(2) - 1) as f32;
            // Smooth step; linger at both ends, sweep in the middle.
            let f = s * s * (3.0 - 2.0 * s);
            // The device is raised and lowered while scanning (±0.25 m), so tops of furniture
            // are seen from above and not only at grazing angles.
            let sway = Vec3::new((s * 9.0).sin() * 0.15, (s * 11.0).sin() * 0.25, (s * 5.0).sin() * 0.1);
            Pose::look_at(e0.lerp(e1, f) + sway, t0.lerp(t1, f), Vec3::Y)
        })
        .collect()
}

/// Scan the room: `frames` depth frames (Kinect noise with 1 % dropouts when `noisy`) at
/// the given intrinsics, fused at `voxel_m`, meshed at the end.
pub fn scan_room(frames: usize, intrinsics: Intrinsics, voxel_m: f32, noisy: bool) -> Result<Reconstruction> {
    let scene = ShapeScene::room();
    let mut cam = DepthCamera::kinect();
    cam.intrinsics = intrinsics;
    cam.noise = if noisy { NoiseModel::Kinect { dropout: 0.01 } } else { NoiseModel::None };
    let fusion = FusionConfig { max_depth_m: 5.0, ..Default::default() };
    let mut recon = Reconstruction::new(MapConfig::with_voxel_size(voxel_m), fusion)?;
    for (i, pose) in room_scan_poses(frames).into_iter().enumerate() {
        let (frame, _) = cam.capture(&scene, pose, i as f64 / 30.0, 0, 1000 + i as u64);
        recon.integrate(&frame)?;
    }
    recon.update_mesh();
    Ok(recon)
}

/// The AR views: both eyes of a 64 mm stereo rig at each head pose.
pub fn room_views(intrinsics: Intrinsics) -> Vec<Camera> {
    let mut cam = DepthCamera::kinect();
    cam.intrinsics = intrinsics;
    let rig = StereoRig::new(cam);
    room_heads().iter().flat_map(|h| rig.eye_poses(h)).map(|p| Camera::new(intrinsics, p)).collect()
}

/// The live depth frame of an AR view: in this scenario every eye is one of the stereo
/// rig's depth cameras, so at render time the sensor has a current frame at exactly the
/// rendered viewpoint and intrinsics. Kinect noise with 1 % dropouts (0 = invalid) when
/// `noisy`, else exact; deterministic for a seed. This is what hybrid occlusion
/// ([`crate::RenderSettings::hybrid_tolerance_m`]) takes as [`crate::ViewInput::live_depth`].
///
/// The simulated sensor samples the same pixel centres as the ground truth and has no
/// edge artefacts (flying pixels, depth shadows), so occlusion edges taken from it are
/// an upper bound for what a real sensor gives.
pub fn room_live_depth(cam: &Camera, noisy: bool, seed: u64) -> Vec<f32> {
    let mut sensor = DepthCamera::kinect();
    sensor.intrinsics = cam.intrinsics;
    sensor.noise = if noisy { NoiseModel::Kinect { dropout: 0.01 } } else { NoiseModel::None };
    let (frame, _) = sensor.capture(&ShapeScene::room(), cam.world_from_camera, 0.0, 0, seed);
    (0..frame.depth.len()).map(|i| frame.depth.metres(i)).collect()
}

/// One written composite.
#[derive(Clone, Debug)]
pub struct DemoComposite {
    /// The file.
    pub path: PathBuf,
    /// What it shows.
    pub kind: &'static str,
}

/// Write AR composites of `mesh` (the reconstruction) with the room's holograms for the
/// left eye at each head pose: optical see-through, video see-through over a synthetic
/// camera image of `scene_truth`, the occlusion mask and the normal debug view. Uses the
/// CPU renderer (no adapter needed), 640×480. Returns the files written.
pub fn write_demo_composites(mesh: &Mesh, scene_truth: &ShapeScene, out_dir: &Path) -> Result<Vec<PathBuf>> {
    std::fs::create_dir_all(out_dir)
        .map_err(|source| RenderError::Io { path: out_dir.display().to_string(), source })?;
    let k = DepthCamera::kinect().intrinsics;
    let mut r = CpuRenderer::new();
    r.set_occluders(&[Occluder::whole(mesh.clone())]);
    r.set_holograms(&room_holograms());
    let mut written = Vec::new();
    for (vi, cam) in room_views(k).into_iter().step_by(2).enumerate() {
        let (colour, _) = synthetic_colour(scene_truth, &cam, 20.0);
        let input = ViewInput { camera: cam, live_depth: None, colour: Some(&colour) };
        for mode in [SeeThrough::Optical, SeeThrough::Video] {
            let s = RenderSettings {
                mode,
                debug: if mode == SeeThrough::Optical { vec![DebugView::Normal] } else { vec![] },
                ..Default::default()
            };
            let out = r.render(&[input], &s)?.remove(0);
            let mut put = |name: String, rgba: &[u8]| -> Result<()> {
                let p = out_dir.join(name);
                write_png(&p, out.width, out.height, rgba)?;
                written.push(p);
                Ok(())
            };
            match mode {
                SeeThrough::Optical => {
                    put(format!("ar_view{vi}_optical.png"), &out.composite)?;
                    put(format!("ar_view{vi}_mask.png"), &out.mask_rgba())?;
                    for (dv, img) in &out.debug {
                        put(format!("ar_view{vi}_{}.png", dv.name()), img)?;
                    }
                }
                SeeThrough::Video => put(format!("ar_view{vi}_video.png"), &out.composite)?,
            }
        }
    }
    Ok(written)
}

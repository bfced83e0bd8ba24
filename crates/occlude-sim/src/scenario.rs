//! The built-in scenarios, each defined once: the rig, where it walks in which world, and
//! [`RigWalk`], the driver that renders the rig's frames step by step. `occlude demo`,
//! `bench`, `render` and `serve` and the engine's examples take their walks from here; the
//! consumer (a `Reconstruction`, an `Engine`, the server's live source) is the caller's
//! loop over [`RigWalk::steps`], so this crate needs nothing above core.
//!
//! - The room ([`ShapeScene::room`]): [`room_scan`] (the demo and the server),
//!   [`room_centre_walk`] (bench `demo-walk`), [`room_engine_walk`] (the engine run of the
//!   demo), [`room_tour`] (the walk-through example), and the AR scenario of `occlude
//!   render`: [`room_ar_heads`], [`room_ar_eyes`], [`room_ar_scan`], [`room_live_depth`].
//! - The office building: [`BuildingScene::walkthrough`].
//! - Dynamic worlds (a person, a door, a hand): [`crate::dynamic::DynamicWorld::all`].

use crate::building::BuildingScene;
use crate::scene::{Scene, ShapeScene};
use crate::sensor::{DepthCamera, NoiseModel, StereoRig};
use crate::trajectory::{walk, TimedPose};
use glam::Vec3;
use occlude_core::{DepthFrame, FusionConfig, Intrinsics, MapConfig, Pose, Reconstruction};
use rayon::prelude::*;
use std::sync::Arc;
use std::time::Instant;

/// The room walks' loop (x/z, y = 0): along the walls around the table and back.
pub const ROOM_LOOP: [Vec3; 5] = [
    Vec3::new(-1.9, 0.0, -1.2),
    Vec3::new(1.9, 0.0, -1.4),
    Vec3::new(2.0, 0.0, 1.4),
    Vec3::new(-1.9, 0.0, 1.6),
    Vec3::new(-1.9, 0.0, -1.2),
];

/// The middle of the room the loop walks look towards.
pub const ROOM_CENTRE: Vec3 = Vec3::new(0.0, 0.3, 0.0);

/// The headset's depth camera: the 640×480 Kinect at 1/`downscale`, with Kinect noise
/// (1 % dropouts) when `noisy`, else exact.
pub fn kinect(downscale: u32, noisy: bool) -> DepthCamera {
    let mut camera = DepthCamera::kinect();
    camera.intrinsics = camera.intrinsics.downscaled(downscale.max(1));
    camera.noise = if noisy { NoiseModel::Kinect { dropout: 0.01 } } else { NoiseModel::None };
    camera
}

/// The loop at 2.4 m/s and eye height, looking towards the middle of the room with a
/// gentle sway, so a few seconds cover walls, furniture and floor.
pub fn room_scan_walk(seconds: f32) -> Vec<TimedPose> {
    walk(&ROOM_LOOP, 2.4, 30.0, 1.6, 0.0, seconds)
        .into_iter()
        .map(|mut tp| {
            let t = tp.t_s as f32;
            let sway = Vec3::new((t * 1.3).sin(), 0.3 * (t * 0.9).sin(), (t * 1.1).cos()) * 1.8;
            tp.pose = Pose::look_at(tp.pose.translation, ROOM_CENTRE + sway, Vec3::Y);
            tp
        })
        .collect()
}

/// The stereo rig on [`room_scan_walk`] in the room: `occlude demo` and `occlude serve`.
pub fn room_scan(seconds: f32, downscale: u32, noisy: bool) -> RigWalk {
    RigWalk::new(Arc::new(ShapeScene::room()), kinect(downscale, noisy), room_scan_walk(seconds))
}

/// The loop at 2.4 m/s looking steadily at the middle of the room (bench `demo-walk`).
pub fn room_centre_walk(seconds: f32) -> Vec<TimedPose> {
    walk(&ROOM_LOOP, 2.4, 30.0, 1.6, 0.0, seconds)
        .into_iter()
        .map(|mut tp| {
            tp.pose = Pose::look_at(tp.pose.translation, ROOM_CENTRE, Vec3::Y);
            tp
        })
        .collect()
}

/// The loop at 1.2 m/s looking along the path, 0.3 rad down (`occlude demo --budget-ms`).
pub fn room_engine_walk(seconds: f32) -> Vec<TimedPose> {
    walk(&ROOM_LOOP, 1.2, 30.0, 1.6, 0.3, seconds)
}

/// A tour through the middle of the room at 0.8 m/s × `speed`, looking along the path
/// 0.35 rad down (the engine's walk-through example).
pub fn room_tour(speed: f32, rate_hz: f32, seconds: f32) -> Vec<TimedPose> {
    let wp = [
        Vec3::new(-1.8, 0.0, -0.6),
        Vec3::new(-0.2, 0.0, -1.5),
        Vec3::new(1.9, 0.0, -0.3),
        Vec3::new(1.6, 0.0, 1.7),
        Vec3::new(-0.4, 0.0, 0.2),
        Vec3::new(-2.2, 0.0, 0.9),
    ];
    walk(&wp, 0.8 * speed, rate_hz, 1.6, 0.35, seconds)
}

/// The office building's walk-through at 1.2 m/s × `speed`.
pub fn building_walk(building: &BuildingScene, speed: f32, rate_hz: f32, seconds: f32) -> Vec<TimedPose> {
    building.walkthrough(1.2 * speed, rate_hz, seconds)
}

/// Head poses (eye height 1.5–1.7 m) the room's AR views are rendered from: one looking
/// down at the table, one at the turned cabinet in the corner.
pub fn room_ar_heads() -> [Pose; 2] {
    [
        Pose::look_at(Vec3::new(0.3, 1.5, 2.1), Vec3::new(0.7, 0.6, 0.4), Vec3::Y),
        Pose::look_at(Vec3::new(-0.4, 1.7, 0.5), Vec3::new(-2.2, 0.7, -1.6), Vec3::Y),
    ]
}

/// The AR views: both eyes of a 64 mm stereo rig at each of [`room_ar_heads`] (left,
/// right, left, right).
pub fn room_ar_eyes() -> Vec<Pose> {
    let rig = StereoRig::new(DepthCamera::kinect());
    room_ar_heads().iter().flat_map(|h| rig.eye_poses(h)).collect()
}

/// The AR scan: `frames` poses gliding from the first AR head pose to the second (with
/// a small sway), so everything the AR views see has been observed.
pub fn room_ar_scan_poses(frames: usize) -> Vec<Pose> {
    let heads = room_ar_heads();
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

/// Scan the room along [`room_ar_scan_poses`]: `frames` depth frames (Kinect noise with
/// 1 % dropouts when `noisy`) at `intrinsics`, fused at `voxel_m`, meshed at the end.
pub fn room_ar_scan(
    frames: usize,
    intrinsics: Intrinsics,
    voxel_m: f32,
    noisy: bool,
) -> Result<Reconstruction, occlude_core::Error> {
    let scene = ShapeScene::room();
    let cam = DepthCamera { intrinsics, ..kinect(1, noisy) };
    let fusion = FusionConfig { max_depth_m: 5.0, ..Default::default() };
    let mut recon = Reconstruction::new(MapConfig::with_voxel_size(voxel_m), fusion)?;
    for (i, pose) in room_ar_scan_poses(frames).into_iter().enumerate() {
        let (frame, _) = cam.capture(&scene, pose, i as f64 / 30.0, 0, 1000 + i as u64);
        recon.integrate(&frame)?;
    }
    recon.update_mesh()?;
    Ok(recon)
}

/// The live depth frame of an AR view (metres, 0 = invalid): every eye is one of the
/// stereo rig's depth cameras, so at render time the sensor has a current frame at
/// exactly the rendered viewpoint and intrinsics. Kinect noise with 1 % dropouts when
/// `noisy`, else exact; deterministic for a seed.
///
/// The simulated sensor samples the same pixel centres as the ground truth and has no
/// edge artefacts (flying pixels, depth shadows), so occlusion edges taken from it are
/// an upper bound for what a real sensor gives.
pub fn room_live_depth(intrinsics: Intrinsics, world_from_camera: Pose, noisy: bool, seed: u64) -> Vec<f32> {
    let sensor = DepthCamera { intrinsics, ..kinect(1, noisy) };
    let (frame, _) = sensor.capture(&ShapeScene::room(), world_from_camera, 0.0, 0, seed);
    (0..frame.depth.len()).map(|i| frame.depth.metres(i)).collect()
}

/// A rig walked along a path through a scene: one depth camera per eye of a 64 mm
/// stereo rig (or the left one alone), every eye rendered at every pose of the path.
#[derive(Clone)]
pub struct RigWalk {
    /// The world.
    pub scene: Arc<dyn Scene>,
    /// The camera of each eye.
    pub camera: DepthCamera,
    /// Head poses of the rig.
    pub path: Vec<TimedPose>,
    /// 2: both eyes (camera ids 0 and 1); 1: the left eye only.
    pub eyes: usize,
    /// Noise seed of the first frame; frame `eye` of step `i` is seeded `seed + 2i + eye`.
    pub seed: u64,
}

impl std::fmt::Debug for RigWalk {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("RigWalk")
            .field("scene_bounds", &self.scene.bounds())
            .field("camera", &self.camera)
            .field("steps", &self.path.len())
            .field("eyes", &self.eyes)
            .field("seed", &self.seed)
            .finish()
    }
}

/// One eye's frame of a step.
#[derive(Clone, Debug)]
pub struct Shot {
    /// The eye's camera pose (also the frame's `world_from_camera`).
    pub pose: Pose,
    /// What the camera delivers (noisy when the camera is).
    pub frame: DepthFrame,
    /// The noise-free depth of the same view (for coverage bookkeeping), metres.
    pub clean: Vec<f32>,
}

/// One pose of the walk, rendered.
#[derive(Clone, Debug)]
pub struct Step {
    /// Index in the path.
    pub index: usize,
    /// Time of the pose, seconds from the start of the walk.
    pub t_s: f64,
    /// The frames, left eye first.
    pub shots: Vec<Shot>,
    /// Wall time spent rendering them, seconds (a harness cost, not the consumer's).
    pub render_s: f64,
}

impl Step {
    /// The frames without their clean depth, left eye first.
    pub fn into_frames(self) -> Vec<DepthFrame> {
        self.shots.into_iter().map(|s| s.frame).collect()
    }
}

impl RigWalk {
    /// Both eyes of a stereo rig of `camera`s along `path`, seeds from 0.
    pub fn new(scene: Arc<dyn Scene>, camera: DepthCamera, path: Vec<TimedPose>) -> Self {
        RigWalk { scene, camera, path, eyes: 2, seed: 0 }
    }

    /// The steps, rendered lazily in order (the eyes of a step in parallel).
    pub fn steps(&self) -> Steps {
        self.steps_seeded(self.seed)
    }

    /// [`Self::steps`] with another first seed (a repeated walk with fresh noise).
    pub fn steps_seeded(&self, seed: u64) -> Steps {
        Steps { walk: RigWalk { seed, ..self.clone() }, next: 0 }
    }
}

/// The iterator of [`RigWalk::steps`]; owns what it renders from.
#[derive(Debug)]
pub struct Steps {
    walk: RigWalk,
    next: usize,
}

impl Iterator for Steps {
    type Item = Step;

    fn next(&mut self) -> Option<Step> {
        let w = &self.walk;
        let tp = *w.path.get(self.next)?;
        let index = self.next;
        self.next += 1;
        let started = Instant::now();
        let rig = StereoRig::new(w.camera);
        let poses = rig.eye_poses(&tp.pose);
        let shots = (0..w.eyes.clamp(1, 2))
            .into_par_iter()
            .map(|eye| {
                let seed = w.seed.wrapping_add((index * 2 + eye) as u64);
                let (frame, clean) = w.camera.capture(&*w.scene, poses[eye], tp.t_s, eye as u32, seed);
                Shot { pose: poses[eye], frame, clean }
            })
            .collect();
        Some(Step { index, t_s: tp.t_s, shots, render_s: started.elapsed().as_secs_f64() })
    }

    fn size_hint(&self) -> (usize, Option<usize>) {
        let left = self.walk.path.len() - self.next;
        (left, Some(left))
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_stereo_walk_renders_both_eyes_with_distinct_seeds_and_ids() {
        let w = RigWalk::new(Arc::new(ShapeScene::room()), kinect(8, true), room_scan_walk(0.2));
        let steps: Vec<Step> = w.steps().collect();
        assert_eq!(steps.len(), 6);
        for (i, s) in steps.iter().enumerate() {
            assert_eq!((s.index, s.shots.len()), (i, 2));
            assert_eq!(s.t_s, w.path[i].t_s);
            let [l, r] = StereoRig::new(w.camera).eye_poses(&w.path[i].pose);
            assert_eq!((s.shots[0].pose, s.shots[1].pose), (l, r));
            assert_eq!((s.shots[0].frame.camera_id, s.shots[1].frame.camera_id), (0, 1));
            // The same seed as a capture by hand.
            let (f, clean) = w.camera.capture(&ShapeScene::room(), r, s.t_s, 1, (2 * i + 1) as u64);
            assert_eq!(s.shots[1].frame.depth, f.depth);
            assert_eq!(s.shots[1].clean, clean);
        }
        // Another seed: the same clean depth, other noise.
        let again = w.steps_seeded(100).next().expect("a step");
        assert_eq!(again.shots[0].clean, steps[0].shots[0].clean);
        assert_ne!(again.shots[0].frame.depth, steps[0].shots[0].frame.depth);
    }

    #[test]
    fn a_mono_walk_renders_the_left_eye() {
        let mut w = RigWalk::new(Arc::new(ShapeScene::room()), kinect(8, false), room_engine_walk(0.1));
        w.eyes = 1;
        let s: Vec<Step> = w.steps().collect();
        assert_eq!(s.len(), 3);
        assert!(s.iter().all(|s| s.shots.len() == 1 && s.shots[0].frame.camera_id == 0));
        assert_eq!(s[2].shots[0].pose, StereoRig::new(w.camera).eye_poses(&w.path[2].pose)[0]);
    }

    #[test]
    fn the_room_walks_stay_in_the_room_at_eye_height() {
        let (lo, hi) = ShapeScene::room().bounds();
        for path in [room_scan_walk(8.0), room_centre_walk(8.0), room_engine_walk(8.0), room_tour(1.0, 30.0, 8.0)] {
            assert_eq!(path.len(), 240);
            for tp in &path {
                let p = tp.pose.translation;
                tp.pose.validate().expect("rigid");
                assert!(p.x > lo.x && p.x < hi.x && p.z > lo.z && p.z < hi.z, "{p}");
                assert!((p.y - 1.6).abs() < 0.03, "{p}");
            }
        }
        // The centre walk looks at the centre; the scan walk sways around it.
        let tp = room_centre_walk(1.0)[10];
        let to_centre = (ROOM_CENTRE - tp.pose.translation).normalize();
        assert!(tp.pose.rotation.z_axis.dot(to_centre) > 0.999);
    }

    #[test]
    fn the_ar_views_are_the_eyes_of_the_heads() {
        let eyes = room_ar_eyes();
        assert_eq!(eyes.len(), 4);
        for (h, pair) in room_ar_heads().iter().zip(eyes.chunks(2)) {
            let mid = (pair[0].translation + pair[1].translation) * 0.5;
            assert!((mid - h.translation).length() < 1e-6);
            assert!(((pair[1].translation - pair[0].translation).length() - 0.064).abs() < 1e-6);
        }
        let scan = room_ar_scan_poses(30);
        assert!((scan[0].translation - room_ar_heads()[0].translation).length() < 1e-5);
        let k = kinect(8, false).intrinsics;
        let live = room_live_depth(k, eyes[0], false, 1);
        assert_eq!(live.len(), k.pixels());
        assert!(live.iter().all(|&z| z > 0.3 && z < 10.0), "the room is closed");
    }
}

//! Shared helpers: the built-in room seen by a small simulated camera, 4 cm voxels.
#![allow(dead_code, clippy::unwrap_used)]

use glam::Vec3;
use occlude_core::{DepthFrame, FusionConfig, MapConfig, Pose};
use occlude_engine::{Engine, EngineConfig};
use occlude_sim::scene::ShapeScene;
use occlude_sim::sensor::DepthCamera;

pub fn camera() -> DepthCamera {
    DepthCamera { intrinsics: DepthCamera::kinect().intrinsics.downscaled(4), ..DepthCamera::kinect() }
}

pub fn config() -> EngineConfig {
    EngineConfig {
        map: MapConfig { voxel_size_m: 0.04, sector_bricks: 4 },
        fusion: FusionConfig { max_depth_m: 4.0, ..Default::default() },
        active_range_m: 6.0,
        ..Default::default()
    }
}

/// Poses looking around the room from a few places.
pub fn poses(n: usize) -> Vec<Pose> {
    (0..n)
        .map(|i| {
            let a = i as f32 * 0.7;
            let eye = Vec3::new(-1.0 + 0.25 * i as f32, 1.5, -0.5 + 0.1 * (i % 3) as f32);
            let target = eye + Vec3::new(a.cos(), -0.35, a.sin());
            Pose::look_at(eye, target, Vec3::Y)
        })
        .collect()
}

pub fn frames(n: usize, camera_id: u32) -> Vec<DepthFrame> {
    let scene = ShapeScene::room();
    let cam = camera();
    poses(n)
        .into_iter()
        .enumerate()
        .map(|(i, p)| cam.capture(&scene, p, i as f64 / 30.0, camera_id, i as u64).0)
        .collect()
}

pub fn engine() -> Engine {
    Engine::cpu(config()).unwrap()
}

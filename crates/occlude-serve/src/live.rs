//! A live source for the viewer: the built-in room scanned by a simulated stereo rig on
//! a walk-through, fused and meshed by the [`Engine`] under a tick budget, its mesh
//! events and camera poses published to a [`Hub`].

use crate::hub::Hub;
use crate::protocol::CameraPose;
use glam::Vec3;
use occlude_core::{FusionConfig, MapConfig, Pose};
use occlude_engine::{Engine, EngineConfig};
use occlude_sim::scene::ShapeScene;
use occlude_sim::sensor::{DepthCamera, NoiseModel, StereoRig};
use occlude_sim::trajectory::{walk, TimedPose};
use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::Arc;
use std::time::{Duration, Instant};

/// Settings of the room walk-through.
#[derive(Copy, Clone, Debug, PartialEq)]
pub struct LiveConfig {
    /// Walk length, seconds (30 stereo frames per second).
    pub seconds: f32,
    /// Start the walk again when it ends (versions keep increasing).
    pub looping: bool,
    /// Voxel edge, metres.
    pub voxel_size_m: f32,
    /// Render at 1/K of 640×480.
    pub downscale: u32,
    /// Engine tick budget, ms.
    pub tick_budget_ms: f64,
    /// Pace frames at 30 Hz (false: as fast as the machine renders).
    pub realtime: bool,
    /// Kinect-like depth noise.
    pub noise: bool,
}

impl Default for LiveConfig {
    fn default() -> Self {
        LiveConfig {
            seconds: 12.0,
            looping: false,
            voxel_size_m: 0.03,
            downscale: 2,
            tick_budget_ms: 8.0,
            realtime: true,
            noise: true,
        }
    }
}

impl LiveConfig {
    /// Map configuration for these settings.
    pub fn map(&self) -> MapConfig {
        MapConfig::with_voxel_size(self.voxel_size_m)
    }
    /// Sector edge, metres.
    pub fn sector_size_m(&self) -> f32 {
        let m = self.map();
        m.voxel_size_m * (m.sector_bricks * 8) as f32
    }
}

/// The walk-through path (the same loop as `occlude demo`).
pub fn room_path(seconds: f32) -> Vec<TimedPose> {
    let waypoints = [
        Vec3::new(-1.9, 0.0, -1.2),
        Vec3::new(1.9, 0.0, -1.4),
        Vec3::new(2.0, 0.0, 1.4),
        Vec3::new(-1.9, 0.0, 1.6),
        Vec3::new(-1.9, 0.0, -1.2),
    ];
    let centre = Vec3::new(0.0, 0.3, 0.0);
    walk(&waypoints, 2.4, 30.0, 1.6, 0.0, seconds)
        .into_iter()
        .map(|mut tp| {
            let t = tp.t_s as f32;
            let sway = Vec3::new((t * 1.3).sin(), 0.3 * (t * 0.9).sin(), (t * 1.1).cos()) * 1.8;
            tp.pose = Pose::look_at(tp.pose.translation, centre + sway, Vec3::Y);
            tp
        })
        .collect()
}

fn camera_pose(id: u32, camera: &DepthCamera, pose: &Pose) -> CameraPose {
    let k = camera.intrinsics;
    CameraPose {
        id,
        width: k.width,
        height: k.height,
        fx: k.fx,
        fy: k.fy,
        cx: k.cx,
        cy: k.cy,
        far_m: 0.35,
        world_from_camera: pose.to_mat4().to_cols_array(),
    }
}

/// Run the walk-through until it ends (or forever with `looping`), or until `stop`.
/// After the walk the engine keeps ticking until its mesh queue is empty.
pub fn run_room(hub: &Hub, config: LiveConfig, stop: &AtomicBool) -> Result<(), occlude_engine::EngineError> {
    let scene = ShapeScene::room();
    let mut camera = DepthCamera::kinect();
    camera.intrinsics = camera.intrinsics.downscaled(config.downscale.max(1));
    camera.noise = if config.noise { NoiseModel::Kinect { dropout: 0.01 } } else { NoiseModel::None };
    let rig = StereoRig::new(camera);
    let engine_config = EngineConfig {
        map: config.map(),
        fusion: FusionConfig { max_depth_m: 4.0, ..Default::default() },
        ..Default::default()
    };
    let mut engine = Engine::cpu(engine_config)?;
    let path = room_path(config.seconds);
    let mut frame_no = 0u64;
    loop {
        let start = Instant::now();
        for tp in &path {
            if stop.load(Ordering::Relaxed) {
                return Ok(());
            }
            for (eye, pose) in rig.eye_poses(&tp.pose).into_iter().enumerate() {
                let (frame, _) = camera.capture(&scene, pose, tp.t_s, eye as u32, frame_no * 2 + eye as u64);
                engine.submit(frame)?;
                hub.set_camera(camera_pose(eye as u32, &camera, &pose));
            }
            frame_no += 1;
            engine.tick(config.tick_budget_ms);
            hub.publish(&engine.drain_events());
            if config.realtime {
                let due = Duration::from_secs_f64(tp.t_s);
                if let Some(wait) = due.checked_sub(start.elapsed()) {
                    std::thread::sleep(wait);
                }
            }
        }
        // Finish meshing what is queued, one budgeted tick at a time.
        for _ in 0..10_000 {
            if stop.load(Ordering::Relaxed) || (engine.mesh_queue().is_empty() && engine.queued() == 0) {
                break;
            }
            engine.tick(config.tick_budget_ms);
            hub.publish(&engine.drain_events());
        }
        if !config.looping || path.is_empty() {
            return Ok(());
        }
    }
}

/// Run [`run_room`] on a background thread.
pub fn spawn_room(
    hub: Arc<Hub>,
    config: LiveConfig,
    stop: Arc<AtomicBool>,
) -> std::thread::JoinHandle<Result<(), occlude_engine::EngineError>> {
    std::thread::Builder::new()
        .name("occlude-serve-engine".into())
        .spawn(move || run_room(&hub, config, &stop))
        .expect("spawning the engine thread")
}

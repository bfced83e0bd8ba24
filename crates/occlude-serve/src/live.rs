//! A live source for the viewer: steps of depth frames (`occlude serve` feeds a simulated
//! stereo rig walking through the built-in room) fused and meshed by the [`Engine`] under
//! a tick budget, its mesh events and camera poses published to a [`Hub`].

use crate::hub::Hub;
use crate::protocol::CameraPose;
use occlude_core::DepthFrame;
use occlude_engine::{Engine, EngineConfig, EngineError};
use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::Arc;
use std::time::{Duration, Instant};

/// How a live source is run.
#[derive(Copy, Clone, Debug, PartialEq)]
pub struct LiveConfig {
    /// Start the source again when it ends (versions keep increasing).
    pub looping: bool,
    /// Engine tick budget, ms.
    pub tick_budget_ms: f64,
    /// Pace steps at their timestamps (false: as fast as the source delivers them).
    pub realtime: bool,
}

impl Default for LiveConfig {
    fn default() -> Self {
        LiveConfig { looping: false, tick_budget_ms: 8.0, realtime: true }
    }
}

/// The frames of one moment of a live source, taken `t_s` seconds into its pass.
#[derive(Clone, Debug)]
pub struct LiveStep {
    /// Seconds from the start of the pass.
    pub t_s: f64,
    /// The frames (each camera's id is its frustum's id in the viewer).
    pub frames: Vec<DepthFrame>,
}

/// Fuse what `source` delivers until it ends (or, with `looping`, forever), or until
/// `stop`: `source(pass)` gives the steps of pass 0, 1, ... Every step's frames are
/// submitted, the engine ticks once, its events and the cameras go to `hub`. After each
/// pass the engine keeps ticking until its mesh queue is empty.
pub fn run_live<I>(
    hub: &Hub,
    engine_config: EngineConfig,
    config: LiveConfig,
    mut source: impl FnMut(u64) -> I,
    stop: &AtomicBool,
) -> Result<(), EngineError>
where
    I: IntoIterator<Item = LiveStep>,
{
    let mut engine = Engine::cpu(engine_config)?;
    for pass in 0u64.. {
        let start = Instant::now();
        let mut steps = source(pass).into_iter();
        let mut stepped = false;
        loop {
            if stop.load(Ordering::Relaxed) {
                return Ok(());
            }
            let Some(step) = steps.next() else { break };
            stepped = true;
            for frame in step.frames {
                let camera = CameraPose::from_camera(frame.camera_id, &frame.intrinsics, &frame.world_from_camera);
                engine.submit(frame)?;
                hub.set_camera(camera);
            }
            engine.tick(config.tick_budget_ms);
            hub.publish(&engine.drain_events());
            if config.realtime {
                let due = Duration::from_secs_f64(step.t_s.max(0.0));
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
        if !config.looping || !stepped {
            return Ok(());
        }
    }
    Ok(())
}

/// Run [`run_live`] on a background thread.
pub fn spawn_live<I>(
    hub: Arc<Hub>,
    engine_config: EngineConfig,
    config: LiveConfig,
    source: impl FnMut(u64) -> I + Send + 'static,
    stop: Arc<AtomicBool>,
) -> std::io::Result<std::thread::JoinHandle<Result<(), EngineError>>>
where
    I: IntoIterator<Item = LiveStep>,
{
    std::thread::Builder::new()
        .name("occlude-serve-engine".into())
        .spawn(move || run_live(&hub, engine_config, config, source, &stop))
}

#[cfg(test)]
mod tests {
    use super::*;
    use occlude_core::{DepthData, Intrinsics, MapConfig, Pose};

    /// A wall 1.5 m in front of camera `id`, seen from a few poses.
    fn steps(id: u32, n: usize) -> Vec<LiveStep> {
        let k = Intrinsics { width: 32, height: 24, fx: 30.0, fy: 30.0, cx: 15.5, cy: 11.5 };
        (0..n)
            .map(|i| {
                let pose = Pose { translation: glam::Vec3::new(0.01 * i as f32, 0.0, 0.0), ..Pose::IDENTITY };
                let frame = DepthFrame {
                    intrinsics: k,
                    depth: DepthData::F32(vec![1.5; k.pixels()]),
                    world_from_camera: pose,
                    timestamp_s: i as f64 / 30.0,
                    camera_id: id,
                };
                LiveStep { t_s: i as f64 / 30.0, frames: vec![frame] }
            })
            .collect()
    }

    #[test]
    fn a_source_is_fused_published_and_looped_until_stopped() {
        let map = MapConfig::with_voxel_size(0.05);
        let hub = Hub::new(map.voxel_size_m, map.voxel_size_m * (map.sector_bricks * 8) as f32, 8 << 20);
        let config = LiveConfig { realtime: false, ..Default::default() };
        let engine = EngineConfig { map, ..Default::default() };
        let mut passes = Vec::new();
        let stop = AtomicBool::new(false);
        run_live(
            &hub,
            engine.clone(),
            config,
            |p| {
                passes.push(p);
                steps(3, 4)
            },
            &stop,
        )
        .unwrap();
        assert_eq!(passes, [0], "one pass without looping");
        let s = hub.stats();
        assert!(s.sectors > 0 && s.triangles > 0, "{s:?}");
        // Looping: passes until the source stops the run (here from inside the source).
        let mut n = 0;
        let looping = LiveConfig { looping: true, ..config };
        run_live(
            &hub,
            engine.clone(),
            looping,
            |p| {
                n = p;
                if p == 2 {
                    stop.store(true, Ordering::Relaxed);
                }
                steps(0, 2)
            },
            &stop,
        )
        .unwrap();
        assert_eq!(n, 2);
        // An empty source ends a looping run.
        stop.store(false, Ordering::Relaxed);
        run_live(&hub, engine, looping, |_| Vec::<LiveStep>::new(), &stop).unwrap();
    }
}

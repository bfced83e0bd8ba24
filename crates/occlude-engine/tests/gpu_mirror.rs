//! Issue 17 item 10: the host mirror bounds what a GPU device loss can lose. With the
//! mirror every N ticks, an injected `DeviceLost` on the real GPU backend restores every
//! sector the device cannot hand back from the mirror (bit for bit its state at the last
//! mirror point); only sectors created after that point are dropped, the frames fused
//! since then are reported as lost (at most N ticks' worth), and the map equals a
//! CPU-only run that skipped exactly those frames. With the mirror off, today's
//! behaviour: every GPU-resident sector is lost.
//!
//! With `OCCLUDE_REQUIRE_GPU=1` a missing adapter fails these tests; otherwise they print
//! "skipping: no GPU adapter" and return.

#![allow(clippy::unwrap_used)]

mod common;

use occlude_core::DepthFrame;
use occlude_engine::{DeviceConfig, Engine, EngineConfig, InjectedFault, MeshEventKind, TickReport};

const N: u32 = 3;

fn gpu_engine(cfg: EngineConfig) -> Option<Engine> {
    let (e, reason) = Engine::gpu(cfg, &DeviceConfig::default()).unwrap();
    match reason {
        None => Some(e),
        Some(r) if std::env::var("OCCLUDE_REQUIRE_GPU").is_ok_and(|v| v == "1") => {
            panic!("OCCLUDE_REQUIRE_GPU=1 but the GPU backend failed to open: {r}")
        }
        Some(r) => {
            eprintln!("skipping: no GPU adapter ({r})");
            None
        }
    }
}

fn config(mirror_every: u32) -> EngineConfig {
    EngineConfig { gpu_mirror_every_ticks: mirror_every, cost_model_learning: false, ..common::config() }
}

fn feed(e: &mut Engine, frames: &[DepthFrame]) {
    for f in frames {
        e.submit(f.clone()).unwrap();
        let r = e.tick(f64::INFINITY);
        assert!(r.errors.is_empty(), "{:?}", r.errors);
    }
}

fn cpu_run(frames: &[&DepthFrame]) -> Engine {
    let mut c = Engine::cpu(config(N)).unwrap();
    for f in frames {
        c.submit((*f).clone()).unwrap();
        c.tick(f64::INFINITY);
    }
    c
}

/// Five frames, one per tick: the mirror point is the end of tick 3 (frames 0-2), and
/// frames 3 and 4 are fused after it.
fn run_past_mirror_point(g: &mut Engine, frames: &[DepthFrame]) -> Vec<occlude_engine::SectorVoxels> {
    feed(g, &frames[..3]);
    assert_eq!(g.frames_since_mirror(), Some(0), "tick 3 is a mirror point");
    assert!(g.memory().mirror_bytes > 0, "the mirror holds the sectors: {:?}", g.memory());
    let snapshot: Vec<_> = g.resident_sectors().iter().map(|&k| g.sector_voxels(k).unwrap().unwrap()).collect();
    feed(g, &frames[3..5]);
    assert_eq!(g.frames_since_mirror(), Some(2));
    snapshot
}

#[test]
fn device_loss_restores_the_mirror_snapshot_bit_for_bit() {
    let Some(mut g) = gpu_engine(config(N)) else { return };
    let frames = common::frames(8, 0);
    let snapshot = run_past_mirror_point(&mut g, &frames);
    let at_mirror = cpu_run(&frames[..3].iter().collect::<Vec<_>>());
    let before = g.resident_sectors();
    g.drain_events();
    assert!(g.inject_fault(InjectedFault::DeviceLost));
    let mut r = TickReport::default();
    let lost = g.fail_over("injected device loss", &mut r);
    assert_eq!(g.backend().name(), "cpu");
    assert_eq!(r.sectors_recovered, snapshot.len(), "every mirrored sector comes back");
    assert_eq!(lost, before.len() - snapshot.len(), "only sectors born after the mirror point are lost");
    assert_eq!(r.frames_lost, 2, "frames 3 and 4 were fused after the mirror point");
    assert!(r.frames_lost <= N as usize, "one frame per tick: at most N ticks' worth");
    // The map is the mirror snapshot, bit for bit, and equals a CPU run of frames 0-2.
    let keys: Vec<_> = snapshot.iter().map(|s| s.key).collect();
    assert_eq!(g.all_sectors(), keys);
    for s in &snapshot {
        assert_eq!(g.sector_voxels(s.key).unwrap().as_ref(), Some(s), "sector {:?}", s.key);
    }
    assert_eq!(g.content_digest().unwrap(), at_mirror.content_digest().unwrap());
    // Meshes of the dropped sectors are withdrawn.
    let removed: Vec<_> =
        g.drain_events().into_iter().filter(|e| e.kind == MeshEventKind::Removed).map(|e| e.key).collect();
    assert!(removed.iter().all(|k| !keys.contains(k)), "only dropped sectors are withdrawn");
    assert_eq!(g.memory().mirror_bytes, 0, "no mirror on the CPU backend");
    assert_eq!(g.frames_since_mirror(), None);
    // The run goes on on the CPU and ends equal to a CPU run that skipped frames 3 and 4.
    feed(&mut g, &frames[5..]);
    let cpu = cpu_run(&[&frames[0], &frames[1], &frames[2], &frames[5], &frames[6], &frames[7]]);
    assert_eq!(g.content_digest().unwrap(), cpu.content_digest().unwrap());
    let t = g.totals();
    assert_eq!((t.fail_overs, t.sectors_recovered, t.frames_lost), (1, snapshot.len() as u64, 2));
}

#[test]
fn device_loss_in_a_tick_loses_only_the_frames_since_the_mirror_point() {
    let Some(mut g) = gpu_engine(config(N)) else { return };
    let frames = common::frames(8, 0);
    let snapshot = run_past_mirror_point(&mut g, &frames);
    assert!(g.inject_fault(InjectedFault::DeviceLost));
    // The fault hits fusing frame 5: fail-over, and frame 5 is fused on the CPU.
    g.submit(frames[5].clone()).unwrap();
    let r = g.tick(f64::INFINITY);
    assert!(r.failed_over, "{:?}", r.errors);
    assert_eq!((r.frames_fused, r.frames_failed), (1, 0), "{:?}", r.errors);
    assert_eq!(r.sectors_recovered, snapshot.len());
    assert_eq!(r.frames_lost, 2);
    assert!(r.errors.iter().any(|e| e.to_string().contains("at most 2 frame(s) lost")), "{:?}", r.errors);
    assert_eq!(
        g.content_digest().unwrap(),
        cpu_run(&[&frames[0], &frames[1], &frames[2], &frames[5]]).content_digest().unwrap()
    );
    for k in g.all_sectors() {
        assert!(g.sector_voxels(k).unwrap().is_some());
    }
}

#[test]
fn with_the_mirror_off_device_loss_loses_every_gpu_resident_sector() {
    let Some(mut g) = gpu_engine(config(0)) else { return };
    let frames = common::frames(5, 0);
    feed(&mut g, &frames);
    assert_eq!(g.memory().mirror_bytes, 0);
    assert_eq!(g.frames_since_mirror(), None);
    let resident = g.resident_sectors().len();
    assert!(resident > 0);
    assert!(g.inject_fault(InjectedFault::DeviceLost));
    let mut r = TickReport::default();
    assert_eq!(g.fail_over("injected device loss", &mut r), resident);
    assert_eq!((r.sectors_lost, r.sectors_recovered), (resident, 0));
    assert_eq!(r.frames_lost, 5, "no mirror point: every frame may be lost");
    assert!(g.all_sectors().is_empty());
}

#[test]
fn the_cpu_backend_keeps_no_mirror() {
    let mut c = Engine::cpu(config(1)).unwrap();
    feed(&mut c, &common::frames(3, 0));
    assert_eq!(c.memory().mirror_bytes, 0);
    assert_eq!(c.frames_since_mirror(), None);
    assert_eq!(EngineConfig::default().gpu_mirror_every_ticks, 8, "documented default");
}

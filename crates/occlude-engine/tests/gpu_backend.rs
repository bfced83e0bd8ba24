//! The same scripted engine run on the CPU and the GPU backends (bit-exact today), and
//! residency (eviction → restore) on the GPU backend.
//!
//! With `OCCLUDE_REQUIRE_GPU=1` a missing adapter fails these tests; otherwise they print
//! "skipping: no GPU adapter" and return.

#![allow(clippy::unwrap_used)]

mod common;

use occlude_core::Mesh;
use occlude_engine::{DeviceConfig, Engine, EngineConfig, LodConfig};

fn gpu_engine(cfg: EngineConfig) -> Option<Engine> {
    let (e, reason) = Engine::gpu(cfg, &DeviceConfig::default()).unwrap();
    match reason {
        None => {
            assert_eq!(e.backend().name(), "gpu");
            Some(e)
        }
        Some(r) if std::env::var("OCCLUDE_REQUIRE_GPU").is_ok_and(|v| v == "1") => {
            panic!("OCCLUDE_REQUIRE_GPU=1 but the GPU backend failed to open: {r}")
        }
        Some(r) => {
            assert_eq!(e.backend().name(), "cpu", "falls back to the CPU backend");
            eprintln!("skipping: no GPU adapter ({r})");
            None
        }
    }
}

/// Triangles as sorted position-bit triples (rotation-normalised), for comparing meshes
/// independently of vertex order.
fn canonical(m: &Mesh) -> Vec<[[u32; 3]; 3]> {
    let mut v: Vec<[[u32; 3]; 3]> = m
        .indices
        .chunks_exact(3)
        .map(|t| {
            let p: Vec<[u32; 3]> = t.iter().map(|&i| m.positions[i as usize].to_array().map(f32::to_bits)).collect();
            let r = (0..3).min_by_key(|&k| p[k]).unwrap();
            [p[r], p[(r + 1) % 3], p[(r + 2) % 3]]
        })
        .collect();
    v.sort_unstable();
    v
}

fn script(e: &mut Engine) {
    for (i, f) in common::frames(8, 0).into_iter().enumerate() {
        e.submit(f).unwrap();
        let r = e.tick(if i % 3 == 2 { 2.0 } else { f64::INFINITY });
        assert!(r.errors.is_empty(), "{:?}", r.errors);
    }
    // Settle all deferred meshing.
    let r = e.tick(f64::INFINITY);
    assert!(r.errors.is_empty(), "{:?}", r.errors);
}

fn assert_same_meshes(a: &Engine, b: &Engine) {
    assert_eq!(a.meshed_sectors(), b.meshed_sectors(), "same sectors have meshes");
    for k in a.meshed_sectors() {
        let (ma, mb) = (a.sector_mesh(k).unwrap(), b.sector_mesh(k).unwrap());
        assert_eq!(ma.triangle_count(), mb.triangle_count(), "sector {k:?}");
        assert_eq!(ma.positions.len(), mb.positions.len(), "sector {k:?}: welded vertices");
        assert_eq!(canonical(&ma), canonical(&mb), "sector {k:?}: triangles differ");
    }
}

#[test]
fn same_script_on_cpu_and_gpu_gives_identical_maps_and_meshes() {
    let mut cfg = common::config();
    cfg.cost_model_learning = false;
    let Some(mut g) = gpu_engine(cfg.clone()) else { return };
    let mut c = Engine::cpu(cfg).unwrap();
    script(&mut c);
    script(&mut g);
    assert_eq!(c.content_digest().unwrap(), g.content_digest().unwrap(), "bit-identical maps");
    assert_same_meshes(&c, &g);
    let (m, cm) = (g.memory(), c.memory());
    assert!(m.device_bytes > 0 && m.device_voxel_bytes > 0, "{m:?}");
    assert_eq!((cm.device_bytes, cm.device_voxel_bytes), (0, 0));
    // The same bricks: the CPU's host voxels are the GPU's device voxels.
    assert_eq!(m.device_voxel_bytes, cm.live_voxel_bytes);
    // A GPU engine's RAM accounting holds no voxels: only the host parts add up.
    assert_eq!(m.live_voxel_bytes, 0, "{m:?}");
    let host_parts =
        m.backend_host_bytes + m.mesh_bytes + m.cold_ram_bytes + m.mirror_bytes + m.store_pending_bytes + m.queue_bytes;
    assert_eq!(m.accounted_ram_bytes, host_parts, "{m:?}");
    assert!(m.accounted_ram_bytes < cm.accounted_ram_bytes, "{m:?} vs {cm:?}");
}

#[test]
fn lod_meshes_match_on_both_backends() {
    let mut cfg = common::config();
    cfg.cost_model_learning = false;
    cfg.lod = Some(LodConfig { distances_m: [1.5, 3.0], leave_factor: 0.9 });
    let Some(mut g) = gpu_engine(cfg.clone()) else { return };
    let mut c = Engine::cpu(cfg).unwrap();
    script(&mut c);
    script(&mut g);
    let r = g.tick(f64::INFINITY);
    assert!(r.lod[1].sectors + r.lod[2].sectors > 0, "some sectors are coarse: {:?}", r.lod);
    assert_same_meshes(&c, &g);
}

#[test]
fn eviction_and_restore_are_bit_exact_on_the_gpu_backend() {
    let Some(mut g) = gpu_engine(common::config()) else { return };
    script(&mut g);
    let digest = g.content_digest().unwrap();
    let keys = g.resident_sectors();
    assert!(keys.len() > 4);
    let before: Vec<_> = keys.iter().map(|&k| g.backend().read_sector(k).unwrap().unwrap()).collect();
    let meshes_before: Vec<_> =
        g.meshed_sectors().into_iter().map(|k| (k, canonical(&g.sector_mesh(k).unwrap()))).collect();
    for &k in &keys {
        assert!(g.evict_sector(k));
    }
    assert!(g.resident_sectors().is_empty());
    assert_eq!(g.content_digest().unwrap(), digest, "the cold tiers hold the same map");
    g.spill_all().unwrap();
    g.restore_all_for_tests();
    assert_eq!(g.resident_sectors(), keys);
    assert_eq!(g.content_digest().unwrap(), digest, "bit-exact after the GPU round trip");
    for (k, b) in keys.iter().zip(&before) {
        assert_eq!(&g.backend().read_sector(*k).unwrap().unwrap(), b, "sector {k:?}");
    }
    g.tick(f64::INFINITY);
    let meshes_after: Vec<_> =
        g.meshed_sectors().into_iter().map(|k| (k, canonical(&g.sector_mesh(k).unwrap()))).collect();
    assert_eq!(meshes_before, meshes_after, "same meshes after restore");
    // Fusion after a restore lands in the restored slots (no stale or cleared bricks).
    let mut c = Engine::cpu(common::config()).unwrap();
    script(&mut c);
    for f in common::frames(10, 0).into_iter().skip(8) {
        g.submit(f.clone()).unwrap();
        c.submit(f).unwrap();
        g.tick(f64::INFINITY);
        c.tick(f64::INFINITY);
    }
    assert_eq!(g.content_digest().unwrap(), c.content_digest().unwrap());
}

/// Issue 9, part 5, on the real GPU backend: out of device memory in the middle of a run
/// moves the map to the CPU backend inside the running engine. Every sector is read back
/// from the device bit-exact, the frame that hit the fault is fused on the CPU, and the
/// run ends equal to one that never left the CPU.
#[test]
fn out_of_device_memory_fails_over_to_the_cpu_without_losing_anything() {
    let Some(mut g) = gpu_engine(common::config()) else { return };
    let mut c = Engine::cpu(common::config()).unwrap();
    let frames = common::frames(8, 0);
    for f in &frames[..4] {
        g.submit(f.clone()).unwrap();
        c.submit(f.clone()).unwrap();
        g.tick(f64::INFINITY);
        c.tick(f64::INFINITY);
    }
    let digest = g.content_digest().unwrap();
    assert!(g.inject_fault(occlude_engine::InjectedFault::OutOfMemory));
    g.submit(frames[4].clone()).unwrap();
    c.submit(frames[4].clone()).unwrap();
    let r = g.tick(f64::INFINITY);
    c.tick(f64::INFINITY);
    assert!(r.failed_over, "{:?}", r.errors);
    assert_eq!((r.sectors_lost, r.frames_fused, r.frames_failed), (0, 1, 0), "{:?}", r.errors);
    assert!(r.errors.iter().any(|e| e.to_string().contains("out of device memory")), "{:?}", r.errors);
    // The typed errors say what happened: a device fault in fusion, then the move.
    assert!(r.errors.iter().any(|e| e.is_device_fault() && e.stage() == occlude_engine::TickStage::Fusion));
    assert!(r.errors.iter().any(|e| matches!(e, occlude_engine::TickError::FailedOver { sectors_lost: 0, .. })));
    assert_eq!(g.backend().name(), "cpu");
    assert!(g.fallback_reason().is_some_and(|m| m.contains("continuing on the CPU")));
    assert_ne!(g.content_digest().unwrap(), digest, "the faulted frame was fused after all");
    for f in &frames[5..] {
        g.submit(f.clone()).unwrap();
        c.submit(f.clone()).unwrap();
        assert!(g.tick(f64::INFINITY).errors.is_empty());
        c.tick(f64::INFINITY);
    }
    assert_eq!(g.content_digest().unwrap(), c.content_digest().unwrap(), "same map as a CPU-only run");
    assert_same_meshes(&c, &g);
    assert_eq!((g.totals().fail_overs, g.totals().sectors_lost), (1, 0));
}

/// Adapter loss on the real GPU backend: the device can no longer hand anything back, so
/// the resident sectors are lost, reported with `Removed` events and counted. The cold
/// tiers (RAM and disk) are intact, the engine continues on the CPU, and its map stays
/// consistent: every sector is readable, and it saves and loads bit-exactly.
#[test]
fn device_loss_fails_over_keeping_the_cold_tiers_and_a_consistent_map() {
    let Some(mut g) = gpu_engine(common::config()) else { return };
    let frames = common::frames(8, 0);
    for f in &frames[..4] {
        g.submit(f.clone()).unwrap();
        g.tick(f64::INFINITY);
    }
    // The sectors the next frame cannot see go cold first: those survive the loss.
    let view = occlude_engine::CameraView {
        camera_id: 0,
        intrinsics: frames[4].intrinsics,
        pose: frames[4].world_from_camera,
        far_m: 1e3,
    }
    .frustum();
    let map = g.config().map;
    let (cold, hot): (Vec<_>, Vec<_>) =
        g.resident_sectors().into_iter().partition(|&k| !view.intersects(&occlude_engine::Aabb::of_sector(k, &map)));
    assert!(!cold.is_empty() && !hot.is_empty());
    let cold_data: Vec<_> = cold.iter().map(|&k| g.sector_voxels(k).unwrap().unwrap()).collect();
    for &k in &cold {
        assert!(g.evict_sector(k));
    }
    g.spill_all().unwrap();
    g.drain_events();
    assert!(g.inject_fault(occlude_engine::InjectedFault::DeviceLost));
    g.submit(frames[4].clone()).unwrap();
    let r = g.tick(f64::INFINITY);
    assert!(r.failed_over, "{:?}", r.errors);
    assert_eq!(g.backend().name(), "cpu");
    assert!(r.sectors_lost > 0 && r.sectors_lost <= hot.len(), "lost {} of {}", r.sectors_lost, hot.len());
    assert!(r.errors.iter().any(|e| e.to_string().contains("device lost")), "{:?}", r.errors);
    let removed: Vec<_> = g
        .drain_events()
        .into_iter()
        .filter(|e| e.kind == occlude_engine::MeshEventKind::Removed && !e.evicted)
        .map(|e| e.key)
        .collect();
    assert!(!removed.is_empty() && removed.iter().all(|k| hot.contains(k)), "lost meshes are withdrawn");
    // Cold sectors the frame did not touch are still cold and bit-exact; the frame
    // restored the ones it needed (into the CPU backend, after the failed GPU upload).
    let still_cold = g.cold_sectors();
    let mut checked = 0;
    for (k, d) in cold.iter().zip(&cold_data) {
        if still_cold.contains(k) {
            assert_eq!(g.sector_voxels(*k).unwrap().as_ref(), Some(d), "cold sector {k:?}");
            checked += 1;
        } else {
            assert!(g.resident_sectors().contains(k), "sector {k:?} neither cold nor resident");
        }
    }
    assert!(checked > 0, "some cold sectors should be outside the frame");
    for f in &frames[5..] {
        g.submit(f.clone()).unwrap();
        assert!(g.tick(f64::INFINITY).errors.is_empty());
    }
    for k in g.all_sectors() {
        assert!(g.sector_voxels(k).unwrap().is_some());
    }
    let dir = tempfile::tempdir().unwrap();
    let path = dir.path().join("after-loss.occmap");
    g.save(&path).unwrap();
    let loaded = Engine::load_cpu(&path, common::config()).unwrap();
    assert_eq!(loaded.content_digest().unwrap(), g.content_digest().unwrap());
}

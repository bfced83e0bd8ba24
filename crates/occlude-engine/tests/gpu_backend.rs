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
    let m = g.memory();
    assert!(m.device_bytes > 0 && m.live_voxel_bytes > 0, "{m:?}");
    assert_eq!(c.memory().device_bytes, 0);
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

//! Residency: eviction to the RAM tier and to disk, restore bit-exact, range-driven
//! activation, and the hard RAM budget.

#![allow(clippy::unwrap_used)]

mod common;

use glam::Vec3;
use occlude_core::Pose;
use occlude_engine::{CameraView, Engine, EngineConfig};

fn fused_engine(cfg: EngineConfig, n: usize) -> Engine {
    let mut e = Engine::cpu(cfg).unwrap();
    for f in common::frames(n, 0) {
        e.submit(f).unwrap();
        e.tick(f64::INFINITY);
    }
    e
}

#[test]
fn evict_to_ram_and_disk_then_restore_is_bit_exact() {
    let mut e = fused_engine(common::config(), 4);
    let digest = e.content_digest().unwrap();
    let keys = e.resident_sectors();
    assert!(keys.len() > 10);
    let before: Vec<_> = keys.iter().map(|&k| e.sector_voxels(k).unwrap().unwrap()).collect();
    for &k in &keys {
        assert!(e.evict_sector(k));
    }
    assert!(e.resident_sectors().is_empty());
    assert_eq!(e.cold_sectors(), keys);
    assert_eq!(e.content_digest().unwrap(), digest, "digest over the RAM tier");
    // Half of them to disk.
    let spilled = e.spill_all().unwrap();
    assert_eq!(spilled, keys.len());
    assert_eq!(e.memory().disk_tier_sectors, keys.len());
    assert_eq!(e.memory().cold_ram_bytes, 0);
    assert_eq!(e.content_digest().unwrap(), digest, "digest over the disk tier");
    for &k in &keys {
        assert!(e.restore_sector(k).unwrap());
    }
    assert!(e.cold_sectors().is_empty());
    for (k, b) in keys.iter().zip(&before) {
        assert_eq!(&e.backend().read_sector(*k).unwrap().unwrap(), b, "sector {k:?} differs after restore");
    }
    assert_eq!(e.content_digest().unwrap(), digest);
    assert_eq!(e.totals().restored_verified, keys.len() as u64);
}

/// Walk away (sectors leave the active range and are evicted), come back and fuse
/// again: the map must equal one that never evicted anything.
#[test]
fn range_eviction_and_return_equals_never_evicting() {
    let cfg = EngineConfig {
        fusion: occlude_core::FusionConfig { max_depth_m: 2.5, ..Default::default() },
        active_range_m: 3.0,
        range_hysteresis_m: 0.2,
        max_residency_moves_per_tick: 1000,
        ram_cache_bytes: 64 << 10, // tiny: most evicted sectors go on to disk
        ..common::config()
    };
    let reference_cfg = EngineConfig { active_range_m: 1e6, ..cfg.clone() };
    let frames = common::frames(6, 0);
    let far_view = CameraView {
        camera_id: 0,
        intrinsics: common::camera().intrinsics,
        pose: Pose::look_at(Vec3::new(40.0, 1.5, 0.0), Vec3::new(41.0, 1.5, 0.0), Vec3::Y),
        far_m: 3.0,
    };
    let mut e = Engine::cpu(cfg).unwrap();
    let mut reference = Engine::cpu(reference_cfg).unwrap();
    let mut evicted = 0;
    for (i, f) in frames.iter().enumerate() {
        for eng in [&mut e, &mut reference] {
            eng.submit(f.clone()).unwrap();
            eng.tick(f64::INFINITY);
        }
        if i % 2 == 1 {
            // Teleport the camera far away: everything leaves the range.
            e.set_camera(far_view);
            let r = e.tick(f64::INFINITY);
            evicted += r.evicted;
            assert!(e.resident_sectors().is_empty(), "all sectors out of range are evicted");
        }
    }
    assert!(evicted > 0);
    assert!(e.totals().restored > 0, "coming back restores sectors");
    assert!(e.memory().disk_tier_sectors > 0, "the disk tier was used");
    assert_eq!(e.content_digest().unwrap(), reference.content_digest().unwrap());
    // And the restored sectors mesh the same as the reference.
    e.remove_camera(0);
    reference.remove_camera(0);
    e.restore_all_for_tests();
    e.tick(f64::INFINITY);
    reference.tick(f64::INFINITY);
    let (a, b) = (e.merged_mesh(), reference.merged_mesh());
    assert!(a.triangle_count() > 1000);
    assert!(a == b, "meshes differ: {} vs {} triangles", a.triangle_count(), b.triangle_count());
}

#[test]
fn ram_budget_is_enforced_and_content_is_kept() {
    let unbounded = fused_engine(common::config(), 6);
    let full = unbounded.memory().accounted_ram_bytes;
    let budget = full / 3;
    let cfg = EngineConfig { ram_budget_bytes: budget, ram_cache_bytes: budget / 8, ..common::config() };
    let mut e = Engine::cpu(cfg).unwrap();
    let mut budget_evictions = 0;
    for f in common::frames(6, 0) {
        e.submit(f).unwrap();
        let r = e.tick(f64::INFINITY);
        budget_evictions += r.evicted_for_budget;
        assert!(
            r.memory.accounted_ram_bytes <= budget || r.over_ram_budget,
            "over budget without saying so: {} > {budget}",
            r.memory.accounted_ram_bytes
        );
    }
    assert!(budget_evictions > 0, "the budget forced evictions");
    assert_eq!(e.content_digest().unwrap(), unbounded.content_digest().unwrap(), "nothing lost");
}

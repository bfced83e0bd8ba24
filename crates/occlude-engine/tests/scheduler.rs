//! Scheduler semantics: budgets, priorities, back-pressure and events. Assertions are on
//! counts and orders, never on timings.

#![allow(clippy::unwrap_used)]

mod common;

use glam::Vec3;
use occlude_core::Pose;
use occlude_engine::{BackPressure, CameraView, Engine, EngineConfig, MeshEventKind};

#[test]
fn zero_budget_fuses_but_defers_all_meshing() {
    // Whole frames (slicing off): a tick fuses at least one frame.
    let mut e = Engine::cpu(EngineConfig { slice_fusion: false, ..common::config() }).unwrap();
    for f in common::frames(2, 0) {
        e.submit(f).unwrap();
    }
    // Without budget, one frame per tick is still fused (progress); the other waits.
    let r = e.tick(0.0);
    assert_eq!((r.frames_fused, r.frames_queued), (1, 1));
    let r = e.tick(0.0);
    assert_eq!((r.frames_fused, r.frames_queued), (1, 0));
    assert_eq!(r.sectors_meshed, 0);
    assert!(r.sectors_deferred > 0);
    assert_eq!(e.mesh_queue().len(), r.sectors_deferred);
    // An unbounded tick does everything that is pending.
    let r2 = e.tick(f64::INFINITY);
    assert_eq!(r2.frames_fused, 0);
    assert_eq!(r2.sectors_meshed, r.sectors_deferred);
    assert_eq!(r2.sectors_deferred, 0);
    assert!(r2.triangles_meshed > 1000);
}

#[test]
fn fixed_cost_model_meshes_what_fits_in_priority_order() {
    // 1 ms per brick (fixed): a 60 ms budget fits a few sectors, never more than predicted.
    let cfg = EngineConfig {
        cost_model_learning: false,
        initial_mesh_ms_per_brick: 1.0,
        slice_fusion: false,
        ..common::config()
    };
    let mut e = Engine::cpu(cfg).unwrap();
    for f in common::frames(3, 0) {
        e.submit(f).unwrap();
        e.tick(0.0);
    }
    let before = e.mesh_queue();
    let mut total_meshed = 0;
    let mut ticks = 0;
    while !e.mesh_queue().is_empty() && ticks < 500 {
        let order = e.mesh_queue();
        let r = e.tick(60.0);
        ticks += 1;
        assert!(r.predicted_mesh_ms <= 60.0, "predicted {} ms over the budget", r.predicted_mesh_ms);
        assert_eq!(r.sectors_meshed + r.sectors_deferred, order.len());
        // What was meshed is the head of the priority order, apart from skipped ones.
        let left = e.mesh_queue();
        let meshed: Vec<_> = order.iter().filter(|k| !left.contains(k)).collect();
        assert_eq!(meshed.len(), r.sectors_meshed);
        if r.sectors_skipped == 0 {
            for (i, k) in meshed.iter().enumerate() {
                assert_eq!(**k, order[i], "meshed out of priority order");
            }
        }
        total_meshed += r.sectors_meshed;
    }
    assert!(ticks > 1, "the budget should spread the work over several ticks");
    assert_eq!(total_meshed, before.len());
}

#[test]
fn a_sector_costlier_than_the_whole_budget_is_still_meshed() {
    // 50 ms per brick (fixed): every sector alone is predicted far over an 8 ms budget.
    // Without a progress rule none would ever fit, the queue would never drain and the
    // engine never go idle.
    let cfg = EngineConfig {
        cost_model_learning: false,
        initial_mesh_ms_per_brick: 50.0,
        slice_fusion: false,
        ..common::config()
    };
    let mut e = Engine::cpu(cfg).unwrap();
    for f in common::frames(2, 0) {
        e.submit(f).unwrap();
        e.tick(0.0);
    }
    let pending = e.mesh_queue().len();
    assert!(pending > 1, "need several sectors");
    let mut ticks = 0;
    while !e.mesh_queue().is_empty() && ticks < 10 * pending {
        let order = e.mesh_queue();
        let r = e.tick(8.0);
        ticks += 1;
        // One oversized sector per tick, the first in priority order.
        assert_eq!(r.sectors_meshed, 1);
        let left = e.mesh_queue();
        assert!(!left.contains(&order[0]) && left.len() == order.len() - 1);
    }
    assert!(e.mesh_queue().is_empty(), "{} sectors still pending after {ticks} ticks", e.mesh_queue().len());
    // A zero budget still defers all meshing.
    for f in common::frames(1, 1) {
        e.submit(f).unwrap();
    }
    let r = e.tick(0.0);
    assert!(r.sectors_meshed == 0 && r.sectors_deferred > 0);
}

#[test]
fn visible_near_sectors_come_first() {
    let mut e = common::engine();
    for f in common::frames(6, 0) {
        e.submit(f).unwrap();
        e.tick(0.0);
    }
    // A render-only camera looking at one corner decides the order from now on.
    let pose = Pose::look_at(Vec3::new(1.5, 1.5, 1.5), Vec3::new(2.9, 0.5, 2.4), Vec3::Y);
    let k = common::camera().intrinsics;
    e.remove_camera(0);
    e.set_camera(CameraView { camera_id: 7, intrinsics: k, pose, far_m: 5.0 });
    let view = e.cameras().next().copied().unwrap();
    let f = view.frustum();
    let q = e.mesh_queue();
    let vis: Vec<bool> =
        q.iter().map(|&s| f.intersects(&occlude_engine::Aabb::of_sector(s, &e.config().map))).collect();
    assert!(vis.iter().any(|v| *v) && vis.iter().any(|v| !*v), "need both kinds for the test");
    let first_hidden = vis.iter().position(|v| !v).unwrap();
    assert!(vis[first_hidden..].iter().all(|v| !v), "a visible sector queued after a hidden one");
}

#[test]
fn back_pressure_coalesces_per_camera() {
    let cfg = EngineConfig { back_pressure: BackPressure::CoalescePerCamera { per_camera: 2 }, ..common::config() };
    let mut e = Engine::cpu(cfg).unwrap();
    let a = common::frames(5, 0);
    let b = common::frames(5, 1);
    for (x, y) in a.into_iter().zip(b) {
        e.submit(x).unwrap();
        e.submit(y).unwrap();
    }
    assert_eq!(e.queued(), 4);
    let r = e.tick(f64::INFINITY);
    assert_eq!(r.frames_dropped, 6);
    assert_eq!(r.frames_fused, 4);
    assert_eq!(e.totals().frames_dropped, 6);
    assert_eq!(e.tick(0.0).frames_dropped, 0, "counted once");
}

#[test]
fn back_pressure_drop_oldest() {
    let cfg = EngineConfig { back_pressure: BackPressure::DropOldest { capacity: 3 }, ..common::config() };
    let mut e = Engine::cpu(cfg).unwrap();
    let frames = common::frames(5, 0);
    let newest = frames[4].timestamp_s;
    for f in frames {
        e.submit(f).unwrap();
    }
    assert_eq!(e.queued(), 3);
    let r = e.tick(f64::INFINITY);
    assert_eq!((r.frames_dropped, r.frames_fused), (2, 3));
    assert!(newest > 0.0);
}

#[test]
fn invalid_input_is_rejected_before_the_map() {
    let mut e = common::engine();
    let mut f = common::frames(1, 0).remove(0);
    f.world_from_camera.translation.x = f32::NAN;
    assert!(e.submit(f.clone()).is_err());
    f.world_from_camera.translation.x = 0.0;
    if let occlude_core::DepthData::F32(d) = &mut f.depth {
        d.pop();
    }
    assert!(e.submit(f).is_err());
    assert_eq!(e.queued(), 0);
    assert_eq!(e.totals().frames_rejected, 2);
    let bad = EngineConfig { active_range_m: 1.0, ..common::config() };
    assert!(Engine::cpu(bad).is_err(), "active range below max depth is rejected");
}

#[test]
fn mesh_events_sequence_and_versions() {
    let mut e = common::engine();
    let frames = common::frames(3, 0);
    e.submit(frames[0].clone()).unwrap();
    e.tick(f64::INFINITY);
    let ev = e.drain_events();
    assert!(!ev.is_empty());
    assert!(ev.iter().all(|x| x.kind == MeshEventKind::Added && x.version == 1 && x.mesh.is_some()));
    assert!(ev.iter().all(|x| x.triangles == x.mesh.as_ref().unwrap().triangle_count() && x.lod == 0));
    let first = ev[0].clone();
    // The same view again: the sectors update, versions go up.
    e.submit(frames[0].clone()).unwrap();
    e.tick(f64::INFINITY);
    let ev2 = e.drain_events();
    let again = ev2.iter().find(|x| x.key == first.key).expect("sector seen again updates");
    assert_eq!(again.kind, MeshEventKind::Updated);
    assert_eq!(again.version, 2);
    assert!(again.map_version > first.map_version);
    // Eviction removes, restore adds back with a higher version.
    assert!(e.evict_sector(first.key));
    let ev3 = e.drain_events();
    let rm = ev3.iter().find(|x| x.key == first.key).unwrap();
    assert_eq!((rm.kind, rm.evicted, rm.mesh.is_none()), (MeshEventKind::Removed, true, true));
    assert!(rm.version > again.version);
    assert!(e.restore_sector(first.key).unwrap());
    e.tick(f64::INFINITY);
    let ev4 = e.drain_events();
    let back = ev4.iter().find(|x| x.key == first.key).unwrap();
    assert_eq!(back.kind, MeshEventKind::Added);
    assert!(back.version > rm.version);
    assert_eq!(back.triangles, again.triangles, "same voxels, same mesh");
}

#[test]
fn draw_list_is_frustum_culled() {
    let mut e = common::engine();
    for f in common::frames(6, 0) {
        e.submit(f).unwrap();
        e.tick(0.0);
    }
    e.tick(f64::INFINITY);
    let k = common::camera().intrinsics;
    let total = e.meshed_sectors().len();
    let look = |target: Vec3| CameraView {
        camera_id: 0,
        intrinsics: k,
        pose: Pose::look_at(Vec3::new(0.0, 1.5, 0.0), target, Vec3::Y),
        far_m: 5.0,
    };
    let a = e.draw_list(&look(Vec3::new(3.0, 1.0, 0.0)));
    let b = e.draw_list(&look(Vec3::new(-3.0, 1.0, 0.0)));
    assert!(!a.is_empty() && !b.is_empty());
    assert!(a.len() < total && b.len() < total, "culling drops something");
    assert!(a.windows(2).all(|w| w[0].distance_m <= w[1].distance_m));
}

#[test]
fn several_cameras_feed_one_map() {
    let mut e = common::engine();
    let a = common::frames(2, 0);
    let b = common::frames(4, 1);
    e.submit(a[0].clone()).unwrap();
    e.submit(b[3].clone()).unwrap();
    let r = e.tick(f64::INFINITY);
    assert_eq!(r.frames_fused, 2);
    assert_eq!(e.cameras().count(), 2);
    // One map: the same as fusing both frames in one engine in order.
    let mut single = Engine::cpu(EngineConfig { slice_fusion: false, ..common::config() }).unwrap();
    single.submit(a[0].clone()).unwrap();
    single.tick(0.0);
    single.submit(b[3].clone()).unwrap();
    single.tick(0.0);
    assert_eq!(e.content_digest().unwrap(), single.content_digest().unwrap());
}

#[test]
fn sliced_fusion_spreads_a_frame_over_ticks_and_equals_whole_frames() {
    let frames = common::frames(4, 0);
    let mut whole = Engine::cpu(EngineConfig { slice_fusion: false, ..common::config() }).unwrap();
    for f in &frames {
        whole.submit(f.clone()).unwrap();
        whole.tick(f64::INFINITY);
    }
    // A zero budget still makes progress, one small slice per tick.
    let mut e = common::engine();
    assert!(e.config().slice_fusion, "slicing is the default");
    let mut ticks = 0;
    for f in &frames {
        e.submit(f.clone()).unwrap();
        loop {
            let r = e.tick(0.0);
            ticks += 1;
            assert!(r.bricks_fused > 0 || r.frames_fused > 0, "no progress in tick {ticks}");
            assert_eq!(r.frame_in_progress, e.frame_in_progress());
            if r.frames_fused == 1 {
                assert!(!r.frame_in_progress);
                break;
            }
            assert!(r.frame_in_progress && r.frames_fused == 0);
        }
    }
    assert!(ticks > 2 * frames.len(), "frames should take several ticks at zero budget, took {ticks}");
    e.tick(f64::INFINITY);
    assert_eq!(e.content_digest().unwrap(), whole.content_digest().unwrap());
    assert_eq!(e.totals().frames_fused, frames.len() as u64);
    assert_eq!(e.merged_mesh(), whole.merged_mesh());
}

#[test]
fn a_frame_in_progress_is_finished_before_eviction_and_save() {
    let frames = common::frames(3, 0);
    let mut whole = Engine::cpu(EngineConfig { slice_fusion: false, ..common::config() }).unwrap();
    for f in &frames {
        whole.submit(f.clone()).unwrap();
        whole.tick(f64::INFINITY);
    }
    let dir = tempfile::tempdir().unwrap();
    let mut e = common::engine();
    for f in &frames[..2] {
        e.submit(f.clone()).unwrap();
        e.tick(f64::INFINITY);
    }
    e.submit(frames[2].clone()).unwrap();
    assert!(e.tick(0.0).frame_in_progress);
    // Evicting a sector the frame still writes finishes the frame first: the frame is
    // never split between a sector's cold copy and fresh bricks.
    let k = e.resident_sectors()[0];
    assert!(e.evict_sector(k));
    assert!(!e.frame_in_progress());
    assert!(e.restore_sector(k).unwrap());
    assert_eq!(e.content_digest().unwrap(), whole.content_digest().unwrap());
    // Saving mid-frame writes the whole frame.
    let mut e2 = common::engine();
    for f in &frames {
        e2.submit(f.clone()).unwrap();
        e2.tick(0.0);
    }
    assert!(e2.frame_in_progress() || e2.queued() > 0);
    while e2.queued() > 0 {
        e2.tick(0.0);
    }
    let path = dir.path().join("m.occmap");
    e2.save(&path).unwrap();
    let loaded = Engine::load_cpu(&path, common::config()).unwrap();
    assert_eq!(loaded.content_digest().unwrap(), whole.content_digest().unwrap());
}

//! Property tests (proptest) on the map and the engine (issue 9, part 2):
//!
//! - arbitrary sequences of frames, point clouds, poses, budgets, evictions, spills,
//!   saves and configurations never panic;
//! - invalid input always returns an error and leaves the map bit-identical;
//! - incremental meshing (after every frame, under any budget) equals batch meshing;
//! - save → load round-trips bit-exactly (content digest, sector set, and the re-saved
//!   file is byte-identical).
//!
//! Frames are small (≤ 40×30 px) and voxels 4–8 cm so each property stays well under
//! 20 s in the optimised test profile. Case counts can be raised with `PROPTEST_CASES`.

#![allow(clippy::unwrap_used)]

mod common;

use glam::{Mat3, Quat, Vec3};
use occlude_core::{DepthData, DepthFrame, FusionConfig, Intrinsics, MapConfig, PointCloud, Pose, Reconstruction};
use occlude_engine::{BackPressure, Engine, EngineConfig};
use occlude_sim::scene::ShapeScene;
use occlude_sim::sensor::DepthCamera;
use proptest::prelude::*;

// ---------------------------------------------------------------------------------------
// Strategies

/// A rigid pose inside (or near) the 6 × 2.7 × 5 m room.
fn valid_pose() -> impl Strategy<Value = Pose> {
    (
        (-2.5f32..2.5, 0.2f32..2.5, -2.0f32..2.0),
        (-1.0f32..1.0, -1.0f32..1.0, -1.0f32..1.0),
        0.0f32..std::f32::consts::TAU,
    )
        .prop_map(|((x, y, z), (ax, ay, az), angle)| {
            let axis = Vec3::new(ax, ay, az);
            let axis = if axis.length() < 1e-3 { Vec3::Y } else { axis.normalize() };
            Pose { rotation: Mat3::from_quat(Quat::from_axis_angle(axis, angle)), translation: Vec3::new(x, y, z) }
        })
}

/// Any pose at all: rigid ones anywhere (also very far away), and broken ones (NaN,
/// infinite, scaled, sheared, reflected).
fn any_pose() -> impl Strategy<Value = Pose> {
    prop_oneof![
        4 => valid_pose(),
        1 => (valid_pose(), prop_oneof![Just(1e3f32), Just(1e6), Just(-1e7), Just(3e9)]).prop_map(|(p, far)| Pose {
            translation: p.translation + Vec3::splat(far),
            ..p
        }),
        1 => (valid_pose(), 0usize..6).prop_map(|(p, kind)| broken_pose(p, kind)),
    ]
}

fn broken_pose(p: Pose, kind: usize) -> Pose {
    match kind {
        0 => Pose { translation: Vec3::new(f32::NAN, 0.0, 0.0), ..p },
        1 => Pose { translation: Vec3::new(0.0, f32::INFINITY, 0.0), ..p },
        2 => Pose { rotation: p.rotation * 1.5, ..p },
        3 => Pose { rotation: p.rotation * Mat3::from_diagonal(Vec3::new(1.0, 1.0, -1.0)), ..p },
        4 => Pose { rotation: Mat3::from_cols(Vec3::X, Vec3::X, Vec3::Z), ..p },
        _ => Pose { rotation: Mat3::from_cols_array(&[f32::NAN; 9]), ..p },
    }
}

/// A depth value: mostly plausible metres, sometimes invalid or extreme.
fn depth_value() -> impl Strategy<Value = f32> {
    prop_oneof![
        8 => 0.2f32..6.0,
        1 => Just(0.0f32),
        1 => prop_oneof![
            Just(f32::NAN),
            Just(f32::INFINITY),
            Just(f32::NEG_INFINITY),
            Just(-1.0f32),
            Just(1e-30f32),
            Just(1e30f32),
            Just(f32::MAX),
            Just(f32::MIN_POSITIVE),
        ],
    ]
}

#[derive(Clone, Debug)]
struct FrameSpec {
    width: u32,
    height: u32,
    fx: f32,
    fy: f32,
    cx: f32,
    cy: f32,
    depth: Vec<f32>,
    u16_scale: Option<f32>,
    pose: Pose,
    camera_id: u32,
    /// Length error injected into the depth buffer (0 = correct size).
    size_error: i32,
    timestamp_s: f64,
}

impl FrameSpec {
    fn frame(&self) -> DepthFrame {
        let mut d = self.depth.clone();
        if self.size_error > 0 {
            d.extend(std::iter::repeat_n(1.0, self.size_error as usize));
        } else if self.size_error < 0 {
            d.truncate(d.len().saturating_sub((-self.size_error) as usize));
        }
        let depth = match self.u16_scale {
            None => DepthData::F32(d),
            Some(scale_m) => DepthData::U16 {
                data: d
                    .iter()
                    .map(|&m| if m.is_finite() && m > 0.0 { (m * 1000.0).min(65535.0) as u16 } else { 0 })
                    .collect(),
                scale_m,
            },
        };
        DepthFrame {
            intrinsics: Intrinsics {
                width: self.width,
                height: self.height,
                fx: self.fx,
                fy: self.fy,
                cx: self.cx,
                cy: self.cy,
            },
            depth,
            world_from_camera: self.pose,
            timestamp_s: self.timestamp_s,
            camera_id: self.camera_id,
        }
    }
}

fn focal() -> impl Strategy<Value = f32> {
    prop_oneof![8 => 5.0f32..80.0, 1 => Just(0.0f32), 1 => Just(-10.0f32), 1 => Just(f32::NAN), 1 => Just(1e-6f32), 1 => Just(1e9f32)]
}

fn frame_spec() -> impl Strategy<Value = FrameSpec> {
    (1u32..40, 1u32..30).prop_flat_map(|(w, h)| {
        (
            (focal(), focal(), -5.0f32..45.0, -5.0f32..35.0),
            proptest::collection::vec(depth_value(), (w * h) as usize),
            prop_oneof![3 => Just(None), 1 => Just(Some(0.001f32)), 1 => Just(Some(0.0f32)), 1 => Just(Some(f32::NAN))],
            any_pose(),
            0u32..3,
            prop_oneof![8 => Just(0i32), 1 => -3i32..0, 1 => 1i32..4],
            prop_oneof![8 => 0.0f64..100.0, 1 => Just(f64::NAN)],
        )
            .prop_map(move |((fx, fy, cx, cy), depth, u16_scale, pose, camera_id, size_error, timestamp_s)| {
                FrameSpec {
                    width: w,
                    height: h,
                    fx,
                    fy,
                    cx,
                    cy,
                    depth,
                    u16_scale,
                    pose,
                    camera_id,
                    size_error,
                    timestamp_s,
                }
            })
    })
}

#[derive(Clone, Debug)]
enum Op {
    Frame(FrameSpec),
    Points { points: Vec<Vec3>, origin: Vec3, camera_id: u32 },
    Tick(f64),
    Evict(usize),
    Restore(usize),
    SpillAll,
    RemoveCamera(u32),
    SaveLoad,
}

fn point() -> impl Strategy<Value = Vec3> {
    prop_oneof![
        10 => (-3.0f32..3.0, -0.5f32..3.0, -3.0f32..3.0).prop_map(|(x, y, z)| Vec3::new(x, y, z)),
        1 => Just(Vec3::new(f32::NAN, 0.0, 0.0)),
        1 => Just(Vec3::new(1e7, -1e7, 3.0)),
    ]
}

fn op() -> impl Strategy<Value = Op> {
    prop_oneof![
        6 => frame_spec().prop_map(Op::Frame),
        2 => (proptest::collection::vec(point(), 0..60), point(), 0u32..3)
            .prop_map(|(points, origin, camera_id)| Op::Points { points, origin, camera_id: camera_id + 10 }),
        5 => prop_oneof![Just(f64::INFINITY), 0.0f64..20.0, Just(0.0), Just(-1.0), Just(f64::NAN)].prop_map(Op::Tick),
        1 => any::<usize>().prop_map(Op::Evict),
        1 => any::<usize>().prop_map(Op::Restore),
        1 => Just(Op::SpillAll),
        1 => (0u32..3).prop_map(Op::RemoveCamera),
        1 => Just(Op::SaveLoad),
    ]
}

/// Engine configurations: valid ones across the interesting ranges, plus invalid ones
/// (which `Engine::cpu` must reject with an error).
fn engine_config() -> impl Strategy<Value = EngineConfig> {
    (
        prop_oneof![Just(0.04f32), Just(0.05), Just(0.08)],
        prop_oneof![Just(1i32), Just(2), Just(4)],
        (1.0f32..8.0, 0.5f32..3.0, 1.0f32..64.0),
        (any::<bool>(), any::<bool>(), 1usize..4, any::<bool>()),
        (prop_oneof![Just(64usize << 10), Just(1 << 20), Just(64 << 20)], 0usize..4),
        (2.0f32..5.0, 0.0f32..2.0, 0usize..20),
    )
        .prop_map(
            |(
                vs,
                sb,
                (trunc, max_depth, max_w),
                (carve, dynamic, q, coalesce),
                (ram, cache_div),
                (range_extra, hyst, moves),
            )| {
                let fusion = FusionConfig {
                    truncation_voxels: trunc,
                    max_depth_m: max_depth,
                    max_weight: max_w,
                    carve_weight: if carve { 0.5 } else { 0.0 },
                    dynamic: if dynamic { occlude_core::DynamicConfig::on() } else { Default::default() },
                    ..Default::default()
                };
                EngineConfig {
                    map: MapConfig { voxel_size_m: vs, sector_bricks: sb },
                    fusion,
                    back_pressure: if coalesce {
                        BackPressure::CoalescePerCamera { per_camera: q }
                    } else {
                        BackPressure::DropOldest { capacity: q }
                    },
                    active_range_m: max_depth + range_extra,
                    range_hysteresis_m: hyst,
                    ram_budget_bytes: ram,
                    ram_cache_bytes: if cache_div == 0 { 0 } else { ram / (4 * cache_div) },
                    max_residency_moves_per_tick: moves,
                    ..Default::default()
                }
            },
        )
}

fn broken_config(mut c: EngineConfig, kind: usize) -> EngineConfig {
    match kind % 8 {
        0 => c.map.voxel_size_m = 0.0,
        1 => c.map.voxel_size_m = f32::NAN,
        2 => c.map.sector_bricks = 0,
        3 => c.fusion.max_depth_m = -1.0,
        4 => c.active_range_m = c.fusion.max_depth_m * 0.5,
        5 => c.back_pressure = BackPressure::DropOldest { capacity: 0 },
        6 => c.ram_cache_bytes = c.ram_budget_bytes + 1,
        _ => c.cost_ewma_alpha = 0.0,
    }
    c
}

// ---------------------------------------------------------------------------------------
// Helpers

fn room_frame(pose: Pose, cam: &DepthCamera, scene: &ShapeScene, seed: u64) -> DepthFrame {
    cam.capture(scene, pose, seed as f64 / 30.0, 0, seed).0
}

fn small_camera() -> DepthCamera {
    DepthCamera { intrinsics: DepthCamera::kinect().intrinsics.downscaled(16), ..DepthCamera::kinect() }
}

/// Apply one op; returns Err(()) only for property violations (asserted inside).
fn apply(e: &mut Engine, op: &Op, dir: &std::path::Path, step: usize) {
    match op {
        Op::Frame(spec) => {
            let f = spec.frame();
            let c = e.config();
            let valid = f.validate().is_ok() && occlude_core::fusion::check_frame_extent(&c.map, &c.fusion, &f).is_ok();
            let before = e.content_digest().unwrap();
            let queued = e.queued();
            let res = e.submit(f);
            assert_eq!(res.is_ok(), valid, "submit accepts exactly the frames that validate");
            if res.is_err() {
                assert_eq!(e.content_digest().unwrap(), before, "rejected frame changed the map");
                assert_eq!(e.queued(), queued, "rejected frame was queued");
            }
        }
        Op::Points { points, origin, camera_id } => {
            let cloud = PointCloud { points: points.clone(), origin: *origin, timestamp_s: step as f64 };
            let c = e.config();
            let valid =
                cloud.validate().is_ok() && occlude_core::fusion::check_cloud_extent(&c.map, &c.fusion, &cloud).is_ok();
            let before = e.content_digest().unwrap();
            let res = e.submit_points(cloud, *camera_id);
            assert_eq!(res.is_ok(), valid);
            if res.is_err() {
                assert_eq!(e.content_digest().unwrap(), before, "rejected cloud changed the map");
            }
        }
        Op::Tick(b) => {
            let r = e.tick(*b);
            assert!(r.memory.accounted_ram_bytes < usize::MAX / 2);
        }
        Op::Evict(i) => {
            // Residency moves finish a frame being fused in slices first: that is new
            // fusion, not the move, so the content is compared from after it.
            e.finish_fusion();
            let res = e.resident_sectors();
            if !res.is_empty() {
                let before = e.content_digest().unwrap();
                assert!(e.evict_sector(res[i % res.len()]));
                assert_eq!(e.content_digest().unwrap(), before, "eviction changed the content");
            }
        }
        Op::Restore(i) => {
            let cold = e.cold_sectors();
            if !cold.is_empty() {
                let before = e.content_digest().unwrap();
                assert!(e.restore_sector(cold[i % cold.len()]).unwrap());
                assert_eq!(e.content_digest().unwrap(), before, "restore changed the content");
            }
        }
        Op::SpillAll => {
            // As for eviction (a frame, a zero-budget tick that starts slicing it, then a
            // spill was the case that showed it).
            e.finish_fusion();
            let before = e.content_digest().unwrap();
            e.spill_all().unwrap();
            assert_eq!(e.content_digest().unwrap(), before, "spill changed the content");
        }
        Op::RemoveCamera(id) => e.remove_camera(*id),
        Op::SaveLoad => {
            // Queued frames are not part of a map file: tick them in first.
            e.tick(f64::INFINITY);
            let path = dir.join(format!("m{step}.occl"));
            e.save(&path).unwrap();
            let loaded = Engine::load_cpu(&path, e.config().clone()).unwrap();
            assert_eq!(loaded.content_digest().unwrap(), e.content_digest().unwrap());
            assert_eq!(loaded.all_sectors(), e.all_sectors());
            let _ = std::fs::remove_file(&path);
        }
    }
}

// ---------------------------------------------------------------------------------------
// Properties

proptest! {
    #![proptest_config(ProptestConfig { cases: 48, max_shrink_iters: 200, ..ProptestConfig::default() })]

    /// Arbitrary sequences of frames, clouds, poses, budgets, residency moves and saves on
    /// arbitrary (valid) configurations never panic, and every step keeps its contract.
    #[test]
    fn arbitrary_sequences_never_panic(config in engine_config(), ops in proptest::collection::vec(op(), 1..14)) {
        let dir = tempfile::tempdir().unwrap();
        let mut e = Engine::cpu(config).unwrap();
        for (i, op) in ops.iter().enumerate() {
            apply(&mut e, op, dir.path(), i);
        }
        e.tick(f64::INFINITY);
        // Whatever happened, the map is still readable in every tier.
        for k in e.all_sectors() {
            prop_assert!(e.sector_voxels(k).unwrap().is_some());
        }
    }

    /// Invalid engine configurations are rejected with an error, never a panic.
    #[test]
    fn invalid_configs_are_rejected(config in engine_config(), kind in 0usize..8) {
        prop_assert!(Engine::cpu(config.clone()).is_ok());
        prop_assert!(Engine::cpu(broken_config(config, kind)).is_err());
    }

    /// Invalid input (pose, intrinsics, buffer size, scale, timestamp, point cloud) always
    /// returns an error and leaves the map bit-identical, in the engine (also after the
    /// next tick) and in the core `Reconstruction`.
    #[test]
    fn invalid_input_leaves_map_bit_identical(
        poses in proptest::collection::vec(valid_pose(), 1..4),
        bad in frame_spec().prop_filter("invalid", |s| s.frame().validate().is_err()),
        bad_points in proptest::collection::vec(point(), 1..30)
            .prop_filter("invalid", |p| p.iter().any(|q| !q.is_finite())),
    ) {
        let scene = ShapeScene::room();
        let cam = small_camera();
        let config = EngineConfig { ram_budget_bytes: 8 << 20, ram_cache_bytes: 1 << 20, ..common::config() };
        let mut e = Engine::cpu(config.clone()).unwrap();
        let mut rec = Reconstruction::new(config.map, config.fusion).unwrap();
        for (i, p) in poses.iter().enumerate() {
            let f = room_frame(*p, &cam, &scene, i as u64);
            e.submit(f.clone()).unwrap();
            e.tick(f64::INFINITY);
            let _ = rec.integrate(&f);
            rec.update_mesh().unwrap();
        }
        let res = e.resident_sectors();
        if let Some(&k) = res.first() {
            e.evict_sector(k);
        }
        let digest = e.content_digest().unwrap();
        let frame = bad.frame();
        prop_assert!(e.submit(frame.clone()).is_err());
        let bad_cloud = PointCloud { points: bad_points, origin: Vec3::ZERO, timestamp_s: 0.0 };
        prop_assert!(e.submit_points(bad_cloud.clone(), 7).is_err());
        prop_assert_eq!(e.queued(), 0);
        prop_assert_eq!(e.content_digest().unwrap(), digest);
        e.tick(f64::INFINITY);
        prop_assert_eq!(e.content_digest().unwrap(), digest, "the tick after a rejection changed the map");
        prop_assert_eq!(e.totals().frames_rejected, 2);

        let core_digest = rec.map().content_digest();
        let core_mesh = rec.mesh();
        prop_assert!(rec.integrate(&frame).is_err());
        prop_assert!(rec.integrate_points(&bad_cloud).is_err());
        prop_assert_eq!(rec.map().content_digest(), core_digest);
        rec.update_mesh().unwrap();
        prop_assert_eq!(rec.mesh(), core_mesh);
    }

    /// Incremental meshing equals batch meshing: an engine that ticks after every frame
    /// under an arbitrary budget (deferring sectors), then drains, has exactly the mesh of
    /// an engine that fused everything and meshed once; both equal the core's full mesh.
    #[test]
    fn incremental_meshing_equals_batch(
        poses in proptest::collection::vec(valid_pose(), 1..6),
        budgets in proptest::collection::vec(prop_oneof![Just(f64::INFINITY), 0.0f64..3.0], 6),
    ) {
        let scene = ShapeScene::room();
        let cam = small_camera();
        let config = EngineConfig { active_range_m: 100.0, cost_model_learning: false, ..common::config() };
        let frames: Vec<_> = poses.iter().enumerate().map(|(i, p)| room_frame(*p, &cam, &scene, i as u64)).collect();
        let mut inc = Engine::cpu(config.clone()).unwrap();
        // Sliced incremental fusion against whole-frame batch fusion.
        let mut batch = Engine::cpu(EngineConfig { slice_fusion: false, ..config.clone() }).unwrap();
        for (i, f) in frames.iter().enumerate() {
            inc.submit(f.clone()).unwrap();
            inc.tick(budgets[i]);
            inc.tick(f64::INFINITY);
        }
        // Drain whatever a zero budget left behind.
        for _ in 0..3 {
            inc.tick(f64::INFINITY);
        }
        let mut rec = Reconstruction::new(config.map, config.fusion).unwrap();
        for f in &frames {
            // Fuse without meshing: a zero budget still fuses one frame per tick (and
            // ticking per frame keeps back-pressure from dropping any).
            batch.submit(f.clone()).unwrap();
            let r = batch.tick(0.0);
            prop_assert_eq!(r.sectors_meshed, 0);
            let _ = rec.integrate(f);
        }
        batch.tick(f64::INFINITY);
        prop_assert_eq!(inc.content_digest().unwrap(), batch.content_digest().unwrap());
        prop_assert!(inc.mesh_queue().is_empty() && batch.mesh_queue().is_empty());
        prop_assert_eq!(inc.meshed_sectors(), batch.meshed_sectors());
        let (mi, mb) = (inc.merged_mesh(), batch.merged_mesh());
        prop_assert_eq!(&mi, &mb, "incremental mesh differs from batch mesh");
        // The core's incremental mesher agrees with its own full extraction.
        rec.update_mesh().unwrap();
        let full = occlude_core::mesh::mesh_all(rec.map(), config.fusion.min_weight_for_mesh);
        prop_assert_eq!(rec.mesh().triangle_count(), full.triangle_count());
        prop_assert_eq!(mi.triangle_count(), full.triangle_count());
    }

    /// Save → load round-trips bit-exactly whatever the tiers hold: same digest, same
    /// sectors, and saving the loaded map writes a byte-identical file.
    #[test]
    fn save_load_roundtrip_is_bit_exact(
        poses in proptest::collection::vec(valid_pose(), 1..5),
        evict in proptest::collection::vec(any::<usize>(), 0..6),
        spill in any::<bool>(),
    ) {
        let scene = ShapeScene::room();
        let cam = small_camera();
        let config = EngineConfig { ram_cache_bytes: 16 << 10, ..common::config() };
        let dir = tempfile::tempdir().unwrap();
        let mut e = Engine::cpu(config.clone()).unwrap();
        for (i, p) in poses.iter().enumerate() {
            e.submit(room_frame(*p, &cam, &scene, i as u64)).unwrap();
            e.tick(f64::INFINITY);
        }
        for i in evict {
            let r = e.resident_sectors();
            if !r.is_empty() {
                e.evict_sector(r[i % r.len()]);
            }
        }
        if spill {
            e.spill_all().unwrap();
        }
        let (a, b) = (dir.path().join("a.occl"), dir.path().join("b.occl"));
        e.save(&a).unwrap();
        let mut loaded = Engine::load_cpu(&a, config.clone()).unwrap();
        prop_assert_eq!(loaded.content_digest().unwrap(), e.content_digest().unwrap());
        prop_assert_eq!(loaded.all_sectors(), e.all_sectors());
        prop_assert_eq!(loaded.totals().frames_fused, e.totals().frames_fused);
        loaded.save(&b).unwrap();
        prop_assert!(std::fs::read(&a).unwrap() == std::fs::read(&b).unwrap(), "re-saved file differs");
        // Every loaded sector decodes to exactly the voxels of the original.
        for k in e.all_sectors() {
            prop_assert_eq!(loaded.sector_voxels(k).unwrap(), e.sector_voxels(k).unwrap());
        }
    }

    /// A damaged map file (any flipped byte, any truncation) is rejected with an error:
    /// never a panic, never a half-loaded engine.
    #[test]
    fn damaged_map_files_are_rejected(pose in valid_pose(), flips in proptest::collection::vec((any::<usize>(), 1u8..=255), 1..4), cut in any::<usize>()) {
        let scene = ShapeScene::room();
        let cam = small_camera();
        let dir = tempfile::tempdir().unwrap();
        let mut e = common::engine();
        e.submit(room_frame(pose, &cam, &scene, 1)).unwrap();
        e.tick(f64::INFINITY);
        let path = dir.path().join("m.occl");
        e.save(&path).unwrap();
        let good = std::fs::read(&path).unwrap();
        let mut bad = good.clone();
        for (at, x) in &flips {
            let n = bad.len();
            bad[at % n] ^= x;
        }
        std::fs::write(&path, &bad).unwrap();
        prop_assert!(Engine::load_cpu(&path, common::config()).is_err());
        std::fs::write(&path, &good[..cut % good.len()]).unwrap();
        prop_assert!(Engine::load_cpu(&path, common::config()).is_err());
    }
}

// ---------------------------------------------------------------------------------------
// Regression tests for bugs the properties found, and the fuzz corpus of the engine's
// readers.

/// A camera or point past the map's addressable extent (±2²⁰ voxels) used to overflow
/// `i32` brick arithmetic (a panic in debug builds, wrapped keys in release); now it is
/// rejected at submit and by the core integrator, and the map is untouched.
#[test]
fn far_input_is_rejected_not_overflowed() {
    let scene = ShapeScene::room();
    let cam = small_camera();
    let mut e = common::engine();
    let mut rec = Reconstruction::new(common::config().map, common::config().fusion).unwrap();
    let good = room_frame(common::poses(1)[0], &cam, &scene, 0);
    e.submit(good.clone()).unwrap();
    e.tick(f64::INFINITY);
    rec.integrate(&good).unwrap();
    let (d, dc) = (e.content_digest().unwrap(), rec.map().content_digest());
    for far in [3e9f32, -1e6, 4.2e4] {
        let mut f = good.clone();
        f.world_from_camera.translation = Vec3::new(far, 1.0, 0.0);
        assert!(matches!(
            e.submit(f.clone()),
            Err(occlude_engine::EngineError::Core(occlude_core::Error::InvalidPose(_)))
        ));
        assert!(rec.integrate(&f).is_err());
        let cloud = PointCloud { points: vec![Vec3::new(0.0, 1.0, far)], origin: Vec3::ZERO, timestamp_s: 0.0 };
        assert!(e.submit_points(cloud.clone(), 3).is_err());
        assert!(rec.integrate_points(&cloud).is_err());
    }
    e.tick(f64::INFINITY);
    assert_eq!((e.content_digest().unwrap(), rec.map().content_digest()), (d, dc));
    // Just inside the extent still works (4 cm voxels: ±41.9 km).
    let mut f = good.clone();
    f.world_from_camera.translation = Vec3::new(4.0e4, 1.0, 0.0);
    e.submit(f).unwrap();
    e.tick(f64::INFINITY);
}

/// Map files with a repeated sector, or a sector holding a brick of another sector, are
/// rejected at load (before, the duplicate double-counted RAM and the stray brick only
/// failed at restore, losing the sector).
#[test]
fn malformed_sector_records_are_rejected_at_load() {
    let dir = tempfile::tempdir().unwrap();
    let mut e = common::engine();
    for f in common::frames(2, 0) {
        e.submit(f).unwrap();
        e.tick(f64::INFINITY);
    }
    let path = dir.path().join("m.occl");
    e.save(&path).unwrap();
    let bytes = std::fs::read(&path).unwrap();
    // Rebuild the file with the first record twice.
    let hlen = u32::from_le_bytes(bytes[12..16].try_into().unwrap()) as usize;
    let rec0 = 16 + hlen;
    let blen = u32::from_le_bytes(bytes[rec0 + 8..rec0 + 12].try_into().unwrap()) as usize;
    let record = bytes[rec0..rec0 + 12 + blen].to_vec();
    let mut header: serde_json::Value = serde_json::from_slice(&bytes[16..16 + hlen]).unwrap();
    header["sectors"] = serde_json::json!(header["sectors"].as_u64().unwrap() + 1);
    let hj = serde_json::to_vec(&header).unwrap();
    let mut body = bytes[..12].to_vec();
    body.extend_from_slice(&(hj.len() as u32).to_le_bytes());
    body.extend_from_slice(&hj);
    body.extend_from_slice(&record);
    body.extend_from_slice(&bytes[rec0..bytes.len() - 12]);
    let crc = crc32fast_hash(&body);
    body.extend_from_slice(&crc.to_le_bytes());
    body.extend_from_slice(b"OCCLEND\0");
    std::fs::write(&path, &body).unwrap();
    let err = Engine::load_cpu(&path, common::config()).unwrap_err().to_string();
    assert!(err.contains("twice"), "{err}");
}

fn crc32fast_hash(b: &[u8]) -> u32 {
    // CRC-32 (IEEE), bitwise: the test does not depend on the engine's crc crate.
    let mut c = !0u32;
    for &x in b {
        c ^= x as u32;
        for _ in 0..8 {
            c = if c & 1 != 0 { (c >> 1) ^ 0xEDB8_8320 } else { c >> 1 };
        }
    }
    !c
}

/// The seeds of the `map_file` and `sector_blob` fuzz targets (rewritten with
/// `OCCLUDE_WRITE_FUZZ_CORPUS=1`), and a replay of their committed corpora on stable.
#[test]
fn engine_fuzz_corpus_replays_cleanly() {
    let root = std::path::Path::new(env!("CARGO_MANIFEST_DIR")).join("../../fuzz/corpus");
    // The geometry of the fuzz target `map_file`.
    let config = EngineConfig {
        map: MapConfig { voxel_size_m: 0.04, sector_bricks: 2 },
        fusion: FusionConfig { max_depth_m: 4.0, ..Default::default() },
        active_range_m: 6.0,
        ram_budget_bytes: 64 << 20,
        ram_cache_bytes: 16 << 20,
        ..Default::default()
    };
    if std::env::var_os("OCCLUDE_WRITE_FUZZ_CORPUS").is_some() {
        let dir = tempfile::tempdir().unwrap();
        let cam = DepthCamera { intrinsics: DepthCamera::kinect().intrinsics.downscaled(32), ..DepthCamera::kinect() };
        let mut e = Engine::cpu(config.clone()).unwrap();
        let p = Pose::look_at(Vec3::new(2.0, 1.0, 1.5), Vec3::new(3.0, 0.4, 2.5), Vec3::Y);
        e.submit(room_frame(p, &cam, &ShapeScene::room(), 0)).unwrap();
        e.tick(f64::INFINITY);
        let path = dir.path().join("seed.occl");
        e.save(&path).unwrap();
        let file = std::fs::read(&path).unwrap();
        for (d, name, bytes) in [
            ("map_file", "seed-repair", [&[1u8][..], &file].concat()),
            ("map_file", "seed-raw", [&[0u8][..], &file].concat()),
        ] {
            std::fs::create_dir_all(root.join(d)).unwrap();
            std::fs::write(root.join(d).join(name), bytes).unwrap();
        }
        let k = e.all_sectors()[0];
        let blob = occlude_engine::codec::encode(&e.sector_voxels(k).unwrap().unwrap());
        std::fs::create_dir_all(root.join("sector_blob")).unwrap();
        std::fs::write(root.join("sector_blob/seed"), blob).unwrap();
    }
    let mut n = 0;
    let tmp = tempfile::tempdir().unwrap();
    for target in ["map_file", "sector_blob"] {
        let Ok(entries) = std::fs::read_dir(root.join(target)) else {
            println!("skipping corpus replay of {target}: fuzz/corpus/{target} missing");
            continue;
        };
        for entry in entries {
            let data = std::fs::read(entry.unwrap().path()).unwrap();
            n += 1;
            if target == "sector_blob" {
                if let Ok(s) = occlude_engine::codec::decode(&data) {
                    assert_eq!(occlude_engine::codec::decode(&occlude_engine::codec::encode(&s)).unwrap(), s);
                }
                continue;
            }
            let Some((&mode, body)) = data.split_first() else { continue };
            let mut bytes = body.to_vec();
            if mode & 1 == 1 && bytes.len() >= 12 {
                let m = bytes.len() - 12;
                let crc = crc32fast_hash(&bytes[..m]);
                bytes[m..m + 4].copy_from_slice(&crc.to_le_bytes());
                bytes[m + 4..].copy_from_slice(b"OCCLEND\0");
            }
            let p = tmp.path().join("replay.occl");
            std::fs::write(&p, &bytes).unwrap();
            if let Ok(e) = Engine::load_cpu(&p, config.clone()) {
                for k in e.all_sectors() {
                    let _ = e.sector_voxels(k);
                }
            }
        }
    }
    println!("replayed {n} engine corpus files");
}

//! CPU ↔ GPU parity of the moving-object mechanisms (`FusionConfig::dynamic`: free-space
//! carving along rays, decay of in-view voxels without a return, change detection with
//! change windows) on the dynamic worlds of `occlude_sim::dynamic`, at reduced
//! resolution for lavapipe: voxels after every frame, the voxels each frame cleared or
//! reset, bricks changed, the final mesh, the ghost area and time-to-clear per vacated
//! spot.
//!
//! With `OCCLUDE_REQUIRE_GPU=1` (set by `.ci/run`) a missing adapter fails these tests;
//! otherwise they print "skipping: no GPU adapter" and return.

#![allow(clippy::unwrap_used)] // unwrap is fine in tests (DESIGN: conventions)

use occlude_core::{DepthData, DepthFrame, DynamicConfig, FusionConfig, MapConfig, Mesh, Reconstruction, Weighting};
use occlude_gpu::{open_backend, BackendPreference, DeviceConfig, GpuReconstruction};
use occlude_sim::dynamic::{ghost_area_m2, DynamicWorld, GhostTracker, View, GHOST_DIST_VOXELS};
use occlude_sim::sensor::{DepthCamera, NoiseModel};
use std::time::Instant;

/// Largest difference of the i16 TSDF of a voxel between the backends, in quantisation
/// steps (1/32767 of the truncation distance).
const TSDF_STEPS: i32 = 1;
/// Largest difference of the u16 8.8 weight, in steps (1/256 observation).
const WEIGHT_STEPS: i32 = 1;
/// Fraction of the voxels either backend holds that may differ by more than the steps
/// above (or be held by one backend only): a voxel projecting within float rounding of
/// a pixel border may sample the neighbouring pixel, and a brick whose change decision
/// is that close can reset a few voxels one frame apart.
const MISMATCH_FRACTION: f64 = 1e-3;
/// Per frame: the voxels each backend cleared or reset (weight went down: carving,
/// decay, change-detection reset) may differ in this fraction of their union.
const RESET_SET_FRACTION: f64 = 1e-3;
/// Bricks changed per frame (the sectors marked for re-meshing) may differ by this
/// fraction.
const BRICKS_CHANGED_FRACTION: f64 = 1e-3;
/// Relative triangle-count difference of the final meshes.
const TRIANGLE_COUNT_TOLERANCE: f64 = 0.01;
/// Ghost area (m²) may differ by this much absolute, plus [`GHOST_AREA_RELATIVE`].
const GHOST_AREA_ABS_M2: f64 = 0.002;
/// Relative part of the ghost-area tolerance.
const GHOST_AREA_RELATIVE: f64 = 0.05;
/// Time-to-clear per vacated spot may differ by this many frames at 30 Hz.
const TIME_TO_CLEAR_FRAMES: f64 = 1.0;

fn require_gpu() -> bool {
    std::env::var("OCCLUDE_REQUIRE_GPU").is_ok_and(|v| v == "1")
}

fn gpu(map: MapConfig, fusion: FusionConfig) -> Option<GpuReconstruction> {
    match GpuReconstruction::new(map, fusion, &DeviceConfig::default()) {
        Ok(g) => Some(g),
        Err(e) if require_gpu() => panic!("OCCLUDE_REQUIRE_GPU=1 but the GPU backend failed to open: {e}"),
        Err(e) => {
            eprintln!("skipping: no GPU adapter ({e})");
            None
        }
    }
}

fn camera(downscale: u32) -> DepthCamera {
    DepthCamera {
        intrinsics: DepthCamera::kinect().intrinsics.downscaled(downscale),
        noise: NoiseModel::None,
        max_range_m: 10.0,
    }
}

/// Invalidate the left `fraction` of the image (0 and NaN on alternate rows): surfaces
/// seen there before are now in view without a return, which is what decay acts on.
fn blank_left(frame: &mut DepthFrame, fraction: f32) {
    let w = frame.intrinsics.width as usize;
    let cut = (w as f32 * fraction) as usize;
    match &mut frame.depth {
        DepthData::U16 { data, .. } => {
            data.iter_mut().enumerate().filter(|(i, _)| i % w < cut).for_each(|(_, d)| *d = 0)
        }
        DepthData::F32(data) => data
            .iter_mut()
            .enumerate()
            .filter(|(i, _)| i % w < cut)
            .for_each(|(i, d)| *d = if (i / w).is_multiple_of(2) { 0.0 } else { f32::NAN }),
    }
}

fn tsdf_i(v: u32) -> i32 {
    (v as u16 as i16) as i32
}

fn weight_i(v: u32) -> i32 {
    (v >> 16) as i32
}

/// Slot-indexed voxel words of the CPU map and of the GPU pool, brick by brick in key
/// order (both backends allocate the same keys).
fn words_by_key(cpu: &Reconstruction, g: &mut GpuReconstruction) -> (Vec<u32>, Vec<u32>) {
    assert_eq!(cpu.map().brick_keys(), g.index().brick_keys(), "both backends allocate the same bricks");
    let gw = g.download_voxels().unwrap();
    let (mut a, mut b) = (Vec::new(), Vec::new());
    for key in cpu.map().brick_keys() {
        a.extend_from_slice(cpu.map().brick(key).unwrap());
        let s = g.index().slot(key).unwrap() as usize;
        b.extend_from_slice(&gw[s * 512..(s + 1) * 512]);
    }
    (a, b)
}

#[derive(Debug, Default)]
struct VoxelDiff {
    /// Voxels held (non-zero) by either backend.
    held: usize,
    /// Beyond the step tolerances, or held by one backend only.
    mismatched: usize,
    /// Of those, held by one backend only (cleared on the other).
    one_sided: usize,
    max_tsdf_steps: i32,
    max_weight_steps: i32,
}

fn compare(a: &[u32], b: &[u32]) -> VoxelDiff {
    let mut d = VoxelDiff::default();
    for (&x, &y) in a.iter().zip(b) {
        if x == 0 && y == 0 {
            continue;
        }
        d.held += 1;
        if (x == 0) != (y == 0) {
            d.mismatched += 1;
            d.one_sided += 1;
            continue;
        }
        let (dt, dw) = ((tsdf_i(x) - tsdf_i(y)).abs(), (weight_i(x) - weight_i(y)).abs());
        if dt > TSDF_STEPS || dw > WEIGHT_STEPS {
            d.mismatched += 1;
        } else {
            d.max_tsdf_steps = d.max_tsdf_steps.max(dt);
            d.max_weight_steps = d.max_weight_steps.max(dw);
        }
    }
    d
}

/// Voxel positions (in the key-ordered word arrays) whose weight went down this frame:
/// cleared by carving or decay, or reset by change detection. Bricks allocated this frame
/// start at zero.
fn lowered(before: &[u32], after: &[u32], out: &mut Vec<bool>) {
    out.clear();
    out.extend(after.iter().enumerate().map(|(i, &v)| before.get(i).is_some_and(|&o| (v >> 16) < (o >> 16))));
}

/// Before/after word arrays need the same brick order: a frame may allocate bricks
/// anywhere in key order, so re-key the previous frame's words onto the new keys.
fn rekey(prev_keys: &[occlude_core::BrickKey], prev: &[u32], keys: &[occlude_core::BrickKey]) -> Vec<u32> {
    let mut out = vec![0u32; keys.len() * 512];
    let mut j = 0;
    for (i, k) in keys.iter().enumerate() {
        while j < prev_keys.len() && prev_keys[j] < *k {
            j += 1;
        }
        if j < prev_keys.len() && prev_keys[j] == *k {
            out[i * 512..(i + 1) * 512].copy_from_slice(&prev[j * 512..(j + 1) * 512]);
        }
    }
    out
}

#[derive(Debug, Default)]
struct Totals {
    frames: usize,
    worst_mismatch: f64,
    worst_one_sided: f64,
    worst_reset_diff: f64,
    reset_voxels: usize,
    worst_changed_diff: f64,
    max_tsdf_steps: i32,
    max_weight_steps: i32,
    cpu_ms: f64,
    gpu_ms: f64,
}

/// Fuse `frames` of `world` (30 Hz frame indices) on both backends and compare after
/// every frame; from frame `blank.0` on, the left `blank.1` of each image is invalid.
/// Returns the totals and both reconstructions.
fn fuse_both(
    world: &DynamicWorld,
    cam: &DepthCamera,
    map: MapConfig,
    fusion: FusionConfig,
    frames: impl Iterator<Item = usize>,
    blank: Option<(usize, f32)>,
    what: &str,
) -> Option<(Totals, Reconstruction, GpuReconstruction)> {
    let mut g = gpu(map, fusion)?;
    let mut cpu = Reconstruction::new(map, fusion).unwrap();
    let mut t = Totals::default();
    let (mut prev_keys, mut prev_cpu, mut prev_gpu) = (Vec::new(), Vec::new(), Vec::new());
    let (mut lc, mut lg) = (Vec::new(), Vec::new());
    for i in frames {
        let time = i as f64 / 30.0;
        let (mut frame, _) = cam.capture(&world.at(time), world.camera(time), time, 0, i as u64);
        if let Some((_, fraction)) = blank.filter(|b| i >= b.0) {
            blank_left(&mut frame, fraction);
        }
        let t0 = Instant::now();
        let sc = cpu.integrate(&frame).unwrap();
        let t1 = Instant::now();
        let sg = g.integrate(&frame).unwrap();
        t.cpu_ms += (t1 - t0).as_secs_f64() * 1e3;
        t.gpu_ms += t1.elapsed().as_secs_f64() * 1e3;
        t.frames += 1;
        assert_eq!(
            (sc.valid, sc.bricks_allocated, sc.bricks_visited),
            (sg.valid, sg.bricks_allocated, sg.bricks_visited),
            "{what}, frame {i}: same input, same allocation"
        );
        let cd = (sc.bricks_changed as f64 - sg.bricks_changed as f64).abs() / sc.bricks_changed.max(1) as f64;
        t.worst_changed_diff = t.worst_changed_diff.max(cd);
        let keys = cpu.map().brick_keys();
        let (a, b) = words_by_key(&cpu, &mut g);
        let d = compare(&a, &b);
        let held = d.held.max(1) as f64;
        t.worst_mismatch = t.worst_mismatch.max(d.mismatched as f64 / held);
        t.worst_one_sided = t.worst_one_sided.max(d.one_sided as f64 / held);
        t.max_tsdf_steps = t.max_tsdf_steps.max(d.max_tsdf_steps);
        t.max_weight_steps = t.max_weight_steps.max(d.max_weight_steps);
        lowered(&rekey(&prev_keys, &prev_cpu, &keys), &a, &mut lc);
        lowered(&rekey(&prev_keys, &prev_gpu, &keys), &b, &mut lg);
        let union = lc.iter().zip(&lg).filter(|(x, y)| **x || **y).count();
        let differ = lc.iter().zip(&lg).filter(|(x, y)| x != y).count();
        t.reset_voxels += lc.iter().filter(|x| **x).count();
        t.worst_reset_diff = t.worst_reset_diff.max(differ as f64 / union.max(1) as f64);
        (prev_keys, prev_cpu, prev_gpu) = (keys, a, b);
    }
    eprintln!(
        "{what}: {} frames; worst frame: {:.2e} of voxels beyond {TSDF_STEPS} tsdf / {WEIGHT_STEPS} weight step \
         ({:.2e} held by one backend only), cleared/reset sets differ in {:.2e} ({} resets in all), bricks \
         changed differ by {:.2e}; max diff among matched: {} tsdf / {} weight steps; fusion {:.2} ms/frame CPU, \
         {:.2} ms/frame GPU (incl. readback)",
        t.frames,
        t.worst_mismatch,
        t.worst_one_sided,
        t.worst_reset_diff,
        t.reset_voxels,
        t.worst_changed_diff,
        t.max_tsdf_steps,
        t.max_weight_steps,
        t.cpu_ms / t.frames as f64,
        t.gpu_ms / t.frames as f64,
    );
    assert!(t.worst_mismatch <= MISMATCH_FRACTION, "{what}: voxels differ: {t:?}");
    assert!(t.worst_reset_diff <= RESET_SET_FRACTION, "{what}: cleared/reset voxels differ: {t:?}");
    assert!(t.worst_changed_diff <= BRICKS_CHANGED_FRACTION, "{what}: changed bricks differ: {t:?}");
    Some((t, cpu, g))
}

fn check_mesh(what: &str, cpu: &Mesh, gpu: &Mesh) {
    let (nc, ng) = (cpu.triangle_count(), gpu.triangle_count());
    let rel = (nc as f64 - ng as f64).abs() / nc.max(1) as f64;
    eprintln!("{what}: triangles cpu {nc} gpu {ng} (rel diff {rel:.2e})");
    assert!(nc > 100, "{what}: CPU mesh too small to compare ({nc})");
    assert!(rel <= TRIANGLE_COUNT_TOLERANCE, "{what}: triangle counts differ by {rel:.3e}");
}

fn ghost_close(a: f64, b: f64) -> bool {
    (a - b).abs() <= GHOST_AREA_ABS_M2 + GHOST_AREA_RELATIVE * a.max(b)
}

/// The tested preset (free-space visiting and change detection) on the walking person,
/// through the standing phase, the walk and after the exit.
#[test]
fn person_change_detection_matches_cpu() {
    let world = DynamicWorld::person();
    let map = MapConfig::with_voxel_size(0.04);
    let fusion = FusionConfig { dynamic: DynamicConfig::on(), ..Default::default() };
    let cam = camera(4);
    let Some((t, mut cpu, mut g)) = fuse_both(&world, &cam, map, fusion, (0..105).step_by(3), None, "person") else {
        return;
    };
    assert!(t.reset_voxels > 100, "the person's ghost must be reset or cleared ({})", t.reset_voxels);
    cpu.update_mesh().unwrap();
    g.update_mesh().unwrap();
    let (mc, mg) = (cpu.mesh(), g.mesh().unwrap());
    check_mesh("person", &mc, &mg);
    let truth = world.at(104.0 / 30.0);
    let dist = GHOST_DIST_VOXELS * map.voxel_size_m;
    let (ac, ag) = (ghost_area_m2(&mc, &truth, dist, None, None), ghost_area_m2(&mg, &truth, dist, None, None));
    eprintln!("person: final ghost area cpu {ac:.5} m², gpu {ag:.5} m²");
    assert!(ghost_close(ac, ag), "ghost areas differ: cpu {ac} gpu {ag}");
}

/// The dynamic kernel with the band along the normal (the scale image after the depth).
#[test]
fn normal_band_change_detection_matches_cpu() {
    let world = DynamicWorld::person();
    let map = MapConfig::with_voxel_size(0.04);
    let fusion = FusionConfig { dynamic: DynamicConfig::on(), normal_band_min_cos: 0.2, ..Default::default() };
    let frames = (0..105).step_by(7);
    let Some((_, mut cpu, mut g)) = fuse_both(&world, &camera(4), map, fusion, frames, None, "normal band") else {
        return;
    };
    cpu.update_mesh().unwrap();
    g.update_mesh().unwrap();
    check_mesh("normal band", &cpu.mesh(), &g.mesh().unwrap());
}

/// Every branch of the dynamic kernel: decay (pixels without a return), carving with
/// 1/z² weighting and a weight cap, beyond-range returns (max depth inside the room),
/// a higher change threshold and a short change window, on the swinging door; the left
/// third of the image goes blank late in the run.
#[test]
fn door_decay_carving_and_far_returns_match_cpu() {
    let world = DynamicWorld::door();
    let map = MapConfig::with_voxel_size(0.04);
    let fusion = FusionConfig {
        max_depth_m: 3.4,
        carve_weight: 0.5,
        weighting: Weighting::InverseDepthSquared,
        max_weight: 16.0,
        dynamic: DynamicConfig {
            visit_free_space: true,
            change_min_voxels: 4,
            change_window_frames: 4,
            decay_weight: 0.25,
            reset_weight: 0.5,
            confident_margin_voxels: 1.0,
        },
        ..Default::default()
    };
    let cam = camera(4);
    let Some((t, mut cpu, mut g)) = fuse_both(&world, &cam, map, fusion, (15..75).step_by(2), Some((55, 0.33)), "door")
    else {
        return;
    };
    assert!(t.reset_voxels > 100, "carving, decay and resets must lower weights ({})", t.reset_voxels);
    cpu.update_mesh().unwrap();
    g.update_mesh().unwrap();
    check_mesh("door", &cpu.mesh(), &g.mesh().unwrap());
}

/// Decay alone (no free-space visiting, no change detection) takes the dynamic kernel
/// too; the hand world has a near object and the room beyond it, and the left half of
/// the image goes blank halfway through.
#[test]
fn hand_decay_only_matches_cpu() {
    let world = DynamicWorld::hand();
    let map = MapConfig::with_voxel_size(0.04);
    let fusion =
        FusionConfig { dynamic: DynamicConfig { decay_weight: 0.5, ..Default::default() }, ..Default::default() };
    let Some((t, _, _)) =
        fuse_both(&world, &camera(4), map, fusion, (20..70).step_by(5), Some((45, 0.5)), "hand, decay only")
    else {
        return;
    };
    assert!(t.reset_voxels > 100, "decay must lower weights ({})", t.reset_voxels);
}

/// Ghost area per frame (time s, m²) and time-to-clear per vacated spot.
type GhostRun = (Vec<(f64, f64)>, Vec<(String, Option<f64>)>);

/// What `DynamicWorld::run` measures (ghost area per frame, time-to-clear per vacated
/// spot), on either backend: the same loop at 30 Hz with a re-mesh after every frame.
fn run_on(world: &DynamicWorld, cam: &DepthCamera, map: MapConfig, backend: &mut Reconstruction) -> GhostRun {
    let mut ghosts = GhostTracker::new(world, map.voxel_size_m);
    for i in 0..(world.duration_s * 30.0) as usize {
        let t = i as f64 / 30.0;
        let truth = world.at(t);
        let pose = world.camera(t);
        let (frame, clean) = cam.capture(&truth, pose, t, 0, i as u64);
        backend.integrate(&frame).unwrap();
        backend.update_mesh().unwrap();
        let view = View { intrinsics: &cam.intrinsics, world_from_camera: &pose, clean_depth: &clean };
        ghosts.observe(world, t, &backend.mesh(), &truth, view);
    }
    ghosts.finish(world)
}

/// The ghost metric on the GPU backend: `open_backend` no longer falls back for dynamic
/// configs, and time-to-clear per vacated spot and the ghost area over the run match the
/// CPU's (the CPU side also equals `DynamicWorld::run`).
#[test]
fn ghost_metric_on_gpu_matches_cpu() {
    let map = MapConfig::with_voxel_size(0.04);
    let fusion = FusionConfig { dynamic: DynamicConfig::on(), ..Default::default() };
    let cam = camera(4);
    for world in [DynamicWorld::person(), DynamicWorld::hand()] {
        let (gb, reason) = open_backend(map, fusion, BackendPreference::Auto, &DeviceConfig::default()).unwrap();
        if gb.name() != "gpu" {
            assert!(!require_gpu(), "OCCLUDE_REQUIRE_GPU=1 but the dynamic config fell back: {reason:?}");
            eprintln!("skipping: no GPU adapter ({reason:?})");
            return;
        }
        assert!(reason.is_none());
        let mut gb = Reconstruction::with_backend(gb).unwrap();
        let mut cb = Reconstruction::new(map, fusion).unwrap();
        let (cs, ct) = run_on(&world, &cam, map, &mut cb);
        let (gs, gt) = run_on(&world, &cam, map, &mut gb);
        let oracle = world.run(&cam, map, fusion, true).unwrap();
        eprintln!("{}: time to clear cpu {ct:?}, gpu {gt:?}", world.name);
        assert_eq!(ct, oracle.time_to_clear_s, "{}: the loop here is DynamicWorld::run's", world.name);
        for ((spot, c), (_, g)) in ct.iter().zip(&gt) {
            let c = c.unwrap_or_else(|| panic!("{spot}: never cleared on the CPU"));
            let g = g.unwrap_or_else(|| panic!("{spot}: never cleared on the GPU"));
            assert!((c - g).abs() <= TIME_TO_CLEAR_FRAMES / 30.0 + 1e-9, "{spot}: time to clear cpu {c} gpu {g}");
        }
        let worst = cs.iter().zip(&gs).map(|(c, g)| (c.1 - g.1).abs()).fold(0.0, f64::max);
        let (lc, lg) = (cs.last().unwrap().1, gs.last().unwrap().1);
        eprintln!("{}: ghost area worst frame diff {worst:.5} m², final cpu {lc:.5} gpu {lg:.5} m²", world.name);
        for (c, g) in cs.iter().zip(&gs) {
            assert!(ghost_close(c.1, g.1), "{}: t = {:.2} s ghost area cpu {} gpu {}", world.name, c.0, c.1, g.1);
        }
    }
}

//! Structural checks of the GPU path through its device counters (`GpuCounters`), not
//! timings: what a steady-state fusion and mesh update ask of the device after warm-up.
//!
//! The numbers asserted are what the code achieves today: a mesh update is three
//! dispatches (count, scan, one emit over all dirty sectors) whatever the number of dirty
//! sectors, one submission and one wait; issue 14's targets are lower still (one
//! submission for fusion + meshing together, no blocking wait on the hot path).
//!
//! With `OCCLUDE_REQUIRE_GPU=1` a missing adapter fails these tests.

#![allow(clippy::unwrap_used)] // unwrap is fine in tests (DESIGN: conventions)

use glam::Vec3;
use occlude_core::{FusionConfig, MapConfig, SectorKey};
use occlude_gpu::{DeviceConfig, GpuReconstruction, MeshBufferConfig};
use occlude_sim::scene::ShapeScene;
use occlude_sim::sensor::{DepthCamera, NoiseModel};
use occlude_sim::trajectory::orbit;

fn gpu(map: MapConfig) -> Option<GpuReconstruction> {
    match GpuReconstruction::new(map, FusionConfig::default(), &DeviceConfig::default()) {
        Ok(g) => Some(g),
        Err(e) if std::env::var("OCCLUDE_REQUIRE_GPU").is_ok_and(|v| v == "1") => {
            panic!("OCCLUDE_REQUIRE_GPU=1 but the GPU backend failed to open: {e}")
        }
        Err(e) => {
            eprintln!("skipping: no GPU adapter ({e})");
            None
        }
    }
}

fn room_frames(n: usize) -> Vec<occlude_core::DepthFrame> {
    let scene = ShapeScene::room();
    let cam = DepthCamera {
        intrinsics: DepthCamera::kinect().intrinsics.downscaled(4),
        noise: NoiseModel::None,
        max_range_m: 10.0,
    };
    orbit(Vec3::new(0.3, 0.8, 0.0), 1.6, 1.4, n, 30.0, 0.5)
        .iter()
        .enumerate()
        .map(|(i, tp)| cam.capture(&scene, tp.pose, tp.t_s, 0, i as u64).0)
        .collect()
}

#[test]
fn steady_state_structure_by_counters() {
    let map = MapConfig { voxel_size_m: 0.04, sector_bricks: 4 };
    let Some(mut g) = gpu(map) else { return };
    let frames = room_frames(2);
    // Warm-up: the same views until every buffer has its steady size and class.
    for _ in 0..3 {
        for f in &frames {
            g.integrate(f).unwrap();
            g.update_mesh().unwrap();
        }
    }
    let overflows = g.stats().overflows;

    g.take_counters();
    g.integrate(&frames[0]).unwrap();
    let fuse = g.take_counters();
    assert_eq!(fuse.buffers_created, 0, "fusion creates no buffer in steady state: {fuse}");
    assert_eq!(fuse.submissions, 1, "one submission per fused frame: {fuse}");
    assert_eq!(fuse.blocking_waits, 1, "fusion waits once (its completion or timestamps): {fuse}");
    assert_eq!(fuse.dispatches, 1, "no fresh slot to clear, one fusion dispatch: {fuse}");
    assert_eq!(fuse.uploads, 3, "depth, visit list and params: {fuse}");

    g.update_mesh().unwrap();
    let mesh = g.take_counters();
    assert_eq!(g.stats().overflows, overflows, "no overflow in steady state");
    assert_eq!(mesh.buffers_created, 0, "meshing creates no buffer in steady state: {mesh}");
    assert_eq!(mesh.submissions, 1, "one submission per mesh update: {mesh}");
    assert_eq!(mesh.blocking_waits, 1, "one readback of the counts (and timestamps): {mesh}");
    assert!(mesh.bytes_read_back < 64 * 1024, "only counts come back, no vertices: {mesh}");

    // Dispatches of an explicit re-mesh: count, scan and one emit over all the sectors
    // (the mesh arena is one chunk here), whatever their number.
    let keys: Vec<SectorKey> = g.sector_keys();
    assert!(keys.len() > 2, "the room spans several sectors");
    for n in [1, keys.len()] {
        g.take_counters();
        g.update_mesh_sectors(&keys[..n]).unwrap();
        let c = g.take_counters();
        assert_eq!(c.dispatches, 3, "count + scan + one emit for {n} sectors: {c}");
        assert_eq!(c.submissions, 1, "{c}");
        assert_eq!(c.buffers_created, 0, "{c}");
        // Bricks, ranges, mesh params and the per-sector parameter array; no neighbour
        // row (no brick was allocated or freed).
        assert_eq!(c.uploads, 4, "{c}");
    }
    // Cumulative counters are the sum of the deltas taken.
    let total = g.counters();
    assert!(total.submissions >= fuse.submissions + mesh.submissions + 2);
}

#[test]
fn readback_is_counted() {
    let map = MapConfig { voxel_size_m: 0.04, sector_bricks: 4 };
    let Some(mut g) = gpu(map) else { return };
    let frames = room_frames(1);
    g.integrate(&frames[0]).unwrap();
    g.update_mesh().unwrap();
    g.take_counters();
    let meshes = g.sector_meshes().unwrap();
    let c = g.take_counters();
    let vertices: usize = meshes.iter().map(|(_, m)| m.positions.len()).sum();
    assert!(vertices > 0);
    assert_eq!(c.bytes_read_back, vertices as u64 * 24, "24-byte vertices read back: {c}");
    assert_eq!((c.submissions, c.blocking_waits, c.dispatches), (1, 1, 0), "{c}");
}

#[test]
fn overflow_is_re_emitted_without_another_wait() {
    let map = MapConfig { voxel_size_m: 0.04, sector_bricks: 4 };
    let Some(mut g) = gpu(map) else { return };
    // Ranges far too small for the room: most sectors overflow their first range.
    g.mesh_buffers = MeshBufferConfig { initial_triangles: 16, grow_at_fill: 0.8, first_triangles_per_brick: 0 };
    let frames = room_frames(1);
    g.integrate(&frames[0]).unwrap();
    g.take_counters();
    g.update_mesh().unwrap();
    let c = g.take_counters();
    let overflowed = g.stats().overflows;
    assert!(overflowed > 2, "tiny ranges overflow: {:?}", g.stats());
    assert_eq!(c.blocking_waits, 1, "the counts are read once; the re-emit is queued, not waited for: {c}");
    // Count, scan, one emit, one re-emit of just the overflowed sectors (one chunk).
    assert_eq!(c.dispatches, 4, "{c}");
}

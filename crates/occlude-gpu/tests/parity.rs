//! CPU ↔ GPU parity on identical inputs, the foundation's accuracy checks on both
//! backends, mesh buffer growth / overflow, pooling and memory accounting.
//!
//! With `OCCLUDE_REQUIRE_GPU=1` (set by `.ci/run`) a missing adapter fails these tests;
//! otherwise they print "skipping: no GPU adapter" and return.

#![allow(clippy::unwrap_used)] // unwrap is fine in tests (DESIGN: conventions)

use glam::Vec3;
use occlude_core::mesh::mesh_all;
use occlude_core::{voxel, FusionConfig, MapConfig, Mesh, Reconstruction};
use occlude_gpu::{open_backend, BackendPreference, DeviceConfig, GpuBackend, GpuReconstruction, MeshBufferConfig};
use occlude_sim::eval::{evaluate, Coverage};
use occlude_sim::scene::{Scene, Shape, ShapeScene};
use occlude_sim::sensor::{DepthCamera, NoiseModel, RaySensor};
use occlude_sim::trajectory::orbit;
use rustc_hash::FxHashMap;

/// Largest TSDF difference (normalised units, 1 = truncation distance) allowed for a voxel
/// both backends observed: 4e-4 ≈ 13 quantisation steps of 1/32767. The kernels do the
/// same arithmetic; GPU division and fused multiply-adds may differ in the last bits.
const TSDF_TOLERANCE: f32 = 4e-4;
/// Largest weight difference (observations) for such a voxel.
const WEIGHT_TOLERANCE: f32 = 0.01;
/// Fraction of voxels allowed to differ beyond the tolerances: voxels whose projection
/// lands within float rounding of a pixel border may pick the neighbouring depth sample.
const MISMATCH_FRACTION: f64 = 2e-3;
/// Relative triangle-count difference allowed between CPU and GPU meshes.
const TRIANGLE_COUNT_TOLERANCE: f64 = 0.01;
/// Symmetric Hausdorff distance allowed between CPU and GPU meshes, in voxels.
const HAUSDORFF_VOXELS: f32 = 0.05;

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

fn camera() -> DepthCamera {
    DepthCamera {
        intrinsics: DepthCamera::kinect().intrinsics.downscaled(4),
        noise: NoiseModel::None,
        max_range_m: 10.0,
    }
}

fn room_frames(n: usize) -> Vec<occlude_core::DepthFrame> {
    let scene = ShapeScene::room();
    let cam = camera();
    orbit(Vec3::new(0.3, 0.8, 0.0), 1.6, 1.4, n, 30.0, 0.5)
        .iter()
        .enumerate()
        .map(|(i, tp)| cam.capture(&scene, tp.pose, tp.t_s, 0, i as u64).0)
        .collect()
}

/// Per-voxel comparison of the GPU voxels against the CPU map: (compared, mismatched,
/// max tsdf diff among matched, max weight diff among matched).
fn compare_voxels(cpu: &Reconstruction, g: &mut GpuReconstruction) -> (usize, usize, f32, f32) {
    assert_eq!(cpu.map().brick_keys(), g.index().brick_keys(), "both backends allocate the same bricks");
    let words = g.download_voxels().unwrap();
    let (mut n, mut bad, mut dt, mut dw) = (0, 0, 0.0f32, 0.0f32);
    for key in cpu.map().brick_keys() {
        let c = cpu.map().brick(key).unwrap();
        let s = g.index().slot(key).unwrap() as usize;
        let gv = &words[s * 512..(s + 1) * 512];
        for (a, b) in c.iter().zip(gv) {
            if *a == 0 && *b == 0 {
                continue;
            }
            n += 1;
            let t = (voxel::tsdf(*a) - voxel::tsdf(*b)).abs();
            let w = (voxel::weight(*a) - voxel::weight(*b)).abs();
            if t > TSDF_TOLERANCE || w > WEIGHT_TOLERANCE {
                bad += 1;
            } else {
                dt = dt.max(t);
                dw = dw.max(w);
            }
        }
    }
    (n, bad, dt, dw)
}

/// Distance from p to triangle abc.
fn point_triangle(p: Vec3, a: Vec3, b: Vec3, c: Vec3) -> f32 {
    let (ab, ac, ap) = (b - a, c - a, p - a);
    let (d1, d2) = (ab.dot(ap), ac.dot(ap));
    if d1 <= 0.0 && d2 <= 0.0 {
        return ap.length();
    }
    let bp = p - b;
    let (d3, d4) = (ab.dot(bp), ac.dot(bp));
    if d3 >= 0.0 && d4 <= d3 {
        return bp.length();
    }
    let cp = p - c;
    let (d5, d6) = (ab.dot(cp), ac.dot(cp));
    if d6 >= 0.0 && d5 <= d6 {
        return cp.length();
    }
    let vc = d1 * d4 - d3 * d2;
    if vc <= 0.0 && d1 >= 0.0 && d3 <= 0.0 {
        let v = d1 / (d1 - d3);
        return (p - (a + ab * v)).length();
    }
    let vb = d5 * d2 - d1 * d6;
    if vb <= 0.0 && d2 >= 0.0 && d6 <= 0.0 {
        let w = d2 / (d2 - d6);
        return (p - (a + ac * w)).length();
    }
    let va = d3 * d6 - d5 * d4;
    if va <= 0.0 && (d4 - d3) >= 0.0 && (d5 - d6) >= 0.0 {
        let w = (d4 - d3) / ((d4 - d3) + (d5 - d6));
        return (p - (b + (c - b) * w)).length();
    }
    let denom = 1.0 / (va + vb + vc);
    let (v, w) = (vb * denom, vc * denom);
    (p - (a + ab * v + ac * w)).length()
}

/// One-sided Hausdorff distance from the vertices of `a` to the surface of `b`, capped
/// at `cell` (a vertex with no triangle of `b` within one grid cell reports `cell`).
fn one_sided(a: &Mesh, b: &Mesh, cell: f32) -> f32 {
    let key = |p: Vec3| (p / cell).floor().as_ivec3();
    let mut grid: FxHashMap<glam::IVec3, Vec<u32>> = FxHashMap::default();
    for (t, tri) in b.indices.chunks_exact(3).enumerate() {
        let ps = [b.positions[tri[0] as usize], b.positions[tri[1] as usize], b.positions[tri[2] as usize]];
        let lo = key(ps[0].min(ps[1]).min(ps[2]));
        let hi = key(ps[0].max(ps[1]).max(ps[2]));
        for z in lo.z..=hi.z {
            for y in lo.y..=hi.y {
                for x in lo.x..=hi.x {
                    grid.entry(glam::IVec3::new(x, y, z)).or_default().push(t as u32);
                }
            }
        }
    }
    let mut worst = 0.0f32;
    for p in &a.positions {
        let c = key(*p);
        let mut best = cell;
        for dz in -1..=1 {
            for dy in -1..=1 {
                for dx in -1..=1 {
                    if let Some(ts) = grid.get(&(c + glam::IVec3::new(dx, dy, dz))) {
                        for &t in ts {
                            let i = &b.indices[t as usize * 3..t as usize * 3 + 3];
                            let d = point_triangle(
                                *p,
                                b.positions[i[0] as usize],
                                b.positions[i[1] as usize],
                                b.positions[i[2] as usize],
                            );
                            best = best.min(d);
                        }
                    }
                }
            }
        }
        worst = worst.max(best);
    }
    worst
}

fn hausdorff(a: &Mesh, b: &Mesh, voxel: f32) -> f32 {
    one_sided(a, b, voxel).max(one_sided(b, a, voxel))
}

fn assert_mesh_parity(what: &str, cpu: &Mesh, gpu: &Mesh, voxel: f32) {
    let (nc, ng) = (cpu.triangle_count(), gpu.triangle_count());
    let rel = (nc as f64 - ng as f64).abs() / nc.max(1) as f64;
    let h = hausdorff(cpu, gpu, voxel) / voxel;
    eprintln!("{what}: triangles cpu {nc} gpu {ng} (rel diff {rel:.2e}), symmetric Hausdorff {h:.4} voxel");
    assert!(nc > 100, "{what}: CPU mesh too small to compare ({nc})");
    assert!(rel <= TRIANGLE_COUNT_TOLERANCE, "{what}: triangle counts differ by {rel:.3e}");
    assert!(h <= HAUSDORFF_VOXELS, "{what}: Hausdorff {h} voxel > {HAUSDORFF_VOXELS}");
}

fn fusion_parity(fusion: FusionConfig, what: &str) {
    let map = MapConfig::with_voxel_size(0.04);
    let Some(mut g) = gpu(map, fusion) else { return };
    let mut cpu = Reconstruction::new(map, fusion).unwrap();
    for f in room_frames(4) {
        let sc = cpu.integrate(&f).unwrap();
        let sg = g.integrate(&f).unwrap();
        assert_eq!(
            (sc.valid, sc.bricks_allocated, sc.bricks_visited),
            (sg.valid, sg.bricks_allocated, sg.bricks_visited)
        );
    }
    let (n, bad, dt, dw) = compare_voxels(&cpu, &mut g);
    let frac = bad as f64 / n.max(1) as f64;
    eprintln!(
        "{what}: {n} voxels, {bad} beyond tolerance ({frac:.2e}), max tsdf diff {dt:.2e}, max weight diff {dw:.3}"
    );
    assert!(n > 10_000, "{what}: too few voxels observed ({n})");
    assert!(frac <= MISMATCH_FRACTION, "{what}: {bad} of {n} voxels differ");
}

#[test]
fn depth_fusion_matches_cpu() {
    fusion_parity(FusionConfig::default(), "depth fusion");
}

#[test]
fn normal_band_fusion_matches_cpu() {
    // The band along the normal: the kernel reads the scale image after the depth.
    fusion_parity(FusionConfig { normal_band_min_cos: 0.2, ..Default::default() }, "normal band");
    let carve = FusionConfig { normal_band_min_cos: 0.2, carve_weight: 0.5, ..Default::default() };
    fusion_parity(carve, "normal band + carving");
}

#[test]
fn carving_and_weighting_fusion_matches_cpu() {
    let fusion = FusionConfig {
        carve_weight: 0.5,
        weighting: occlude_core::Weighting::InverseDepthSquared,
        max_weight: 3.0,
        ..Default::default()
    };
    fusion_parity(fusion, "carving + 1/z² weighting + weight cap");
}

#[test]
fn mesh_matches_cpu_on_identical_voxels_and_end_to_end() {
    let voxel = 0.04;
    let map = MapConfig { voxel_size_m: voxel, sector_bricks: 4 };
    let fusion = FusionConfig::default();
    let Some(mut g) = gpu(map, fusion) else { return };
    let mut cpu = Reconstruction::new(map, fusion).unwrap();
    for f in room_frames(4) {
        cpu.integrate(&f).unwrap();
        g.integrate(&f).unwrap();
        cpu.update_mesh().unwrap();
        g.update_mesh().unwrap();
    }
    let gm = g.mesh().unwrap();
    // Identical voxels: the GPU's own TSDF meshed by the CPU mesher.
    let oracle = mesh_all(&g.read_map().unwrap(), fusion.min_weight_for_mesh).welded();
    assert_mesh_parity("mesh on identical voxels", &oracle, &gm, voxel);
    assert_eq!(oracle.triangle_count(), gm.triangle_count(), "same voxels give the same triangle count");
    assert_eq!(oracle.positions.len(), gm.positions.len(), "welding finds the same vertices");
    // End to end: CPU pipeline vs GPU pipeline on the same frames.
    assert_mesh_parity("end to end", &cpu.mesh(), &gm, voxel);
    assert_eq!(g.stats().count_readbacks, 4, "one batched count readback per update");
}

#[test]
fn point_cloud_fusion_matches_cpu() {
    let voxel = 0.02;
    let map = MapConfig::with_voxel_size(voxel);
    let fusion = FusionConfig::default();
    let Some(mut g) = gpu(map, fusion) else { return };
    let mut cpu = Reconstruction::new(map, fusion).unwrap();
    let c = Vec3::ZERO;
    let scene = ShapeScene { shapes: vec![Shape::Sphere { center: c, radius: 0.3 }] };
    let rays = RaySensor { camera: camera(), rays_per_second: 1.5e6, rate_hz: 30.0 };
    for (i, tp) in orbit(c, 1.2, 0.4, 4, 30.0, 1.0).iter().enumerate() {
        let cloud = rays.capture(&scene, &tp.pose, tp.t_s, i as u64);
        let sc = cpu.integrate_points(&cloud).unwrap();
        let sg = g.integrate_points(&cloud).unwrap();
        assert_eq!(
            (sc.valid, sc.bricks_allocated, sc.bricks_visited),
            (sg.valid, sg.bricks_allocated, sg.bricks_visited)
        );
    }
    let (n, bad, dt, dw) = compare_voxels(&cpu, &mut g);
    let frac = bad as f64 / n.max(1) as f64;
    eprintln!("point fusion: {n} voxels, {bad} beyond tolerance ({frac:.2e}), max tsdf diff {dt:.2e}, max weight diff {dw:.3}");
    assert!(n > 10_000 && frac <= MISMATCH_FRACTION);
    cpu.update_mesh().unwrap();
    g.update_mesh().unwrap();
    let gm = g.mesh().unwrap();
    assert_mesh_parity("point-cloud mesh", &cpu.mesh(), &gm, voxel);
    let mean = gm.positions.iter().map(|p| scene.distance(*p)).sum::<f32>() / gm.positions.len() as f32;
    assert!(mean <= 0.2 * voxel, "GPU ray-sensor mean error {mean}");
}

#[test]
fn overflow_is_detected_and_remeshed_before_publishing() {
    let voxel = 0.04;
    let map = MapConfig { voxel_size_m: voxel, sector_bricks: 4 };
    let fusion = FusionConfig::default();
    let Some(mut g) = gpu(map, fusion) else { return };
    // Tiny first class, not sized from the brick count: every non-trivial sector
    // overflows on its first emit.
    g.mesh_buffers = MeshBufferConfig { initial_triangles: 16, grow_at_fill: 0.8, first_triangles_per_brick: 0 };
    let frames = room_frames(3);
    g.integrate(&frames[0]).unwrap();
    g.update_mesh().unwrap();
    let s = g.stats();
    assert!(s.overflows > 0, "tiny buffers must overflow: {s:?}");
    for k in g.sector_keys() {
        let (_, _, idx) = g.sector_buffers(k).unwrap();
        assert!(idx / 3 <= g.sector_capacity(k).unwrap(), "published mesh fits its buffer");
    }
    // The published meshes equal the CPU mesher on the same voxels: nothing truncated.
    let gm = g.mesh().unwrap();
    let oracle = mesh_all(&g.read_map().unwrap(), fusion.min_weight_for_mesh).welded();
    assert_eq!(gm.triangle_count(), oracle.triangle_count());
    // More frames: sectors past 80 % fill move up a class; still exact.
    for f in &frames[1..] {
        g.integrate(f).unwrap();
        g.update_mesh().unwrap();
    }
    let gm = g.mesh().unwrap();
    let oracle = mesh_all(&g.read_map().unwrap(), fusion.min_weight_for_mesh).welded();
    assert_eq!(gm.triangle_count(), oracle.triangle_count());
    eprintln!("growth: {:?}", g.stats());
    for k in g.sector_keys() {
        let (_, _, idx) = g.sector_buffers(k).unwrap();
        assert!(idx / 3 <= g.sector_capacity(k).unwrap());
    }
}

#[test]
fn steady_state_reuses_buffers_and_memory_is_exact() {
    let voxel = 0.04;
    let map = MapConfig { voxel_size_m: voxel, sector_bricks: 4 };
    let Some(mut g) = gpu(map, FusionConfig::default()) else { return };
    let frames = room_frames(2);
    // Warm-up: two rounds, so that sectors whose first buffer (sized from their brick
    // count) filled past 80 % as the weights grew have moved up a class.
    for _ in 0..2 {
        for f in &frames {
            g.integrate(f).unwrap();
            g.update_mesh().unwrap();
        }
    }
    let created = g.stats().mesh_buffers_created;
    let before = g.memory();
    // Same views again: same bricks, same sectors; nothing new may be created.
    for f in &frames {
        g.integrate(f).unwrap();
        g.update_mesh().unwrap();
    }
    let after = g.memory();
    assert_eq!(g.stats().mesh_buffers_created, created, "no mesh buffers created in steady state");
    assert_eq!(before.gpu_total_bytes(), after.gpu_total_bytes(), "no GPU growth in steady state");
    // Exact accounting: voxel pool = slots × 2 KiB, mesh = Σ per-sector entries.
    assert_eq!(after.gpu_voxels_bytes, g.gpu_slot_capacity() * 2048);
    let cfg = g.mesh_buffers;
    let expect: u64 = g
        .sector_keys()
        .iter()
        .map(|k| {
            let cap = g.sector_capacity(*k).unwrap() as u64;
            g.entry_bytes((cap / cfg.initial_triangles as u64).trailing_zeros())
        })
        .sum();
    assert_eq!(after.gpu_mesh_bytes, expect);
    eprintln!("memory: {after:?}, total GPU {} bytes", after.gpu_total_bytes());
}

/// The foundation's analytic accuracy test (sphere, box, plane), run on both backends
/// against the same expectations, at a reduced resolution for lavapipe.
#[test]
fn analytic_accuracy_on_both_backends() {
    let voxel = 0.02;
    let scene = ShapeScene {
        shapes: vec![
            Shape::Box { center: Vec3::new(0.0, -0.5, 0.0), half: Vec3::new(1.5, 0.5, 1.5), yaw: 0.0 },
            Shape::Box { center: Vec3::new(-0.35, 0.2, 0.1), half: Vec3::new(0.2, 0.2, 0.25), yaw: 0.4 },
            Shape::Sphere { center: Vec3::new(0.35, 0.3, -0.1), radius: 0.25 },
        ],
    };
    let map = MapConfig::with_voxel_size(voxel);
    let fusion = FusionConfig::default();
    let mut backends = vec![Reconstruction::new(map, fusion).unwrap()];
    if let Some(g) = gpu(map, fusion) {
        backends.push(Reconstruction::with_backend(Box::new(GpuBackend::new(g))).unwrap());
    }
    let cam = DepthCamera { intrinsics: DepthCamera::kinect().intrinsics.downscaled(2), ..camera() };
    let poses = orbit(Vec3::new(0.0, 0.2, 0.0), 1.4, 1.1, 12, 30.0, 1.0);
    let frames: Vec<_> =
        poses.iter().enumerate().map(|(i, tp)| cam.capture(&scene, tp.pose, tp.t_s, 0, i as u64)).collect();
    let mut cov = Coverage::new(&scene, 50_000, 3);
    for (tp, (_, clean)) in poses.iter().zip(&frames) {
        cov.observe(&cam.intrinsics, &tp.pose, clean, 5.0, 0.01);
    }
    for b in &mut backends {
        for (f, _) in &frames {
            b.integrate(f).unwrap();
        }
        b.update_mesh().unwrap();
        let mesh = b.mesh();
        let m = evaluate(&mesh, &scene, &cov, voxel);
        let name = b.backend().name();
        eprintln!("{name}: {m:?}");
        assert!(m.accuracy_mean_m <= (0.1 * voxel) as f64, "{name}: mean error {} m", m.accuracy_mean_m);
        assert!(m.completeness > 0.97, "{name}: completeness {}", m.completeness);
    }
}

#[test]
fn missing_adapter_falls_back_to_cpu_with_reason() {
    let cfg = DeviceConfig { adapter: Some("no-such-adapter-4711".into()), ignore_env: true, ..Default::default() };
    let (map, fusion) = (MapConfig::default(), FusionConfig::default());
    let (b, reason) = open_backend(map, fusion, BackendPreference::Auto, &cfg).unwrap();
    assert_eq!(b.name(), "cpu");
    let reason = reason.expect("a fallback says why");
    assert!(reason.contains("no GPU adapter"), "{reason}");
    // Asking for the GPU alone gives the reason as an error; the CPU needs no adapter.
    let e = open_backend(map, fusion, BackendPreference::Gpu, &cfg).unwrap_err();
    assert!(e.to_string().contains("no GPU adapter"), "{e}");
    let (b, reason) = open_backend(map, fusion, BackendPreference::Cpu, &cfg).unwrap();
    assert_eq!((b.name(), reason), ("cpu", None));
    // Bad config is an error, not a fallback.
    let bad = FusionConfig { max_weight: 1e6, ..Default::default() };
    for pref in [BackendPreference::Cpu, BackendPreference::Auto, BackendPreference::Gpu] {
        assert!(open_backend(map, bad, pref, &cfg).is_err(), "{pref:?}");
    }
}

/// `Reconstruction` over the GPU backend: its meshes are the GPU's own (bit for bit), its
/// host copy of the map (`sync_map`, read back per changed sector) equals the GPU's voxels,
/// and a map it saves loads on the CPU with the same voxels.
#[test]
fn reconstruction_over_the_gpu_backend_reads_back_exactly() {
    let voxel = 0.04;
    let map = MapConfig { voxel_size_m: voxel, sector_bricks: 4 };
    let fusion = FusionConfig::default();
    let Some(mut g) = gpu(map, fusion) else { return };
    let Some(inner) = gpu(map, fusion) else { return };
    let mut r = Reconstruction::with_backend(Box::new(GpuBackend::new(inner))).unwrap();
    assert!(r.backend().host_map().is_none() && r.backend().device_resident());
    let frames = room_frames(4);
    for (i, f) in frames.iter().enumerate() {
        g.integrate(f).unwrap();
        r.integrate(f).unwrap();
        g.update_mesh().unwrap();
        let up = r.update_mesh().unwrap();
        assert!(!up.updated.is_empty(), "frame {i} changes sectors");
        assert_eq!(r.mesh(), g.mesh().unwrap(), "frame {i}: welded mesh");
        // The copy follows the GPU after every frame (changed sectors re-read).
        assert_eq!(
            r.sync_map().unwrap().content_digest(),
            g.read_map().unwrap().content_digest(),
            "frame {i}: host copy"
        );
    }
    assert_eq!(r.brick_count(), g.index().brick_count());
    assert_eq!(r.frames(), frames.len());
    // Level 0 everywhere through the copy is the CPU mesher's mesh of the copy: the GPU's
    // triangles, in the CPU's order.
    let near = occlude_core::LodConfig { distances_m: [100.0, 200.0], leave_factor: 0.9 };
    let lod = r.mesh_lod(&near, Vec3::ZERO).unwrap();
    assert_eq!(lod, mesh_all(r.map(), fusion.min_weight_for_mesh).welded());
    assert_eq!(lod.triangle_count(), r.mesh().triangle_count());
    let dir = std::env::temp_dir().join(format!("occlude-gpu-recon-{}", std::process::id()));
    std::fs::create_dir_all(&dir).unwrap();
    let path = dir.join("gpu.occl");
    r.save(&path).unwrap();
    let mut back = Reconstruction::load(&path).unwrap();
    assert_eq!(
        back.map().content_digest(),
        g.read_map().unwrap().content_digest(),
        "saved from the GPU, loaded on the CPU"
    );
    back.update_mesh().unwrap();
    assert_eq!(back.mesh().triangle_count(), r.mesh().triangle_count());
    std::fs::remove_dir_all(&dir).unwrap();
}

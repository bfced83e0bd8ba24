//! Moving objects leave no ghosts: each vacated spot clears within a bounded time, and
//! the static scene is reconstructed as well as without the movers. Also shows the
//! thesis's corner erosion under naive carving, and that change detection avoids it.

use occlude_core::{DynamicConfig, FusionConfig, MapConfig, Reconstruction};
use occlude_sim::dynamic::{ghost_area_m2, DynamicWorld, View};
use occlude_sim::eval::{evaluate, Coverage, SurfaceMetrics};
use occlude_sim::scene::{Shape, ShapeScene};
use occlude_sim::sensor::{DepthCamera, NoiseModel};

const VOXEL: f32 = 0.02;
/// Ghosts are measured as mesh farther than 2 voxels from every current surface.
const GHOST_DIST_M: f32 = 2.0 * VOXEL;
/// A spot counts as clear when less than this much ghost area remains in it (20 cm²).
const CLEAR_AREA_M2: f64 = 0.002;
/// Target: gone within 0.5 s at 30 Hz.
const MAX_TIME_TO_CLEAR_S: f64 = 0.5;

fn camera() -> DepthCamera {
    DepthCamera {
        intrinsics: DepthCamera::kinect().intrinsics.downscaled(2),
        noise: NoiseModel::None,
        max_range_m: 10.0,
    }
}

struct Run {
    recon: Reconstruction,
    /// Per vacated spot: time-to-clear in seconds (None: never cleared).
    time_to_clear: Vec<(String, Option<f64>)>,
    coverage: Coverage,
}

fn run(world: &DynamicWorld, fusion: FusionConfig, with_movers: bool) -> Run {
    let cam = camera();
    let mut recon = Reconstruction::new(MapConfig::with_voxel_size(VOXEL), fusion).unwrap();
    let mut coverage = Coverage::new(&world.static_scene, 60_000, 11);
    let frames = (world.duration_s * 30.0) as usize;
    // Last time each spot still had a ghost (or its leave time).
    let mut clear_since: Vec<Option<f64>> = vec![None; world.vacated.len()];
    for i in 0..frames {
        let t = i as f64 / 30.0;
        let truth = if with_movers { world.at(t) } else { world.static_scene.clone() };
        let pose = world.camera(t);
        let (frame, clean) = cam.capture(&truth, pose, t, 0, i as u64);
        recon.integrate(&frame).unwrap();
        coverage.observe(&cam.intrinsics, &pose, &clean, 5.0, 0.01);
        recon.update_mesh();
        if !with_movers {
            continue;
        }
        let mesh = recon.mesher.merged();
        for (k, v) in world.vacated.iter().enumerate() {
            if t < v.left_s {
                continue;
            }
            // Only what the sensor can see now can be expected to clear.
            let view = View { intrinsics: &cam.intrinsics, world_from_camera: &pose, clean_depth: &clean };
            let ghost = ghost_area_m2(&mesh, &truth, GHOST_DIST_M, Some(&v.shape), Some(view));
            if ghost >= CLEAR_AREA_M2 {
                clear_since[k] = None;
            } else if clear_since[k].is_none() {
                clear_since[k] = Some(t);
            }
        }
    }
    let time_to_clear = world
        .vacated
        .iter()
        .zip(&clear_since)
        .map(|(v, c)| (v.name.clone(), c.map(|c| (c - v.left_s).max(0.0))))
        .collect();
    Run { recon, time_to_clear, coverage }
}

/// Static-scene quality: the mesh away from where movers went (2 voxels margin) against
/// the static ground truth.
fn static_metrics(run: &Run, world: &DynamicWorld) -> SurfaceMetrics {
    let mesh = world.static_part_of(&run.recon.mesh(), 2.0 * VOXEL);
    let mut coverage = run.coverage.clone();
    for (p, o) in coverage.samples.iter().zip(coverage.observed.iter_mut()) {
        *o = *o && world.swept_distance(*p) > 2.0 * VOXEL;
    }
    evaluate(&mesh, &world.static_scene, &coverage, VOXEL)
}

fn dynamic_fusion() -> FusionConfig {
    FusionConfig { dynamic: DynamicConfig::on(), ..Default::default() }
}

#[test]
fn ghosts_clear_in_bounded_time_and_static_quality_holds() {
    for world in DynamicWorld::all() {
        let dynamic = run(&world, dynamic_fusion(), true);
        let reference = run(&world, FusionConfig::default(), false);
        let d = static_metrics(&dynamic, &world);
        let r = static_metrics(&reference, &world);
        eprintln!(
            "{}: time to clear {:?}; static completeness {:.4} vs {:.4}, accuracy {:.3} mm vs {:.3} mm",
            world.name,
            dynamic.time_to_clear,
            d.completeness,
            r.completeness,
            d.accuracy_mean_m * 1e3,
            r.accuracy_mean_m * 1e3
        );
        for (spot, ttc) in &dynamic.time_to_clear {
            let ttc = ttc.unwrap_or_else(|| panic!("{spot}: ghost never cleared"));
            assert!(ttc <= MAX_TIME_TO_CLEAR_S, "{spot}: ghost took {ttc:.2} s to clear");
        }
        assert!(
            r.completeness - d.completeness < 0.01,
            "{}: completeness dropped {:.4} -> {:.4}",
            world.name,
            r.completeness,
            d.completeness
        );
        assert!(
            d.accuracy_mean_m - r.accuracy_mean_m < 0.0005,
            "{}: accuracy {:.4} vs {:.4}",
            world.name,
            d.accuracy_mean_m,
            r.accuracy_mean_m
        );
    }
}

#[test]
fn without_change_detection_the_person_leaves_a_ghost() {
    let world = DynamicWorld::person();
    let plain = run(&world, FusionConfig::default(), true);
    let stuck = plain.time_to_clear.iter().filter(|(_, t)| t.is_none_or(|t| t > MAX_TIME_TO_CLEAR_S)).count();
    assert!(stuck > 0, "plain TSDF fusion should keep a ghost past 0.5 s: {:?}", plain.time_to_clear);
}

/// Ground-truth samples within 3 cm of a box edge or on the thin plate: where naive
/// carving erodes first.
fn edge_coverage(scene: &ShapeScene, run_cov: &Coverage) -> Coverage {
    let near_edge = |p: glam::Vec3| {
        scene.shapes.iter().any(|s| match *s {
            Shape::Box { center, half, yaw } => {
                let l = glam::Mat3::from_rotation_y(-yaw) * (p - center);
                let inside_axes = (0..3).filter(|&a| (half[a] - l[a].abs()).abs() < 0.03).count();
                inside_axes >= 2 || half.min_element() < 0.01
            }
            _ => false,
        })
    };
    let mut c = run_cov.clone();
    for (p, o) in c.samples.iter().zip(c.observed.iter_mut()) {
        *o = *o && near_edge(*p);
    }
    c
}

#[test]
fn change_detection_does_not_erode_corners_or_thin_objects_but_naive_carving_does() {
    let world = DynamicWorld::person();
    let scene = &world.static_scene;
    let plain = run(&world, FusionConfig::default(), false);
    let ours = run(&world, dynamic_fusion(), false);
    // The thesis's melting: free-space observations remove weight fast, unguarded.
    let naive = run(&world, FusionConfig { carve_weight: 16.0, ..Default::default() }, false);
    let edges = edge_coverage(scene, &plain.coverage);
    assert!(edges.observed_count() > 500, "enough corner samples: {}", edges.observed_count());
    let m = |r: &Run| evaluate(&r.recon.mesh(), scene, &edges, VOXEL).completeness;
    let (p, o, n) = (m(&plain), m(&ours), m(&naive));
    eprintln!("corner/thin completeness: plain {p:.4}, change detection {o:.4}, naive carving {n:.4}");
    assert!(p - o < 0.005, "change detection eroded corners: {p:.4} -> {o:.4}");
    assert!(p - n > 0.005, "naive carving was expected to erode corners: {p:.4} -> {n:.4}");
}

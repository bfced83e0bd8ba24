//! Moving objects leave no ghosts: each vacated spot clears within a bounded time, and
//! the static scene is reconstructed as well as without the movers. Also shows the
//! thesis's corner erosion under naive carving, and that change detection avoids it.
#![allow(clippy::unwrap_used)]

use occlude_core::{DynamicConfig, FusionConfig, MapConfig};
use occlude_sim::dynamic::{DynamicRun, DynamicWorld};
use occlude_sim::eval::{evaluate, Coverage};
use occlude_sim::scene::{Shape, ShapeScene};
use occlude_sim::sensor::{DepthCamera, NoiseModel};

const VOXEL: f32 = 0.02;
/// Target: a ghost is gone within 0.5 s at 30 Hz.
const MAX_TIME_TO_CLEAR_S: f64 = 0.5;
/// Static completeness may drop by less than 1 % (absolute) against a static-only run.
const MAX_COMPLETENESS_DROP: f64 = 0.01;
/// Static accuracy may worsen by less than 0.5 mm.
const MAX_ACCURACY_LOSS_M: f64 = 0.0005;

fn camera() -> DepthCamera {
    DepthCamera {
        intrinsics: DepthCamera::kinect().intrinsics.downscaled(2),
        noise: NoiseModel::None,
        max_range_m: 10.0,
    }
}

fn run(world: &DynamicWorld, fusion: FusionConfig, with_movers: bool) -> DynamicRun {
    world.run(&camera(), MapConfig::with_voxel_size(VOXEL), fusion, with_movers).unwrap()
}

fn dynamic_fusion() -> FusionConfig {
    FusionConfig { dynamic: DynamicConfig::on(), ..Default::default() }
}

#[test]
fn ghosts_clear_in_bounded_time_and_static_quality_holds() {
    for world in DynamicWorld::all() {
        let dynamic = run(&world, dynamic_fusion(), true);
        let reference = run(&world, FusionConfig::default(), false);
        let d = world.static_metrics(&dynamic);
        let r = world.static_metrics(&reference);
        eprintln!(
            "{}: time to clear {:?}; static completeness {:.4} vs {:.4}, accuracy {:.3} mm vs {:.3} mm",
            world.name,
            dynamic.time_to_clear_s,
            d.completeness,
            r.completeness,
            d.accuracy_mean_m * 1e3,
            r.accuracy_mean_m * 1e3
        );
        for (spot, ttc) in &dynamic.time_to_clear_s {
            let ttc = ttc.unwrap_or_else(|| panic!("{spot}: ghost never cleared"));
            assert!(ttc <= MAX_TIME_TO_CLEAR_S, "{spot}: ghost took {ttc:.2} s to clear");
        }
        assert!(
            r.completeness - d.completeness < MAX_COMPLETENESS_DROP,
            "{}: completeness dropped {:.4} -> {:.4}",
            world.name,
            r.completeness,
            d.completeness
        );
        assert!(
            d.accuracy_mean_m - r.accuracy_mean_m < MAX_ACCURACY_LOSS_M,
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
    let stuck = plain.time_to_clear_s.iter().filter(|(_, t)| t.is_none_or(|t| t > MAX_TIME_TO_CLEAR_S)).count();
    assert!(stuck > 0, "plain TSDF fusion should keep a ghost past 0.5 s: {:?}", plain.time_to_clear_s);
}

/// Ground-truth samples within 3 cm of a box edge or on the thin plate: where naive
/// carving erodes first.
fn edge_coverage(scene: &ShapeScene, run_cov: &Coverage) -> Coverage {
    let near_edge = |p: glam::Vec3| {
        scene.shapes.iter().any(|s| match *s {
            Shape::Box { center, half, yaw } => {
                let l = glam::Mat3::from_rotation_y(-yaw) * (p - center);
                let on_faces = (0..3).filter(|&a| (half[a] - l[a].abs()).abs() < 0.03).count();
                on_faces >= 2 || half.min_element() < 0.01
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
    let m = |r: &DynamicRun| evaluate(&r.recon.mesh(), scene, &edges, VOXEL).completeness;
    let (p, o, n) = (m(&plain), m(&ours), m(&naive));
    eprintln!("corner/thin completeness: plain {p:.4}, change detection {o:.4}, naive carving {n:.4}");
    assert!(p - o < 0.005, "change detection eroded corners: {p:.4} -> {o:.4}");
    assert!(p - n > 0.005, "naive carving was expected to erode corners: {p:.4} -> {n:.4}");
}

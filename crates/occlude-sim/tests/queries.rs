//! Spatial queries (hit tests, signed distances) against the analytic ground truth of a
//! fused synthetic scene.
#![allow(clippy::unwrap_used)]

use glam::Vec3;
use occlude_core::{FusionConfig, MapConfig, Reconstruction};
use occlude_sim::scene::{Scene, Shape, ShapeScene};
use occlude_sim::sensor::{DepthCamera, NoiseModel};
use occlude_sim::trajectory::orbit;

const VOXEL: f32 = 0.02;

fn scene() -> ShapeScene {
    ShapeScene {
        shapes: vec![
            Shape::Box { center: Vec3::new(0.0, -0.5, 0.0), half: Vec3::new(1.5, 0.5, 1.5), yaw: 0.0 },
            Shape::Box { center: Vec3::new(-0.35, 0.2, 0.1), half: Vec3::new(0.2, 0.2, 0.25), yaw: 0.4 },
            Shape::Sphere { center: Vec3::new(0.35, 0.3, -0.1), radius: 0.25 },
        ],
    }
}

fn camera() -> DepthCamera {
    DepthCamera {
        intrinsics: DepthCamera::kinect().intrinsics.downscaled(2),
        noise: NoiseModel::None,
        max_range_m: 10.0,
    }
}

const TARGET: Vec3 = Vec3::new(0.0, 0.2, 0.0);

/// Fuse 24 noise-free views from an orbit.
fn fused(scene: &ShapeScene) -> Reconstruction {
    let cam = camera();
    let mut recon = Reconstruction::new(MapConfig::with_voxel_size(VOXEL), FusionConfig::default()).unwrap();
    for (i, tp) in orbit(TARGET, 1.4, 1.1, 24, 30.0, 1.0).iter().enumerate() {
        let (frame, _) = cam.capture(scene, tp.pose, tp.t_s, 0, i as u64);
        recon.integrate(&frame).unwrap();
    }
    recon.update_mesh().unwrap();
    recon
}

/// Rays through every 6th pixel of views between the fused ones: they see observed
/// surfaces, but are not the rays fusion used.
fn test_rays() -> Vec<(Vec3, Vec3)> {
    let k = camera().intrinsics;
    let mut rays = Vec::new();
    for tp in orbit(TARGET, 1.4, 1.1, 48, 30.0, 1.0).iter().skip(1).step_by(4) {
        for v in (0..k.height).step_by(6) {
            for u in (0..k.width).step_by(6) {
                let d = tp.pose.rotation * k.unproject(u as f32, v as f32).normalize();
                rays.push((tp.pose.translation, d));
            }
        }
    }
    rays
}

/// Unit normal of the scene's surface at a point, from its SDF.
fn sdf_normal(scene: &ShapeScene, p: Vec3) -> Vec3 {
    let h = 1e-4;
    let d = |e: Vec3| scene.sdf(p + e) - scene.sdf(p - e);
    Vec3::new(d(Vec3::X * h), d(Vec3::Y * h), d(Vec3::Z * h)).normalize()
}

fn quantile(v: &mut [f32], q: f64) -> f32 {
    if v.is_empty() {
        return 0.0;
    }
    v.sort_by(f32::total_cmp);
    v[((v.len() - 1) as f64 * q).round() as usize]
}

#[test]
fn hit_tests_match_the_exact_raycast() {
    let scene = scene();
    let recon = fused(&scene);
    let q = recon.query();
    let rays = test_rays();
    let hits = q.raycast_batch(&rays, 5.0, 1.0).unwrap();
    let (mut along, mut off_surface, mut normal_deg) = (Vec::new(), Vec::new(), Vec::new());
    let mut grazing = Vec::new();
    let (mut truth_hits, mut found, mut spurious, mut meshed) = (0, 0, 0, 0);
    for (&(o, d), h) in rays.iter().zip(&hits) {
        let truth = scene.raycast(o, d, 5.0);
        match (truth, h) {
            (Some(t), Some(h)) => {
                truth_hits += 1;
                found += 1;
                // At grazing incidence (beyond ~78°) a sub-voxel offset of the surface
                // moves the hit far along the ray; those rays are reported, not bounded.
                let err = (h.distance_m - t).abs() / VOXEL;
                if sdf_normal(&scene, o + d * t).dot(d).abs() < 0.2 {
                    grazing.push(err);
                } else {
                    along.push(err);
                }
                off_surface.push(scene.distance(h.position) / VOXEL);
                assert!((h.position - (o + d * h.distance_m)).length() < 1e-4);
                assert!((h.normal.length() - 1.0).abs() < 1e-3, "normal {:?}", h.normal);
                let truth_normal = sdf_normal(&scene, o + d * t);
                normal_deg.push(h.normal.dot(truth_normal).clamp(-1.0, 1.0).acos().to_degrees());
                meshed += recon.meshes().sector_mesh(h.sector).is_some() as usize;
            }
            (Some(_), None) => truth_hits += 1,
            (None, Some(_)) => spurious += 1,
            (None, None) => {}
        }
    }
    let n = along.len() + grazing.len();
    let gmed = quantile(&mut grazing, 0.5);
    eprintln!("{} grazing hits (error median {gmed:.3} voxel) left out of the bounds", grazing.len());
    assert!(grazing.len() * 50 < n, "{} of {n} hits are grazing", grazing.len());
    let (med, p99) = (quantile(&mut along, 0.5), quantile(&mut along, 0.99));
    let all_p99 = quantile(&mut along.iter().chain(&grazing).copied().collect::<Vec<_>>(), 0.99);
    let (smed, sp99) = (quantile(&mut off_surface, 0.5), quantile(&mut off_surface, 0.99));
    let (nmed, n95) = (quantile(&mut normal_deg, 0.5), quantile(&mut normal_deg, 0.95));
    eprintln!("normal error median {nmed:.2} p95 {n95:.2} degrees");
    assert!(nmed <= 3.0 && n95 <= 20.0, "normal error median {nmed} p95 {n95} degrees");
    eprintln!(
        "{} rays, {truth_hits} true hits, {found} found, {spurious} spurious; along-ray error median {med:.3} p99 {p99:.3} (with grazing {all_p99:.3}) voxel; \
         off-surface median {smed:.3} p99 {sp99:.3} voxel",
        rays.len()
    );
    assert!(truth_hits > 10_000, "test covers {truth_hits} hits");
    assert!(found as f64 >= 0.98 * truth_hits as f64, "found {found} of {truth_hits}");
    assert!(spurious as f64 <= 0.005 * rays.len() as f64, "{spurious} hits where the scene has none");
    assert_eq!(meshed, n, "every hit's sector has a mesh");
    assert!(med <= 0.25, "median along-ray error {med} voxel");
    assert!(p99 <= 1.0, "p99 along-ray error {p99} voxel");
}

#[test]
fn batched_raycast_is_identical_for_any_thread_count() {
    let scene = scene();
    let recon = fused(&scene);
    let q = recon.query();
    let rays = test_rays();
    let run = |threads: usize| {
        rayon::ThreadPoolBuilder::new()
            .num_threads(threads)
            .build()
            .unwrap()
            .install(|| q.raycast_batch(&rays, 5.0, 1.0))
    };
    let one = run(1).unwrap();
    assert_eq!(one, run(2).unwrap());
    assert_eq!(one, run(5).unwrap());
    // The batch agrees with single queries.
    for (i, &(o, d)) in rays.iter().enumerate().step_by(97) {
        assert_eq!(q.raycast(o, d, 5.0, 1.0).unwrap(), one[i]);
    }
}

#[test]
fn distances_inside_the_band_match_the_scene_sdf() {
    let scene = scene();
    let recon = fused(&scene);
    let q = recon.query();
    // Points up to 2 voxels in front of and behind true hit points, along the view rays.
    let mut points = Vec::new();
    for (i, &(o, d)) in test_rays().iter().enumerate().step_by(3) {
        if let Some(t) = scene.raycast(o, d, 5.0) {
            let off = ((i * 7919 % 1000) as f32 / 1000.0 * 4.0 - 2.0) * VOXEL;
            points.push(o + d * (t + off));
        }
    }
    let samples = q.distance_batch(&points, 1.0).unwrap();
    let mut err = Vec::new();
    for (p, s) in points.iter().zip(&samples) {
        if let Some(s) = s {
            err.push((s.distance_m - scene.sdf(*p)).abs() / VOXEL);
            assert!((s.gradient.length() - 1.0).abs() < 1e-3);
        }
    }
    let known = err.len();
    let (med, p95, p99) = (quantile(&mut err, 0.5), quantile(&mut err, 0.95), quantile(&mut err, 0.99));
    eprintln!("{} points, {known} known; error median {med:.3} p95 {p95:.3} p99 {p99:.3} voxel", points.len());
    assert!(known as f64 >= 0.9 * points.len() as f64, "only {known} of {} points known", points.len());
    // The tail is at box edges and the box/floor corner, where the nearest surface is
    // not the one the point was placed in front of or behind.
    assert!(med <= 0.1 && p95 <= 0.5, "distance error median {med} p95 {p95} voxel");
    // Far outside the band, and in unobserved space: unknown, not a number.
    assert_eq!(q.distance(Vec3::new(0.0, 1.5, 0.0), 1.0).unwrap(), None);
    assert_eq!(q.distance(Vec3::new(40.0, 0.0, 0.0), 1.0).unwrap(), None);
    assert_eq!(q.distance(Vec3::splat(1e30), 1.0).unwrap(), None);
}

#[test]
fn planes_of_the_room_floor_and_table_top() {
    use occlude_core::query::{detect_planes, PlaneConfig, PlaneKind};
    let scene = ShapeScene::room();
    let cam = camera();
    let mut recon = Reconstruction::new(MapConfig::with_voxel_size(VOXEL), FusionConfig::default()).unwrap();
    // Look at the table and the floor around it from a few places.
    for (i, eye) in [[-0.8, 1.5, -0.8], [2.2, 1.4, 1.8], [-0.6, 1.6, 2.0], [2.4, 1.5, -0.6], [0.8, 1.7, -1.2]]
        .into_iter()
        .enumerate()
    {
        let pose = occlude_core::Pose::look_at(Vec3::from(eye), Vec3::new(0.8, 0.5, 0.6), Vec3::Y);
        recon.integrate(&cam.capture(&scene, pose, i as f64, 0, i as u64).0).unwrap();
    }
    recon.update_mesh().unwrap();
    let planes = detect_planes(&recon.mesh(), &PlaneConfig::default());
    let up: Vec<_> = planes.iter().filter(|p| p.kind == PlaneKind::HorizontalUp).collect();
    let angle = |n: Vec3| n.dot(Vec3::Y).clamp(-1.0, 1.0).acos().to_degrees();
    for p in &up {
        eprintln!(
            "up plane at {:.4} m, {:.2} deg, {:.2} m², {} inliers, centroid {:?}",
            p.offset_m,
            angle(p.normal),
            p.area_m2,
            p.inliers,
            p.centroid
        );
    }
    let floor = up.iter().find(|p| p.offset_m.abs() < 0.05).expect("floor found");
    assert!(floor.offset_m.abs() <= 0.01 && floor.centroid.y.abs() <= 0.01, "floor {floor:?}");
    assert!(angle(floor.normal) <= 2.0, "floor normal {}", floor.normal);
    assert!(floor.area_m2 > 1.0, "floor area {}", floor.area_m2);
    let table = up.iter().find(|p| (p.offset_m - 0.76).abs() < 0.05).expect("table top found");
    assert!((table.offset_m - 0.76).abs() <= 0.01 && (table.centroid.y - 0.76).abs() <= 0.01, "table {table:?}");
    assert!(angle(table.normal) <= 2.0, "table normal {}", table.normal);
    // The table's extent lies on the top (x 0.2..1.4, z 0.2..1.0, with a 5 cm margin)
    // and covers most of it (0.96 m²).
    for q in &table.polygon {
        assert!((0.15..=1.45).contains(&q.x) && (0.15..=1.05).contains(&q.z), "polygon corner {q}");
        assert!((q.dot(table.normal) - table.offset_m).abs() < 1e-4, "corner {q} off the plane");
    }
    assert!(table.area_m2 > 0.5, "table area {}", table.area_m2);
    // Walls: vertical planes with normals within 2 degrees of the horizontal.
    let walls: Vec<_> = planes.iter().filter(|p| p.kind == PlaneKind::Vertical && p.area_m2 > 1.0).collect();
    assert!(!walls.is_empty(), "no wall found");
    for w in walls {
        assert!((90.0 - angle(w.normal)).abs() <= 2.0, "wall {w:?}");
    }
}

//! End-to-end CPU pipeline tests against ground truth: analytic scenes, incremental vs
//! batch meshing, thread-count determinism, point clouds, multiple cameras, real data.
#![allow(clippy::unwrap_used)]

use glam::Vec3;
use occlude_core::mesh::mesh_all;
use occlude_core::{DepthData, DepthFrame, FusionConfig, Intrinsics, MapConfig, PointCloud, Pose, Reconstruction};
use occlude_sim::eval::{evaluate, Coverage, MeshScene};
use occlude_sim::scene::{Scene, Shape, ShapeScene};
use occlude_sim::sensor::{DepthCamera, NoiseModel, RaySensor, StereoRig};
use occlude_sim::trajectory::orbit;

fn shared_data() -> Option<std::path::PathBuf> {
    let p = std::path::Path::new(env!("CARGO_MANIFEST_DIR")).join("../../../shared/data");
    if p.is_dir() {
        Some(p)
    } else {
        eprintln!("skipping: ../shared/data missing ({})", p.display());
        None
    }
}

fn small_camera() -> DepthCamera {
    DepthCamera {
        intrinsics: DepthCamera::kinect().intrinsics.downscaled(2),
        noise: NoiseModel::None,
        max_range_m: 10.0,
    }
}

/// Fuse views of `scene` from an orbit; mesh after every view.
fn scan(
    scene: &dyn Scene,
    target: Vec3,
    radius: f32,
    height: f32,
    views: usize,
    voxel: f32,
) -> (Reconstruction, Coverage) {
    let cam = small_camera();
    let mut recon = Reconstruction::new(MapConfig::with_voxel_size(voxel), FusionConfig::default()).unwrap();
    let mut cov = Coverage::new(scene, 50_000, 3);
    for (i, tp) in orbit(target, radius, height, views, 30.0, 1.0).iter().enumerate() {
        let (frame, clean) = cam.capture(scene, tp.pose, tp.t_s, 0, i as u64);
        recon.integrate(&frame).unwrap();
        cov.observe(&cam.intrinsics, &tp.pose, &clean, 5.0, 0.01);
        recon.update_mesh().unwrap();
    }
    (recon, cov)
}

/// Max allowed mean vertex error for noise-free input: 0.1 voxel.
const MEAN_ERROR_VOXELS: f32 = 0.1;

#[test]
fn analytic_sphere_box_plane_accuracy() {
    let voxel = 0.02;
    let scene = ShapeScene {
        shapes: vec![
            // Floor slab (a plane), a box and a sphere standing on it.
            Shape::Box { center: Vec3::new(0.0, -0.5, 0.0), half: Vec3::new(1.5, 0.5, 1.5), yaw: 0.0 },
            Shape::Box { center: Vec3::new(-0.35, 0.2, 0.1), half: Vec3::new(0.2, 0.2, 0.25), yaw: 0.4 },
            Shape::Sphere { center: Vec3::new(0.35, 0.3, -0.1), radius: 0.25 },
        ],
    };
    let (recon, cov) = scan(&scene, Vec3::new(0.0, 0.2, 0.0), 1.4, 1.1, 24, voxel);
    let mesh = recon.mesh();
    let m = evaluate(&mesh, &scene, &cov, voxel);
    eprintln!("analytic: {m:?}");
    assert!(m.accuracy_mean_m <= (MEAN_ERROR_VOXELS * voxel) as f64, "mean error {} m", m.accuracy_mean_m);
    assert!(m.completeness > 0.97, "completeness {}", m.completeness);
    // Per-shape: vertices near the sphere are on the sphere.
    let sphere = Shape::Sphere { center: Vec3::new(0.35, 0.3, -0.1), radius: 0.25 };
    let near: Vec<f32> =
        mesh.positions.iter().map(|p| sphere.sdf(*p)).filter(|d| d.abs() < 0.03).map(f32::abs).collect();
    let mean = near.iter().sum::<f32>() / near.len() as f32;
    assert!(near.len() > 1000 && mean <= MEAN_ERROR_VOXELS * voxel, "sphere mean error {mean}");
}

fn assert_closed_manifold(mesh: &occlude_core::Mesh) {
    if let Err(e) = mesh.closed_manifold_euler() {
        panic!("not a closed manifold: {e}");
    }
}

#[test]
fn fused_floating_sphere_is_closed_across_brick_and_sector_borders() {
    // Sectors of 2 bricks (0.32 m) so the sphere straddles many sector borders.
    let c = Vec3::new(0.32, 0.33, 0.31);
    let scene = ShapeScene { shapes: vec![Shape::Sphere { center: c, radius: 0.22 }] };
    let cam = small_camera();
    let mut recon =
        Reconstruction::new(MapConfig { voxel_size_m: 0.02, sector_bricks: 2 }, FusionConfig::default()).unwrap();
    // 40 views spread evenly over the sphere of directions (Fibonacci lattice): with no
    // background, voxels just outside the surface are only observed from views that see
    // the sphere behind them, so coverage must be all-round.
    let n = 40;
    for i in 0..n {
        let y = 1.0 - 2.0 * (i as f32 + 0.5) / n as f32;
        let a = i as f32 * 2.399_963;
        let r = (1.0 - y * y).sqrt();
        let dir = Vec3::new(r * a.cos(), y, r * a.sin());
        let up = if dir.y.abs() > 0.9 { Vec3::X } else { Vec3::Y };
        let (frame, _) = cam.capture(&scene, Pose::look_at(c + dir, c, up), i as f64, 0, i as u64);
        recon.integrate(&frame).unwrap();
    }
    recon.update_mesh().unwrap();
    assert!(recon.meshes().sector_keys().len() >= 8, "sphere spans several sectors");
    let mesh = recon.mesh();
    assert!(mesh.triangle_count() > 1000);
    assert_closed_manifold(&mesh);
    for p in &mesh.positions {
        assert!(((*p - c).length() - 0.22).abs() < 0.01);
    }
}

#[test]
fn incremental_meshing_equals_batch() {
    let scene = ShapeScene::room();
    let (mut recon, _) = scan(&scene, Vec3::new(0.0, 0.8, 0.0), 1.5, 1.5, 12, 0.04);
    recon.update_mesh().unwrap();
    let batch = mesh_all(recon.map(), recon.fusion_config().min_weight_for_mesh);
    assert!(batch.triangle_count() > 1000);
    assert_eq!(recon.meshes().merged(), batch, "union of incrementally updated sectors == full re-mesh");
}

#[test]
fn one_and_many_threads_give_identical_maps_and_meshes() {
    let scene = ShapeScene::room();
    let run = |threads: usize| {
        let pool = rayon::ThreadPoolBuilder::new().num_threads(threads).build().unwrap();
        pool.install(|| {
            let (recon, _) = scan(&scene, Vec3::new(0.0, 0.8, 0.0), 1.5, 1.5, 6, 0.04);
            (recon.map().content_digest(), recon.mesh())
        })
    };
    let (d1, m1) = run(1);
    let (d4, m4) = run(4);
    assert_eq!(d1, d4, "TSDF map differs between 1 and 4 threads");
    assert_eq!(m1, m4, "mesh differs between 1 and 4 threads");
}

#[test]
fn stereo_rig_and_point_clouds_fuse_into_one_map() {
    let scene = ShapeScene::room();
    let rig = StereoRig::new(small_camera());
    let mut recon = Reconstruction::new(MapConfig::with_voxel_size(0.04), FusionConfig::default()).unwrap();
    let head = Pose::look_at(Vec3::new(0.0, 1.6, -1.0), Vec3::new(0.8, 0.7, 0.6), Vec3::Y);
    for (eye, pose) in rig.eye_poses(&head).into_iter().enumerate() {
        let (f, _) = rig.camera.capture(&scene, pose, 0.0, eye as u32, eye as u64);
        recon.integrate(&f).unwrap();
    }
    let rays = RaySensor { camera: small_camera(), rays_per_second: 3.0e6, rate_hz: 30.0 };
    let cloud =
        rays.capture(&scene, &Pose::look_at(Vec3::new(-1.0, 1.5, 1.0), Vec3::new(-2.2, 0.6, -1.6), Vec3::Y), 0.0, 9);
    let before = recon.map().brick_count();
    let s = recon.integrate_points(&cloud).unwrap();
    assert!(s.bricks_allocated > 0 && recon.map().brick_count() > before);
    recon.update_mesh().unwrap();
    let mesh = recon.mesh();
    let mean = mesh.positions.iter().map(|p| scene.distance(*p)).sum::<f32>() / mesh.positions.len() as f32;
    assert!(mean < 0.004, "mean error {mean}");
}

#[test]
fn point_cloud_sphere_accuracy() {
    let c = Vec3::new(0.0, 0.0, 0.0);
    let scene = ShapeScene { shapes: vec![Shape::Sphere { center: c, radius: 0.3 }] };
    let rays = RaySensor { camera: small_camera(), rays_per_second: 6.0e6, rate_hz: 30.0 };
    let mut recon = Reconstruction::new(MapConfig::with_voxel_size(0.02), FusionConfig::default()).unwrap();
    for (i, tp) in orbit(c, 1.2, 0.4, 8, 30.0, 1.0).iter().enumerate() {
        let cloud = rays.capture(&scene, &tp.pose, tp.t_s, i as u64);
        recon.integrate_points(&cloud).unwrap();
    }
    recon.update_mesh().unwrap();
    let mesh = recon.mesh();
    assert!(mesh.triangle_count() > 500);
    let mean = mesh.positions.iter().map(|p| scene.distance(*p)).sum::<f32>() / mesh.positions.len() as f32;
    // Ray integration measures distance along each ray, which over-estimates it at
    // oblique incidence, so the bound is looser than the projective 0.1 voxel.
    assert!(mean <= 0.2 * 0.02, "ray-sensor mean error {mean}");
}

fn frame_with(k: Intrinsics, depth: DepthData, pose: Pose) -> DepthFrame {
    DepthFrame { intrinsics: k, depth, world_from_camera: pose, timestamp_s: 0.0, camera_id: 0 }
}

#[test]
fn bad_input_is_rejected_and_leaves_the_map_unchanged() {
    let scene = ShapeScene::room();
    let (mut recon, _) = scan(&scene, Vec3::new(0.0, 0.8, 0.0), 1.5, 1.5, 2, 0.04);
    let digest = recon.map().content_digest();
    let bricks = recon.map().brick_count();
    let cam = small_camera();
    let good_pose = Pose::look_at(Vec3::new(0.0, 1.5, 0.0), Vec3::new(1.0, 1.0, 1.0), Vec3::Y);
    let (good, _) = cam.capture(&scene, good_pose, 0.0, 0, 1);
    let k = cam.intrinsics;
    let mut nan_pose = good.clone();
    nan_pose.world_from_camera.translation.x = f32::NAN;
    let mut skew = good.clone();
    skew.world_from_camera.rotation.x_axis *= 1.1;
    let mut zero_f = good.clone();
    zero_f.intrinsics.fx = 0.0;
    let short = frame_with(k, DepthData::F32(vec![1.0; k.pixels() - 1]), good_pose);
    let invalid = frame_with(k, DepthData::F32(vec![f32::NAN; k.pixels()]), good_pose);
    let zeros = frame_with(k, DepthData::U16 { data: vec![0; k.pixels()], scale_m: 0.001 }, good_pose);
    let far = frame_with(k, DepthData::F32(vec![50.0; k.pixels()]), good_pose);
    for (name, f) in [
        ("NaN pose", nan_pose),
        ("non-orthonormal rotation", skew),
        ("zero focal length", zero_f),
        ("buffer size", short),
        ("all NaN", invalid),
        ("all zero", zeros),
        ("all beyond range", far),
    ] {
        assert!(recon.integrate(&f).is_err(), "{name} accepted");
        assert_eq!(recon.map().content_digest(), digest, "{name} changed the map");
        assert_eq!(recon.map().brick_count(), bricks, "{name} allocated bricks");
    }
    let bad_cloud = PointCloud { points: vec![Vec3::new(f32::NAN, 0.0, 0.0)], origin: Vec3::ZERO, timestamp_s: 0.0 };
    assert!(recon.integrate_points(&bad_cloud).is_err());
    assert_eq!(recon.map().content_digest(), digest);
    // An unreadable depth file is an error naming the file, before anything is fused.
    let garbage = std::env::temp_dir().join(format!("occlude-garbage-{}.png", std::process::id()));
    std::fs::write(&garbage, b"not a png at all").unwrap();
    let e = occlude_sim::datasets::read_depth_png(&garbage).unwrap_err().to_string();
    assert!(e.contains("occlude-garbage"), "{e}");
    let _ = std::fs::remove_file(&garbage);
    assert_eq!(recon.map().content_digest(), digest);
    // A good frame still works afterwards.
    recon.integrate(&good).unwrap();
    assert_ne!(recon.map().content_digest(), digest);
}

#[test]
fn replica_office0_100_views_at_2cm() {
    let Some(data) = shared_data() else { return };
    let root = data.join("replica-office0");
    let gt = MeshScene::new(occlude_sim::mesh_io::TriMesh::load(&root.join("office0_mesh.ply")).unwrap());
    let (k, poses) = occlude_sim::datasets::replica_poses(&root).unwrap();
    // Reduced resolution keeps the test quick; the benchmark renders at full size.
    let cam = DepthCamera { intrinsics: k.downscaled(4), noise: NoiseModel::None, max_range_m: 10.0 };
    let voxel = 0.02;
    let mut recon = Reconstruction::new(MapConfig::with_voxel_size(voxel), FusionConfig::default()).unwrap();
    let mut cov = Coverage::new(&gt, 100_000, 5);
    for (i, pose) in poses.iter().step_by(20).take(100).enumerate() {
        let (frame, clean) = cam.capture(&gt, *pose, i as f64 / 30.0, 0, i as u64);
        recon.integrate(&frame).unwrap();
        cov.observe(&cam.intrinsics, pose, &clean, 5.0, 0.01);
        if i % 10 == 9 {
            recon.update_mesh().unwrap();
        }
    }
    recon.update_mesh().unwrap();
    let m = evaluate(&recon.mesh(), &gt, &cov, voxel);
    eprintln!("replica 2 cm: {m:?}");
    // Open3D 0.20 on full-resolution renders: 1.4 mm and 98.6 %; reduced resolution
    // costs a little completeness at silhouettes.
    assert!(m.accuracy_mean_m < 0.003, "accuracy {} m", m.accuracy_mean_m);
    assert!(m.completeness > 0.95, "completeness {}", m.completeness);
}

#[test]
fn seven_scenes_frames_give_a_plausible_kitchen() {
    let Some(data) = shared_data() else { return };
    let ds = occlude_sim::datasets::Dataset::open(
        occlude_sim::datasets::DatasetFormat::SevenScenes,
        &data.join("7scenes-redkitchen"),
    )
    .unwrap();
    assert!(ds.frames.len() >= 300);
    let mut recon = Reconstruction::new(MapConfig::with_voxel_size(0.04), FusionConfig::default()).unwrap();
    for i in (0..ds.frames.len()).step_by(30) {
        recon.integrate(&ds.load_frame(i).unwrap()).unwrap();
    }
    recon.update_mesh().unwrap();
    let mesh = recon.mesh();
    let (lo, hi) = mesh.bounds().unwrap();
    let ext = hi - lo;
    eprintln!("7-Scenes extent {ext:?}, {} triangles", mesh.triangle_count());
    // A kitchen seen from a hand-held Kinect: metres across, not centimetres or tens of metres.
    assert!(ext.min_element() > 0.8 && ext.max_element() < 8.0, "extent {ext:?}");
    assert!(mesh.triangle_count() > 20_000);
    assert!(mesh.area_m2() > 5.0);
}

/// The four shipped Replica renders (office0 frames 0–3) with the ground-truth mesh.
fn shipped_replica() -> Option<(occlude_sim::datasets::Dataset, MeshScene)> {
    let root = shared_data()?.join("replica-office0");
    let gt = MeshScene::new(occlude_sim::mesh_io::TriMesh::load(&root.join("office0_mesh.ply")).unwrap());
    let ds = occlude_sim::datasets::Dataset::open(occlude_sim::datasets::DatasetFormat::Replica, &root).unwrap();
    assert_eq!(ds.frames.len(), 4);
    Some((ds, gt))
}

#[test]
fn mesh_renderer_matches_the_shipped_replica_renders() {
    let Some((ds, gt)) = shipped_replica() else { return };
    // Our renderer, with the intrinsics exactly as the Replica reader gives them.
    let cam = DepthCamera { intrinsics: ds.intrinsics, noise: NoiseModel::None, max_range_m: 20.0 };
    let k = ds.intrinsics;
    for i in 0..ds.frames.len() {
        let real = ds.load_frame(i).unwrap();
        let pose = real.world_from_camera;
        // Every 7th pixel keeps the test quick.
        let mut diffs = Vec::new();
        for v in (0..k.height).step_by(7) {
            for u in (0..k.width).step_by(7) {
                let d_real = real.depth.metres((v * k.width + u) as usize);
                if d_real <= 0.0 {
                    continue;
                }
                diffs.push((cam.render_pixel(&gt, &pose, u, v) - d_real).abs());
            }
        }
        diffs.sort_by(f32::total_cmp);
        let q = |f: f64| diffs[((diffs.len() as f64 * f) as usize).min(diffs.len() - 1)];
        eprintln!(
            "replica render {i}: |diff| p50 {:.3} mm p90 {:.2} mm p99 {:.1} mm",
            q(0.5) * 1e3,
            q(0.9) * 1e3,
            q(0.99) * 1e3
        );
        // The shipped renders come from the full-resolution mesh, ours from the decimated
        // copy; with matching pixel centres the median is ~0.1 mm. Half a pixel off (rays
        // through i instead of i + 0.5) gives ~1.4 mm, so 0.3 mm catches that again.
        assert!(q(0.5) <= 0.3e-3 && q(0.9) < 3e-3, "render {i}: median {} m, p90 {} m", q(0.5), q(0.9));
        let gross = diffs.iter().filter(|&&d| d > 0.02).count() as f64 / diffs.len() as f64;
        assert!(gross < 0.01, "render {i}: {:.1} % of pixels off by more than 2 cm", gross * 100.0);
    }
}

/// Mean distance from mesh vertices to the ground truth, metres.
fn mean_accuracy(positions: &[Vec3], gt: &MeshScene) -> f64 {
    positions.iter().map(|p| gt.distance(*p) as f64).sum::<f64>() / positions.len().max(1) as f64
}

#[test]
fn shipped_replica_renders_fuse_to_the_ground_truth() {
    let Some((ds, gt)) = shipped_replica() else { return };
    let voxel = 0.01;
    let fusion = FusionConfig { truncation_voxels: 4.0, ..FusionConfig::default() };
    let mut recon = Reconstruction::new(MapConfig::with_voxel_size(voxel), fusion).unwrap();
    for i in 0..ds.frames.len() {
        recon.integrate(&ds.load_frame(i).unwrap()).unwrap();
    }
    recon.update_mesh().unwrap();
    let mesh = recon.mesh();
    let ours = mean_accuracy(&mesh.positions, &gt);
    eprintln!("shipped Replica renders, 1 cm: {} vertices, accuracy mean {:.3} mm", mesh.positions.len(), ours * 1e3);
    // Four 1200×680 views of an office: hundreds of thousands of vertices, not a fragment.
    assert!(mesh.positions.len() > 100_000, "{} vertices", mesh.positions.len());
    // Measured 0.68 mm with the renders' pixel centres (i + 0.5), 1.8 mm with the file's
    // principal point taken as integer centres, 0.76 mm a tenth of a pixel off.
    assert!(ours <= 0.8e-3, "accuracy {ours} m");

    // Open3D on the same files, when it is installed (bench/requirements.txt).
    let script = std::path::Path::new(env!("CARGO_MANIFEST_DIR")).join("../../bench/open3d_baseline.py");
    let python = std::env::var("OCCLUDE_PYTHON").unwrap_or_else(|_| "python3".into());
    let has_open3d =
        std::process::Command::new(&python).args(["-c", "import open3d"]).output().is_ok_and(|o| o.status.success());
    if !has_open3d {
        eprintln!("skipping the Open3D half: `{python} -c 'import open3d'` fails");
        return;
    }
    let out = std::env::temp_dir().join(format!("occlude-o3d-replica-{}", std::process::id()));
    std::fs::create_dir_all(&out).unwrap();
    let status = std::process::Command::new(&python)
        .arg(&script)
        .arg("fuse-replica")
        .arg("--input")
        .arg(&ds.root)
        .args(["--voxel-size", "0.01", "--trunc-m", "0.04", "--no-warmup"])
        // Open3D meshes voxels with weight > threshold, we those with weight ≥ min; its
        // weights count observations, so min − 0.5 keeps the same voxels.
        .args(["--weight-threshold", &(fusion.min_weight_for_mesh - 0.5).to_string()])
        .arg("--out-mesh")
        .arg(out.join("o3d.ply"))
        .arg("--out-json")
        .arg(out.join("o3d.json"))
        .status()
        .unwrap();
    assert!(status.success(), "open3d_baseline.py failed: {status}");
    let theirs_mesh = occlude_sim::mesh_io::TriMesh::load(&out.join("o3d.ply")).unwrap();
    let theirs = mean_accuracy(&theirs_mesh.positions, &gt);
    let _ = std::fs::remove_dir_all(&out);
    eprintln!(
        "Open3D on the same renders: {} vertices, accuracy mean {:.3} mm",
        theirs_mesh.positions.len(),
        theirs * 1e3
    );
    assert!(ours <= theirs, "Occlude {ours} m vs Open3D {theirs} m");
}

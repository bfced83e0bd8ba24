//! `occlude demo`: the built-in synthetic room, scanned by a simulated stereo rig on a
//! walk-through, fused and meshed frame by frame, then measured against ground truth.

use crate::report::{open_backend, progress, BackendArg, RunReport};
use anyhow::{Context, Result};
use clap::{Args, ValueEnum};
use glam::Vec3;
use occlude_core::{export, FusionConfig, MapConfig};
use occlude_sim::eval::{evaluate, Coverage};
use occlude_sim::scenario;
use occlude_sim::scene::{Scene, ShapeScene};
use std::path::PathBuf;

#[derive(Copy, Clone, Debug, PartialEq, Eq, ValueEnum)]
pub enum Noise {
    /// Exact depth.
    None,
    /// Kinect-like axial noise and 1 % dropouts.
    Kinect,
}

#[derive(Copy, Clone, Debug, PartialEq, Eq, ValueEnum)]
pub enum DemoScene {
    /// The synthetic room (6 × 2.7 × 5 m).
    Room,
    /// A 2,160 m² office floor with 32 rooms and corridors, through the real-time engine.
    Building,
    /// A walking person, a door swinging open and a hand: ghosts and their removal.
    Dynamic,
}

#[derive(Args, Debug)]
pub struct DemoArgs {
    /// Which built-in world to scan.
    #[arg(long, value_enum, default_value_t = DemoScene::Room)]
    pub scene: DemoScene,
    /// Run through the real-time engine with this budget per tick, ms (the building
    /// always does; default there 8). Range: 0.1 to 1000.
    #[arg(long, value_parser = crate::args::f64_in(0.1, 1000.0))]
    pub budget_ms: Option<f64>,
    /// RAM budget of the engine, MiB (with the engine; default 1024). Range: 16 to 1048576.
    #[arg(long, value_parser = crate::args::int_in(16usize, 1 << 20), default_value_t = 1024)]
    pub ram_budget_mb: usize,
    /// Folder for the mesh (PLY and GLB) and the JSON report.
    #[arg(long, default_value = "occlude-demo")]
    pub out: PathBuf,
    /// Voxel edge length in metres. Range: 0.001 to 1.
    #[arg(long, value_parser = crate::args::f32_in(0.001, 1.0), default_value_t = 0.02)]
    pub voxel_size: f32,
    /// Length of the walk-through in seconds (30 stereo frames per second). Range: 0.1 to 600.
    #[arg(long, value_parser = crate::args::f32_in(0.1, 600.0), default_value_t = 6.0)]
    pub seconds: f32,
    /// Depth noise of the simulated cameras.
    #[arg(long, value_enum, default_value_t = Noise::Kinect)]
    pub noise: Noise,
    /// Render at 1/K of 640×480 (faster on small machines). Range: 1 to 16.
    #[arg(long, value_parser = crate::args::int_in(1u32, 16), default_value_t = 1)]
    pub downscale: u32,
    /// Also write the report to this file.
    #[arg(long)]
    pub report: Option<PathBuf>,
    /// Compute backend.
    #[arg(long, value_enum, default_value_t = BackendArg::Cpu)]
    pub backend: BackendArg,
}

pub fn run(a: DemoArgs) -> Result<()> {
    std::fs::create_dir_all(&a.out).with_context(|| format!("creating {}", a.out.display()))?;
    let write = |json: String| -> Result<()> {
        std::fs::write(a.out.join("report.json"), &json)?;
        if let Some(r) = &a.report {
            std::fs::write(r, &json).with_context(|| format!("writing {}", r.display()))?;
        }
        Ok(())
    };
    if a.scene == DemoScene::Dynamic {
        println!("occlude demo --scene dynamic: {:.0} mm voxels, change detection on", a.voxel_size * 1e3);
        let r = crate::ghosts::run_on(a.backend, a.voxel_size, a.downscale.max(2), &a.out)?;
        crate::ghosts::print(&r);
        return write(serde_json::to_string_pretty(&r)?);
    }
    if a.scene == DemoScene::Building || a.budget_ms.is_some() {
        let o = crate::realtime::RealtimeOptions {
            building: a.scene == DemoScene::Building,
            voxel_size_m: a.voxel_size,
            seconds: if a.scene == DemoScene::Building && a.seconds == 6.0 { 60.0 } else { a.seconds },
            budget_ms: a.budget_ms.unwrap_or(8.0),
            ram_budget_mb: a.ram_budget_mb,
            downscale: a.downscale,
            gpu: a.backend == BackendArg::Gpu,
        };
        let r = crate::realtime::run(&o, &a.out)?;
        crate::realtime::print(&r);
        return write(serde_json::to_string_pretty(&r)?);
    }
    let scene = ShapeScene::room();
    let walk = scenario::room_scan(a.seconds, a.downscale, a.noise == Noise::Kinect);
    let camera = walk.camera;
    let fusion = FusionConfig { max_depth_m: 4.0, ..Default::default() };
    let mut recon = open_backend(a.backend, MapConfig::with_voxel_size(a.voxel_size), fusion)?;
    let mut coverage = Coverage::new(&scene, 200_000, 7);
    println!(
        "occlude demo: synthetic room 6 × 2.7 × 5 m, stereo rig {}×{} at 30 Hz, {} s walk, {:.0} mm voxels",
        camera.intrinsics.width,
        camera.intrinsics.height,
        a.seconds,
        a.voxel_size * 1e3
    );
    let pb = progress(walk.path.len() as u64, "scanning");
    for step in walk.steps() {
        for shot in step.shots {
            recon.integrate(&shot.frame)?;
            coverage.observe(&camera.intrinsics, &shot.pose, &shot.clean, fusion.max_depth_m, 0.01);
        }
        recon.update_mesh()?;
        pb.inc(1);
    }
    pb.finish_and_clear();
    let mesh = recon.mesh();
    let metrics = evaluate(&mesh, &scene, &coverage, a.voxel_size);
    let mut report = RunReport::new("demo", &recon, &mesh, Some(metrics));
    let ply = a.out.join("demo.ply");
    export::save(&mesh, &ply)?;
    export::save(&mesh, &a.out.join("demo.glb"))?;
    report.mesh_file = Some(format!("{} (and demo.glb)", ply.display()));
    // A picture: ground truth on the left, the reconstruction on the right.
    let view_k = occlude_core::Intrinsics { width: 640, height: 400, fx: 330.0, fy: 330.0, cx: 319.5, cy: 199.5 };
    let view = occlude_core::Pose::look_at(Vec3::new(2.8, 2.5, -2.4), Vec3::new(-0.3, 0.5, 0.4), Vec3::Y);
    let truth = crate::preview::render_scene(&scene, &|p| scene.sdf(p), &view_k, &view);
    let ours = crate::preview::render_mesh(&mesh, &view_k, &view);
    // Holograms behind and in front of the real furniture, occluded by the mesh.
    let composites = write_ar_composites(&mesh, &scene, &a.out)?;
    println!("  AR composites: {} images in {} (ar_view*_optical.png, …)", composites.len(), a.out.display());
    let png = a.out.join("preview.png");
    crate::preview::save_png(&crate::preview::side_by_side(&truth, &ours), &png)?;
    report.mesh_file = Some(format!("{} (and demo.glb; picture {})", ply.display(), png.display()));
    report.print_table();
    report.write_json(&a.out.join("report.json"))?;
    if let Some(r) = &a.report {
        report.write_json(r)?;
    }
    Ok(())
}

/// AR composites of `mesh` with the room's holograms for the left eye at each AR head
/// pose, 640×480, over a synthetic camera image of `scene` (the truth).
fn write_ar_composites(mesh: &occlude_core::Mesh, scene: &ShapeScene, out: &std::path::Path) -> Result<Vec<PathBuf>> {
    let k = scenario::kinect(1, false).intrinsics;
    let left_eyes: Vec<occlude_render::Camera> =
        scenario::room_ar_eyes().into_iter().step_by(2).map(|p| occlude_render::Camera::new(k, p)).collect();
    let colour = |c: &occlude_render::Camera| {
        occlude_render::image::synthetic_colour(|o, d, t| scene.raycast(o, d, t), |p| scene.sdf(p), c, 20.0).0
    };
    Ok(occlude_render::write_composites(mesh, &occlude_render::room_holograms(), &left_eyes, colour, out)?)
}

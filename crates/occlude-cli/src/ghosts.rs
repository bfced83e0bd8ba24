//! `occlude demo --scene dynamic`: the moving-object scenes (a person, a door, a hand)
//! with change detection on, beside static-only reference runs: ghost area per frame,
//! time-to-clear per vacated spot, static completeness and accuracy. Runs on either
//! backend (the GPU has the moving-object kernels too); the CPU run is
//! `DynamicWorld::run`, the GPU run the same loop over a [`Reconstruction`] on the GPU backend.

use crate::report::{open_backend, BackendArg};
use anyhow::Result;
use occlude_core::{DynamicConfig, FusionConfig, MapConfig, Mesh, Reconstruction};
use occlude_sim::dynamic::{DynamicWorld, GhostTracker, View, GHOST_DIST_VOXELS};
use occlude_sim::eval::{evaluate, Coverage, SurfaceMetrics};
use occlude_sim::sensor::{DepthCamera, NoiseModel};
use serde::Serialize;
use std::path::Path;

#[derive(Debug, Serialize)]
pub struct WorldReport {
    pub scene: String,
    /// (time s, ghost area m²) per frame, with change detection on.
    pub ghost_area_m2: Vec<(f64, f64)>,
    /// The same with plain TSDF fusion, for comparison.
    pub ghost_area_plain_m2: Vec<(f64, f64)>,
    /// Seconds from an object leaving a spot until the visible ghost there is gone.
    pub time_to_clear_s: Vec<(String, Option<f64>)>,
    pub time_to_clear_plain_s: Vec<(String, Option<f64>)>,
    pub static_metrics: SurfaceMetrics,
    pub static_only_metrics: SurfaceMetrics,
}

#[derive(Debug, Serialize)]
pub struct DynamicReport {
    pub command: String,
    /// "cpu" or "gpu": where fusion and meshing ran.
    pub backend: String,
    pub voxel_size_m: f32,
    pub fusion: FusionConfig,
    pub worlds: Vec<WorldReport>,
}

/// What one scan of a world measured (`DynamicRun` without the CPU reconstruction).
struct WorldRun {
    ghost_area_m2: Vec<(f64, f64)>,
    time_to_clear_s: Vec<(String, Option<f64>)>,
    static_metrics: SurfaceMetrics,
    mesh: Mesh,
}

/// `DynamicWorld::run` plus `DynamicWorld::static_metrics` on any backend: scan at
/// 30 Hz, re-mesh after every frame, ghost area per frame, time-to-clear per vacated
/// spot, static quality away from where the movers went.
fn scan(
    world: &DynamicWorld,
    camera: &DepthCamera,
    map: MapConfig,
    fusion: FusionConfig,
    with_movers: bool,
    backend: &mut Reconstruction,
) -> Result<WorldRun> {
    let mut coverage = Coverage::new(&world.static_scene, 60_000, 11);
    let mut ghosts = GhostTracker::new(world, map.voxel_size_m);
    for i in 0..(world.duration_s * 30.0) as usize {
        let t = i as f64 / 30.0;
        let truth = if with_movers { world.at(t) } else { world.static_scene.clone() };
        let pose = world.camera(t);
        let (frame, clean) = camera.capture(&truth, pose, t, 0, i as u64);
        backend.integrate(&frame)?;
        coverage.observe(&camera.intrinsics, &pose, &clean, fusion.max_depth_m, 0.01);
        backend.update_mesh()?;
        if with_movers {
            let view = View { intrinsics: &camera.intrinsics, world_from_camera: &pose, clean_depth: &clean };
            // Unwelded: the ghost metric sums triangle areas.
            ghosts.observe(world, t, &backend.meshes().merged(), &truth, view);
        }
    }
    let (ghost_series, time_to_clear_s) = ghosts.finish(world);
    let mesh = backend.mesh();
    let margin = GHOST_DIST_VOXELS * map.voxel_size_m;
    for (p, o) in coverage.samples.iter().zip(coverage.observed.iter_mut()) {
        *o = *o && world.swept_distance(*p) > margin;
    }
    let static_metrics =
        evaluate(&world.static_part_of(&mesh, margin), &world.static_scene, &coverage, map.voxel_size_m);
    Ok(WorldRun { ghost_area_m2: ghost_series, time_to_clear_s, static_metrics, mesh })
}

/// One world on one backend: the CPU through `DynamicWorld::run` (the oracle), the GPU
/// through [`scan`] (falls back to the CPU, with the printed reason, without an adapter).
fn scan_on(
    choice: BackendArg,
    world: &DynamicWorld,
    camera: &DepthCamera,
    map: MapConfig,
    fusion: FusionConfig,
    with_movers: bool,
) -> Result<(WorldRun, &'static str)> {
    if choice == BackendArg::Gpu {
        let mut b = open_backend(choice, map, fusion)?;
        let r = scan(world, camera, map, fusion, with_movers, &mut b)?;
        return Ok((r, b.backend().name()));
    }
    let run = world.run(camera, map, fusion, with_movers)?;
    let static_metrics = world.static_metrics(&run);
    let mesh = run.recon.mesh();
    Ok((
        WorldRun { ghost_area_m2: run.ghost_area_m2, time_to_clear_s: run.time_to_clear_s, static_metrics, mesh },
        "cpu",
    ))
}

/// The dynamic demo on the chosen backend (`--backend gpu`: the GPU's moving-object
/// kernels; the CPU only without an adapter).
pub fn run_on(backend: BackendArg, voxel_size_m: f32, downscale: u32, out: &Path) -> Result<DynamicReport> {
    let camera = DepthCamera {
        intrinsics: DepthCamera::kinect().intrinsics.downscaled(downscale.max(1)),
        noise: NoiseModel::None,
        max_range_m: 10.0,
    };
    let map = MapConfig::with_voxel_size(voxel_size_m);
    let fusion = FusionConfig { dynamic: DynamicConfig::on(), ..Default::default() };
    let mut worlds = Vec::new();
    let mut used = "cpu";
    for world in DynamicWorld::all() {
        println!("  {}: scanning with change detection, plain fusion and static-only ...", world.name);
        let (dynamic, name) = scan_on(backend, &world, &camera, map, fusion, true)?;
        let (plain, _) = scan_on(backend, &world, &camera, map, FusionConfig::default(), true)?;
        let (reference, _) = scan_on(backend, &world, &camera, map, FusionConfig::default(), false)?;
        used = name;
        occlude_core::export::save(&dynamic.mesh, &out.join(format!("dynamic-{}.ply", world.name)))?;
        worlds.push(WorldReport {
            scene: world.name.clone(),
            static_metrics: dynamic.static_metrics,
            static_only_metrics: reference.static_metrics,
            ghost_area_m2: dynamic.ghost_area_m2,
            ghost_area_plain_m2: plain.ghost_area_m2,
            time_to_clear_s: dynamic.time_to_clear_s,
            time_to_clear_plain_s: plain.time_to_clear_s,
        });
    }
    Ok(DynamicReport { command: "demo --scene dynamic".into(), backend: used.into(), voxel_size_m, fusion, worlds })
}

pub fn print(r: &DynamicReport) {
    let fmt = |t: &Option<f64>| t.map_or("never".to_string(), |t| format!("{t:.2} s"));
    println!();
    println!("  {:<26} {:>16} {:>16}", "vacated spot", "time to clear", "plain TSDF");
    for w in &r.worlds {
        for ((spot, t), (_, tp)) in w.time_to_clear_s.iter().zip(&w.time_to_clear_plain_s) {
            println!("  {:<26} {:>16} {:>16}", spot, fmt(t), fmt(tp));
        }
    }
    println!();
    println!("  {:<10} {:>22} {:>22} {:>18}", "scene", "static completeness", "static accuracy", "final ghost area");
    for w in &r.worlds {
        let last = w.ghost_area_m2.last().map_or(0.0, |g| g.1);
        let last_plain = w.ghost_area_plain_m2.last().map_or(0.0, |g| g.1);
        println!(
            "  {:<10} {:>9.2} % (ref {:.2}) {:>8.3} mm (ref {:.3}) {:>7.4} m² (plain {:.4})",
            w.scene,
            w.static_metrics.completeness * 100.0,
            w.static_only_metrics.completeness * 100.0,
            w.static_metrics.accuracy_mean_m * 1e3,
            w.static_only_metrics.accuracy_mean_m * 1e3,
            last,
            last_plain
        );
    }
    println!();
}

#[cfg(test)]
#[allow(clippy::unwrap_used)] // unwrap is fine in tests (DESIGN: conventions)
mod tests {
    use super::*;

    /// `--backend gpu` runs the moving-object kernels on the GPU (no fallback where an
    /// adapter exists) and measures what the CPU's `DynamicWorld::run` measures.
    #[test]
    fn gpu_scan_matches_the_cpu_run() {
        let camera = DepthCamera {
            intrinsics: DepthCamera::kinect().intrinsics.downscaled(4),
            noise: NoiseModel::None,
            max_range_m: 10.0,
        };
        let map = MapConfig::with_voxel_size(0.04);
        let fusion = FusionConfig { dynamic: DynamicConfig::on(), ..Default::default() };
        let world = DynamicWorld::hand();
        let (gpu, name) = scan_on(BackendArg::Gpu, &world, &camera, map, fusion, true).unwrap();
        if std::env::var("OCCLUDE_REQUIRE_GPU").is_ok_and(|v| v == "1") {
            assert_eq!(name, "gpu", "dynamic configs run on the GPU backend");
        }
        let (cpu, _) = scan_on(BackendArg::Cpu, &world, &camera, map, fusion, true).unwrap();
        assert_eq!(gpu.time_to_clear_s, cpu.time_to_clear_s);
        assert_eq!(gpu.mesh.triangle_count(), cpu.mesh.triangle_count());
        for (g, c) in gpu.ghost_area_m2.iter().zip(&cpu.ghost_area_m2) {
            assert!((g.1 - c.1).abs() < 1e-6, "t = {}: ghost area gpu {} cpu {}", g.0, g.1, c.1);
        }
        assert!((gpu.static_metrics.completeness - cpu.static_metrics.completeness).abs() < 1e-9);
    }
}

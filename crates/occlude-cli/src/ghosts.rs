//! `occlude demo --scene dynamic`: the moving-object scenes (a person, a door, a hand)
//! with change detection on, beside static-only reference runs: ghost area per frame,
//! time-to-clear per vacated spot, static completeness and accuracy.

use anyhow::Result;
use occlude_core::{DynamicConfig, FusionConfig, MapConfig};
use occlude_sim::dynamic::DynamicWorld;
use occlude_sim::eval::SurfaceMetrics;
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
    pub voxel_size_m: f32,
    pub fusion: FusionConfig,
    pub worlds: Vec<WorldReport>,
}

pub fn run(voxel_size_m: f32, downscale: u32, out: &Path) -> Result<DynamicReport> {
    let camera = DepthCamera {
        intrinsics: DepthCamera::kinect().intrinsics.downscaled(downscale.max(1)),
        noise: NoiseModel::None,
        max_range_m: 10.0,
    };
    let map = MapConfig::with_voxel_size(voxel_size_m);
    let fusion = FusionConfig { dynamic: DynamicConfig::on(), ..Default::default() };
    let mut worlds = Vec::new();
    for world in DynamicWorld::all() {
        println!("  {}: scanning with change detection, plain fusion and static-only ...", world.name);
        let dynamic = world.run(&camera, map, fusion, true)?;
        let plain = world.run(&camera, map, FusionConfig::default(), true)?;
        let reference = world.run(&camera, map, FusionConfig::default(), false)?;
        occlude_core::export::save(&dynamic.recon.mesh(), &out.join(format!("dynamic-{}.ply", world.name)))?;
        worlds.push(WorldReport {
            scene: world.name.clone(),
            static_metrics: world.static_metrics(&dynamic),
            static_only_metrics: world.static_metrics(&reference),
            ghost_area_m2: dynamic.ghost_area_m2,
            ghost_area_plain_m2: plain.ghost_area_m2,
            time_to_clear_s: dynamic.time_to_clear_s,
            time_to_clear_plain_s: plain.time_to_clear_s,
        });
    }
    Ok(DynamicReport { command: "demo --scene dynamic".into(), voxel_size_m, fusion, worlds })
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

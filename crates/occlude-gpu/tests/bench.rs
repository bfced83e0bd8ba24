//! Per-stage timings of the CPU and GPU backends on the same frames (a benchmark, not a
//! test: run with `cargo test -p occlude-gpu --release --test bench -- --ignored --nocapture`).
//! Reports wall time per stage for both backends and GPU timestamp-query times where the
//! adapter supports them, at each voxel size of `OCCLUDE_BENCH_VOXELS` (metres, comma
//! separated; default `0.01,0.02`), then the GPU/CPU ratios of the fusion and meshing medians.

#![allow(clippy::unwrap_used)] // unwrap is fine in tests (DESIGN: conventions)

use glam::Vec3;
use occlude_core::{FusionConfig, MapConfig, Reconstruction};
use occlude_gpu::{DeviceConfig, GpuCounters, GpuReconstruction};
use occlude_sim::scene::ShapeScene;
use occlude_sim::sensor::{DepthCamera, NoiseModel};
use occlude_sim::trajectory::orbit;
use std::time::Instant;

#[test]
#[ignore = "benchmark; run explicitly"]
fn bench_cpu_vs_gpu_stages() {
    let frames_n: usize = std::env::var("OCCLUDE_BENCH_FRAMES").ok().and_then(|s| s.parse().ok()).unwrap_or(20);
    let downscale: u32 = std::env::var("OCCLUDE_BENCH_DOWNSCALE").ok().and_then(|s| s.parse().ok()).unwrap_or(2);
    let scene = ShapeScene::room();
    let cam = DepthCamera {
        intrinsics: DepthCamera::kinect().intrinsics.downscaled(downscale),
        noise: NoiseModel::None,
        max_range_m: 10.0,
    };
    let frames: Vec<_> = orbit(Vec3::new(0.3, 0.8, 0.0), 1.6, 1.4, frames_n, 30.0, 0.5)
        .iter()
        .enumerate()
        .map(|(i, tp)| cam.capture(&scene, tp.pose, tp.t_s, 0, i as u64).0)
        .collect();
    let voxels: Vec<f32> = std::env::var("OCCLUDE_BENCH_VOXELS")
        .ok()
        .map(|s| s.split(',').filter_map(|v| v.trim().parse().ok()).collect())
        .unwrap_or_else(|| vec![0.01, 0.02]);
    for vs in voxels {
        bench_stages_at(&frames, cam.intrinsics, vs);
    }
}

fn bench_stages_at(frames: &[occlude_core::DepthFrame], w: occlude_core::Intrinsics, voxel_m: f32) {
    let map = MapConfig::with_voxel_size(voxel_m);
    let fusion = FusionConfig::default();
    let mut cpu = Reconstruction::new(map, fusion).unwrap();
    let t = Instant::now();
    for f in frames {
        cpu.integrate(f).unwrap();
        cpu.update_mesh().unwrap();
    }
    let cpu_s = t.elapsed().as_secs_f64();
    let mut gpu = match GpuReconstruction::new(map, fusion, &DeviceConfig::default()) {
        Ok(g) => g,
        Err(e) => {
            eprintln!("skipping GPU half: {e}");
            return;
        }
    };
    gpu.take_counters();
    let (mut fuse_c, mut mesh_c) = (GpuCounters::default(), GpuCounters::default());
    let t = Instant::now();
    for f in frames {
        gpu.integrate(f).unwrap();
        fuse_c = fuse_c + gpu.take_counters();
        gpu.update_mesh().unwrap();
        mesh_c = mesh_c + gpu.take_counters();
    }
    let gpu_s = t.elapsed().as_secs_f64();
    println!(
        "voxel {:.0} mm: {} frames {}x{}, {} bricks, {} triangles",
        voxel_m * 1e3,
        frames.len(),
        w.width,
        w.height,
        cpu.map().brick_count(),
        cpu.meshes().triangle_count()
    );
    println!("adapter: {} ({:?})", gpu.adapter_info().name, gpu.adapter_info().device_type);
    for (name, times) in [("cpu", cpu.times()), ("gpu", &gpu.times)] {
        for (stage, p) in times.summary() {
            println!(
                "{name} {stage:<26} p50 {:>9.3} ms  p95 {:>9.3} ms  max {:>9.3} ms  (n={})",
                p.p50, p.p95, p.max, p.count
            );
        }
    }
    println!("gpu counters over {} frames, fusion:  {fuse_c}", frames.len());
    println!("gpu counters over {} frames, meshing: {mesh_c}", frames.len());
    println!("gpu stats: {:?}", gpu.stats());
    for stage in ["fusion", "meshing"] {
        let p50 =
            |t: &occlude_core::stats::StageTimes| t.summary().into_iter().find(|(s, _)| s == stage).map(|(_, p)| p.p50);
        if let (Some(c), Some(g)) = (p50(cpu.times()), p50(&gpu.times)) {
            println!("ratio {stage:<8} gpu/cpu p50 = {:.2} ({g:.3} ms / {c:.3} ms)", g / c);
        }
    }
    println!("total wall: cpu {:.3} s, gpu {:.3} s, gpu/cpu = {:.2}", cpu_s, gpu_s, gpu_s / cpu_s);
}

/// Fusion with the moving-object mechanisms (`DynamicConfig::on()`) on the walking
/// person, CPU vs GPU, per frame (`OCCLUDE_BENCH_DOWNSCALE`, default 2 = 320×240, 2 cm;
/// every frame of the 4 s run, fusion only).
#[test]
#[ignore = "benchmark; run explicitly"]
fn bench_dynamic_fusion_cpu_vs_gpu() {
    use occlude_core::DynamicConfig;
    use occlude_sim::dynamic::DynamicWorld;
    let downscale: u32 = std::env::var("OCCLUDE_BENCH_DOWNSCALE").ok().and_then(|s| s.parse().ok()).unwrap_or(2);
    let world = DynamicWorld::person();
    let cam = DepthCamera {
        intrinsics: DepthCamera::kinect().intrinsics.downscaled(downscale),
        noise: NoiseModel::None,
        max_range_m: 10.0,
    };
    let frames: Vec<_> = (0..(world.duration_s * 30.0) as usize)
        .map(|i| {
            let t = i as f64 / 30.0;
            cam.capture(&world.at(t), world.camera(t), t, 0, i as u64).0
        })
        .collect();
    let map = MapConfig::with_voxel_size(0.02);
    let fusion = FusionConfig { dynamic: DynamicConfig::on(), ..Default::default() };
    let mut cpu = Reconstruction::new(map, fusion).unwrap();
    for f in &frames {
        cpu.integrate(f).unwrap();
    }
    let mut gpu = match GpuReconstruction::new(map, fusion, &DeviceConfig::default()) {
        Ok(g) => g,
        Err(e) => {
            eprintln!("skipping GPU half: {e}");
            return;
        }
    };
    for f in &frames {
        gpu.integrate(f).unwrap();
    }
    let w = cam.intrinsics;
    println!(
        "person, dynamic fusion: {} frames {}x{}, {} bricks",
        frames.len(),
        w.width,
        w.height,
        cpu.map().brick_count()
    );
    println!("adapter: {} ({:?})", gpu.adapter_info().name, gpu.adapter_info().device_type);
    for (name, times) in [("cpu", cpu.times()), ("gpu", &gpu.times)] {
        for (stage, p) in times.summary() {
            if stage.starts_with("fusion") {
                println!("{name} {stage:<26} p50 {:>9.3} ms  p95 {:>9.3} ms  (n={})", p.p50, p.p95, p.count);
            }
        }
    }
}

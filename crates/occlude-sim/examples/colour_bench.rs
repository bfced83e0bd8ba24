//! Colour fusion overhead: fuse the first frames of a dataset depth-only and with colour,
//! interleaved, and print per-frame medians. Frames and colour images are decoded first, so
//! only fusion is timed (the colour pass is the difference).
//!
//! `cargo run --release -p occlude-sim --example colour_bench -- [DIR] [FRAMES] [VOXEL_M] [REPS]`
//! (defaults: ../shared/data/7scenes-redkitchen, 100, 0.01, 5).

use occlude_core::{ColourImage, DepthFrame, FusionConfig, MapConfig, Reconstruction};
use occlude_sim::datasets::{Dataset, DatasetFormat};
use std::time::Instant;

/// CPU seconds used by this process so far (user + system, from /proc; `None` elsewhere):
/// unlike wall time it ignores the time other processes hold the cores.
fn cpu_s() -> Option<f64> {
    let stat = std::fs::read_to_string("/proc/self/stat").ok()?;
    let rest = &stat[stat.rfind(')')? + 2..];
    let f: Vec<&str> = rest.split_whitespace().collect();
    let ticks: f64 = f.get(11)?.parse::<f64>().ok()? + f.get(12)?.parse::<f64>().ok()?;
    Some(ticks / 100.0)
}

fn median(v: &mut [f64]) -> f64 {
    v.sort_by(f64::total_cmp);
    v[v.len() / 2]
}

fn main() -> Result<(), Box<dyn std::error::Error>> {
    let args: Vec<String> = std::env::args().collect();
    let dir = args.get(1).cloned().unwrap_or_else(|| "../shared/data/7scenes-redkitchen".into());
    let frames: usize = args.get(2).map_or(Ok(100), |s| s.parse())?;
    let voxel: f32 = args.get(3).map_or(Ok(0.01), |s| s.parse())?;
    let reps: usize = args.get(4).map_or(Ok(5), |s| s.parse())?;
    let ds = Dataset::open(DatasetFormat::SevenScenes, std::path::Path::new(&dir))?;
    let n = frames.min(ds.len());
    let mut data: Vec<(DepthFrame, ColourImage)> = Vec::with_capacity(n);
    for i in 0..n {
        let colour = ds.load_colour(i)?.ok_or("frame without colour")?;
        data.push((ds.load_frame(i)?, colour));
    }
    let run = |colour: bool| -> Result<(f64, f64, usize), occlude_core::Error> {
        let mut r = Reconstruction::new(MapConfig::with_voxel_size(voxel), FusionConfig::default())?;
        let c0 = cpu_s().unwrap_or(0.0);
        let t0 = Instant::now();
        for (f, c) in &data {
            if colour {
                r.integrate_with_colour(f, &c.view())?;
            } else {
                r.integrate(f)?;
            }
        }
        let wall = t0.elapsed().as_secs_f64() * 1e3 / n as f64;
        if colour {
            let sum = |stage: &str| r.times().samples(stage).iter().sum::<f64>() / n as f64;
            println!(
                "  stages: fusion {:.2} ms/frame, fusion.colour {:.2} ms/frame",
                sum("fusion"),
                sum("fusion.colour")
            );
        }
        let cpu = (cpu_s().unwrap_or(0.0) - c0) * 1e3 / n as f64;
        Ok((wall, cpu, r.map().brick_count()))
    };
    let (mut depth, mut both, mut depth_cpu, mut both_cpu) = (Vec::new(), Vec::new(), Vec::new(), Vec::new());
    run(true)?; // warm-up
    for _ in 0..reps {
        let (d, dc, bricks) = run(false)?;
        let (b, bc, _) = run(true)?;
        println!(
            "depth only {d:.2} ms/frame ({dc:.2} CPU), with colour {b:.2} ms/frame ({bc:.2} CPU), {bricks} bricks"
        );
        depth.push(d);
        both.push(b);
        depth_cpu.push(dc);
        both_cpu.push(bc);
    }
    let (d, b) = (median(&mut depth), median(&mut both));
    let (dc, bc) = (median(&mut depth_cpu), median(&mut both_cpu));
    println!(
        "{n} frames at {:.0} mm, {} threads: median wall depth only {d:.2} ms/frame, with colour {b:.2}: +{:.1} %; \
         CPU {dc:.2} vs {bc:.2} ms/frame: +{:.1} %",
        voxel * 1e3,
        rayon::current_num_threads(),
        (b / d - 1.0) * 100.0,
        (bc / dc - 1.0) * 100.0
    );
    Ok(())
}

//! Hit-test throughput: the query test scene fused at 2 cm from 24 orbit views, then
//! every pixel of 4 held-out 640×480 views cast as one batch, several times; prints the
//! median rays per second (all threads and one thread) and the hit rate.
//!
//! `--esdf`: instead, the ESDF of a 5 × 5 × 3 m box at 5 cm around the middle of the room
//! on a 2 cm map fused along the room walk (640×480, 30 Hz): the median full build and
//! the median incremental update after each frame.
//!
//! `cargo run --release -p occlude-sim --example query_bench [-- --repeats N] [--esdf]`
#![allow(clippy::unwrap_used, clippy::expect_used)]

use glam::Vec3;
use occlude_core::query::Esdf;
use occlude_core::{FusionConfig, MapConfig, Reconstruction};
use occlude_sim::scenario::room_scan_walk;
use occlude_sim::scene::{Shape, ShapeScene};
use occlude_sim::sensor::{DepthCamera, NoiseModel};
use occlude_sim::trajectory::orbit;
use std::time::Instant;

fn main() {
    let args: Vec<String> = std::env::args().collect();
    let repeats = args
        .iter()
        .position(|a| a == "--repeats")
        .and_then(|i| args.get(i + 1))
        .map(|s| s.parse::<usize>().expect("--repeats N"))
        .unwrap_or(5);
    if args.iter().any(|a| a == "--esdf") {
        return esdf(repeats);
    }
    let scene = ShapeScene {
        shapes: vec![
            Shape::Box { center: Vec3::new(0.0, -0.5, 0.0), half: Vec3::new(1.5, 0.5, 1.5), yaw: 0.0 },
            Shape::Box { center: Vec3::new(-0.35, 0.2, 0.1), half: Vec3::new(0.2, 0.2, 0.25), yaw: 0.4 },
            Shape::Sphere { center: Vec3::new(0.35, 0.3, -0.1), radius: 0.25 },
        ],
    };
    let cam = DepthCamera { noise: NoiseModel::None, max_range_m: 10.0, ..DepthCamera::kinect() };
    let target = Vec3::new(0.0, 0.2, 0.0);
    let mut recon = Reconstruction::new(MapConfig::with_voxel_size(0.02), FusionConfig::default()).unwrap();
    for (i, tp) in orbit(target, 1.4, 1.1, 24, 30.0, 1.0).iter().enumerate() {
        let (frame, _) = cam.capture(&scene, tp.pose, tp.t_s, 0, i as u64);
        recon.integrate(&frame).unwrap();
    }
    let k = cam.intrinsics;
    let mut rays = Vec::new();
    for tp in orbit(target, 1.4, 1.1, 48, 30.0, 1.0).iter().skip(1).step_by(12) {
        for v in 0..k.height {
            for u in 0..k.width {
                rays.push((tp.pose.translation, tp.pose.rotation * k.unproject(u as f32, v as f32)));
            }
        }
    }
    let q = recon.query();
    let run = |pool: &rayon::ThreadPool| {
        let mut rates = Vec::new();
        let mut hits = 0;
        let mut cpu = Vec::new();
        for _ in 0..repeats {
            let (t0, c0) = (Instant::now(), cpu_s());
            let out = pool.install(|| q.raycast_batch(&rays, 10.0, 0.0)).unwrap();
            rates.push(rays.len() as f64 / t0.elapsed().as_secs_f64());
            cpu.push((cpu_s() - c0) / rays.len() as f64);
            hits = out.iter().filter(|h| h.is_some()).count();
        }
        rates.sort_by(f64::total_cmp);
        cpu.sort_by(f64::total_cmp);
        (rates[rates.len() / 2], cpu[cpu.len() / 2], hits)
    };
    let all = rayon::ThreadPoolBuilder::new().build().unwrap();
    let one = rayon::ThreadPoolBuilder::new().num_threads(1).build().unwrap();
    let (r_all, _, hits) = run(&all);
    let (r_one, c_one, _) = run(&one);
    println!(
        "{} rays ({:.1} % hit), {} bricks at 2 cm: {:.2} M rays/s on {} threads, {:.2} M rays/s on 1 thread, \
         {:.2} us CPU per ray (medians of {repeats}; the CPU time is what a loaded machine distorts least)",
        rays.len(),
        100.0 * hits as f64 / rays.len() as f64,
        recon.map().brick_count(),
        r_all / 1e6,
        all.current_num_threads(),
        r_one / 1e6,
        c_one * 1e6,
    );
}

fn median(v: &mut [f64]) -> f64 {
    v.sort_by(f64::total_cmp);
    v.get(v.len() / 2).copied().unwrap_or(f64::NAN)
}

fn esdf(repeats: usize) {
    let scene = ShapeScene::room();
    let cam = DepthCamera { noise: NoiseModel::None, max_range_m: 10.0, ..DepthCamera::kinect() };
    let mut recon = Reconstruction::new(MapConfig::with_voxel_size(0.02), FusionConfig::default()).unwrap();
    let (lo, hi) = (Vec3::new(-2.5, 0.0, -2.5), Vec3::new(2.5, 3.0, 2.5));
    let mut field = Esdf::new(lo, hi, 0.05).unwrap();
    let (mut inc_ms, mut inc_cpu, mut changed, mut sectors) = (Vec::new(), Vec::new(), Vec::new(), Vec::new());
    let mut inc_seed = Vec::new();
    for (i, tp) in room_scan_walk(6.0).iter().enumerate() {
        let (frame, _) = cam.capture(&scene, tp.pose, tp.t_s, 0, i as u64);
        recon.integrate(&frame).unwrap();
        let c0 = thread_cpu_s();
        let s = field.update(&recon.query()).unwrap();
        if !s.full {
            inc_ms.push(s.ms);
            inc_seed.push(s.seed_ms);
            inc_cpu.push((thread_cpu_s() - c0) * 1e3);
            changed.push(s.cells_changed as f64);
            sectors.push(s.sectors_changed as f64);
        }
    }
    let (mut full_ms, mut full_cpu) = (Vec::new(), Vec::new());
    for _ in 0..repeats {
        let mut f = Esdf::new(lo, hi, 0.05).unwrap();
        let c0 = thread_cpu_s();
        full_ms.push(f.update(&recon.query()).unwrap().ms);
        full_cpu.push((thread_cpu_s() - c0) * 1e3);
    }
    let [nx, ny, nz] = field.dims();
    println!(
        "ESDF {nx}x{ny}x{nz} cells at 5 cm over a {} brick map, {} threads: full build {:.1} ms ({:.1} ms CPU, median of \
         {repeats}); incremental per frame of the walk {:.2} ms (of which seeding {:.2} ms; {:.1} ms CPU; {:.0} sectors, {:.0} cells changed; \
         medians of {} frames)",
        recon.map().brick_count(),
        rayon::current_num_threads(),
        median(&mut full_ms),
        median(&mut full_cpu),
        median(&mut inc_ms),
        median(&mut inc_seed),
        median(&mut inc_cpu),
        median(&mut sectors),
        median(&mut changed),
        inc_ms.len(),
    );
}

/// CPU time of all the process's threads, seconds, in nanoseconds' resolution (the sum
/// of `/proc/self/task/*/schedstat`; Linux, 0 elsewhere): the ESDF's updates are a few
/// of `/proc/self/stat`'s 10 ms ticks.
fn thread_cpu_s() -> f64 {
    let Ok(dir) = std::fs::read_dir("/proc/self/task") else { return 0.0 };
    dir.flatten()
        .filter_map(|t| std::fs::read_to_string(t.path().join("schedstat")).ok())
        .filter_map(|s| s.split_whitespace().next().and_then(|x| x.parse::<f64>().ok()))
        .sum::<f64>()
        * 1e-9
}

/// Process CPU time (user + system), seconds, from `/proc/self/stat` (Linux; 0 elsewhere).
fn cpu_s() -> f64 {
    let stat = std::fs::read_to_string("/proc/self/stat").unwrap_or_default();
    // After the parenthesised command name come the state, then fields 4..; utime and
    // stime (fields 14 and 15) are the 12th and 13th there, in ticks of 1/100 s (USER_HZ).
    let rest = stat.rsplit_once(')').map(|(_, r)| r).unwrap_or("");
    let f: Vec<&str> = rest.split_whitespace().collect();
    let tick = |i: usize| f.get(i).and_then(|x| x.parse::<f64>().ok()).unwrap_or(0.0);
    (tick(11) + tick(12)) / 100.0
}

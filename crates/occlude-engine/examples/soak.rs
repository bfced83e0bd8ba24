//! Soak (issue 9, part 3): random walks through the office building with RAM budgets set,
//! for a bounded time. Tracks the engine's accounted bytes every tick and the process's
//! RSS every few seconds, checks that the budget holds and that nothing grows over time,
//! then replays the same frames into a fresh engine without any budget (no eviction ever)
//! and checks that the two maps are bit-identical: residency never changes the map.
//!
//! ```text
//! cargo run --release -p occlude-engine --example soak -- --minutes 30 --seed 1
//! ```
//! Options: `--minutes M --seed S --voxel V --ram-budget-mb B --budget-ms T --rate HZ
//! --downscale K --json FILE`. Exit status 1 when a check fails.

#![allow(clippy::unwrap_used)]

use occlude_core::FusionConfig;
use occlude_engine::{peak_rss_bytes, Engine, EngineConfig};
use occlude_sim::building::BuildingScene;
use occlude_sim::scenario;
use occlude_sim::trajectory::{walk, TimedPose};
use std::time::Instant;

struct Args {
    minutes: f64,
    seed: u64,
    voxel: f32,
    ram_mb: usize,
    budget_ms: f64,
    rate_hz: f32,
    downscale: u32,
    json: Option<String>,
}

fn parse() -> Args {
    let mut a = Args {
        minutes: 5.0,
        seed: 1,
        voxel: 0.04,
        ram_mb: 24,
        budget_ms: 8.0,
        rate_hz: 15.0,
        downscale: 4,
        json: None,
    };
    let mut it = std::env::args().skip(1);
    while let Some(k) = it.next() {
        let v = it.next().unwrap_or_else(|| panic!("{k} needs a value"));
        match k.as_str() {
            "--minutes" => a.minutes = v.parse().unwrap(),
            "--seed" => a.seed = v.parse().unwrap(),
            "--voxel" => a.voxel = v.parse().unwrap(),
            "--ram-budget-mb" => a.ram_mb = v.parse().unwrap(),
            "--budget-ms" => a.budget_ms = v.parse().unwrap(),
            "--rate" => a.rate_hz = v.parse().unwrap(),
            "--downscale" => a.downscale = v.parse().unwrap(),
            "--json" => a.json = Some(v),
            _ => panic!("unknown argument {k}"),
        }
    }
    a
}

fn current_rss_bytes() -> Option<u64> {
    let s = std::fs::read_to_string("/proc/self/status").ok()?;
    let line = s.lines().find(|l| l.starts_with("VmRSS:"))?;
    Some(line.split_whitespace().nth(1)?.parse::<u64>().ok()? * 1024)
}

/// A random trajectory: legs between random waypoints of the building's walk-through,
/// always following the walkable polyline (through the doors), `legs` long.
fn random_waypoints(b: &BuildingScene, seed: u64, legs: usize) -> Vec<glam::Vec3> {
    let wp = b.walkthrough_waypoints();
    let mut s = seed.wrapping_mul(0x9e37_79b9_7f4a_7c15) | 1;
    let mut next = || {
        s ^= s << 13;
        s ^= s >> 7;
        s ^= s << 17;
        s
    };
    let mut at = (next() as usize) % wp.len();
    let mut out = vec![wp[at]];
    for _ in 0..legs {
        let to = (next() as usize) % wp.len();
        while at != to {
            at = if to > at { at + 1 } else { at - 1 };
            out.push(wp[at]);
        }
    }
    out
}

fn mb(b: u64) -> f64 {
    b as f64 / (1 << 20) as f64
}

/// One soak sample: time (s), accounted bytes, RSS, peak RSS, then resident / RAM-tier /
/// disk-tier sector counts.
type Sample = (f64, usize, u64, u64, usize, usize, usize);

fn main() {
    let a = parse();
    let building = BuildingScene::office();
    let camera = scenario::kinect(a.downscale, true);
    let mut config = EngineConfig {
        fusion: FusionConfig { max_depth_m: 4.0, ..Default::default() },
        ram_budget_bytes: a.ram_mb << 20,
        ram_cache_bytes: (a.ram_mb << 20) / 8,
        active_range_m: 6.0,
        ..Default::default()
    };
    config.map.voxel_size_m = a.voxel;
    config.map.sector_bricks = 4;
    let seconds = a.minutes * 60.0;
    // Frames are rendered on the fly; the frame count is fixed by the time limit.
    let path: Vec<TimedPose> =
        walk(&random_waypoints(&building, a.seed, 400), 1.2, a.rate_hz, 1.6, 0.3, (seconds * 4.0).max(60.0) as f32);
    // Past its end the walk starts over (with later timestamps), so any time limit works.
    let frame = |i: usize| {
        let t_s = i as f64 / a.rate_hz as f64;
        camera.capture(&building, path[i % path.len()].pose, t_s, 0, a.seed ^ i as u64).0
    };

    println!(
        "soak: building {:.0} m², {:.0} mm voxels, RAM budget {} MiB (cache {} MiB), tick budget {} ms, {}×{} at {} Hz, {:.1} min",
        building.floor_area_m2(),
        a.voxel * 1e3,
        a.ram_mb,
        ((a.ram_mb << 20) / 8) >> 20,
        a.budget_ms,
        camera.intrinsics.width,
        camera.intrinsics.height,
        a.rate_hz,
        a.minutes
    );
    let mut engine = Engine::cpu(config.clone()).unwrap();
    let t0 = Instant::now();
    let mut n = 0usize;
    let (mut max_accounted, mut over_ticks, mut errors) = (0usize, 0usize, 0usize);
    // Samples: (seconds, accounted bytes, RSS, peak RSS, resident, RAM tier, disk).
    let mut samples: Vec<Sample> = Vec::new();
    let mut next_sample = 0.0;
    while t0.elapsed().as_secs_f64() < seconds {
        engine.submit(frame(n)).unwrap();
        let r = engine.tick(a.budget_ms);
        n += 1;
        max_accounted = max_accounted.max(r.memory.accounted_ram_bytes);
        over_ticks += (r.memory.accounted_ram_bytes > config.ram_budget_bytes) as usize;
        errors += r.errors.len();
        for e in &r.errors {
            eprintln!("tick {}: {e}", r.tick);
        }
        engine.drain_events();
        let t = t0.elapsed().as_secs_f64();
        if t >= next_sample {
            next_sample += (seconds / 60.0).max(2.0);
            let m = r.memory;
            let s = (
                t,
                m.accounted_ram_bytes,
                current_rss_bytes().unwrap_or(0),
                peak_rss_bytes().unwrap_or(0),
                m.resident_sectors,
                m.ram_tier_sectors,
                m.disk_tier_sectors,
            );
            if samples.len().is_multiple_of(5) {
                println!(
                    "  {:6.0} s  frame {:6}  accounted {:6.1} MiB  RSS {:6.1} MiB (peak {:6.1})  sectors: resident {} / RAM tier {} / disk {}",
                    s.0,
                    n,
                    mb(s.1 as u64),
                    mb(s.2),
                    mb(s.3),
                    s.4,
                    s.5,
                    s.6
                );
            }
            samples.push(s);
        }
    }
    // Finish what is queued or half-fused (time-sliced fusion can leave a frame pending).
    while engine.queued() > 0 || engine.frame_in_progress() {
        engine.tick(a.budget_ms);
    }
    let soak_s = t0.elapsed().as_secs_f64();
    let tot = engine.totals();
    let tp = engine.tick_percentiles();
    let final_rss = current_rss_bytes().unwrap_or(0);
    let peak_rss = peak_rss_bytes().unwrap_or(0);
    // Growth: the RSS and accounted bytes of the last quarter against the second quarter
    // (after warm-up, when the building's first rooms have been seen).
    let q = |lo: f64, hi: f64, f: &dyn Fn(&Sample) -> u64| {
        samples.iter().filter(|s| s.0 >= lo * soak_s && s.0 < hi * soak_s).map(f).max().unwrap_or(0)
    };
    let rss_q2 = q(0.25, 0.5, &|s| s.2);
    let rss_q4 = q(0.75, 1.01, &|s| s.2);
    let acc_q2 = q(0.25, 0.5, &|s| s.1 as u64);
    let acc_q4 = q(0.75, 1.01, &|s| s.1 as u64);
    println!(
        "soak done: {} frames in {:.1} s, tick p50 {:.2} ms p99 {:.2} ms max {:.2} ms; evicted {}, restored {} (verified {}), spilled {}; errors {}",
        n, soak_s, tp.p50, tp.p99, tp.max, tot.evicted, tot.restored, tot.restored_verified, tot.spilled, errors
    );
    println!(
        "memory: max accounted {:.1} MiB of {} MiB budget, ticks over budget {}; RSS 2nd quarter max {:.1} MiB, last quarter max {:.1} MiB, final {:.1} MiB, peak {:.1} MiB",
        mb(max_accounted as u64),
        a.ram_mb,
        over_ticks,
        mb(rss_q2),
        mb(rss_q4),
        mb(final_rss),
        mb(peak_rss)
    );
    let digest = engine.content_digest().unwrap();
    let sectors = engine.all_sectors();
    drop(engine);

    // Replay: same frames, no budget (nothing is ever evicted), fused only.
    let tr = Instant::now();
    let replay_cfg = EngineConfig {
        // Far above anything the building needs (and reservable as address space).
        ram_budget_bytes: 4 << 30,
        ram_cache_bytes: 1 << 30,
        active_range_m: 1e6,
        // Whole frames: a zero-budget tick then fuses exactly one.
        slice_fusion: false,
        ..config.clone()
    };
    let mut replay = Engine::cpu(replay_cfg).unwrap();
    for i in 0..n {
        replay.submit(frame(i)).unwrap();
        replay.tick(0.0);
    }
    let replay_digest = replay.content_digest().unwrap();
    let same = replay_digest == digest && replay.all_sectors() == sectors && replay.cold_sectors().is_empty();
    println!(
        "replay: {} frames in {:.1} s without budgets: map {} ({} sectors, digest {:#018x})",
        n,
        tr.elapsed().as_secs_f64(),
        if same { "bit-identical" } else { "DIFFERS" },
        sectors.len(),
        digest
    );
    // Checks. Growth tolerance: 10 % plus 8 MiB of allocator slack.
    let grew = |a: u64, b: u64| b as f64 > a as f64 * 1.10 + 8.0 * (1 << 20) as f64;
    let mut fails = Vec::new();
    if over_ticks > 0 {
        fails.push(format!("{over_ticks} ticks ended over the RAM budget"));
    }
    if grew(rss_q2, rss_q4) {
        fails.push(format!("RSS grew from {:.1} to {:.1} MiB", mb(rss_q2), mb(rss_q4)));
    }
    if grew(acc_q2, acc_q4) {
        fails.push(format!("accounted bytes grew from {:.1} to {:.1} MiB", mb(acc_q2), mb(acc_q4)));
    }
    if !same {
        fails.push("final map differs from the replay".into());
    }
    if errors > 0 {
        fails.push(format!("{errors} tick errors"));
    }
    if let Some(p) = &a.json {
        let j = serde_json::json!({
            "minutes": a.minutes, "seconds": soak_s, "frames": n, "voxel_m": a.voxel,
            "ram_budget_mb": a.ram_mb, "tick_budget_ms": a.budget_ms,
            "max_accounted_mb": mb(max_accounted as u64), "ticks_over_budget": over_ticks,
            "rss_q2_mb": mb(rss_q2), "rss_q4_mb": mb(rss_q4), "final_rss_mb": mb(final_rss), "peak_rss_mb": mb(peak_rss),
            "accounted_q2_mb": mb(acc_q2), "accounted_q4_mb": mb(acc_q4),
            "evicted": tot.evicted, "restored": tot.restored, "spilled": tot.spilled,
            "tick_p50_ms": tp.p50, "tick_p99_ms": tp.p99, "replay_identical": same, "sectors": sectors.len(),
            "failures": fails,
        });
        std::fs::write(p, serde_json::to_string_pretty(&j).unwrap()).unwrap();
    }
    if fails.is_empty() {
        println!("soak: all checks passed");
    } else {
        for f in &fails {
            println!("soak FAILED: {f}");
        }
        std::process::exit(1);
    }
}

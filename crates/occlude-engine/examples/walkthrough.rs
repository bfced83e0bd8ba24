//! Real-time walk-through: a simulated stereo rig walks through the built-in room or the
//! office building; every frame is submitted and the engine ticks under a budget.
//! Rendering the simulated depth is outside the tick and not timed. `--whole-frames`
//! turns time-sliced fusion off (every tick fuses at least one whole frame);
//! `--ticks-csv FILE` writes every tick's timings.
//!
//! ```text
//! cargo run --release -p occlude-engine --example walkthrough -- \
//!     --scene building --voxel 0.02 --budget-ms 8 --ram-budget-mb 1024 --seconds 120
//! ```

use occlude_core::stats::percentiles;
use occlude_core::FusionConfig;
use occlude_engine::{peak_rss_bytes, Engine, EngineConfig};
use occlude_sim::building::BuildingScene;
use occlude_sim::scenario::{self, RigWalk};
use occlude_sim::scene::ShapeScene;
use std::sync::Arc;
use std::time::Instant;

struct Args {
    scene: String,
    voxel: f32,
    budget_ms: f64,
    ram_mb: usize,
    seconds: f32,
    downscale: u32,
    rate_hz: f32,
    speed: f32,
    mono: bool,
    whole_frames: bool,
    sector_bricks: i32,
    ticks_csv: Option<String>,
    margin: Option<f64>,
}

fn parse() -> Result<Args, String> {
    let mut a = Args {
        scene: "room".into(),
        voxel: 0.02,
        budget_ms: 8.0,
        ram_mb: 1024,
        seconds: 10.0,
        downscale: 1,
        rate_hz: 30.0,
        speed: 1.0,
        mono: false,
        whole_frames: false,
        sector_bricks: 8,
        ticks_csv: None,
        margin: None,
    };
    let mut it = std::env::args().skip(1);
    while let Some(k) = it.next() {
        if k == "--mono" {
            a.mono = true;
            continue;
        }
        if k == "--whole-frames" {
            a.whole_frames = true;
            continue;
        }
        let v = it.next().ok_or(format!("{k} needs a value"))?;
        let bad = |e: &dyn std::fmt::Display| format!("{k}: {e}");
        match k.as_str() {
            "--scene" => a.scene = v,
            "--voxel" => a.voxel = v.parse().map_err(|e| bad(&e))?,
            "--budget-ms" => a.budget_ms = v.parse().map_err(|e| bad(&e))?,
            "--ram-budget-mb" => a.ram_mb = v.parse().map_err(|e| bad(&e))?,
            "--seconds" => a.seconds = v.parse().map_err(|e| bad(&e))?,
            "--downscale" => a.downscale = v.parse().map_err(|e| bad(&e))?,
            "--rate" => a.rate_hz = v.parse().map_err(|e| bad(&e))?,
            "--speed" => a.speed = v.parse().map_err(|e| bad(&e))?,
            "--sector-bricks" => a.sector_bricks = v.parse().map_err(|e| bad(&e))?,
            "--ticks-csv" => a.ticks_csv = Some(v),
            "--budget-margin" => a.margin = Some(v.parse().map_err(|e| bad(&e))?),
            _ => return Err(format!("unknown argument {k}")),
        }
    }
    Ok(a)
}

fn mb(b: usize) -> f64 {
    b as f64 / (1 << 20) as f64
}

fn main() -> Result<(), Box<dyn std::error::Error>> {
    let a = parse()?;
    let camera = scenario::kinect(a.downscale, true);
    let mut walk = match a.scene.as_str() {
        "room" => {
            RigWalk::new(Arc::new(ShapeScene::room()), camera, scenario::room_tour(a.speed, a.rate_hz, a.seconds))
        }
        "building" => {
            let b = BuildingScene::office();
            println!(
                "building: {:.0} m² floor, {} rooms, {} shapes, walk {:.0} m",
                b.floor_area_m2(),
                b.rooms.len(),
                b.shapes.len(),
                b.walkthrough_length_m()
            );
            let p = scenario::building_walk(&b, a.speed, a.rate_hz, a.seconds);
            RigWalk::new(Arc::new(b), camera, p)
        }
        s => return Err(format!("unknown scene {s} (room, building)").into()),
    };
    walk.eyes = if a.mono { 1 } else { 2 };
    let mut config = EngineConfig {
        fusion: FusionConfig { max_depth_m: 4.0, ..Default::default() },
        ram_budget_bytes: a.ram_mb << 20,
        ram_cache_bytes: (a.ram_mb << 20) / 16,
        active_range_m: 6.0,
        slice_fusion: !a.whole_frames,
        ..Default::default()
    };
    if let Some(m) = a.margin {
        config.budget_margin = m;
    }
    config.map.voxel_size_m = a.voxel;
    config.map.sector_bricks = a.sector_bricks;
    let mut engine = Engine::cpu(config)?;
    println!(
        "{} walk: {} steps at {} Hz, {} camera(s) {}×{}, {:.0} mm voxels, budget {} ms, RAM budget {} MiB, {} threads",
        a.scene,
        walk.path.len(),
        a.rate_hz,
        if a.mono { 1 } else { 2 },
        camera.intrinsics.width,
        camera.intrinsics.height,
        a.voxel * 1e3,
        a.budget_ms,
        a.ram_mb,
        rayon::current_num_threads()
    );
    let (mut fuse, mut mesh, mut res) = (Vec::new(), Vec::new(), Vec::new());
    let mut max_accounted = 0usize;
    let (mut deferred_max, mut over_budget_ticks, mut dropped) = (0usize, 0usize, 0usize);
    let mut lod_tris = [0usize; 3];
    let mut lod_ms = [0f64; 3];
    let t_all = Instant::now();
    let mut render_s = 0.0;
    let mut csv = String::from(
        "tick,total_ms,fuse_ms,mesh_ms,residency_ms,frames_fused,bricks_fused,sectors_meshed,predicted_mesh_ms\n",
    );
    for step in walk.steps() {
        // Rendering is outside the timed tick.
        render_s += step.render_s;
        let i = step.index;
        for f in step.into_frames() {
            engine.submit(f)?;
        }
        let r = engine.tick(a.budget_ms);
        if a.ticks_csv.is_some() {
            csv.push_str(&format!(
                "{},{:.3},{:.3},{:.3},{:.3},{},{},{},{}\n",
                r.tick,
                r.total_ms,
                r.fuse_ms,
                r.mesh_ms,
                r.residency_ms,
                r.frames_fused,
                r.bricks_fused,
                r.sectors_meshed,
                r.predicted_mesh_ms
            ));
        }
        fuse.push(r.fuse_ms);
        mesh.push(r.mesh_ms);
        res.push(r.residency_ms);
        max_accounted = max_accounted.max(r.memory.accounted_ram_bytes);
        deferred_max = deferred_max.max(r.sectors_deferred);
        over_budget_ticks += r.over_ram_budget as usize;
        dropped += r.frames_dropped;
        for l in 0..3 {
            lod_tris[l] = r.lod[l].triangles;
            lod_ms[l] += r.lod[l].mesh_ms;
        }
        for e in &r.errors {
            eprintln!("tick {}: {e}", r.tick);
        }
        if i % 300 == 0 {
            println!(
                "  step {i:5}: tick {:.2} ms (fuse {:.2}, mesh {:.2}, residency {:.2}), deferred {}, resident {} / RAM-tier {} / disk {}, accounted {:.0} MiB",
                r.total_ms,
                r.fuse_ms,
                r.mesh_ms,
                r.residency_ms,
                r.sectors_deferred,
                r.memory.resident_sectors,
                r.memory.ram_tier_sectors,
                r.memory.disk_tier_sectors,
                mb(r.memory.accounted_ram_bytes)
            );
        }
        engine.drain_events();
    }
    if let Some(p) = &a.ticks_csv {
        std::fs::write(p, &csv)?;
    }
    let t = engine.tick_percentiles();
    let p = |v: &[f64]| percentiles(v);
    let (pf, pm, pr) = (p(&fuse), p(&mesh), p(&res));
    let m = engine.memory();
    let tot = engine.totals();
    println!("ticks: {}  (wall {:.1} s, of which rendering {:.1} s)", t.count, t_all.elapsed().as_secs_f64(), render_s);
    println!("tick ms      p50 {:.2}  p95 {:.2}  p99 {:.2}  max {:.2}", t.p50, t.p95, t.p99, t.max);
    println!("  fuse ms    p50 {:.2}  p95 {:.2}  p99 {:.2}  max {:.2}", pf.p50, pf.p95, pf.p99, pf.max);
    println!("  mesh ms    p50 {:.2}  p95 {:.2}  p99 {:.2}  max {:.2}", pm.p50, pm.p95, pm.p99, pm.max);
    println!("  resid. ms  p50 {:.2}  p95 {:.2}  p99 {:.2}  max {:.2}", pr.p50, pr.p95, pr.p99, pr.max);
    println!(
        "frames fused {}, dropped {}; sectors meshed {}; max deferred {}; cost model {:.4} ms/brick",
        tot.frames_fused,
        dropped,
        tot.sectors_meshed,
        deferred_max,
        engine.tick(0.0).mesh_ms_per_brick
    );
    println!(
        "residency: evicted {}, restored {} (CRC-verified bit-identical {}), spilled to disk {}",
        tot.evicted, tot.restored, tot.restored_verified, tot.spilled
    );
    println!(
        "memory at end (MiB): backend host {:.1} (live voxels {:.1}), meshes {:.1}, RAM tier {:.1}, store pending {:.1}, disk {:.1}; accounted {:.1}, max accounted {:.1}, ticks over budget {}",
        mb(m.backend_host_bytes),
        mb(m.live_voxel_bytes),
        mb(m.mesh_bytes),
        mb(m.cold_ram_bytes),
        mb(m.store_pending_bytes),
        mb(m.disk_bytes),
        mb(m.accounted_ram_bytes),
        mb(max_accounted),
        over_budget_ticks
    );
    println!("sectors: resident {}, RAM tier {}, disk {}", m.resident_sectors, m.ram_tier_sectors, m.disk_tier_sectors);
    for l in 0..3 {
        println!("LoD {l}: {} triangles held, {:.1} ms meshing in total", lod_tris[l], lod_ms[l]);
    }
    if let Some(rss) = peak_rss_bytes() {
        println!("peak RSS (VmHWM): {:.1} MiB", rss as f64 / (1 << 20) as f64);
    }
    Ok(())
}

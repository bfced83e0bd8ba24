//! `occlude demo --scene building` (and `--scene room --budget-ms N`): the real-time
//! engine under a frame budget and a RAM budget, with the report of issue 4 — tick
//! percentiles, frame → mesh-event latency, back-pressure, peak RSS, engine bytes by
//! kind, sectors evicted and restored.

use crate::report::progress;
use anyhow::{Context, Result};
use occlude_core::stats::{percentiles, Percentiles};
use occlude_core::{FusionConfig, SectorKey};
use occlude_engine::{peak_rss_bytes, Engine, EngineConfig, EngineMemory, MeshEventKind};
use occlude_sim::building::BuildingScene;
use occlude_sim::scenario::{self, RigWalk};
use occlude_sim::scene::ShapeScene;
use rustc_hash::FxHashMap;
use serde::Serialize;
use std::path::Path;
use std::sync::Arc;
use std::time::Instant;

/// Options of an engine run.
#[derive(Debug, Clone)]
pub struct RealtimeOptions {
    pub building: bool,
    pub voxel_size_m: f32,
    pub seconds: f32,
    pub budget_ms: f64,
    pub ram_budget_mb: usize,
    pub downscale: u32,
    pub gpu: bool,
}

#[derive(Debug, Serialize)]
pub struct RealtimeReport {
    pub command: String,
    pub scene: String,
    pub frames_submitted: usize,
    pub frames_fused: u64,
    /// Frames coalesced away or dropped by back-pressure (sensors outpacing the engine).
    pub frames_dropped: u64,
    pub budget_ms: f64,
    pub ram_budget_bytes: usize,
    pub timings_ms: std::collections::BTreeMap<String, Percentiles>,
    /// From a frame's submission to the mesh event of a sector it changed.
    pub latency_ms: Percentiles,
    pub peak_rss_bytes: Option<u64>,
    pub max_accounted_ram_bytes: usize,
    pub memory_bytes: EngineMemory,
    pub sectors_evicted: u64,
    pub sectors_restored: u64,
    pub sectors_restored_verified: u64,
    pub sectors_spilled_to_disk: u64,
    pub ticks_over_ram_budget: usize,
    pub triangles: usize,
    pub threads: usize,
}

pub fn run(o: &RealtimeOptions, out: &Path) -> Result<RealtimeReport> {
    let camera = scenario::kinect(o.downscale, true);
    let (walk, name) = if o.building {
        let b = BuildingScene::office();
        println!(
            "occlude demo --scene building: {:.0} m² floor, {} rooms, {:.0} m walk-through",
            b.floor_area_m2(),
            b.rooms.len(),
            b.walkthrough_length_m()
        );
        let p = scenario::building_walk(&b, 1.0, 30.0, o.seconds);
        (RigWalk::new(Arc::new(b), camera, p), "building")
    } else {
        (RigWalk::new(Arc::new(ShapeScene::room()), camera, scenario::room_engine_walk(o.seconds)), "room")
    };
    let mut config = EngineConfig {
        fusion: FusionConfig { max_depth_m: 4.0, ..Default::default() },
        ram_budget_bytes: o.ram_budget_mb << 20,
        ram_cache_bytes: (o.ram_budget_mb << 20) / 16,
        active_range_m: 6.0,
        ..Default::default()
    };
    config.map.voxel_size_m = o.voxel_size_m;
    let mut engine = if o.gpu {
        let (e, fallback) = Engine::gpu(config, &occlude_gpu::DeviceConfig::default())?;
        if let Some(why) = fallback {
            println!("  GPU backend unavailable, running on the CPU: {why}");
        }
        e
    } else {
        Engine::cpu(config)?
    };
    println!(
        "  stereo rig {}×{} at 30 Hz, {} s, {:.0} mm voxels, budget {} ms per tick, RAM budget {} MiB",
        camera.intrinsics.width,
        camera.intrinsics.height,
        o.seconds,
        o.voxel_size_m * 1e3,
        o.budget_ms,
        o.ram_budget_mb
    );
    let mut stages: FxHashMap<&'static str, Vec<f64>> = FxHashMap::default();
    // Sector → submission time of the oldest frame whose change it has not published yet.
    let mut pending: FxHashMap<SectorKey, Instant> = FxHashMap::default();
    let mut latency = Vec::new();
    let (mut max_accounted, mut over_budget) = (0usize, 0usize);
    let pb = progress(walk.path.len() as u64, "walking");
    for step in walk.steps() {
        let submitted = Instant::now();
        for f in step.into_frames() {
            engine.submit(f)?;
        }
        let r = engine.tick(o.budget_ms);
        for (k, v) in
            [("tick", r.total_ms), ("fusion", r.fuse_ms), ("meshing", r.mesh_ms), ("residency", r.residency_ms)]
        {
            stages.entry(k).or_default().push(v);
        }
        max_accounted = max_accounted.max(r.memory.accounted_ram_bytes);
        over_budget += r.over_ram_budget as usize;
        let now = Instant::now();
        for ev in engine.drain_events() {
            if ev.kind != MeshEventKind::Removed {
                let since = pending.remove(&ev.key).unwrap_or(submitted);
                latency.push((now - since).as_secs_f64() * 1e3);
            }
        }
        // Sectors still waiting for meshing carry the oldest unpublished submission.
        for key in engine.mesh_queue() {
            pending.entry(key).or_insert(submitted);
        }
        pb.inc(1);
    }
    pb.finish_and_clear();
    // Publish what is still deferred (not counted in the tick statistics above).
    engine.tick(f64::INFINITY);
    engine.drain_events();
    let totals = engine.totals();
    let mesh = engine.merged_mesh();
    occlude_core::export::save(&mesh, &out.join(format!("{name}.ply"))).context("writing the mesh")?;
    let timings_ms = stages.into_iter().map(|(k, v)| (k.to_string(), percentiles(&v))).collect();
    Ok(RealtimeReport {
        command: "demo".into(),
        scene: name.into(),
        frames_submitted: walk.path.len() * 2,
        frames_fused: totals.frames_fused,
        frames_dropped: totals.frames_dropped,
        budget_ms: o.budget_ms,
        ram_budget_bytes: o.ram_budget_mb << 20,
        timings_ms,
        latency_ms: percentiles(&latency),
        peak_rss_bytes: peak_rss_bytes(),
        max_accounted_ram_bytes: max_accounted,
        memory_bytes: engine.memory(),
        sectors_evicted: totals.evicted,
        sectors_restored: totals.restored,
        sectors_restored_verified: totals.restored_verified,
        sectors_spilled_to_disk: totals.spilled,
        ticks_over_ram_budget: over_budget,
        triangles: mesh.triangle_count(),
        threads: rayon::current_num_threads(),
    })
}

pub fn print(r: &RealtimeReport) {
    let mb = |b: f64| b / (1024.0 * 1024.0);
    println!();
    println!("  {:<28} {:>10} {:>10} {:>10} {:>10}", "stage (ms)", "p50", "p95", "p99", "max");
    for (stage, p) in &r.timings_ms {
        println!("  {:<28} {:>10.2} {:>10.2} {:>10.2} {:>10.2}", stage, p.p50, p.p95, p.p99, p.max);
    }
    let l = r.latency_ms;
    println!("  {:<28} {:>10.2} {:>10.2} {:>10.2} {:>10.2}", "frame → mesh event", l.p50, l.p95, l.p99, l.max);
    println!();
    let row = |k: &str, v: String| println!("  {k:<28} {v}");
    row(
        "frames submitted / fused",
        format!("{} / {} ({} coalesced or dropped)", r.frames_submitted, r.frames_fused, r.frames_dropped),
    );
    row("peak RSS", r.peak_rss_bytes.map_or("n/a".into(), |b| format!("{:.0} MiB", mb(b as f64))));
    row(
        "RAM budget / max accounted",
        format!(
            "{:.0} MiB / {:.0} MiB ({} ticks over)",
            mb(r.ram_budget_bytes as f64),
            mb(r.max_accounted_ram_bytes as f64),
            r.ticks_over_ram_budget
        ),
    );
    let m = &r.memory_bytes;
    row(
        "engine bytes at end",
        format!(
            "host {:.0} MiB, meshes {:.0} MiB, GPU {:.0} MiB, RAM tier {:.0} MiB, disk {:.0} MiB",
            mb(m.backend_host_bytes as f64),
            mb(m.mesh_bytes as f64),
            mb(m.device_bytes as f64),
            mb(m.cold_ram_bytes as f64),
            mb(m.disk_bytes as f64)
        ),
    );
    row(
        "sectors evicted / restored",
        format!(
            "{} / {} ({} verified bit-identical), {} spilled to disk",
            r.sectors_evicted, r.sectors_restored, r.sectors_restored_verified, r.sectors_spilled_to_disk
        ),
    );
    row("triangles (resident)", r.triangles.to_string());
    println!();
}

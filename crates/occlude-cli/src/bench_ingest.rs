//! `occlude bench --scenario ingest-latency`: the shared-map server in-process on a
//! loopback port, two devices streaming 7-Scenes RedKitchen at 30 Hz, 2 cm, and a viewer
//! timing each frame from its send to the first mesh events built after it was fused.

use crate::stream::{self, StreamArgs};
use anyhow::{bail, Context, Result};
use occlude_core::{FusionConfig, MapConfig};
use occlude_engine::EngineConfig;
use occlude_serve::ingest::{self, DeviceSpec, Ingest, DEFAULT_QUEUE_PER_DEVICE};
use occlude_serve::protocol::DEFAULT_MAX_SECTOR_MESSAGE;
use occlude_serve::{Hub, Limits, Server, ServerConfig, StaticFiles};
use occlude_sim::datasets::DatasetFormat;
use serde::Serialize;
use std::path::Path;
use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::Arc;

/// Frame → mesh-event latency as a second client sees it, and what the devices sent.
#[derive(Debug, Serialize, Clone, Copy)]
pub struct IngestLatency {
    pub devices: usize,
    pub frames_per_device: usize,
    pub fps: f64,
    pub voxel_size_m: f32,
    pub p50_ms: f64,
    pub p95_ms: f64,
    pub max_ms: f64,
    /// Frames that got a latency marker (the engine may coalesce queued frames).
    pub timed: u64,
    pub fused: u64,
    pub dropped: u64,
}

pub fn run(data: &Path, quick: bool) -> Result<IngestLatency> {
    const DEVICES: usize = 2;
    const FPS: f64 = 30.0;
    let voxel = 0.02;
    let frames = if quick { 30 } else { 150 };
    let map = MapConfig::with_voxel_size(voxel);
    let sector_m = map.voxel_size_m * (map.sector_bricks * occlude_core::keys::BRICK_SIDE) as f32;
    let hub = Arc::new(Hub::new(map.voxel_size_m, sector_m, DEFAULT_MAX_SECTOR_MESSAGE));
    let specs: Vec<DeviceSpec> = (0..DEVICES)
        .map(|i| Ok(DeviceSpec { name: format!("bench-{i}"), token: occlude_serve::generate_token()? }))
        .collect::<Result<_>>()?;
    let devices = Arc::new(Ingest::new(&specs, DEFAULT_QUEUE_PER_DEVICE)?);
    let config =
        EngineConfig { map, fusion: FusionConfig { max_depth_m: 4.0, ..Default::default() }, ..Default::default() };
    let server_config = ServerConfig { bind: ([127, 0, 0, 1], 0).into(), token: None, files: StaticFiles::default() };
    let mut server = Server::start_ingest(
        server_config,
        hub.clone(),
        Limits::default(),
        Some((devices.clone(), config.map, config.fusion)),
    )?;
    let stop = Arc::new(AtomicBool::new(false));
    let engine = ingest::spawn_ingest(hub.clone(), devices, config, 8.0, stop.clone())?;
    let args = StreamArgs {
        format: DatasetFormat::SevenScenes,
        input: data.join("7scenes-redkitchen"),
        to: format!("ws://{}", server.local_addr()),
        tokens: specs.iter().map(|s| s.token.clone()).collect(),
        viewer_token: None,
        frames: Some(frames),
        stride: 1,
        fps: Some(FPS),
        as_fast_as_possible: false,
        measure_latency: true,
        report: None,
    };
    let summary = stream::stream(&args);
    stop.store(true, Ordering::Relaxed);
    let engine_result = engine.join();
    hub.close();
    server.stop();
    let summary = summary.context("streaming to the in-process server")?;
    match engine_result {
        Ok(r) => r.context("the ingest engine failed")?,
        Err(_) => bail!("the ingest engine panicked"),
    }
    let f = |k: &str| summary["latency_ms"][k].as_f64().unwrap_or(f64::NAN);
    let per = |k: &str| summary["per_device"].as_array().map_or(0, |d| d.iter().filter_map(|x| x[k].as_u64()).sum());
    Ok(IngestLatency {
        devices: DEVICES,
        frames_per_device: frames,
        fps: FPS,
        voxel_size_m: voxel,
        p50_ms: f("p50"),
        p95_ms: f("p95"),
        max_ms: f("max"),
        timed: summary["latency_ms"]["timed"].as_u64().unwrap_or(0),
        fused: per("fused"),
        dropped: per("dropped"),
    })
}

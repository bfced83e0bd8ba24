//! `occlude stream`: replay a dataset to `occlude serve --ingest` as one device per
//! `--token`, at the dataset's frame rate or as fast as the server takes it, and report
//! sent and acknowledged frames; with `--measure-latency`, a separate viewer connection
//! times each frame from its send to the mesh events built after it was fused.

use crate::report::progress;
use anyhow::{bail, Context, Result};
use clap::Args;
use occlude_serve::device::{self, DepthFrameMsg, DeviceMessage, MAX_DEVICE_MESSAGE};
use occlude_serve::ingest::unix_us;
use occlude_serve::protocol::{self, Message, MAX_MESSAGE};
use occlude_sim::datasets::{Dataset, DatasetFormat};
use std::collections::HashMap;
use std::net::TcpStream;
use std::path::PathBuf;
use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::{Arc, Mutex};
use std::time::{Duration, Instant};
use tungstenite::WebSocket;

#[derive(Args, Debug)]
pub struct StreamArgs {
    /// Dataset layout: 7scenes, replica, icl or tum.
    #[arg(long)]
    pub format: DatasetFormat,
    /// Dataset folder.
    #[arg(long)]
    pub input: PathBuf,
    /// Server, as ws://HOST:PORT (the device endpoint /ingest is added).
    #[arg(long)]
    pub to: String,
    /// Device token (as given to `occlude serve --device-token`). Repeat it to stream the
    /// same frames as several devices at once, one connection each.
    #[arg(long = "token", required = true)]
    pub tokens: Vec<String>,
    /// Viewer token of the server, for --measure-latency (when the server has one).
    #[arg(long)]
    pub viewer_token: Option<String>,
    /// Use only the first N frames (after --stride). Range: 1 to 10000000.
    #[arg(long, value_parser = crate::args::int_in(1usize, 10_000_000))]
    pub frames: Option<usize>,
    /// Use every K-th frame. Range: 1 to 1000000.
    #[arg(long, value_parser = crate::args::int_in(1usize, 1_000_000), default_value_t = 1)]
    pub stride: usize,
    /// Send at this rate (frames per second) instead of the dataset's timestamps.
    /// Range: 0.1 to 1000.
    #[arg(long, value_parser = crate::args::f64_in(0.1, 1000.0))]
    pub fps: Option<f64>,
    /// Send as fast as the server takes the frames (no pacing).
    #[arg(long)]
    pub as_fast_as_possible: bool,
    /// Time every frame from its send to the first mesh events built after it was fused,
    /// as received by a separate viewer connection; prints p50 / p95 / max.
    #[arg(long)]
    pub measure_latency: bool,
    /// Write a JSON summary here.
    #[arg(long)]
    pub report: Option<PathBuf>,
}

type Ws = WebSocket<TcpStream>;

fn host_port(to: &str) -> Result<String> {
    let rest = to.strip_prefix("ws://").with_context(|| format!("--to {to}: expected ws://HOST:PORT"))?;
    let hp = rest.trim_end_matches('/');
    if hp.is_empty() || hp.contains('/') {
        bail!("--to {to}: expected ws://HOST:PORT (no path)");
    }
    Ok(hp.to_owned())
}

fn open(hp: &str, path: &str) -> Result<Ws> {
    let stream = TcpStream::connect(hp).with_context(|| format!("connecting to {hp}"))?;
    let _ = stream.set_nodelay(true);
    stream.set_read_timeout(Some(Duration::from_secs(30)))?;
    let config = tungstenite::protocol::WebSocketConfig {
        max_message_size: Some(MAX_MESSAGE),
        max_frame_size: Some(MAX_MESSAGE),
        ..Default::default()
    };
    let (ws, _) = tungstenite::client::client_with_config(format!("ws://{hp}{path}"), stream, Some(config))
        .with_context(|| format!("WebSocket handshake with ws://{hp}{path}"))?;
    Ok(ws)
}

fn closed(frame: Option<tungstenite::protocol::CloseFrame>) -> anyhow::Error {
    match frame {
        Some(f) => anyhow::anyhow!("the server closed the connection: {} {}", u16::from(f.code), f.reason),
        None => anyhow::anyhow!("the server closed the connection"),
    }
}

/// One device connection: logged in, its camera id known.
struct DeviceConn {
    ws: Ws,
    camera_id: u32,
    acks: [u64; 3],
}

impl DeviceConn {
    fn login(hp: &str, token: &str) -> Result<Self> {
        let mut ws = open(hp, "/ingest")?;
        ws.send(tungstenite::Message::Binary(device::encode(&DeviceMessage::Hello { token: token.into() })?))?;
        loop {
            match ws.read().context("waiting for DeviceWelcome")? {
                tungstenite::Message::Binary(b) => {
                    if let Ok(DeviceMessage::Welcome { camera_id, .. }) = device::decode(&b, MAX_MESSAGE) {
                        return Ok(DeviceConn { ws, camera_id, acks: [0; 3] });
                    }
                }
                tungstenite::Message::Close(c) => return Err(closed(c)),
                _ => {}
            }
        }
    }

    /// Read what the server sent (meshes, acks) without waiting longer than `wait`.
    fn drain(&mut self, wait: Duration) -> Result<()> {
        self.ws.get_ref().set_read_timeout(Some(wait.max(Duration::from_millis(1))))?;
        loop {
            match self.ws.read() {
                Ok(tungstenite::Message::Binary(b)) => {
                    if let Ok(DeviceMessage::Ack { status, .. }) = device::decode(&b, MAX_MESSAGE) {
                        self.acks[status as usize] += 1;
                    }
                    self.ws.get_ref().set_read_timeout(Some(Duration::from_millis(1)))?;
                }
                Ok(tungstenite::Message::Close(c)) => return Err(closed(c)),
                Ok(_) => {}
                Err(tungstenite::Error::Io(e))
                    if matches!(e.kind(), std::io::ErrorKind::WouldBlock | std::io::ErrorKind::TimedOut) =>
                {
                    return Ok(())
                }
                Err(e) => return Err(e).context("reading from the server"),
            }
        }
    }

    fn acked(&self) -> u64 {
        self.acks.iter().sum()
    }
}

/// Latency samples, ms, per camera id.
type Samples = Arc<Mutex<HashMap<u32, Vec<f64>>>>;

/// Latency samples per camera from a viewer connection that asked for markers.
fn spawn_latency(
    hp: &str,
    token: Option<String>,
    stop: Arc<AtomicBool>,
) -> Result<(std::thread::JoinHandle<()>, Samples)> {
    let mut ws = open(hp, "/ws?marks=1")?;
    if let Some(t) = token {
        ws.send(tungstenite::Message::Binary(protocol::encode(&Message::Auth { token: t })?))?;
    }
    ws.get_ref().set_read_timeout(Some(Duration::from_millis(100)))?;
    let samples: Samples = Arc::default();
    let out = samples.clone();
    let h = std::thread::spawn(move || {
        let mut seen: HashMap<u32, u64> = HashMap::new();
        while !stop.load(Ordering::Relaxed) {
            match ws.read() {
                Ok(tungstenite::Message::Binary(b)) => {
                    if let Ok(DeviceMessage::Meshed { camera_id, frame_id, sent_unix_us }) =
                        device::decode(&b, MAX_MESSAGE)
                    {
                        // A marker is the latest per camera; count each frame once.
                        if seen.insert(camera_id, frame_id) != Some(frame_id) {
                            let ms = unix_us().saturating_sub(sent_unix_us) as f64 / 1e3;
                            out.lock().unwrap_or_else(|e| e.into_inner()).entry(camera_id).or_default().push(ms);
                        }
                    }
                }
                Ok(tungstenite::Message::Close(_)) => break,
                Ok(_) => {}
                Err(tungstenite::Error::Io(e))
                    if matches!(e.kind(), std::io::ErrorKind::WouldBlock | std::io::ErrorKind::TimedOut) => {}
                Err(_) => break,
            }
        }
    });
    Ok((h, samples))
}

fn percentile(sorted: &[f64], p: f64) -> f64 {
    if sorted.is_empty() {
        return f64::NAN;
    }
    let i = ((sorted.len() - 1) as f64 * p).round() as usize;
    sorted[i.min(sorted.len() - 1)]
}

pub fn run(a: StreamArgs) -> Result<()> {
    stream(&a).map(|_| ())
}

/// Stream as [`run`] does and return the JSON summary (what `--report` writes), so
/// `occlude bench` can drive a stream in-process.
pub fn stream(a: &StreamArgs) -> Result<serde_json::Value> {
    let hp = host_port(&a.to)?;
    let ds = Dataset::open(a.format, &a.input)
        .with_context(|| format!("opening {} dataset {}", a.format, a.input.display()))?;
    let indices: Vec<usize> = (0..ds.len()).step_by(a.stride.max(1)).take(a.frames.unwrap_or(usize::MAX)).collect();
    if indices.is_empty() {
        bail!("no frames found in {}", a.input.display());
    }
    // Pacing: --fps, else the dataset's timestamps when they increase, else 30 Hz.
    let t0_ds = ds.frames[indices[0]].timestamp_s;
    let increasing = indices.windows(2).all(|w| ds.frames[w[1]].timestamp_s > ds.frames[w[0]].timestamp_s);
    let due = |n: usize| -> Option<Duration> {
        if a.as_fast_as_possible {
            return None;
        }
        let s = match a.fps {
            Some(fps) => n as f64 / fps,
            None if increasing && indices.len() > 1 => ds.frames[indices[n]].timestamp_s - t0_ds,
            None => n as f64 / 30.0,
        };
        Some(Duration::from_secs_f64(s.max(0.0)))
    };
    let stop = Arc::new(AtomicBool::new(false));
    let latency =
        if a.measure_latency { Some(spawn_latency(&hp, a.viewer_token.clone(), stop.clone())?) } else { None };
    let mut conns = Vec::new();
    for t in &a.tokens {
        conns.push(DeviceConn::login(&hp, t).with_context(|| format!("logging in to {} as a device", a.to))?);
    }
    let k = ds.intrinsics;
    for c in &mut conns {
        c.ws.send(tungstenite::Message::Binary(device::encode(&DeviceMessage::Intrinsics(k))?))?;
    }
    println!(
        "occlude stream: {} frames of {} ({}×{}) to {} as {} device(s) (cameras {})",
        indices.len(),
        a.input.display(),
        k.width,
        k.height,
        a.to,
        conns.len(),
        conns.iter().map(|c| c.camera_id.to_string()).collect::<Vec<_>>().join(", ")
    );
    // Frames are read and compressed ahead on another thread, so pacing is not held up
    // by PNG decoding.
    let (tx, rx) = std::sync::mpsc::sync_channel::<Result<(usize, DepthFrameMsg)>>(8);
    let loader = {
        let (ds, indices) = (ds.clone(), indices.clone());
        std::thread::spawn(move || {
            for i in indices {
                let msg = ds.load_frame(i).with_context(|| format!("frame {i}")).map(|f| {
                    let m = f.world_from_camera.to_mat4().transpose().to_cols_array().map(f64::from);
                    DepthFrameMsg::new(i as u64, f.timestamp_s, 0, m, (k.width, k.height), &f.depth)
                });
                if tx.send(msg.map(|m| (i, m))).is_err() {
                    return;
                }
            }
        })
    };
    let pb = progress(indices.len() as u64, "streaming");
    let start = Instant::now();
    let mut bytes = 0u64;
    for n in 0..indices.len() {
        let (i, mut msg) = rx.recv().context("the frame reader stopped")??;
        if let Some(d) = due(n) {
            let n_conns = conns.len().max(1) as u32;
            while let Some(wait) = d.checked_sub(start.elapsed()) {
                for c in &mut conns {
                    c.drain(wait.min(Duration::from_millis(5)) / n_conns)?;
                }
            }
        }
        for c in &mut conns {
            // Each device's copy gets its own send time.
            msg.sent_unix_us = unix_us();
            let b = device::encode(&DeviceMessage::Depth(msg.clone()))?;
            if b.len() > MAX_DEVICE_MESSAGE {
                bail!("frame {i} takes {} bytes, over the device limit", b.len());
            }
            bytes += b.len() as u64;
            c.ws.send(tungstenite::Message::Binary(b)).context("sending a frame")?;
            c.drain(Duration::from_millis(1))?;
        }
        pb.inc(1);
    }
    let _ = loader.join();
    pb.finish_and_clear();
    let sent_s = start.elapsed().as_secs_f64();
    // Wait for every frame's ack (bounded).
    let deadline = Instant::now() + Duration::from_secs(60);
    while conns.iter().any(|c| c.acked() < indices.len() as u64) && Instant::now() < deadline {
        for c in &mut conns {
            c.drain(Duration::from_millis(20))?;
        }
    }
    // Markers follow the meshes; give the last ones a moment to arrive.
    if latency.is_some() {
        let t = Instant::now();
        while t.elapsed() < Duration::from_millis(500) {
            for c in &mut conns {
                c.drain(Duration::from_millis(20))?;
            }
        }
    }
    stop.store(true, Ordering::Relaxed);
    let mut summary = serde_json::json!({
        "frames": indices.len(),
        "devices": conns.len(),
        "seconds": sent_s,
        "bytes_sent": bytes,
    });
    let mut per_device = Vec::new();
    for c in &conns {
        let [fused, dropped, rejected] = c.acks;
        println!(
            "occlude stream: camera {}: sent {}, acknowledged {} (fused {fused}, dropped {dropped}, rejected {rejected})",
            c.camera_id,
            indices.len(),
            c.acked()
        );
        per_device.push(serde_json::json!({"camera_id": c.camera_id, "sent": indices.len(),
            "fused": fused, "dropped": dropped, "rejected": rejected}));
    }
    println!(
        "occlude stream: {:.1} MB in {sent_s:.1} s ({:.1} frames/s per device)",
        bytes as f64 / 1e6,
        indices.len() as f64 / sent_s.max(1e-9)
    );
    if let Some((h, samples)) = latency {
        let _ = h.join();
        let samples = samples.lock().unwrap_or_else(|e| e.into_inner());
        let mut all: Vec<f64> = samples.values().flatten().copied().collect();
        all.sort_by(f64::total_cmp);
        println!(
            "occlude stream: latency send → mesh at another client: p50 {:.1} ms, p95 {:.1} ms, max {:.1} ms \
             ({} frames timed)",
            percentile(&all, 0.5),
            percentile(&all, 0.95),
            all.last().copied().unwrap_or(f64::NAN),
            all.len()
        );
        summary["latency_ms"] = serde_json::json!({"p50": percentile(&all, 0.5), "p95": percentile(&all, 0.95),
            "max": all.last().copied(), "timed": all.len()});
    }
    summary["per_device"] = per_device.into();
    if let Some(r) = &a.report {
        std::fs::write(r, serde_json::to_string_pretty(&summary)?)
            .with_context(|| format!("writing {}", r.display()))?;
    }
    for c in &mut conns {
        let _ = c.ws.close(None);
        let _ = c.drain(Duration::from_millis(50));
    }
    let lost = conns.iter().any(|c| c.acked() < indices.len() as u64);
    if lost {
        bail!("some frames were never acknowledged within 60 s");
    }
    Ok(summary)
}

//! Devices streaming depth into one map (`occlude serve --ingest`).
//!
//! Each device is known by its token and keeps its record (camera id, intrinsics,
//! counters) across reconnections, so a device that comes back resumes. A device's
//! connection thread validates every frame ([`crate::inbound::depth_frame`]) and puts it
//! in the device's own bounded queue, where a newer frame replaces the oldest when it is
//! full (counted as dropped, acknowledged as such). The engine thread ([`run_ingest`])
//! takes at most one frame per device per round, only when the engine has fused the
//! previous round, so a device that sends faster than the engine fuses loses its own
//! oldest frames and never delays the others, and a silent device costs nothing. Mesh
//! events go to the [`Hub`] like the room's, so every client gets them.

use crate::device::{AckStatus, DeviceMessage};
use crate::hub::Hub;
use crate::protocol::CameraPose;
use crate::server::{check_token, ServeError};
use occlude_core::{DepthFrame, Intrinsics, PointCloud};
use occlude_engine::{Engine, EngineConfig, EngineError};
use std::collections::{HashMap, VecDeque};
use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::{Arc, Condvar, Mutex, MutexGuard};
use std::time::{Duration, Instant};

/// Default frames queued per device (newer frames replace the oldest beyond it).
pub const DEFAULT_QUEUE_PER_DEVICE: usize = 2;

/// A device allowed to stream.
#[derive(Clone, Debug, PartialEq, Eq)]
pub struct DeviceSpec {
    /// Name, for logs and stats.
    pub name: String,
    /// Its token (same rules as the viewer token).
    pub token: String,
}

/// A frame waiting in a device's queue.
#[derive(Debug)]
pub enum Input {
    /// A depth frame (validated).
    Depth(DepthFrame),
    /// A point cloud (validated).
    Points(PointCloud),
}

#[derive(Debug)]
struct Queued {
    frame_id: u64,
    sent_unix_us: u64,
    input: Input,
}

/// Per-device counters.
#[derive(Clone, Debug, Default, PartialEq)]
pub struct DeviceStats {
    /// Device name.
    pub name: String,
    /// Camera id of its frames.
    pub camera_id: u32,
    /// A connection is open.
    pub connected: bool,
    /// Connections so far (a reconnection counts).
    pub connections: u64,
    /// Frames received and queued.
    pub frames_received: u64,
    /// Frames fused into the map.
    pub frames_fused: u64,
    /// Frames replaced by newer ones before fusion (coalesced).
    pub frames_dropped: u64,
    /// Frames the engine refused.
    pub frames_rejected: u64,
    /// Bytes of frame messages received.
    pub bytes_received: u64,
    /// Frames waiting now.
    pub queued: usize,
    /// Last latency from the device's send time to the first meshes built after its
    /// frame was fused, as published by the server, ms (sender and server clocks).
    pub last_latency_ms: Option<f64>,
}

#[derive(Debug, Default)]
struct DeviceState {
    queue: VecDeque<Queued>,
    acks: Vec<DeviceMessage>,
    intrinsics: Option<Intrinsics>,
    epoch: u64,
    stats: DeviceStats,
}

/// One device's record.
#[derive(Debug)]
pub struct Device {
    token: String,
    camera_id: u32,
    capacity: usize,
    state: Mutex<DeviceState>,
    wake: Arc<Wake>,
}

#[derive(Debug, Default)]
struct Wake {
    pending: Mutex<bool>,
    cond: Condvar,
}

impl Wake {
    fn notify(&self) {
        *self.pending.lock().unwrap_or_else(|e| e.into_inner()) = true;
        self.cond.notify_all();
    }
    fn wait(&self, timeout: Duration) {
        let mut p = self.pending.lock().unwrap_or_else(|e| e.into_inner());
        if !*p {
            p = self.cond.wait_timeout(p, timeout).unwrap_or_else(|e| e.into_inner()).0;
        }
        *p = false;
    }
}

impl Device {
    fn lock(&self) -> MutexGuard<'_, DeviceState> {
        self.state.lock().unwrap_or_else(|e| e.into_inner())
    }
    /// Camera id of this device's frames.
    pub fn camera_id(&self) -> u32 {
        self.camera_id
    }
    /// Device name.
    pub fn name(&self) -> String {
        self.lock().stats.name.clone()
    }
    /// A new connection takes over the device (an older one sees [`Device::is_current`]
    /// turn false and closes). Returns the connection's epoch.
    pub fn connect(&self) -> u64 {
        let mut st = self.lock();
        st.epoch += 1;
        st.stats.connected = true;
        st.stats.connections += 1;
        st.epoch
    }
    /// Whether connection `epoch` is still the device's current one.
    pub fn is_current(&self, epoch: u64) -> bool {
        self.lock().epoch == epoch
    }
    /// Connection `epoch` ended.
    pub fn disconnect(&self, epoch: u64) {
        let mut st = self.lock();
        if st.epoch == epoch {
            st.stats.connected = false;
        }
    }
    /// The latest intrinsics the device sent (kept across reconnections).
    pub fn intrinsics(&self) -> Option<Intrinsics> {
        self.lock().intrinsics
    }
    /// Set the intrinsics for the frames that follow.
    pub fn set_intrinsics(&self, k: Intrinsics) {
        self.lock().intrinsics = Some(k);
    }
    /// Queue a validated frame of `bytes` message bytes; when the queue is full the oldest
    /// frame is dropped (acknowledged as dropped).
    pub fn push(&self, frame_id: u64, sent_unix_us: u64, input: Input, bytes: usize) {
        let mut st = self.lock();
        st.stats.frames_received += 1;
        st.stats.bytes_received += bytes as u64;
        while st.queue.len() >= self.capacity.max(1) {
            if let Some(old) = st.queue.pop_front() {
                st.stats.frames_dropped += 1;
                let ack = DeviceMessage::Ack {
                    frame_id: old.frame_id,
                    camera_id: self.camera_id,
                    status: AckStatus::Dropped,
                };
                st.acks.push(ack);
            }
        }
        st.queue.push_back(Queued { frame_id, sent_unix_us, input });
        drop(st);
        self.wake.notify();
    }
    /// Acks to send to the device (taken).
    pub fn take_acks(&self) -> Vec<DeviceMessage> {
        std::mem::take(&mut self.lock().acks)
    }
    fn ack(&self, frame_id: u64, status: AckStatus) {
        let mut st = self.lock();
        match status {
            AckStatus::Fused => st.stats.frames_fused += 1,
            AckStatus::Rejected => st.stats.frames_rejected += 1,
            AckStatus::Dropped => st.stats.frames_dropped += 1,
        }
        st.acks.push(DeviceMessage::Ack { frame_id, camera_id: self.camera_id, status });
    }
    fn pop(&self) -> Option<Queued> {
        self.lock().queue.pop_front()
    }
    /// Counters now.
    pub fn stats(&self) -> DeviceStats {
        let st = self.lock();
        DeviceStats { queued: st.queue.len(), ..st.stats.clone() }
    }
}

/// The engine behind the devices, as of its last tick.
#[derive(Copy, Clone, Debug, Default, PartialEq)]
pub struct EngineStats {
    /// Ticks run.
    pub ticks: u64,
    /// Frames fused over the engine's life.
    pub frames_fused: u64,
    /// Voxel bytes of live bricks (bricks × brick size).
    pub live_voxel_bytes: usize,
    /// RAM the engine's budget is enforced on, bytes.
    pub accounted_ram_bytes: usize,
    /// Last tick, ms.
    pub last_tick_ms: f64,
    /// 95th percentile of the last 256 ticks, ms.
    pub tick_p95_ms: f64,
    /// Content digest of the map, taken whenever the engine went idle (nothing queued
    /// or left to mesh).
    pub idle_digest: Option<u64>,
}

/// The devices of a server.
#[derive(Debug)]
pub struct Ingest {
    devices: Vec<Arc<Device>>,
    wake: Arc<Wake>,
    engine: Mutex<EngineStats>,
}

impl Ingest {
    /// Devices in this order get camera ids 0, 1, ...; names and tokens must be unique
    /// and tokens follow the viewer token's rules.
    pub fn new(specs: &[DeviceSpec], queue_per_device: usize) -> Result<Self, ServeError> {
        let wake = Arc::new(Wake::default());
        let mut devices: Vec<Arc<Device>> = Vec::new();
        for (i, s) in specs.iter().enumerate() {
            check_token(&s.token)?;
            if s.name.is_empty() || s.name.len() > 64 || !s.name.bytes().all(|b| b.is_ascii_graphic()) {
                return Err(ServeError::BadDevice(format!("device name {:?}: 1 to 64 printable characters", s.name)));
            }
            if specs[..i].iter().any(|o| o.name == s.name || o.token == s.token) {
                return Err(ServeError::BadDevice(format!("device {}: names and tokens must be unique", s.name)));
            }
            let stats = DeviceStats { name: s.name.clone(), camera_id: i as u32, ..Default::default() };
            devices.push(Arc::new(Device {
                token: s.token.clone(),
                camera_id: i as u32,
                capacity: queue_per_device.max(1),
                state: Mutex::new(DeviceState { stats, ..Default::default() }),
                wake: wake.clone(),
            }));
        }
        Ok(Ingest { devices, wake, engine: Mutex::default() })
    }

    /// The device with this token. Every token is compared (in time that depends only
    /// on the tokens' lengths), so the answer's timing does not tell which one matched.
    pub fn find(&self, token: &str) -> Option<Arc<Device>> {
        let mut found = None;
        for d in &self.devices {
            if crate::inbound::token_eq(&d.token, token) {
                found = Some(d.clone());
            }
        }
        found
    }

    /// Counters of every device, by camera id.
    pub fn stats(&self) -> Vec<DeviceStats> {
        self.devices.iter().map(|d| d.stats()).collect()
    }

    /// The engine, as of its last tick.
    pub fn engine_stats(&self) -> EngineStats {
        *self.engine.lock().unwrap_or_else(|e| e.into_inner())
    }

    /// One frame from each device that has one, in camera id order.
    fn take_round(&self) -> Vec<(Arc<Device>, Queued)> {
        self.devices.iter().filter_map(|d| d.pop().map(|q| (d.clone(), q))).collect()
    }
}

/// Microseconds since the Unix epoch on this machine's clock.
pub fn unix_us() -> u64 {
    std::time::SystemTime::now().duration_since(std::time::UNIX_EPOCH).map(|d| d.as_micros() as u64).unwrap_or(0)
}

/// A frame handed to the engine, acknowledged once fused.
struct InEngine {
    device: Arc<Device>,
    frame_id: u64,
    sent_unix_us: u64,
}

/// Fuse what the devices send until `stop`: one frame per device per round, each round
/// only once the engine has fused the last one; ticks of `budget_ms`; events published to
/// `hub`; a latency marker per device after the first events built from its latest
/// fused frame; per-device counters logged every `log_every` (when they changed).
pub fn run_ingest(
    hub: &Hub,
    ingest: &Ingest,
    config: EngineConfig,
    budget_ms: f64,
    stop: &AtomicBool,
    log_every: Duration,
) -> Result<(), EngineError> {
    let mut engine = Engine::cpu(config)?;
    let mut in_engine: Vec<InEngine> = Vec::new();
    let mut unmarked: HashMap<u32, InEngine> = HashMap::new();
    let mut last_log = (Instant::now(), ingest.stats());
    let mut digested = false;
    let mut recent_ticks: VecDeque<f64> = VecDeque::with_capacity(256);
    let mut last_stats: Option<Instant> = None;
    while !stop.load(Ordering::Relaxed) {
        // The viewers' stats panel: once a second.
        if last_stats.is_none_or(|t| t.elapsed() >= Duration::from_secs(1)) {
            hub.set_stats(stats_json(ingest));
            last_stats = Some(Instant::now());
        }
        if engine.queued() == 0 && !engine.frame_in_progress() {
            for (device, q) in ingest.take_round() {
                let result = match q.input {
                    Input::Depth(f) => {
                        hub.set_camera(CameraPose::from_camera(device.camera_id, &f.intrinsics, &f.world_from_camera));
                        engine.submit(f)
                    }
                    Input::Points(c) => engine.submit_points(c, device.camera_id),
                };
                match result {
                    Ok(()) => in_engine.push(InEngine { device, frame_id: q.frame_id, sent_unix_us: q.sent_unix_us }),
                    Err(e) => {
                        eprintln!("occlude serve: device {} frame {} refused: {e}", device.name(), q.frame_id);
                        device.ack(q.frame_id, AckStatus::Rejected);
                    }
                }
            }
        }
        let busy = engine.queued() > 0 || engine.frame_in_progress() || !engine.mesh_queue().is_empty();
        if !busy {
            if !digested {
                let d = engine.content_digest()?;
                ingest.engine.lock().unwrap_or_else(|e| e.into_inner()).idle_digest = Some(d);
                digested = true;
            }
            log_devices(ingest, &mut last_log, log_every);
            ingest.wake.wait(Duration::from_millis(50));
            continue;
        }
        let report = engine.tick(budget_ms);
        digested = false;
        for e in &report.errors {
            eprintln!("occlude serve: engine: {e}");
        }
        {
            let mut es = ingest.engine.lock().unwrap_or_else(|e| e.into_inner());
            let m = report.memory;
            es.ticks = engine.ticks();
            es.frames_fused = engine.totals().frames_fused;
            (es.live_voxel_bytes, es.accounted_ram_bytes) = (m.live_voxel_bytes, m.accounted_ram_bytes);
            es.last_tick_ms = report.total_ms;
            es.idle_digest = None;
            if recent_ticks.len() == 256 {
                recent_ticks.pop_front();
            }
            recent_ticks.push_back(report.total_ms);
            es.tick_p95_ms = occlude_core::stats::percentiles(recent_ticks.make_contiguous()).p95;
        }
        // Meshing runs after fusion in a tick, so this tick's events already include
        // every frame fused by now.
        if engine.queued() == 0 && !engine.frame_in_progress() {
            for f in in_engine.drain(..) {
                f.device.ack(f.frame_id, AckStatus::Fused);
                unmarked.insert(f.device.camera_id, f);
            }
        }
        let events = engine.drain_events();
        hub.publish(&events);
        if !events.is_empty() {
            let now = unix_us();
            for (camera_id, f) in unmarked.drain() {
                hub.set_meshed(camera_id, f.frame_id, f.sent_unix_us);
                f.device.lock().stats.last_latency_ms = Some(now.saturating_sub(f.sent_unix_us) as f64 / 1e3);
            }
        }
        log_devices(ingest, &mut last_log, log_every);
    }
    for line in device_lines(&ingest.stats()) {
        eprintln!("occlude serve: {line}");
    }
    Ok(())
}

/// The figures of `ServerStats` (see `PROTOCOL.md`).
pub fn stats_json(ingest: &Ingest) -> String {
    let e = ingest.engine_stats();
    let devices: Vec<serde_json::Value> = ingest
        .stats()
        .iter()
        .map(|d| {
            serde_json::json!({
                "name": d.name, "camera_id": d.camera_id, "connected": d.connected,
                "connections": d.connections, "frames_received": d.frames_received,
                "frames_fused": d.frames_fused, "frames_dropped": d.frames_dropped,
                "frames_rejected": d.frames_rejected, "bytes_received": d.bytes_received,
                "queued": d.queued, "last_latency_ms": d.last_latency_ms,
            })
        })
        .collect();
    serde_json::json!({
        "unix_ms": unix_us() / 1000,
        "devices": devices,
        "engine": {
            "ticks": e.ticks, "frames_fused": e.frames_fused, "last_tick_ms": e.last_tick_ms,
            "tick_p95_ms": e.tick_p95_ms, "ram_bytes": e.accounted_ram_bytes,
            "live_voxel_bytes": e.live_voxel_bytes,
        },
    })
    .to_string()
}

fn log_devices(ingest: &Ingest, last: &mut (Instant, Vec<DeviceStats>), every: Duration) {
    if last.0.elapsed() < every {
        return;
    }
    let now = ingest.stats();
    if now != last.1 {
        for line in device_lines(&now) {
            eprintln!("occlude serve: {line}");
        }
    }
    *last = (Instant::now(), now);
}

/// One log line per device.
pub fn device_lines(stats: &[DeviceStats]) -> Vec<String> {
    stats
        .iter()
        .map(|s| {
            format!(
                "device {} (camera {}): {}, {} connection(s), frames {} received / {} fused / {} dropped / {} \
                 rejected, {:.1} MB, last latency {}",
                s.name,
                s.camera_id,
                if s.connected { "connected" } else { "not connected" },
                s.connections,
                s.frames_received,
                s.frames_fused,
                s.frames_dropped,
                s.frames_rejected,
                s.bytes_received as f64 / 1e6,
                s.last_latency_ms.map(|l| format!("{l:.1} ms")).unwrap_or_else(|| "-".into()),
            )
        })
        .collect()
}

/// Run [`run_ingest`] on a background thread.
pub fn spawn_ingest(
    hub: Arc<Hub>,
    ingest: Arc<Ingest>,
    config: EngineConfig,
    budget_ms: f64,
    stop: Arc<AtomicBool>,
) -> std::io::Result<std::thread::JoinHandle<Result<(), EngineError>>> {
    std::thread::Builder::new()
        .name("occlude-serve-ingest".into())
        .spawn(move || run_ingest(&hub, &ingest, config, budget_ms, &stop, Duration::from_secs(10)))
}

#[cfg(test)]
#[allow(clippy::unwrap_used)]
mod tests {
    use super::*;
    use occlude_core::{DepthData, Pose};

    const T1: &str = "device-one-0123456789abcdefghijk";
    const T2: &str = "device-two-0123456789abcdefghijk";

    fn specs() -> Vec<DeviceSpec> {
        vec![DeviceSpec { name: "a".into(), token: T1.into() }, DeviceSpec { name: "b".into(), token: T2.into() }]
    }

    fn frame() -> Input {
        Input::Depth(DepthFrame {
            intrinsics: Intrinsics { width: 2, height: 2, fx: 2.0, fy: 2.0, cx: 0.5, cy: 0.5 },
            depth: DepthData::F32(vec![1.0; 4]),
            world_from_camera: Pose::IDENTITY,
            timestamp_s: 0.0,
            camera_id: 0,
        })
    }

    #[test]
    fn tokens_find_devices_and_bad_specs_are_refused() {
        let ing = Ingest::new(&specs(), 2).unwrap();
        assert_eq!(ing.find(T2).unwrap().camera_id(), 1);
        assert!(ing.find("device-two-0123456789abcdefghij").is_none());
        assert!(ing.find("").is_none());
        let dup = vec![specs()[0].clone(), DeviceSpec { name: "a".into(), token: T2.into() }];
        assert!(matches!(Ingest::new(&dup, 2), Err(ServeError::BadDevice(_))));
        let short = vec![DeviceSpec { name: "a".into(), token: "short".into() }];
        assert!(matches!(Ingest::new(&short, 2), Err(ServeError::BadToken(_))));
    }

    #[test]
    fn full_queue_drops_the_oldest_and_reconnection_resumes() {
        let ing = Ingest::new(&specs(), 2).unwrap();
        let d = ing.find(T1).unwrap();
        let e1 = d.connect();
        for id in 0..5 {
            d.push(id, 0, frame(), 100);
        }
        let s = d.stats();
        assert_eq!((s.frames_received, s.frames_dropped, s.queued, s.bytes_received), (5, 3, 2, 500));
        let acks = d.take_acks();
        let dropped: Vec<u64> = acks
            .iter()
            .map(|a| match a {
                DeviceMessage::Ack { frame_id, status: AckStatus::Dropped, .. } => *frame_id,
                _ => panic!("{a:?}"),
            })
            .collect();
        assert_eq!(dropped, vec![0, 1, 2]);
        // One round takes the oldest queued frame of each device that has one.
        let round = ing.take_round();
        assert_eq!(round.len(), 1);
        assert_eq!(round[0].1.frame_id, 3);
        // A second connection takes over; the first is no longer current.
        let e2 = d.connect();
        assert!(!d.is_current(e1) && d.is_current(e2));
        d.disconnect(e1);
        assert!(d.stats().connected, "the old connection ending does not disconnect the new one");
        d.disconnect(e2);
        let s = d.stats();
        assert_eq!((s.connected, s.connections, s.frames_received, s.queued), (false, 2, 5, 1));
    }
}

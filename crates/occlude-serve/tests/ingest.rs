//! `/ingest` over loopback: two devices stream rendered frames of the room into one map
//! while a viewer watches; bad frames and tokens close only their own connection, with a
//! clear code, and leave the map as it was; a device that reconnects resumes.
#![allow(clippy::unwrap_used)]

use occlude_core::{DepthFrame, FusionConfig, MapConfig};
use occlude_engine::EngineConfig;
use occlude_serve::device::{self, AckStatus, DepthFrameMsg, DeviceMessage};
use occlude_serve::ingest::{self, DeviceSpec, Ingest};
use occlude_serve::protocol::{self, Message, MAX_MESSAGE};
use occlude_serve::{Hub, Limits, Server, ServerConfig, StaticFiles};
use occlude_sim::scene::ShapeScene;
use occlude_sim::sensor::{DepthCamera, NoiseModel};
use std::net::{SocketAddr, TcpStream};
use std::sync::atomic::AtomicBool;
use std::sync::Arc;
use std::time::{Duration, Instant};
use tungstenite::protocol::frame::coding::CloseCode;
use tungstenite::WebSocket;

const T_A: &str = "device-a-0123456789abcdefghijklm";
const T_B: &str = "device-b-0123456789abcdefghijklm";

type Ws = WebSocket<TcpStream>;

struct Setup {
    server: Server,
    hub: Arc<Hub>,
    ingest: Arc<Ingest>,
    stop: Arc<AtomicBool>,
    engine: Option<std::thread::JoinHandle<Result<(), occlude_engine::EngineError>>>,
}

impl Drop for Setup {
    fn drop(&mut self) {
        self.stop.store(true, std::sync::atomic::Ordering::Relaxed);
        self.hub.close();
        self.server.stop();
        if let Some(e) = self.engine.take() {
            e.join().unwrap().unwrap();
        }
    }
}

fn start() -> Setup {
    start_with(&[("a", T_A), ("b", T_B)], None)
}

fn token(i: usize) -> String {
    format!("device-{i}-0123456789abcdefghijklmnop")
}

fn start_with(devices: &[(&str, &str)], ram_budget_bytes: Option<usize>) -> Setup {
    let map = MapConfig::with_voxel_size(0.05);
    let mut config =
        EngineConfig { map, fusion: FusionConfig { max_depth_m: 4.0, ..Default::default() }, ..Default::default() };
    if let Some(b) = ram_budget_bytes {
        (config.ram_budget_bytes, config.ram_cache_bytes) = (b, b / 4);
    }
    let hub = Arc::new(Hub::new(0.05, map.voxel_size_m * (map.sector_bricks * 8) as f32, 8 << 20));
    let specs: Vec<DeviceSpec> =
        devices.iter().map(|(n, t)| DeviceSpec { name: (*n).into(), token: (*t).into() }).collect();
    let ingest = Arc::new(Ingest::new(&specs, 2).unwrap());
    let server_config =
        ServerConfig { bind: "127.0.0.1:0".parse().unwrap(), token: None, files: StaticFiles::default() };
    let limits = Limits { free_failures: 100, ..Limits::default() };
    let server =
        Server::start_ingest(server_config, hub.clone(), limits, Some((ingest.clone(), config.map, config.fusion)))
            .unwrap();
    let stop = Arc::new(AtomicBool::new(false));
    let engine = ingest::spawn_ingest(hub.clone(), ingest.clone(), config, 20.0, stop.clone()).unwrap();
    Setup { server, hub, ingest, stop, engine: Some(engine) }
}

fn wait_for(what: &str, mut cond: impl FnMut() -> bool) {
    let t0 = Instant::now();
    while !cond() {
        assert!(t0.elapsed() < Duration::from_secs(120), "timed out waiting for {what}");
        std::thread::sleep(Duration::from_millis(10));
    }
}

fn connect(addr: SocketAddr, path: &str) -> Ws {
    let stream = TcpStream::connect(addr).unwrap();
    stream.set_read_timeout(Some(Duration::from_secs(30))).unwrap();
    let (ws, _) = tungstenite::client(format!("ws://{addr}{path}"), stream).unwrap();
    ws
}

fn send(ws: &mut Ws, m: &DeviceMessage) {
    ws.send(tungstenite::Message::Binary(device::encode(m).unwrap())).unwrap();
}

/// Log in as a device; returns its camera id.
fn login(ws: &mut Ws, token: &str) -> u32 {
    send(ws, &DeviceMessage::Hello { token: token.into() });
    loop {
        if let tungstenite::Message::Binary(b) = ws.read().unwrap() {
            if let Ok(DeviceMessage::Welcome { camera_id, .. }) = device::decode(&b, MAX_MESSAGE) {
                return camera_id;
            }
        }
    }
}

/// Reads until the server closes; the close code and reason.
fn closed(ws: &mut Ws) -> Option<(CloseCode, String)> {
    loop {
        match ws.read() {
            Ok(tungstenite::Message::Close(c)) => return c.map(|c| (c.code, c.reason.to_string())),
            Ok(_) => {}
            Err(_) => return None,
        }
    }
}

/// Frames of the room from a short arc of poses, the second device further along.
fn frames(device: usize, n: usize) -> Vec<DepthFrame> {
    let scene = ShapeScene::room();
    let mut cam = DepthCamera::kinect();
    cam.intrinsics = cam.intrinsics.downscaled(4);
    cam.noise = NoiseModel::None;
    let path = occlude_sim::scenario::room_scan_walk(4.0);
    (0..n)
        .map(|i| {
            let tp = &path[(device * 40 + i * 3) % path.len()];
            cam.capture(&scene, tp.pose, tp.t_s, device as u32, i as u64).0
        })
        .collect()
}

fn message(f: &DepthFrame, id: u64) -> DeviceMessage {
    let m = f.world_from_camera.to_mat4().transpose().to_cols_array().map(f64::from);
    let k = f.intrinsics;
    DeviceMessage::Depth(DepthFrameMsg::new(id, f.timestamp_s, ingest::unix_us(), m, (k.width, k.height), &f.depth))
}

/// Reads device messages until `n` acks came; returns them.
fn acks(ws: &mut Ws, n: usize) -> Vec<(u64, AckStatus)> {
    let mut got = Vec::new();
    while got.len() < n {
        match ws.read().unwrap() {
            tungstenite::Message::Binary(b) => {
                if let Ok(DeviceMessage::Ack { frame_id, status, .. }) = device::decode(&b, MAX_MESSAGE) {
                    got.push((frame_id, status));
                }
            }
            tungstenite::Message::Close(c) => panic!("closed: {c:?}"),
            _ => {}
        }
    }
    got
}

#[test]
fn two_devices_fuse_into_one_map_that_a_viewer_receives() {
    let s = start();
    let addr = s.server.local_addr();
    let mut viewer = connect(addr, "/ws?marks=1&stats=1");
    let mut a = connect(addr, "/ingest");
    let mut b = connect(addr, "/ingest");
    assert_eq!((login(&mut a, T_A), login(&mut b, T_B)), (0, 1));
    let (fa, fb) = (frames(0, 4), frames(1, 4));
    for (ws, fs) in [(&mut a, &fa), (&mut b, &fb)] {
        send(ws, &DeviceMessage::Intrinsics(fs[0].intrinsics));
        for (i, f) in fs.iter().enumerate() {
            send(ws, &message(f, i as u64));
        }
    }
    // Every frame is acknowledged, fused or (coalesced) dropped; none is rejected.
    for ws in [&mut a, &mut b] {
        let got = acks(ws, 4);
        assert!(got.iter().all(|(_, st)| *st != AckStatus::Rejected), "{got:?}");
        assert!(got.iter().any(|(_, st)| *st == AckStatus::Fused), "{got:?}");
    }
    // The viewer gets sector meshes, both devices' frusta and latency markers.
    let (mut sectors, mut cameras, mut marks, mut fused_stats) = (0, std::collections::HashSet::new(), 0, 0);
    let t0 = Instant::now();
    while sectors == 0 || cameras.len() < 2 || marks == 0 || fused_stats == 0 {
        assert!(t0.elapsed() < Duration::from_secs(120), "viewer got {sectors} sectors, {cameras:?}, {marks} marks");
        let tungstenite::Message::Binary(m) = viewer.read().unwrap() else { continue };
        match protocol::decode(&m, MAX_MESSAGE) {
            Ok(Message::SectorMesh(_)) => sectors += 1,
            Ok(Message::CameraPose(c)) => {
                cameras.insert(c.id);
            }
            Ok(_) => {}
            Err(_) => match device::decode(&m, MAX_MESSAGE).unwrap() {
                DeviceMessage::Meshed { .. } => marks += 1,
                DeviceMessage::Stats { json } => {
                    // The stats panel's figures: both devices, by name, and the engine.
                    let v: serde_json::Value = serde_json::from_str(&json).unwrap();
                    let names: Vec<&str> =
                        v["devices"].as_array().unwrap().iter().map(|d| d["name"].as_str().unwrap()).collect();
                    assert_eq!(names, ["a", "b"]);
                    let fused: u64 =
                        v["devices"].as_array().unwrap().iter().map(|d| d["frames_fused"].as_u64().unwrap()).sum();
                    if fused > 0 {
                        assert!(
                            v["engine"]["ticks"].as_u64().unwrap() > 0
                                && v["engine"]["ram_bytes"].as_u64().unwrap() > 0
                        );
                        fused_stats += 1;
                    }
                }
                other => panic!("unexpected {other:?}"),
            },
        }
    }
    wait_for("the engine to go idle", || s.ingest.engine_stats().idle_digest.is_some());
    let es = s.ingest.engine_stats();
    assert!(es.live_voxel_bytes > 0 && es.frames_fused >= 2, "{es:?}");
    let st = s.ingest.stats();
    assert_eq!((st[0].frames_received, st[1].frames_received), (4, 4));
    assert_eq!(st[0].frames_fused + st[0].frames_dropped, 4);
    assert!(s.hub.stats().sectors > 0);
}

#[test]
fn bad_frames_and_tokens_close_only_their_connection_and_leave_the_map() {
    let s = start();
    let addr = s.server.local_addr();
    let mut a = connect(addr, "/ingest");
    assert_eq!(login(&mut a, T_A), 0);
    let f = &frames(0, 1)[0];
    send(&mut a, &DeviceMessage::Intrinsics(f.intrinsics));
    send(&mut a, &message(f, 0));
    assert_eq!(acks(&mut a, 1), vec![(0, AckStatus::Fused)]);
    wait_for("the engine to go idle", || s.ingest.engine_stats().idle_digest.is_some());
    let before = s.ingest.engine_stats();

    // Wrong token: 1008. Something else first: 1008.
    let mut w = connect(addr, "/ingest");
    send(&mut w, &DeviceMessage::Hello { token: "device-c-0123456789abcdefghijklm".into() });
    assert_eq!(closed(&mut w).map(|c| c.0), Some(CloseCode::Policy));
    let mut w = connect(addr, "/ingest");
    send(&mut w, &DeviceMessage::Intrinsics(f.intrinsics));
    assert_eq!(closed(&mut w).map(|c| c.0), Some(CloseCode::Policy));
    // Before logging in, anything over 64 KiB: 1009.
    let mut w = connect(addr, "/ingest");
    w.send(tungstenite::Message::Binary(vec![0; 100 * 1024])).unwrap();
    assert_eq!(closed(&mut w).map(|c| c.0), Some(CloseCode::Size));

    // Device b: a frame whose size does not match its intrinsics (1007), garbage (1002).
    let mut b = connect(addr, "/ingest");
    assert_eq!(login(&mut b, T_B), 1);
    send(&mut b, &DeviceMessage::Intrinsics(f.intrinsics));
    let DeviceMessage::Depth(mut bad) = message(f, 1) else { unreachable!() };
    bad.width += 1;
    send(&mut b, &DeviceMessage::Depth(bad));
    let (code, reason) = closed(&mut b).unwrap();
    assert_eq!(code, CloseCode::Invalid, "{reason}");
    assert!(reason.contains("intrinsics"), "{reason}");
    let mut b = connect(addr, "/ingest");
    assert_eq!(login(&mut b, T_B), 1, "a device that reconnects keeps its camera id");
    let mut junk = device::encode(&message(f, 2)).unwrap();
    junk.truncate(junk.len() - 10);
    b.send(tungstenite::Message::Binary(junk)).unwrap();
    assert_eq!(closed(&mut b).map(|c| c.0), Some(CloseCode::Protocol));
    // A non-rigid pose: 1007.
    let mut b = connect(addr, "/ingest");
    login(&mut b, T_B);
    let DeviceMessage::Depth(mut skew) = message(f, 3) else { unreachable!() };
    skew.world_from_camera[0] = 2.0;
    send(&mut b, &DeviceMessage::Depth(skew));
    assert_eq!(closed(&mut b).map(|c| c.0), Some(CloseCode::Invalid));

    // Device a never noticed, and the map is bit-identical.
    send(&mut a, &DeviceMessage::Intrinsics(f.intrinsics));
    let after = s.ingest.engine_stats();
    assert_eq!(
        (after.idle_digest, after.live_voxel_bytes, after.ticks),
        (before.idle_digest, before.live_voxel_bytes, before.ticks)
    );
    let st = s.ingest.stats();
    assert_eq!((st[1].frames_received, st[1].connections), (0, 3));
    assert!(st[0].connected);
    // A new connection of device a replaces the old one (4000) and resumes with its
    // intrinsics: a frame without a new Intrinsics message is taken.
    let mut a2 = connect(addr, "/ingest");
    assert_eq!(login(&mut a2, T_A), 0);
    assert_eq!(closed(&mut a).map(|c| u16::from(c.0)), Some(4000));
    send(&mut a2, &message(f, 5));
    assert_eq!(acks(&mut a2, 1), vec![(5, AckStatus::Fused)]);
}

#[test]
fn a_device_that_floods_and_never_reads_does_not_stall_another() {
    let s = start();
    let addr = s.server.local_addr();
    // Device a sends frames as fast as it can and reads nothing the server sends.
    let mut a = connect(addr, "/ingest");
    assert_eq!(login(&mut a, T_A), 0);
    let fa = frames(0, 12);
    send(&mut a, &DeviceMessage::Intrinsics(fa[0].intrinsics));
    for (i, f) in fa.iter().enumerate() {
        send(&mut a, &message(f, i as u64));
    }
    // Device b, one frame at a time: each is fused, none waits behind a's.
    let mut b = connect(addr, "/ingest");
    assert_eq!(login(&mut b, T_B), 1);
    let fb = frames(1, 3);
    send(&mut b, &DeviceMessage::Intrinsics(fb[0].intrinsics));
    for (i, f) in fb.iter().enumerate() {
        send(&mut b, &message(f, i as u64));
        assert_eq!(acks(&mut b, 1), vec![(i as u64, AckStatus::Fused)]);
    }
    // Every frame of a is accounted for: fused, or dropped from its own queue.
    wait_for("device a's frames to be fused or dropped", || {
        let st = &s.ingest.stats()[0];
        st.frames_received == 12 && st.frames_fused + st.frames_dropped == 12
    });
    let st = s.ingest.stats();
    assert_eq!((st[1].frames_fused, st[1].frames_dropped), (3, 0));
}

#[test]
fn eight_devices_flooding_stay_within_their_queues_and_the_ram_budget() {
    const BUDGET: usize = 48 << 20;
    let tokens: Vec<String> = (0..8).map(token).collect();
    let names: Vec<String> = (0..8).map(|i| format!("d{i}")).collect();
    let devices: Vec<(&str, &str)> = names.iter().map(String::as_str).zip(tokens.iter().map(String::as_str)).collect();
    let s = start_with(&devices, Some(BUDGET));
    let addr = s.server.local_addr();
    let frames = frames(0, 6);
    let mut conns: Vec<Ws> = Vec::new();
    for (i, t) in tokens.iter().enumerate() {
        let mut ws = connect(addr, "/ingest");
        assert_eq!(login(&mut ws, t), i as u32);
        send(&mut ws, &DeviceMessage::Intrinsics(frames[0].intrinsics));
        conns.push(ws);
    }
    // Every device sends 3 rounds of its frames as fast as it can, reading nothing; the
    // queues and the engine's accounted RAM are sampled meanwhile.
    let (mut max_queued, mut max_ram) = (0, 0);
    for round in 0..3u64 {
        for ws in &mut conns {
            for (j, f) in frames.iter().enumerate() {
                send(ws, &message(f, round * 100 + j as u64));
            }
        }
        for d in s.ingest.stats() {
            max_queued = max_queued.max(d.queued);
        }
        max_ram = max_ram.max(s.ingest.engine_stats().accounted_ram_bytes);
    }
    wait_for("every frame to be fused or dropped", || {
        s.ingest.stats().iter().all(|d| d.frames_received == 18 && d.frames_fused + d.frames_dropped == 18)
    });
    let e = s.ingest.engine_stats();
    assert!(max_queued <= 2, "a device queue held {max_queued} frames (cap 2)");
    let ram = max_ram.max(e.accounted_ram_bytes);
    assert!(ram > 0 && ram <= BUDGET, "{ram} bytes against a budget of {BUDGET}");
    assert!(e.frames_fused >= 8, "{e:?}");
}

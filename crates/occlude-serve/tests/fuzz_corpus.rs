//! The viewer fuzz targets on stable Rust (issue 9, network messages):
//!
//! - the seeds of `fuzz/corpus/viewer_{message,http,ws}` reach what they are meant to
//!   (a decoded message, each route, an authenticated WebSocket session, each close code);
//! - every committed corpus and regression file is replayed through the fuzz targets'
//!   own checks (`fuzz/fuzz_targets/common/viewer.rs`, included below), so the corpus
//!   stays a regression suite without nightly;
//! - `OCCLUDE_WRITE_FUZZ_CORPUS=1 cargo test -p occlude-serve --test fuzz_corpus`
//!   rewrites the seed files.
#![allow(clippy::unwrap_used)]

#[path = "../../../fuzz/fuzz_targets/common/viewer.rs"]
mod viewer;

use occlude_serve::device::{self, DepthFrameMsg, DeviceMessage, PointCloudMsg};
use occlude_serve::inbound::Route;
use occlude_serve::protocol::{self, CameraPose, Hello, Message, SectorMesh, MAX_CLIENT_MESSAGE};
use std::path::{Path, PathBuf};

fn fuzz_dir(kind: &str, target: &str) -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR")).join("../../fuzz").join(kind).join(target)
}

/// A masked client frame.
fn frame(fin: bool, opcode: u8, payload: &[u8]) -> Vec<u8> {
    let mut v = vec![(u8::from(fin) << 7) | opcode];
    let len = payload.len();
    if len < 126 {
        v.push(0x80 | len as u8);
    } else if len < 65536 {
        v.push(0x80 | 126);
        v.extend_from_slice(&(len as u16).to_be_bytes());
    } else {
        v.push(0x80 | 127);
        v.extend_from_slice(&(len as u64).to_be_bytes());
    }
    let mask = [0x12, 0x34, 0x56, 0x78];
    v.extend_from_slice(&mask);
    v.extend(payload.iter().enumerate().map(|(i, b)| b ^ mask[i % 4]));
    v
}

fn binary(m: &Message) -> Vec<u8> {
    frame(true, 2, &protocol::encode(m).unwrap())
}

fn auth(token: &str) -> Message {
    Message::Auth { token: token.into() }
}

fn sample_mesh() -> SectorMesh {
    SectorMesh {
        key: [-1, 2, 3],
        version: 42,
        lod: 1,
        bounds_min: [-1.28, 2.56, 3.84],
        bounds_max: [0.0, 3.84, 5.12],
        positions: vec![[0.0, 0.0, 0.0], [1.0, 0.0, 0.0], [0.0, 1.0, 0.5], [0.25, -0.5, 1e-3], [2.0, 2.0, 2.0]],
        normals: vec![[0, 0, 127], [0, -127, 0], [90, 90, 0], [-127, 0, 0], [1, 2, 3]],
        indices: vec![0, 1, 2, 2, 1, 3, 4, 3, 2],
    }
}

fn cat(parts: &[&[u8]]) -> Vec<u8> {
    parts.concat()
}

const WS_HEAD: &str = "GET /ws HTTP/1.1\r\nHost: localhost:8765\r\nUpgrade: websocket\r\nConnection: Upgrade\r\n\
    Sec-WebSocket-Key: dGhlIHNhbXBsZSBub25jZQ==\r\nSec-WebSocket-Version: 13\r\n\r\n";

/// `(target, file name, bytes)` of every seed.
fn seeds() -> Vec<(&'static str, &'static str, Vec<u8>)> {
    let messages = [
        ("hello", Message::Hello(Hello { session: 0xdead_beef, voxel_size_m: 0.02, sector_size_m: 1.28 })),
        ("snapshot-begin", Message::SnapshotBegin { sectors: 7, cameras: 2, seq: 99 }),
        ("sector-mesh", Message::SectorMesh(sample_mesh())),
        ("sector-removed", Message::SectorRemoved { key: [i32::MIN, 0, i32::MAX], version: u64::MAX }),
        (
            "camera-pose",
            Message::CameraPose(CameraPose {
                id: 1,
                width: 320,
                height: 240,
                fx: 292.5,
                fy: 292.5,
                cx: 159.5,
                cy: 119.5,
                far_m: 0.4,
                world_from_camera: core::array::from_fn(|i| (i % 5 == 0) as u8 as f32),
            }),
        ),
        ("snapshot-end", Message::SnapshotEnd { seq: 99 }),
        ("auth", auth("s3cret-\u{fc}")),
    ];
    let mut out: Vec<(&str, &str, Vec<u8>)> = Vec::new();
    for (name, m) in &messages {
        out.push(("viewer_message", name, cat(&[&[0], &protocol::encode(m).unwrap()])));
    }
    // Device messages (/ingest), whole.
    for (name, m) in device_messages() {
        out.push(("viewer_message", name, cat(&[&[0], &device::encode(&m).unwrap()])));
    }
    // Header-repaired form (mode 1): type index, then the payload only.
    let mesh = protocol::encode(&Message::SectorMesh(sample_mesh())).unwrap();
    out.push(("viewer_message", "repaired-sector-mesh", cat(&[&[1, 2], &mesh[protocol::HEADER_LEN..]])));
    out.push(("viewer_message", "repaired-auth", cat(&[&[1, 6], b"token"])));

    let http = |sel: u8, s: &str| cat(&[&[sel], s.as_bytes()]);
    let with_origin = WS_HEAD.replace("Upgrade:", "Origin: http://evil.example\r\nUpgrade:");
    out.extend([
        ("viewer_http", "page", http(0, "GET /index.html HTTP/1.1\r\nHost: localhost\r\n\r\n")),
        ("viewer_http", "head", http(0, "HEAD / HTTP/1.1\r\n\r\n")),
        ("viewer_http", "post", http(0, "POST /ws HTTP/1.1\r\n\r\n")),
        ("viewer_http", "ws-no-upgrade", http(0, "GET /ws HTTP/1.1\r\nHost: localhost\r\n\r\n")),
        ("viewer_http", "ws-loopback", http(0, WS_HEAD)),
        ("viewer_http", "ws-ipv6", http(0, &WS_HEAD.replace("localhost:8765", "[::1]:8765"))),
        ("viewer_http", "ws-rebinding", http(0, &WS_HEAD.replace("localhost", "evil.example"))),
        ("viewer_http", "ws-cross-origin", http(0, &with_origin)),
        (
            "viewer_http",
            "ws-cross-origin-token",
            http(1, &with_origin.replace("/ws ", &format!("/ws?a=1&token={} ", viewer::TOKEN))),
        ),
    ]);

    let mut ping = frame(true, 9, b"hi");
    ping.extend(frame(true, 10, b""));
    let fragmented = {
        let bytes = protocol::encode(&auth("frag")).unwrap();
        cat(&[&frame(false, 2, &bytes[..5]), &frame(true, 9, b"p"), &frame(true, 0, &bytes[5..])])
    };
    // A frame header claiming 2^40 bytes: refused at the header (1009).
    let claim = [0x82u8, 0xff, 0, 0, 1, 0, 0, 0, 0, 0, 1, 2, 3, 4];
    out.extend([
        ("viewer_ws", "auth-ping-close", cat(&[&[1], &ping, &binary(&auth("x")), &frame(true, 8, &[3, 232])])),
        ("viewer_ws", "token-by-auth", cat(&[&[3], &binary(&auth(viewer::TOKEN)), &binary(&auth("again"))])),
        ("viewer_ws", "token-in-url", cat(&[&[7], &binary(&Message::SnapshotEnd { seq: 1 })])),
        ("viewer_ws", "wrong-token", cat(&[&[3], &binary(&auth("guess"))])),
        ("viewer_ws", "fragmented", cat(&[&[1], &fragmented])),
        ("viewer_ws", "text", cat(&[&[1], &frame(true, 1, b"hello")])),
        ("viewer_ws", "malformed", cat(&[&[1], &frame(true, 2, b"OCCL junk")])),
        ("viewer_ws", "huge-claim", cat(&[&[1], &claim])),
        ("viewer_ws", "raw-request", cat(&[&[0], WS_HEAD.as_bytes(), &binary(&auth("raw"))])),
    ]);
    out
}

fn device_messages() -> Vec<(&'static str, DeviceMessage)> {
    let k = occlude_core::Intrinsics { width: 4, height: 2, fx: 3.0, fy: 3.0, cx: 1.5, cy: 0.5 };
    let pose = [1.0, 0.0, 0.0, 0.1, 0.0, 1.0, 0.0, 0.2, 0.0, 0.0, 1.0, 0.3, 0.0, 0.0, 0.0, 1.0];
    let u16s = occlude_core::DepthData::U16 { data: vec![1000, 0, 1200, 65535, 7, 8, 9, 10], scale_m: 0.001 };
    let f32s = occlude_core::DepthData::F32(vec![1.0, 0.0, f32::NAN, 2.5, 3.0, -1.0, 0.5, 0.25]);
    vec![
        ("device-hello", DeviceMessage::Hello { token: "device-token".into() }),
        ("device-intrinsics", DeviceMessage::Intrinsics(k)),
        ("device-depth-u16", DeviceMessage::Depth(DepthFrameMsg::new(1, 0.5, 2, pose, (4, 2), &u16s))),
        ("device-depth-f32", DeviceMessage::Depth(DepthFrameMsg::new(2, 0.6, 3, pose, (4, 2), &f32s))),
        (
            "device-points",
            DeviceMessage::Points(PointCloudMsg {
                frame_id: 3,
                timestamp_s: 0.7,
                sent_unix_us: 4,
                origin: [0.0, 0.0, 0.0],
                points: vec![[1.0, 0.0, 2.0], [0.0, 1.0, 2.0]],
            }),
        ),
        ("device-ack", DeviceMessage::Ack { frame_id: 1, camera_id: 0, status: device::AckStatus::Fused }),
    ]
}

fn seed(name: &str) -> Vec<u8> {
    seeds().into_iter().find(|s| s.1 == name).unwrap().2
}

#[test]
fn seeds_reach_their_paths() {
    for (target, name, bytes) in seeds() {
        if target == "viewer_message" && name.starts_with("device-") {
            assert!(viewer::check_device_message(&bytes).is_some(), "{name} decodes");
        } else if target == "viewer_message" {
            assert!(viewer::check_message(&bytes).is_some(), "{name} decodes");
        }
    }
    let route = |n: &str| viewer::check_http(&seed(n)).unwrap();
    assert!(matches!(route("page"), Route::Page { head_only: false, .. }));
    assert!(matches!(route("head"), Route::Page { head_only: true, .. }));
    assert_eq!(route("post"), Route::MethodNotAllowed);
    assert_eq!(route("ws-no-upgrade"), Route::UpgradeRequired);
    assert_eq!(route("ws-loopback"), Route::WebSocket { url_token: None });
    assert_eq!(route("ws-ipv6"), Route::WebSocket { url_token: None });
    assert_eq!(route("ws-rebinding"), Route::HostNotLoopback);
    assert_eq!(route("ws-cross-origin"), Route::CrossOrigin);
    assert_eq!(route("ws-cross-origin-token"), Route::WebSocket { url_token: Some(viewer::TOKEN.into()) });

    let ws = |n: &str| {
        let o = viewer::check_ws(&seed(n));
        assert!(o.upgraded, "{n}: {o:?}");
        (o.messages, o.authenticated, o.close)
    };
    // Ping and pong are answered internally; Auth after authentication is accepted; the
    // client's close ends the session (the reader reports it as gone: 1001).
    assert_eq!(ws("auth-ping-close"), (1, true, Some(1001)));
    assert_eq!(ws("token-by-auth"), (2, true, Some(1001)));
    assert_eq!(ws("token-in-url"), (1, true, Some(1002)));
    assert_eq!(ws("wrong-token"), (1, false, Some(1008)));
    assert_eq!(ws("fragmented"), (1, true, Some(1001)));
    assert_eq!(ws("text"), (0, true, Some(1003)));
    assert_eq!(ws("malformed"), (0, true, Some(1002)));
    assert_eq!(ws("huge-claim"), (0, true, Some(1009)));
    assert_eq!(ws("raw-request"), (1, true, Some(1001)));
}

#[test]
fn oversize_messages_are_refused_before_they_are_buffered() {
    // One frame just over the limit, and a message of two frames each under it.
    let big = vec![7u8; MAX_CLIENT_MESSAGE + 1];
    let one = cat(&[&[1], &frame(true, 2, &big)]);
    assert_eq!(viewer::check_ws(&one).close, Some(1009));
    let half = &big[..MAX_CLIENT_MESSAGE / 2 + 1];
    let two = cat(&[&[1], &frame(false, 2, half), &frame(true, 0, half)]);
    assert_eq!(viewer::check_ws(&two).close, Some(1009));
    // At the limit the message gets through (and is then malformed: 1002).
    let exact = cat(&[&[1], &frame(true, 2, &big[..MAX_CLIENT_MESSAGE])]);
    assert_eq!(viewer::check_ws(&exact).close, Some(1002));
    // Over the limit in the protocol parser itself.
    let mut msg = vec![0u8];
    msg.extend(protocol::encode(&auth("t")).unwrap());
    msg.resize(MAX_CLIENT_MESSAGE + 2, 0);
    assert!(viewer::check_message(&msg).is_none());
}

#[test]
fn committed_corpus_and_regressions_replay_cleanly() {
    if std::env::var_os("OCCLUDE_WRITE_FUZZ_CORPUS").is_some() {
        for (target, name, bytes) in seeds() {
            let d = fuzz_dir("corpus", target);
            std::fs::create_dir_all(&d).unwrap();
            std::fs::write(d.join(name), bytes).unwrap();
        }
    }
    let mut replayed = 0;
    for target in ["viewer_message", "viewer_http", "viewer_ws"] {
        for kind in ["corpus", "regressions"] {
            let Ok(entries) = std::fs::read_dir(fuzz_dir(kind, target)) else { continue };
            for e in entries {
                let p = e.unwrap().path();
                let data = std::fs::read(&p).unwrap();
                let run = || match target {
                    "viewer_message" => drop((viewer::check_message(&data), viewer::check_device_message(&data))),
                    "viewer_http" => drop(viewer::check_http(&data)),
                    _ => drop(viewer::check_ws(&data)),
                };
                if std::panic::catch_unwind(run).is_err() {
                    panic!("{} fails its fuzz check", p.display());
                }
                replayed += 1;
            }
        }
    }
    println!("replayed {replayed} corpus files");
}

//! The server over loopback with a Rust WebSocket client: snapshot then deltas,
//! resynchronisation on reconnect, token enforcement, size limits, HTTP and origin rules.
#![allow(clippy::unwrap_used)]

use glam::{IVec3, Vec3};
use occlude_core::keys::SectorKey;
use occlude_core::Mesh;
use occlude_engine::{Aabb, MeshEvent, MeshEventKind};
use occlude_serve::protocol::{self, CameraPose, Message, MAX_MESSAGE};
use occlude_serve::{Hub, Limits, ServeError, Server, ServerConfig, StaticFiles};
use std::io::{Read, Write};
use std::net::{SocketAddr, TcpStream};
use std::sync::Arc;
use std::time::Duration;
use tungstenite::protocol::frame::coding::CloseCode;
use tungstenite::WebSocket;

fn event(kind: MeshEventKind, x: i32, version: u64) -> MeshEvent {
    let mesh = (kind != MeshEventKind::Removed).then(|| {
        Arc::new(Mesh {
            colours: Vec::new(),
            positions: vec![Vec3::ZERO, Vec3::X, Vec3::Y, Vec3::ONE],
            normals: vec![Vec3::Z; 4],
            indices: vec![0, 1, 2, 2, 1, 3],
        })
    });
    MeshEvent {
        kind,
        key: SectorKey(IVec3::new(x, 0, 0)),
        version,
        map_version: version,
        lod: 0,
        bounds: Aabb { min: Vec3::ZERO, max: Vec3::ONE },
        triangles: 2,
        mesh,
        collider: None,
        evicted: false,
    }
}

fn start(token: Option<&str>) -> (Server, Arc<Hub>) {
    start_with(token, Limits::default())
}

fn start_with(token: Option<&str>, limits: Limits) -> (Server, Arc<Hub>) {
    let hub = Arc::new(Hub::new(0.02, 1.28, 1 << 20));
    let mut files = StaticFiles::default();
    files.insert("/index.html", b"<!doctype html><title>t</title>".to_vec());
    let config = ServerConfig { bind: "127.0.0.1:0".parse().unwrap(), token: token.map(Into::into), files };
    (Server::start_with_limits(config, hub.clone(), limits).unwrap(), hub)
}

/// Polls `cond` until it holds (generous deadline for a loaded machine).
fn wait_for(what: &str, mut cond: impl FnMut() -> bool) {
    let t0 = std::time::Instant::now();
    while !cond() {
        assert!(t0.elapsed() < Duration::from_secs(120), "timed out waiting for {what}");
        std::thread::sleep(Duration::from_millis(10));
    }
}

type Ws = WebSocket<TcpStream>;

/// A valid token (tokens need 32+ characters).
const TOKEN: &str = "0pen-sesame-0123456789abcdefghij";

fn connect(addr: SocketAddr, query: &str) -> Ws {
    let stream = TcpStream::connect(addr).unwrap();
    stream.set_read_timeout(Some(Duration::from_secs(10))).unwrap();
    let (ws, _) = tungstenite::client(format!("ws://{addr}/ws{query}"), stream).unwrap();
    ws
}

fn next(ws: &mut Ws) -> Message {
    loop {
        match ws.read().expect("message") {
            tungstenite::Message::Binary(b) => return protocol::decode(&b, MAX_MESSAGE).expect("valid message"),
            tungstenite::Message::Close(c) => panic!("closed: {c:?}"),
            _ => {}
        }
    }
}

/// Reads until the server closes; returns the close code (None: dropped without one).
fn close_code(ws: &mut Ws) -> Option<CloseCode> {
    loop {
        match ws.read() {
            Ok(tungstenite::Message::Close(c)) => return c.map(|c| c.code),
            Ok(tungstenite::Message::Binary(b)) => {
                if let Ok(Message::Hello(_)) = protocol::decode(&b, MAX_MESSAGE) {
                    panic!("server greeted a client it should have closed");
                }
            }
            Ok(_) => {}
            Err(_) => return None,
        }
    }
}

/// Reads a full snapshot; returns its sector messages.
fn snapshot(ws: &mut Ws) -> (u64, Vec<(i32, u64)>, u32) {
    let Message::Hello(h) = next(ws) else { panic!("expected Hello") };
    let Message::SnapshotBegin { sectors, cameras, seq } = next(ws) else { panic!("expected SnapshotBegin") };
    let mut got = Vec::new();
    for _ in 0..sectors + cameras {
        match next(ws) {
            Message::SectorMesh(s) => got.push((s.key[0], s.version)),
            Message::CameraPose(_) => {}
            m => panic!("unexpected in snapshot: {m:?}"),
        }
    }
    assert_eq!(next(ws), Message::SnapshotEnd { seq });
    got.sort();
    (h.session, got, cameras)
}

#[test]
fn snapshot_then_deltas_then_resync() {
    let (server, hub) = start(None);
    hub.publish(&[event(MeshEventKind::Added, 1, 1), event(MeshEventKind::Added, 2, 1)]);
    hub.publish(&[event(MeshEventKind::Updated, 1, 2)]);
    hub.set_camera(CameraPose {
        id: 0,
        width: 320,
        height: 240,
        fx: 290.0,
        fy: 290.0,
        cx: 160.0,
        cy: 120.0,
        far_m: 0.3,
        world_from_camera: glam::Mat4::IDENTITY.to_cols_array(),
    });
    let mut ws = connect(server.local_addr(), "");
    let (session, sectors, cameras) = snapshot(&mut ws);
    assert_eq!(sectors, vec![(1, 2), (2, 1)], "latest version of each sector");
    assert_eq!(cameras, 1);

    // Live deltas, in order; a stale event never reaches the client.
    hub.publish(&[event(MeshEventKind::Updated, 2, 5), event(MeshEventKind::Updated, 2, 4)]);
    hub.publish(&[event(MeshEventKind::Removed, 1, 3)]);
    hub.publish(&[event(MeshEventKind::Added, 7, 1)]);
    let Message::SectorMesh(s) = next(&mut ws) else { panic!("expected a sector") };
    assert_eq!((s.key, s.version, s.indices.len()), ([2, 0, 0], 5, 6));
    assert_eq!(next(&mut ws), Message::SectorRemoved { key: [1, 0, 0], version: 3 });
    let Message::SectorMesh(s) = next(&mut ws) else { panic!("expected a sector") };
    assert_eq!((s.key, s.version), ([7, 0, 0], 1));

    // A reconnecting client gets the current state only, same session.
    drop(ws);
    let mut ws = connect(server.local_addr(), "");
    let (session2, sectors, _) = snapshot(&mut ws);
    assert_eq!(session, session2);
    assert_eq!(sectors, vec![(2, 5), (7, 1)]);
    assert_eq!(hub.stats().stale, 1);
}

#[test]
fn token_is_enforced() {
    // Back-off has its own test; here every failure is allowed.
    let (server, _hub) = start_with(Some(TOKEN), Limits { free_failures: 100, ..Limits::default() });
    let addr = server.local_addr();
    // Wrong token in the URL: closed with a policy violation.
    let mut ws = connect(addr, "?token=nope");
    assert_eq!(close_code(&mut ws), Some(CloseCode::Policy));
    // No token, wrong Auth message: closed.
    let mut ws = connect(addr, "");
    ws.send(tungstenite::Message::Binary(protocol::encode(&Message::Auth { token: "guess".into() }).unwrap())).unwrap();
    assert_eq!(close_code(&mut ws), Some(CloseCode::Policy));
    // No token, something other than Auth first: closed.
    let mut ws = connect(addr, "");
    ws.send(tungstenite::Message::Binary(protocol::encode(&Message::SnapshotEnd { seq: 0 }).unwrap())).unwrap();
    assert_eq!(close_code(&mut ws), Some(CloseCode::Policy));
    // Right token either way: greeted.
    let mut ws = connect(addr, &format!("?token={TOKEN}"));
    assert!(matches!(next(&mut ws), Message::Hello(_)));
    let mut ws = connect(addr, "");
    ws.send(tungstenite::Message::Binary(protocol::encode(&Message::Auth { token: TOKEN.into() }).unwrap())).unwrap();
    assert!(matches!(next(&mut ws), Message::Hello(_)));
}

#[test]
fn non_loopback_bind_without_token_is_refused() {
    let hub = Arc::new(Hub::new(0.02, 1.28, 1 << 20));
    let config = ServerConfig { bind: "0.0.0.0:0".parse().unwrap(), token: None, files: StaticFiles::default() };
    let err = Server::start(config, hub).unwrap_err();
    assert!(matches!(err, ServeError::TokenRequired(_)));
    assert!(err.to_string().contains("--token"), "{err}");
}

#[test]
fn oversize_or_malformed_client_messages_close_the_connection() {
    let (server, _hub) = start(None);
    let mut ws = connect(server.local_addr(), "");
    let _ = snapshot(&mut ws);
    let _ = ws.send(tungstenite::Message::Binary(vec![0u8; 100 * 1024]));
    assert_eq!(close_code(&mut ws), Some(CloseCode::Size));
    let mut ws = connect(server.local_addr(), "");
    let _ = snapshot(&mut ws);
    ws.send(tungstenite::Message::Binary(b"not a protocol message".to_vec())).unwrap();
    assert_eq!(close_code(&mut ws), Some(CloseCode::Protocol));
}

fn http(addr: SocketAddr, request: &str) -> String {
    let mut s = TcpStream::connect(addr).unwrap();
    s.set_read_timeout(Some(Duration::from_secs(10))).unwrap();
    s.write_all(request.as_bytes()).unwrap();
    let mut out = String::new();
    let _ = s.read_to_string(&mut out);
    out
}

#[test]
fn http_page_limits_and_origin_check() {
    let (server, _hub) = start(None);
    let addr = server.local_addr();
    let page = http(addr, "GET / HTTP/1.1\r\nHost: x\r\n\r\n");
    assert!(page.starts_with("HTTP/1.1 200") && page.contains("<title>t</title>"), "{page}");
    assert!(http(addr, "GET /../Cargo.toml HTTP/1.1\r\n\r\n").starts_with("HTTP/1.1 404"));
    assert!(http(addr, "POST / HTTP/1.1\r\n\r\n").starts_with("HTTP/1.1 405"));
    let long = format!("GET / HTTP/1.1\r\nX: {}\r\n\r\n", "a".repeat(20_000));
    assert!(http(addr, &long).starts_with("HTTP/1.1 431"));
    let cross = format!(
        "GET /ws HTTP/1.1\r\nHost: {addr}\r\nOrigin: http://evil.example\r\nUpgrade: websocket\r\n\
         Connection: Upgrade\r\nSec-WebSocket-Key: dGhlIHNhbXBsZSBub25jZQ==\r\nSec-WebSocket-Version: 13\r\n\r\n"
    );
    assert!(http(addr, &cross).starts_with("HTTP/1.1 403"));
    let rebound = cross
        .replace(&format!("Host: {addr}"), "Host: evil.example:80")
        .replace("http://evil.example", "http://evil.example:80");
    assert!(http(addr, &rebound).starts_with("HTTP/1.1 403"));
    let same = cross.replace("http://evil.example", &format!("http://{addr}"));
    let mut s = TcpStream::connect(addr).unwrap();
    s.set_read_timeout(Some(Duration::from_secs(10))).unwrap();
    s.write_all(same.as_bytes()).unwrap();
    let mut buf = [0u8; 12];
    s.read_exact(&mut buf).unwrap();
    assert_eq!(&buf, b"HTTP/1.1 101");
}

/// Issue 17 item 3: connections that never authenticate used to count against the same
/// 64-connection cap as real clients, so a loop of them locked everyone out (503). Now
/// they hold pending places only; a client with the token still gets a session.
#[test]
fn unauthenticated_connections_cannot_lock_out_a_client_with_the_token() {
    // One test address for attacker and client, so lift the per-address quota here (its
    // own test is below) and keep the idle ones alive long enough.
    let limits = Limits { max_pending_per_addr: 1000, login_deadline: Duration::from_secs(300), ..Limits::default() };
    let (server, _hub) = start_with(Some(TOKEN), limits);
    let addr = server.local_addr();
    let idle: Vec<Ws> = (0..100).map(|_| connect(addr, "")).collect();
    wait_for("100 pending connections", || server.stats().pending == 100);
    let mut ws = connect(addr, &format!("?token={TOKEN}"));
    let _ = snapshot(&mut ws);
    let mut ws2 = connect(addr, "");
    ws2.send(tungstenite::Message::Binary(protocol::encode(&Message::Auth { token: TOKEN.into() }).unwrap())).unwrap();
    let _ = snapshot(&mut ws2);
    wait_for("two sessions", || server.stats().sessions == 2);
    assert_eq!(server.stats().refused_busy, 0);
    drop(idle);
}

fn raw_idle(addr: SocketAddr) -> TcpStream {
    let s = TcpStream::connect(addr).unwrap();
    s.set_read_timeout(Some(Duration::from_secs(120))).unwrap();
    s
}

/// Reads what the server sends before it closes (empty if it closed without a word).
fn read_all(mut s: TcpStream) -> String {
    let mut out = Vec::new();
    let _ = s.read_to_end(&mut out);
    String::from_utf8_lossy(&out).into_owned()
}

/// Issue 17 item 3: unauthenticated connections have a small quota per address, and
/// connection threads are capped (a slowloris of 5,000 connections used to reach 1,521
/// threads).
#[test]
fn pending_quota_per_address_and_thread_cap() {
    let limits = Limits { login_deadline: Duration::from_secs(300), ..Limits::default() };
    let (server, _hub) = start_with(None, limits);
    let addr = server.local_addr();
    let held: Vec<TcpStream> = (0..limits.max_pending_per_addr).map(|_| raw_idle(addr)).collect();
    wait_for("the quota held", || server.stats().pending == limits.max_pending_per_addr);
    let extra = read_all(raw_idle(addr));
    assert!(extra.starts_with("HTTP/1.1 503"), "{extra}");
    assert_eq!(server.stats().refused_busy, 1);
    drop(held);
    wait_for("places given back", || server.stats().pending == 0);
    drop(server);

    // The thread cap, with the per-address quota out of the way: pending connections get
    // at most max_threads - max_sessions threads, the rest are refused at accept.
    let limits = Limits {
        max_threads: 24,
        max_sessions: 8,
        max_pending_per_addr: 1000,
        login_deadline: Duration::from_secs(300),
        ..Limits::default()
    };
    let (server, _hub) = start_with(None, limits);
    let addr = server.local_addr();
    let flood: Vec<TcpStream> = (0..200).map(|_| raw_idle(addr)).collect();
    wait_for("every connection accepted or refused", || {
        let s = server.stats();
        s.pending as u64 + s.refused_busy == 200
    });
    let s = server.stats();
    assert_eq!(s.pending, 16, "{s:?}");
    assert!(s.peak_threads <= 24, "{s:?}");
    // Sessions still have their places while the flood holds every pending one... once a
    // pending place frees up for the client's own connection.
    drop(flood);
    wait_for("the flood gone", || server.stats().pending == 0);
    let mut ws = connect(addr, "");
    let _ = snapshot(&mut ws);
}

/// Issue 17 item 3: a connection that sends nothing is closed at the login deadline and
/// counted, not logged one line each.
#[test]
fn silent_connections_time_out_and_are_counted() {
    let limits = Limits { login_deadline: Duration::from_millis(200), ..Limits::default() };
    let (server, _hub) = start_with(Some(TOKEN), limits);
    let addr = server.local_addr();
    let silent: Vec<TcpStream> = (0..3).map(|_| raw_idle(addr)).collect();
    // A WebSocket client that never sends Auth. On a loaded machine its handshake may
    // itself miss the short deadline; it times out either way.
    let stream = TcpStream::connect(addr).unwrap();
    stream.set_read_timeout(Some(Duration::from_secs(120))).unwrap();
    if let Ok((mut ws, _)) = tungstenite::client(format!("ws://{addr}/ws"), stream) {
        assert_eq!(close_code(&mut ws), Some(CloseCode::Policy));
    }
    for s in silent {
        assert_eq!(read_all(s), "", "closed without an answer");
    }
    wait_for("4 timeouts counted", || server.stats().timed_out == 4);
    wait_for("all places given back", || server.stats().pending == 0);
    assert_eq!(server.stats().failed_logins, 0, "silence is not a wrong token");
}

/// Issue 17 item 4: failed logins back off per address: after the free attempts, new
/// connections from that address get 429 until the back-off ends, whatever they carry.
#[test]
fn failed_logins_back_off() {
    let limits = Limits { free_failures: 2, backoff_base: Duration::from_secs(600), ..Limits::default() };
    let (server, _hub) = start_with(Some(TOKEN), limits);
    let addr = server.local_addr();
    for _ in 0..2 {
        let mut ws = connect(addr, "?token=0pen-sesame-0123456789abcdefghiX");
        assert_eq!(close_code(&mut ws), Some(CloseCode::Policy));
    }
    // A wrong Auth message counts too.
    let mut ws = connect(addr, "");
    ws.send(tungstenite::Message::Binary(protocol::encode(&Message::Auth { token: "guess".into() }).unwrap())).unwrap();
    assert_eq!(close_code(&mut ws), Some(CloseCode::Policy));
    assert_eq!(server.stats().failed_logins, 3);
    let stream = raw_idle(addr);
    let answer = read_all(stream);
    assert!(answer.starts_with("HTTP/1.1 429") && answer.contains("retry in"), "{answer}");
    let stream = TcpStream::connect(addr).unwrap();
    let refused = tungstenite::client(format!("ws://{addr}/ws?token={TOKEN}"), stream);
    assert!(refused.is_err(), "backing off: even the right token waits");
    assert_eq!(server.stats().refused_backoff, 2);
    assert_eq!(server.stats().sessions, 0);
}

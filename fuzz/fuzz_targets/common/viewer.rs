//! Checks of the viewer fuzz targets (`viewer_message`, which also covers the device
//! messages of `/ingest`, `viewer_http`, `viewer_ws`).
//!
//! Shared, as source, with the stable replay test
//! `crates/occlude-serve/tests/fuzz_corpus.rs` (`#[path]` include), so every committed
//! corpus file is checked exactly as the fuzzer checks it, without nightly. Everything
//! called here is what `occlude_serve::server` runs on network input: `inbound::*`
//! (request head, routing, WebSocket limits, client messages) and tungstenite's
//! handshake and frame reader with the server's configuration.
#![allow(dead_code)]

use occlude_serve::device::{self, DeviceMessage, MAX_DEVICE_MESSAGE};
use occlude_serve::inbound::{self, Route, MAX_REQUEST_HEAD};
use occlude_serve::protocol::{self, DecodeError, Message, HEADER_LEN, MAGIC, MAX_CLIENT_MESSAGE, MAX_MESSAGE};
use std::io::{self, Read, Write};
use tungstenite::handshake::server::{Request, Response};

/// The token of a fuzzed server that has one.
pub const TOKEN: &str = "fuzz-T0k3n";

/// Bytes the server reads at most while looking for the end of a request head: it stops
/// once it holds more than `MAX_REQUEST_HEAD`, and reads 2048 bytes at a time.
pub const HEAD_WINDOW: usize = MAX_REQUEST_HEAD + 2048;

const TYPES: [u8; 7] = [1, 2, 3, 4, 5, 6, 16];

/// The message a `viewer_message` input stands for. First byte: odd = "repair the
/// header" (magic, version, type from the next byte, payload length = the rest), so the
/// fuzzer spends its time on payloads; even = the bytes after it, as they are.
pub fn message_bytes(data: &[u8]) -> Option<Vec<u8>> {
    let (&mode, rest) = data.split_first()?;
    if mode & 1 == 0 {
        return Some(rest.to_vec());
    }
    let (&ty, payload) = rest.split_first()?;
    let mut v = Vec::with_capacity(HEADER_LEN + payload.len());
    v.extend_from_slice(&MAGIC);
    v.extend_from_slice(&protocol::PROTOCOL_VERSION.to_le_bytes());
    v.push(TYPES[ty as usize % TYPES.len()]);
    v.push(0);
    v.extend_from_slice(&(payload.len() as u32).to_le_bytes());
    v.extend_from_slice(payload);
    Some(v)
}

/// `viewer_message`: the client message parser (`inbound::parse_client_message`, what the
/// server runs on every binary message) and the full decoder (`protocol::decode`, which
/// Rust clients and the tests use on the server's mesh-event frames) give a message or an
/// error, agree with each other, respect their size limits, and what they decode
/// re-encodes to a message of the same length that decodes to the same value.
/// Returns the decoded message, if any.
pub fn check_message(data: &[u8]) -> Option<Message> {
    let msg = message_bytes(data)?;
    let client = inbound::parse_client_message(&msg);
    let any = protocol::decode(&msg, MAX_MESSAGE);
    match (&client, &any) {
        (Ok(a), Ok(b)) => assert_eq!(a, b, "client and full decoder disagree"),
        (Ok(a), Err(e)) => panic!("client parser accepted {a:?}, full decoder refused: {e}"),
        (Err(DecodeError::TooLarge { len, limit }), _) => {
            assert_eq!((*len, *limit), (msg.len(), MAX_CLIENT_MESSAGE));
            assert!(msg.len() > MAX_CLIENT_MESSAGE);
        }
        (Err(a), Err(b)) => assert_eq!(a, b, "same bytes, different errors"),
        (Err(e), Ok(m)) => panic!("full decoder accepted {m:?} of {} bytes, client parser refused: {e}", msg.len()),
    }
    if client.is_ok() {
        assert!(msg.len() <= MAX_CLIENT_MESSAGE);
    }
    if !msg.is_empty() {
        assert!(
            matches!(protocol::decode(&msg, msg.len() - 1), Err(DecodeError::TooLarge { .. })),
            "a limit below the length is enforced"
        );
    }
    let m = any.ok()?;
    let again = protocol::encode(&m).expect("a decoded message re-encodes");
    assert_eq!(again.len(), msg.len(), "re-encoded length");
    // The header matches except the flags byte, which decoders ignore (reserved).
    assert_eq!((&again[..7], &again[8..HEADER_LEN]), (&msg[..7], &msg[8..HEADER_LEN]), "re-encoded header");
    assert_eq!(protocol::decode(&again, MAX_MESSAGE).as_ref(), Ok(&m), "decode(encode(m)) = m");
    Some(m)
}

/// The same input as a device-family message (`device::decode`, what the server runs on
/// every `/ingest` message, at the device limit): message or error, never a panic; what
/// decodes re-encodes to a message of the same length and header that decodes to the same
/// value, and a depth frame's samples decompress to exactly width × height or fail.
pub fn check_device_message(data: &[u8]) -> Option<DeviceMessage> {
    let msg = message_bytes(data)?;
    let got = device::decode(&msg, MAX_DEVICE_MESSAGE);
    if let Err(DecodeError::TooLarge { len, .. }) = got {
        assert!(len > MAX_DEVICE_MESSAGE);
    }
    let m = got.ok()?;
    let again = device::encode(&m).expect("a decoded device message re-encodes");
    assert_eq!(again.len(), msg.len(), "re-encoded length");
    assert_eq!((&again[..7], &again[8..HEADER_LEN]), (&msg[..7], &msg[8..HEADER_LEN]), "re-encoded header");
    assert_eq!(device::decode(&again, MAX_DEVICE_MESSAGE).as_ref(), Ok(&m), "decode(encode(m)) = m");
    if let DeviceMessage::Depth(f) = &m {
        if let Ok(samples) = f.samples() {
            assert_eq!(samples.len() as u64, u64::from(f.width) * u64::from(f.height));
        }
    }
    Some(m)
}

/// A strict reading of "the Host header names this machine": `localhost`, a 127/8
/// address or `[::1]`, then nothing or `:` and a port (RFC 3986: digits, possibly none).
/// The oracle for `inbound::is_loopback_host`.
pub fn host_is_loopback_strictly(host: &str) -> bool {
    let (name, port) = if let Some(rest) = host.strip_prefix('[') {
        let Some((inside, after)) = rest.split_once(']') else { return false };
        let Ok(ip) = inside.parse::<std::net::Ipv6Addr>() else { return false };
        if !ip.is_loopback() {
            return false;
        }
        ("localhost", after)
    } else {
        match host.find(':') {
            Some(i) => (&host[..i], &host[i..]),
            None => (host, ""),
        }
    };
    let port_ok = port.is_empty()
        || port.strip_prefix(':').is_some_and(|p| p.len() <= 5 && p.bytes().all(|b| b.is_ascii_digit()));
    let name_ok =
        name.eq_ignore_ascii_case("localhost") || name.parse::<std::net::Ipv4Addr>().is_ok_and(|ip| ip.is_loopback());
    port_ok && name_ok
}

/// `viewer_http`: request-head parsing and the routing / access decision. First byte: odd
/// = the server has a token ([`TOKEN`]). The rest is what the client sends. Checks that
/// the decision follows the documented rules (`PROTOCOL.md`, Security). Returns the route
/// when the input held a complete head.
pub fn check_http(data: &[u8]) -> Option<Route> {
    let (&sel, raw) = data.split_first()?;
    let token = (sel & 1 == 1).then_some(TOKEN);
    let end = inbound::request_head_end(&raw[..raw.len().min(HEAD_WINDOW)])?;
    assert!(end >= 4 && &raw[end - 4..end] == b"\r\n\r\n");
    assert_eq!(inbound::request_head_end(&raw[..end - 1]), None, "the first \\r\\n\\r\\n ends the head");
    let req = inbound::parse_request_head(&raw[..end]);
    assert!(!req.path.contains('?'));
    for (k, v) in &req.headers {
        assert_eq!(*k, k.trim().to_ascii_lowercase());
        assert_eq!(v, v.trim());
    }
    let get_or_head = req.method == "GET" || req.method == "HEAD";
    let route = inbound::route(&req, token);
    match &route {
        Route::MethodNotAllowed => assert!(!get_or_head),
        Route::Page { path, head_only } => {
            assert!(get_or_head);
            assert!(path != "/ws" && path != "/ingest");
            assert_eq!(*path, req.path);
            assert_eq!(*head_only, req.method == "HEAD");
        }
        Route::UpgradeRequired => assert!(get_or_head && (req.path == "/ws" || req.path == "/ingest")),
        Route::Ingest => {
            assert!(get_or_head && req.path == "/ingest");
            assert!(req.header("upgrade").is_some_and(|u| u.eq_ignore_ascii_case("websocket")));
            if let (Some(origin), Some(host)) = (req.header("origin"), req.header("host")) {
                let origin_host = origin.split_once("://").map_or(origin, |(_, h)| h);
                assert!(origin_host.eq_ignore_ascii_case(host), "a cross-origin device connection");
            }
        }
        Route::HostNotLoopback => assert!(token.is_none()),
        Route::CrossOrigin => assert!(req.header("origin").is_some()),
        Route::WebSocket { url_token } => {
            assert!(get_or_head && req.path == "/ws");
            assert!(req.header("upgrade").is_some_and(|u| u.eq_ignore_ascii_case("websocket")));
            assert_eq!(url_token.as_deref(), inbound::query_param(&req.query, "token"));
            if token.is_none() {
                let host = req.header("host").expect("no token: a Host header is required");
                assert!(host_is_loopback_strictly(host), "no token, yet Host {host:?} is let through");
            }
            if let (Some(origin), Some(host)) = (req.header("origin"), req.header("host")) {
                let origin_host = origin.split_once("://").map_or(origin, |(_, h)| h);
                if !origin_host.eq_ignore_ascii_case(host) {
                    assert!(token.is_some() && url_token.as_deref() == token, "cross-origin without the URL token");
                }
            }
        }
    }
    Some(route)
}

/// An in-memory connection: reads the input, then end of stream; counts what is written.
/// Only the request head (`input[..gate]`) can be read before the server has written
/// something (its 101): a client waits for it before sending frames (RFC 6455 §4.1;
/// tungstenite refuses data pipelined behind the request as junk). Until then a read
/// past the head would block.
struct Wire<'a> {
    input: &'a [u8],
    pos: usize,
    gate: usize,
    written: usize,
}

impl Read for Wire<'_> {
    fn read(&mut self, buf: &mut [u8]) -> io::Result<usize> {
        let end = if self.written > 0 { self.input.len() } else { self.gate };
        if self.pos == end && end < self.input.len() {
            return Err(io::ErrorKind::WouldBlock.into());
        }
        let n = buf.len().min(end - self.pos);
        buf[..n].copy_from_slice(&self.input[self.pos..self.pos + n]);
        self.pos += n;
        Ok(n)
    }
}

impl Write for Wire<'_> {
    fn write(&mut self, buf: &[u8]) -> io::Result<usize> {
        self.written += buf.len();
        Ok(buf.len())
    }
    fn flush(&mut self) -> io::Result<()> {
        Ok(())
    }
}

/// A valid upgrade request from a loopback client, with the token in the URL or not.
pub fn upgrade_request(url_token: bool) -> Vec<u8> {
    format!(
        "GET /ws{} HTTP/1.1\r\nHost: 127.0.0.1:8765\r\nOrigin: http://127.0.0.1:8765\r\nUpgrade: websocket\r\n\
         Connection: Upgrade\r\nSec-WebSocket-Key: dGhlIHNhbXBsZSBub25jZQ==\r\nSec-WebSocket-Version: 13\r\n\r\n",
        if url_token { format!("?token={TOKEN}") } else { String::new() }
    )
    .into_bytes()
}

/// What a `viewer_ws` session came to.
#[derive(Debug, Default, Clone, PartialEq, Eq)]
pub struct WsOutcome {
    /// The handshake completed.
    pub upgraded: bool,
    /// Protocol messages parsed from the client.
    pub messages: usize,
    /// The client authenticated (or no token was needed).
    pub authenticated: bool,
    /// Close code the server would send, if it closed the connection.
    pub close: Option<u16>,
}

/// `viewer_ws`: a whole client connection as the server handles it: request head, route,
/// tungstenite's handshake and frame reader under `inbound::client_ws_config`, and
/// `inbound::client_input` on every read, with the token rules of `Client::run`.
/// First byte: bit 0 = put a valid upgrade request in front of the rest (so the fuzzer
/// works on frames), bit 1 = the server has a token, bit 2 = that request carries it in
/// the URL. No message over `MAX_CLIENT_MESSAGE` may get through.
pub fn check_ws(data: &[u8]) -> WsOutcome {
    let mut out = WsOutcome::default();
    let Some((&sel, rest)) = data.split_first() else { return out };
    let token = (sel & 2 != 0).then_some(TOKEN);
    let owned;
    let input: &[u8] = if sel & 1 == 1 {
        let mut v = upgrade_request(sel & 4 != 0);
        v.extend_from_slice(rest);
        owned = v;
        &owned
    } else {
        rest
    };
    let Some(end) = inbound::request_head_end(&input[..input.len().min(HEAD_WINDOW)]) else { return out };
    let Route::WebSocket { url_token } = inbound::route(&inbound::parse_request_head(&input[..end]), token) else {
        return out;
    };
    let wire = Wire { input, pos: 0, gate: end, written: 0 };
    let accept =
        tungstenite::accept_hdr_with_config(wire, |_: &Request, r: Response| Ok(r), Some(inbound::client_ws_config()));
    let Ok(mut ws) = accept else {
        return out;
    };
    out.upgraded = true;
    out.authenticated = match (token, url_token.as_deref()) {
        (None, _) => true,
        (Some(t), Some(u)) => inbound::token_eq(t, u),
        (Some(_), None) => false,
    };
    if token.is_some() && url_token.is_some() && !out.authenticated {
        out.close = Some(1008);
    }
    let mut reads = 0;
    while out.close.is_none() && reads < 512 {
        reads += 1;
        let r = ws.read();
        match &r {
            Ok(tungstenite::Message::Binary(b)) => {
                assert!(b.len() <= MAX_CLIENT_MESSAGE, "{} bytes got through", b.len())
            }
            Ok(tungstenite::Message::Text(t)) => {
                assert!(t.len() <= MAX_CLIENT_MESSAGE, "{} bytes got through", t.len())
            }
            _ => {}
        }
        match inbound::client_input(r) {
            Ok(Some(m)) => {
                out.messages += 1;
                let bytes = protocol::encode(&m).expect("a parsed client message re-encodes");
                assert!(bytes.len() <= MAX_CLIENT_MESSAGE);
                match (&m, out.authenticated) {
                    (Message::Auth { token: t }, false) if inbound::token_eq(TOKEN, t) => out.authenticated = true,
                    (_, false) => out.close = Some(1008),
                    (Message::Auth { .. }, true) => {}
                    (_, true) => out.close = Some(1002),
                }
            }
            Ok(None) => {}
            Err((code, reason)) => {
                assert!(!reason.is_empty());
                out.close = Some(code.into());
            }
        }
    }
    // The server's close: a close frame, then reads until the client is gone (bounded).
    let _ = ws.close(None);
    for _ in 0..16 {
        if ws.read().is_err() {
            break;
        }
    }
    assert!(ws.get_ref().written < 1 << 20, "unbounded output");
    out
}

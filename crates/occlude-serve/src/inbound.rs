//! Everything the server parses from the network, as pure functions: the HTTP request
//! head, the routing and access decision taken from it, the WebSocket limits handed to
//! tungstenite (which parses the frames), and the client's protocol messages.
//!
//! `server.rs` does the socket I/O and calls these; the fuzz targets
//! `fuzz/fuzz_targets/viewer_{http,ws,message}.rs` call the same functions, so what is
//! fuzzed is exactly what the server runs.

use crate::device::{self, DepthFrameMsg, DeviceMessage, PointCloudMsg, MAX_DEVICE_MESSAGE};
use crate::protocol::{self, DecodeError, Message, MAX_CLIENT_MESSAGE};
use occlude_core::{DepthFrame, FusionConfig, Intrinsics, MapConfig, PointCloud, Pose};
use tungstenite::protocol::frame::coding::CloseCode;
use tungstenite::protocol::WebSocketConfig;

/// Largest HTTP request head read, bytes. The server stops reading and answers 431 once
/// it holds more than this without a complete head.
pub const MAX_REQUEST_HEAD: usize = 8 * 1024;

/// A parsed HTTP request head (lossy: invalid UTF-8 becomes U+FFFD, lines without `:`
/// are ignored). Only what the server looks at.
#[derive(Clone, Debug, Default, PartialEq, Eq)]
pub struct RequestHead {
    /// First word of the request line (`GET`, ...).
    pub method: String,
    /// Request target before any `?`.
    pub path: String,
    /// Request target after the first `?` (empty without one).
    pub query: String,
    /// Header fields in order: lower-case trimmed names, trimmed values.
    pub headers: Vec<(String, String)>,
}

impl RequestHead {
    /// The first field called `name` (lower case).
    pub fn header(&self, name: &str) -> Option<&str> {
        self.headers.iter().find(|(k, _)| k == name).map(|(_, v)| v.as_str())
    }
}

/// Where the request head in `buf` ends (just after its `\r\n\r\n`), if `buf` holds one.
pub fn request_head_end(buf: &[u8]) -> Option<usize> {
    buf.windows(4).position(|w| w == b"\r\n\r\n").map(|i| i + 4)
}

/// Parse a request head (`buf[..request_head_end(buf)]`). Never fails: whatever is
/// missing is empty, and [`route`] refuses it.
pub fn parse_request_head(head: &[u8]) -> RequestHead {
    let text = String::from_utf8_lossy(head);
    let mut lines = text.split("\r\n");
    let mut parts = lines.next().unwrap_or("").split(' ');
    let (method, target) = (parts.next().unwrap_or(""), parts.next().unwrap_or(""));
    let headers = lines
        .filter_map(|l| l.split_once(':'))
        .map(|(k, v)| (k.trim().to_ascii_lowercase(), v.trim().to_owned()))
        .collect();
    let (path, query) = target.split_once('?').unwrap_or((target, ""));
    RequestHead { method: method.to_owned(), path: path.to_owned(), query: query.to_owned(), headers }
}

/// What the server does with a request.
#[derive(Clone, Debug, PartialEq, Eq)]
pub enum Route {
    /// Not GET or HEAD: 405.
    MethodNotAllowed,
    /// A page file (200 if it is in the page's files, else 404).
    Page {
        /// URL path.
        path: String,
        /// HEAD: headers only.
        head_only: bool,
    },
    /// `/ws` without `Upgrade: websocket`: 426.
    UpgradeRequired,
    /// No token configured and the `Host` is not a loopback name (DNS rebinding): 403.
    HostNotLoopback,
    /// `Origin` host differs from `Host` and the URL has no valid token: 403.
    CrossOrigin,
    /// `/ingest`: a device connection (WebSocket handshake, then `DeviceHello`).
    Ingest,
    /// Go on with the WebSocket handshake.
    WebSocket {
        /// `?token=` from the URL, if any (checked again, in constant time, before Hello).
        url_token: Option<String>,
    },
}

/// The routing and access decision for a parsed request, for a server with `token`.
pub fn route(req: &RequestHead, token: Option<&str>) -> Route {
    if req.method != "GET" && req.method != "HEAD" {
        return Route::MethodNotAllowed;
    }
    if req.path != "/ws" && req.path != "/ingest" {
        return Route::Page { path: req.path.clone(), head_only: req.method == "HEAD" };
    }
    if !req.header("upgrade").is_some_and(|v| v.eq_ignore_ascii_case("websocket")) {
        return Route::UpgradeRequired;
    }
    if req.path == "/ingest" {
        // Devices always log in with a device token; a browser page of another site
        // has no business streaming, with or without one.
        return match (req.header("origin"), req.header("host")) {
            (Some(o), Some(h)) if !o.split_once("://").map(|(_, x)| x).unwrap_or(o).eq_ignore_ascii_case(h) => {
                Route::CrossOrigin
            }
            _ => Route::Ingest,
        };
    }
    let url_token = query_param(&req.query, "token");
    let url_token_ok = match (token, url_token) {
        (Some(t), Some(given)) => token_eq(t, given),
        _ => false,
    };
    // DNS rebinding: without a token, only loopback host names may reach the stream.
    if token.is_none() && !req.header("host").is_some_and(is_loopback_host) {
        return Route::HostNotLoopback;
    }
    if let (Some(origin), Some(host)) = (req.header("origin"), req.header("host")) {
        let origin_host = origin.split_once("://").map(|(_, h)| h).unwrap_or(origin);
        if !origin_host.eq_ignore_ascii_case(host) && !url_token_ok {
            return Route::CrossOrigin;
        }
    }
    Route::WebSocket { url_token: url_token.map(str::to_owned) }
}

/// The WebSocket limits of a client connection: any frame or message over
/// [`MAX_CLIENT_MESSAGE`] is refused at its header, before its payload is buffered.
pub fn client_ws_config() -> WebSocketConfig {
    WebSocketConfig {
        max_message_size: Some(MAX_CLIENT_MESSAGE),
        max_frame_size: Some(MAX_CLIENT_MESSAGE),
        ..Default::default()
    }
}

/// Decode one binary WebSocket message from a client (at most [`MAX_CLIENT_MESSAGE`]
/// bytes; checked before anything is allocated).
pub fn parse_client_message(bytes: &[u8]) -> Result<Message, DecodeError> {
    protocol::decode(bytes, MAX_CLIENT_MESSAGE)
}

/// Why the server closes a client connection: close code and reason.
pub type CloseReason = (CloseCode, String);

/// What the server makes of one `WebSocket::read` result: `Ok(Some(message))` for a
/// protocol message, `Ok(None)` for nothing to act on (ping, pong, timeout), or the close
/// code and reason: 1002 for a malformed message, 1003 for a text message, 1009 for one
/// over the size limit or a WebSocket protocol violation (bad framing, unmasked client
/// frame, bad UTF-8 in a close reason) as 1002, and 1001 when the connection is gone.
pub fn client_input(read: Result<tungstenite::Message, tungstenite::Error>) -> Result<Option<Message>, CloseReason> {
    ws_input(read, parse_client_message)
}

/// [`client_input`] for a device connection: device-family messages of at most
/// [`MAX_DEVICE_MESSAGE`] bytes (the WebSocket limit is lower until the device logs in).
pub fn device_input(
    read: Result<tungstenite::Message, tungstenite::Error>,
) -> Result<Option<DeviceMessage>, CloseReason> {
    ws_input(read, |b| device::decode(b, MAX_DEVICE_MESSAGE))
}

fn ws_input<T>(
    read: Result<tungstenite::Message, tungstenite::Error>,
    parse: impl FnOnce(&[u8]) -> Result<T, DecodeError>,
) -> Result<Option<T>, CloseReason> {
    match read {
        Ok(tungstenite::Message::Binary(b)) => match parse(&b) {
            Ok(m) => Ok(Some(m)),
            Err(e) => Err((CloseCode::Protocol, format!("bad message: {e}"))),
        },
        Ok(tungstenite::Message::Text(_)) => {
            Err((CloseCode::Unsupported, "text messages are not part of the protocol".into()))
        }
        Ok(_) => Ok(None),
        Err(tungstenite::Error::Io(e))
            if matches!(e.kind(), std::io::ErrorKind::WouldBlock | std::io::ErrorKind::TimedOut) =>
        {
            Ok(None)
        }
        Err(tungstenite::Error::Capacity(e)) => Err((CloseCode::Size, format!("message over the size limit: {e}"))),
        // A stream that just ends is the peer going away (1001); any other broken WebSocket
        // rule is a protocol error (1002).
        Err(tungstenite::Error::Protocol(tungstenite::error::ProtocolError::ResetWithoutClosingHandshake)) => {
            Err((CloseCode::Away, "connection reset without a closing handshake".into()))
        }
        Err(e @ (tungstenite::Error::Protocol(_) | tungstenite::Error::Utf8)) => {
            Err((CloseCode::Protocol, format!("WebSocket protocol error: {e}")))
        }
        Err(e) => Err((CloseCode::Away, format!("{e}"))),
    }
}

/// A device's depth frame as the engine takes it, or why it is refused (1008 before any
/// `Intrinsics`, 1007 for content that does not fit them or the map: wrong size, a pose
/// that is not rigid, samples that do not decompress, an extent the map cannot hold).
/// Checked completely here, so a frame that is queued never fails in the engine.
pub fn depth_frame(
    msg: &DepthFrameMsg,
    intrinsics: Option<Intrinsics>,
    camera_id: u32,
    map: &MapConfig,
    fusion: &FusionConfig,
) -> Result<DepthFrame, CloseReason> {
    let invalid = |what: String| (CloseCode::Invalid, what);
    let k = intrinsics.ok_or((CloseCode::Policy, "a DepthFrame before any Intrinsics".to_owned()))?;
    if (msg.width, msg.height) != (k.width, k.height) {
        return Err(invalid(format!(
            "depth frame {} is {}x{}, the intrinsics say {}x{}",
            msg.frame_id, msg.width, msg.height, k.width, k.height
        )));
    }
    let depth = msg.samples().map_err(|e| invalid(format!("depth frame {}: {e}", msg.frame_id)))?;
    let pose = Pose::from_row_major(&msg.world_from_camera)
        .map_err(|e| invalid(format!("depth frame {}: {e}", msg.frame_id)))?;
    let frame = DepthFrame { intrinsics: k, depth, world_from_camera: pose, timestamp_s: msg.timestamp_s, camera_id };
    frame
        .validate()
        .and_then(|_| occlude_core::fusion::check_frame_extent(map, fusion, &frame))
        .map_err(|e| invalid(format!("depth frame {}: {e}", msg.frame_id)))?;
    Ok(frame)
}

/// A device's point cloud as the engine takes it, or why it is refused (1007).
pub fn point_cloud(msg: &PointCloudMsg, map: &MapConfig, fusion: &FusionConfig) -> Result<PointCloud, CloseReason> {
    let cloud = PointCloud {
        points: msg.points.iter().map(|p| glam::Vec3::from_array(*p)).collect(),
        origin: glam::Vec3::from_array(msg.origin),
        timestamp_s: msg.timestamp_s,
    };
    cloud
        .validate()
        .and_then(|_| occlude_core::fusion::check_cloud_extent(map, fusion, &cloud))
        .map_err(|e| (CloseCode::Invalid, format!("point cloud {}: {e}", msg.frame_id)))?;
    Ok(cloud)
}

/// Token comparison in time that depends only on the length of `expected` (the server's
/// token), never on where `given` first differs or how long it is.
pub fn token_eq(expected: &str, given: &str) -> bool {
    let (e, g) = (expected.as_bytes(), given.as_bytes());
    let mut diff = (e.len() ^ g.len()) as u64 | (((e.len() ^ g.len()) >> 32) as u64);
    for (i, &x) in e.iter().enumerate() {
        // Past the end of `given` compare against 0 (the length differs anyway).
        let y = std::hint::black_box(g.get(i).copied().unwrap_or(0));
        diff |= (x ^ y) as u64;
    }
    std::hint::black_box(diff) == 0
}

/// `127.x.x.x[:port]`, `localhost[:port]` or `[::1][:port]`, nothing else: the port is
/// digits only, and nothing may follow it (a Host value is `host [":" port]`).
pub fn is_loopback_host(host: &str) -> bool {
    let (name_ok, port) = if let Some(rest) = host.strip_prefix('[') {
        let Some((inside, after)) = rest.split_once(']') else { return false };
        (inside.parse::<std::net::Ipv6Addr>().is_ok_and(|ip| ip.is_loopback()), after)
    } else {
        let (name, port) = host.find(':').map_or((host, ""), |i| host.split_at(i));
        let ok = name.eq_ignore_ascii_case("localhost")
            || name.parse::<std::net::Ipv4Addr>().is_ok_and(|ip| ip.is_loopback());
        (ok, port)
    };
    let port_ok = port.is_empty()
        || port.strip_prefix(':').is_some_and(|p| p.len() <= 5 && p.bytes().all(|b| b.is_ascii_digit()));
    name_ok && port_ok
}

/// The value of `name=` in a query string (no percent-decoding: tokens exclude `%`).
pub fn query_param<'a>(query: &'a str, name: &str) -> Option<&'a str> {
    query.split('&').find_map(|kv| kv.strip_prefix(name).and_then(|r| r.strip_prefix('=')))
}

#[cfg(test)]
#[allow(clippy::unwrap_used)]
mod tests {
    use super::*;

    #[test]
    fn query_and_token_helpers() {
        assert_eq!(query_param("a=1&token=xy", "token"), Some("xy"));
        assert_eq!(query_param("tokens=1", "token"), None);
        assert!(token_eq("abc", "abc"));
        assert!(!token_eq("abc", "abd"));
        assert!(!token_eq("abc", "abcd"));
        assert!(!token_eq("abc", "ab"));
        assert!(!token_eq("abc", ""));
        assert!(!token_eq("", "a"));
        assert!(token_eq("", ""));
        assert!(!token_eq("abc\0", "abc"), "a NUL past the end is no match");
        for h in ["127.0.0.1:8765", "localhost:1", "[::1]:9", "127.1.2.3", "LOCALHOST", "[::1]", "localhost:"] {
            assert!(is_loopback_host(h), "{h}");
        }
        // Found by the viewer_http fuzz target: anything after "[::1]" used to pass.
        for h in [
            "evil.example:8765",
            "10.0.0.1:80",
            "[fe80::1]:1",
            "localhost.evil.example",
            "[::1]:8765\r?\nUpgrade: x",
            "[::1]evil.example",
            "localhost:80x",
            "127.0.0.1:80:80",
            "[localhost]:80",
        ] {
            assert!(!is_loopback_host(h), "{h}");
        }
    }

    fn req(text: &str) -> RequestHead {
        let b = text.as_bytes();
        parse_request_head(&b[..request_head_end(b).unwrap()])
    }

    const UPGRADE: &str = "GET /ws?token=T HTTP/1.1\r\nHost: 127.0.0.1:8765\r\nUpgrade: WebSocket\r\n\
        Connection: Upgrade\r\nSec-WebSocket-Key: dGhlIHNhbXBsZSBub25jZQ==\r\nSec-WebSocket-Version: 13\r\n\r\nrest";

    #[test]
    fn request_heads_parse_and_route() {
        assert_eq!(request_head_end(b"GET / HTTP/1.1\r\n\r"), None);
        assert_eq!(request_head_end(UPGRADE.as_bytes()), Some(UPGRADE.len() - 4));
        let r = req(UPGRADE);
        assert_eq!((r.method.as_str(), r.path.as_str(), r.query.as_str()), ("GET", "/ws", "token=T"));
        assert_eq!(r.header("host"), Some("127.0.0.1:8765"));
        assert_eq!(r.header("sec-websocket-version"), Some("13"));
        assert_eq!(route(&r, None), Route::WebSocket { url_token: Some("T".into()) });
        assert_eq!(route(&r, Some("T")), Route::WebSocket { url_token: Some("T".into()) });
        // A wrong URL token is refused later, in constant time, with a close frame.
        assert_eq!(route(&r, Some("U")), Route::WebSocket { url_token: Some("T".into()) });

        let cross =
            UPGRADE.replace("Host: 127.0.0.1:8765\r\n", "Host: 127.0.0.1:8765\r\nOrigin: http://evil.example\r\n");
        assert_eq!(route(&req(&cross), None), Route::CrossOrigin);
        assert_eq!(route(&req(&cross), Some("U")), Route::CrossOrigin);
        assert_eq!(route(&req(&cross), Some("T")), Route::WebSocket { url_token: Some("T".into()) });
        let same = cross.replace("http://evil.example", "http://127.0.0.1:8765");
        assert_eq!(route(&req(&same), None), Route::WebSocket { url_token: Some("T".into()) });
        let rebound = UPGRADE.replace("127.0.0.1:8765", "evil.example:8765");
        assert_eq!(route(&req(&rebound), None), Route::HostNotLoopback);
        assert_eq!(route(&req(&rebound), Some("x")), Route::WebSocket { url_token: Some("T".into()) });
        assert_eq!(route(&req(&UPGRADE.replace("Upgrade: WebSocket", "Upgrade: h2c")), None), Route::UpgradeRequired);
        assert_eq!(route(&req("POST / HTTP/1.1\r\n\r\n"), None), Route::MethodNotAllowed);
        assert_eq!(
            route(&req("HEAD /a.js HTTP/1.1\r\n\r\n"), None),
            Route::Page { path: "/a.js".into(), head_only: true }
        );
        assert_eq!(route(&req("\r\n\r\n"), None), Route::MethodNotAllowed);
        let lossy = req("GET /\u{e9}\u{0} HTTP/1.1\r\nno colon\r\n\r\n");
        assert_eq!((lossy.path.as_str(), lossy.headers.len()), ("/\u{e9}\u{0}", 0));
        assert_eq!(parse_request_head(b"GET /\xff HTTP/1.1\r\n\r\n").path, "/\u{fffd}");
    }

    #[test]
    fn client_input_maps_reads_to_close_codes() {
        let auth = protocol::encode(&Message::Auth { token: "t".into() }).unwrap();
        assert_eq!(parse_client_message(&auth), Ok(Message::Auth { token: "t".into() }));
        assert!(matches!(
            parse_client_message(&vec![0u8; MAX_CLIENT_MESSAGE + 1]),
            Err(DecodeError::TooLarge { limit: MAX_CLIENT_MESSAGE, .. })
        ));
        let code = |r| client_input(r).map_err(|e| e.0);
        assert_eq!(code(Ok(tungstenite::Message::Binary(auth))), Ok(Some(Message::Auth { token: "t".into() })));
        assert_eq!(code(Ok(tungstenite::Message::Binary(b"junk".to_vec()))), Err(CloseCode::Protocol));
        assert_eq!(code(Ok(tungstenite::Message::Text("hi".into()))), Err(CloseCode::Unsupported));
        assert_eq!(code(Ok(tungstenite::Message::Ping(vec![1]))), Ok(None));
        let timeout = std::io::Error::from(std::io::ErrorKind::WouldBlock);
        assert_eq!(code(Err(tungstenite::Error::Io(timeout))), Ok(None));
        let size = tungstenite::error::CapacityError::MessageTooLong { size: 1 << 20, max_size: MAX_CLIENT_MESSAGE };
        assert_eq!(code(Err(tungstenite::Error::Capacity(size))), Err(CloseCode::Size));
        assert_eq!(code(Err(tungstenite::Error::ConnectionClosed)), Err(CloseCode::Away));
        // A framing violation is a protocol error (1002), not the peer going away (1001).
        let framing = tungstenite::error::ProtocolError::UnmaskedFrameFromClient;
        assert_eq!(code(Err(tungstenite::Error::Protocol(framing))), Err(CloseCode::Protocol));
        let reset = tungstenite::error::ProtocolError::ResetWithoutClosingHandshake;
        assert_eq!(code(Err(tungstenite::Error::Protocol(reset))), Err(CloseCode::Away));
        let cfg = client_ws_config();
        assert_eq!((cfg.max_message_size, cfg.max_frame_size), (Some(MAX_CLIENT_MESSAGE), Some(MAX_CLIENT_MESSAGE)));
    }
}

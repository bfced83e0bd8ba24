//! HTTP + WebSocket server on std::net, one thread per connection.
//!
//! - `GET /` and the page's files: from an in-memory copy of the web folder (loaded once
//!   at start; only files found there are served, so no path ever reaches the disk).
//! - `GET /ws` with a WebSocket upgrade: Hello, a full snapshot, then live deltas.
//!
//! Security: loopback by default; any other bind address needs a token of at least
//! [`MIN_TOKEN_LEN`] characters (`occlude serve` generates one). With a token, a client
//! presents it as `?token=` on `/ws` or as an `Auth` first message within the login
//! deadline ([`AUTH_TIMEOUT`] by default), or is closed (1008); failed attempts back off
//! per address. Connection quotas, the thread cap and the back-off are in
//! [`crate::limits`]; timeouts and refusals are counted and logged as a summary line at
//! most every 10 s, never one line per connection. Cross-origin WebSocket requests (an `Origin`
//! whose host is not the `Host` header) are refused unless they carry the token in the
//! URL, so another site open in the browser cannot read the map; without a token the
//! `Host` must be a loopback name (no DNS rebinding). Incoming messages over
//! [`MAX_CLIENT_MESSAGE`](protocol::MAX_CLIENT_MESSAGE) close the connection (1009);
//! request heads over 8 KiB get 431. Everything parsed from the network (request head,
//! routing, client messages) is in [`crate::inbound`], as pure functions.

use crate::device::{DeviceMessage, MAX_DEVICE_MESSAGE};
use crate::hub::{Batch, Extras, Hub};
use crate::inbound::{self, token_eq, CloseReason, Route};
use crate::ingest::{Device, Ingest, Input};
use crate::limits::{Admission, Event, Limits, QuietLog, Refusal, Ticket};
use crate::protocol::{self, Message};
use std::collections::HashMap;
use std::io::{self, Read, Write};
use std::net::{SocketAddr, TcpListener, TcpStream};
use std::path::Path;
use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::Arc;
use std::thread::JoinHandle;
use std::time::{Duration, Instant};
use tungstenite::handshake::server::{Request, Response};
use tungstenite::protocol::frame::coding::CloseCode;
use tungstenite::protocol::CloseFrame;
use tungstenite::WebSocket;

/// Default login deadline: from accept to authenticated (request head, handshake and,
/// without a URL token, the `Auth` message). See [`Limits::login_deadline`].
pub const AUTH_TIMEOUT: Duration = Duration::from_secs(5);
pub use crate::inbound::MAX_REQUEST_HEAD;
/// Default cap on authenticated sessions; more get 503 (see [`Limits`]).
pub const MAX_CONNECTIONS: usize = 64;
/// Shortest token accepted: 32 characters, e.g. 32 hex digits = 128 bits.
pub const MIN_TOKEN_LEN: usize = 32;

/// A fresh token: 128 bits from the operating system's random source, as 32 hex digits.
pub fn generate_token() -> Result<String, ServeError> {
    loop {
        let mut b = [0u8; 16];
        getrandom::getrandom(&mut b).map_err(|e| ServeError::Io(io::Error::other(format!("random source: {e}"))))?;
        let t: String = b.iter().map(|x| format!("{x:02x}")).collect();
        // Almost never fails; keeps generated tokens inside the validation rules.
        if check_token(&t).is_ok() {
            return Ok(t);
        }
    }
}

pub(crate) fn check_token(t: &str) -> Result<(), ServeError> {
    if t.len() < MIN_TOKEN_LEN || t.len() > protocol::MAX_TOKEN_LEN {
        return Err(ServeError::BadToken(
            "must be 32 to 256 characters (128 bits or more; omit --token to have one generated)",
        ));
    }
    if !t.bytes().all(|b| b.is_ascii_graphic() && b != b'&' && b != b'#' && b != b'%') {
        return Err(ServeError::BadToken("use printable ASCII without spaces, '&', '#' or '%'"));
    }
    let mut seen = [false; 256];
    t.bytes().for_each(|b| seen[b as usize] = true);
    if seen.iter().filter(|&&x| x).count() < 8 {
        return Err(ServeError::BadToken("use at least 8 different characters (a random token)"));
    }
    Ok(())
}

/// Server errors.
#[derive(Debug, thiserror::Error)]
pub enum ServeError {
    /// A non-loopback bind address without a token.
    #[error(
        "refusing to bind {0} without a token: it is reachable from other machines. \
         Pass --token (clients then need it), or bind 127.0.0.1 / [::1]"
    )]
    TokenRequired(SocketAddr),
    /// Token unusable.
    #[error("invalid token: {0}")]
    BadToken(&'static str),
    /// A device list entry unusable.
    #[error("invalid device: {0}")]
    BadDevice(String),
    /// Socket error.
    #[error("{0}")]
    Io(#[from] io::Error),
}

/// Static files of the page, by URL path.
#[derive(Debug, Default, Clone)]
pub struct StaticFiles {
    files: HashMap<String, (Vec<u8>, &'static str)>,
}

fn content_type(name: &str) -> &'static str {
    match name.rsplit('.').next().unwrap_or("") {
        "html" => "text/html; charset=utf-8",
        "js" | "mjs" => "text/javascript; charset=utf-8",
        "css" => "text/css; charset=utf-8",
        "json" | "map" => "application/json",
        "png" => "image/png",
        "svg" => "image/svg+xml",
        _ => "application/octet-stream",
    }
}

const FALLBACK_PAGE: &str = "<!doctype html><meta charset=utf-8><title>occlude serve</title>\
<p>The viewer page is not built. Run <code>npm ci &amp;&amp; npm run build</code> in <code>web/</code> \
(or pass <code>--web-dir</code>). The WebSocket stream is at <code>/ws</code>.";

impl StaticFiles {
    /// Load every file under `dir` (recursively, at most 64 MiB in all).
    pub fn load(dir: &Path) -> io::Result<Self> {
        let mut s = StaticFiles::default();
        let mut total = 0usize;
        let mut stack = vec![dir.to_path_buf()];
        while let Some(d) = stack.pop() {
            for entry in std::fs::read_dir(&d)? {
                let p = entry?.path();
                if p.is_dir() {
                    stack.push(p);
                    continue;
                }
                let rel = p.strip_prefix(dir).map_err(io::Error::other)?;
                let url = format!("/{}", rel.to_string_lossy().replace('\\', "/"));
                let bytes = std::fs::read(&p)?;
                total += bytes.len();
                if total > 64 << 20 {
                    return Err(io::Error::other(format!("{} holds more than 64 MiB", dir.display())));
                }
                s.files.insert(url.clone(), (bytes, content_type(&url)));
            }
        }
        Ok(s)
    }
    /// Add one file.
    pub fn insert(&mut self, url: &str, bytes: Vec<u8>) {
        self.files.insert(url.to_owned(), (bytes, content_type(url)));
    }
    /// Whether `index.html` is there.
    pub fn has_page(&self) -> bool {
        self.files.contains_key("/index.html")
    }
    fn get(&self, path: &str) -> Option<(&[u8], &'static str)> {
        let path = if path == "/" { "/index.html" } else { path };
        match self.files.get(path) {
            Some((b, t)) => Some((b, t)),
            None if path == "/index.html" => Some((FALLBACK_PAGE.as_bytes(), "text/html; charset=utf-8")),
            None => None,
        }
    }
}

/// Server settings.
#[derive(Debug, Clone)]
pub struct ServerConfig {
    /// Address to listen on (port 0 picks a free one).
    pub bind: SocketAddr,
    /// Access token; required for non-loopback addresses.
    pub token: Option<String>,
    /// The page.
    pub files: StaticFiles,
}

impl ServerConfig {
    /// Check the bind / token rules.
    pub fn validate(&self) -> Result<(), ServeError> {
        if let Some(t) = &self.token {
            check_token(t)?;
        } else if !self.bind.ip().is_loopback() {
            return Err(ServeError::TokenRequired(self.bind));
        }
        Ok(())
    }
}

/// A running server.
#[derive(Debug)]
pub struct Server {
    addr: SocketAddr,
    stop: Arc<AtomicBool>,
    thread: Option<JoinHandle<()>>,
    shared: Arc<Shared>,
}

/// Connection counts of a running server (see [`Limits`]).
#[derive(Copy, Clone, Debug, Default, PartialEq, Eq)]
pub struct ServerStats {
    /// Connections not yet authenticated (each holds a thread).
    pub pending: usize,
    /// Authenticated sessions (each holds a thread).
    pub sessions: usize,
    /// Most connection threads held at once.
    pub peak_threads: usize,
    /// Connections closed for missing the login deadline or going silent.
    pub timed_out: u64,
    /// Refused at accept for a quota or the thread cap (503).
    pub refused_busy: u64,
    /// Refused at accept while their address backs off (429).
    pub refused_backoff: u64,
    /// Wrong or missing tokens.
    pub failed_logins: u64,
}

/// Write a short refusal without blocking (the socket is fresh, its send buffer empty)
/// and drop the connection.
fn refuse(stream: TcpStream, status: &str, body: &str) {
    let mut stream = stream;
    let _ = stream.set_nonblocking(true);
    let _ = stream.write_all(
        format!(
            "HTTP/1.1 {status}\r\nContent-Type: text/plain\r\nContent-Length: {}\r\nConnection: close\r\n\r\n{body}",
            body.len()
        )
        .as_bytes(),
    );
}

impl Server {
    /// Bind and start accepting connections in a background thread, with the default
    /// [`Limits`].
    pub fn start(config: ServerConfig, hub: Arc<Hub>) -> Result<Server, ServeError> {
        Self::start_with_limits(config, hub, Limits::default())
    }

    /// [`Server::start`] with other quotas and deadlines.
    pub fn start_with_limits(config: ServerConfig, hub: Arc<Hub>, limits: Limits) -> Result<Server, ServeError> {
        Self::start_ingest(config, hub, limits, None)
    }

    /// [`Server::start_with_limits`], also taking device streams at `/ingest` when
    /// `ingest` is given (frames go to its queues; [`crate::ingest::run_ingest`] fuses
    /// them). `map` and `fusion` are the engine's, to refuse frames it could not take.
    pub fn start_ingest(
        config: ServerConfig,
        hub: Arc<Hub>,
        limits: Limits,
        ingest: Option<(Arc<Ingest>, occlude_core::MapConfig, occlude_core::FusionConfig)>,
    ) -> Result<Server, ServeError> {
        config.validate()?;
        let listener = TcpListener::bind(config.bind)?;
        let addr = listener.local_addr()?;
        listener.set_nonblocking(true)?;
        let stop = Arc::new(AtomicBool::new(false));
        let shared = Arc::new(Shared {
            hub,
            token: config.token,
            files: config.files,
            admission: Admission::new(limits),
            log: QuietLog::new(Duration::from_secs(10)),
            ingest,
        });
        let (stop2, shared2) = (stop.clone(), shared.clone());
        let thread = std::thread::Builder::new().name("occlude-serve-accept".into()).spawn(move || {
            let shared = shared2;
            while !stop2.load(Ordering::Relaxed) {
                match listener.accept() {
                    Ok((stream, peer)) => {
                        let ticket = match shared.admission.enter(peer.ip(), Instant::now()) {
                            Ok(t) => t,
                            Err(Refusal::Busy) => {
                                shared.note(Event::RefusedBusy, "");
                                refuse(stream, "503 Service Unavailable", "too many connections\n");
                                continue;
                            }
                            Err(Refusal::BackOff(wait)) => {
                                shared.note(Event::RefusedBackOff, &format!("{} backing off", peer.ip()));
                                let body = format!("too many failed logins; retry in {} s\n", wait.as_secs() + 1);
                                refuse(stream, "429 Too Many Requests", &body);
                                continue;
                            }
                        };
                        let (conn_shared, stop) = (shared.clone(), stop2.clone());
                        let spawned = std::thread::Builder::new().name("occlude-serve-conn".into()).spawn(move || {
                            let shared = conn_shared;
                            let deadline = Instant::now() + shared.admission.limits().login_deadline;
                            let conn = Conn { peer, deadline, ticket };
                            match handle(stream, &shared, &stop, conn) {
                                Ok(()) => {}
                                Err(e) if matches!(e.kind(), io::ErrorKind::WouldBlock | io::ErrorKind::TimedOut) => {
                                    shared.note(Event::TimedOut, "")
                                }
                                Err(e)
                                    if matches!(
                                        e.kind(),
                                        io::ErrorKind::ConnectionReset
                                            | io::ErrorKind::BrokenPipe
                                            | io::ErrorKind::UnexpectedEof
                                    ) => {}
                                Err(e) => shared.note(Event::Error, &format!("{peer}: {e}")),
                            }
                        });
                        if let Err(e) = spawned {
                            // The ticket went down with the closure; the client sees a reset.
                            shared.note(Event::RefusedBusy, &format!("spawning a thread: {e}"));
                        }
                    }
                    Err(e) if e.kind() == io::ErrorKind::WouldBlock => std::thread::sleep(Duration::from_millis(20)),
                    Err(e) => {
                        shared.note(Event::Error, &format!("accept: {e}"));
                        std::thread::sleep(Duration::from_millis(100));
                    }
                }
            }
        })?;
        Ok(Server { addr, stop, thread: Some(thread), shared })
    }

    /// Connection counts so far.
    pub fn stats(&self) -> ServerStats {
        let o = self.shared.admission.snapshot();
        let log = &self.shared.log;
        ServerStats {
            pending: o.pending,
            sessions: o.sessions,
            peak_threads: o.peak_threads,
            timed_out: log.total(Event::TimedOut),
            refused_busy: log.total(Event::RefusedBusy),
            refused_backoff: log.total(Event::RefusedBackOff),
            failed_logins: log.total(Event::LoginFailed),
        }
    }

    /// The bound address.
    pub fn local_addr(&self) -> SocketAddr {
        self.addr
    }

    /// Stop accepting (connections end when the hub closes).
    pub fn stop(&mut self) {
        self.stop.store(true, Ordering::Relaxed);
        if let Some(t) = self.thread.take() {
            let _ = t.join();
            if let Some(line) = self.shared.log.flush() {
                eprintln!("occlude serve: {line}");
            }
        }
    }
}

impl Drop for Server {
    fn drop(&mut self) {
        self.stop();
    }
}

#[derive(Debug)]
struct Shared {
    hub: Arc<Hub>,
    token: Option<String>,
    files: StaticFiles,
    admission: Arc<Admission>,
    log: QuietLog,
    ingest: Option<(Arc<Ingest>, occlude_core::MapConfig, occlude_core::FusionConfig)>,
}

impl Shared {
    fn note(&self, event: Event, detail: &str) {
        if let Some(line) = self.log.note(event, detail, Instant::now()) {
            eprintln!("occlude serve: {line}");
        }
    }
}

/// Where a WebSocket client stands after its request head.
#[derive(Copy, Clone, Debug, PartialEq, Eq)]
enum Login {
    /// No token needed, or the right URL token.
    In,
    /// A wrong URL token: closed with 1008 after the handshake.
    Refused,
    /// Must send `Auth` before the login deadline.
    AuthMessage,
}

/// One connection's place and login deadline.
struct Conn {
    peer: SocketAddr,
    deadline: Instant,
    ticket: Ticket,
}

impl Conn {
    /// Time left to log in; a `TimedOut` error once it is spent.
    fn left(&self) -> io::Result<Duration> {
        let left = self.deadline.saturating_duration_since(Instant::now());
        if left.is_zero() {
            Err(io::Error::new(io::ErrorKind::TimedOut, "login deadline passed"))
        } else {
            Ok(left)
        }
    }
}

/// A stream that first replays bytes already read (the request head) to tungstenite.
#[derive(Debug)]
struct Replay {
    prefix: Vec<u8>,
    pos: usize,
    inner: TcpStream,
}

impl Read for Replay {
    fn read(&mut self, buf: &mut [u8]) -> io::Result<usize> {
        if self.pos < self.prefix.len() {
            let n = buf.len().min(self.prefix.len() - self.pos);
            buf[..n].copy_from_slice(&self.prefix[self.pos..self.pos + n]);
            self.pos += n;
            return Ok(n);
        }
        self.inner.read(buf)
    }
}

impl Write for Replay {
    fn write(&mut self, buf: &[u8]) -> io::Result<usize> {
        self.inner.write(buf)
    }
    fn flush(&mut self) -> io::Result<()> {
        self.inner.flush()
    }
}

fn respond(stream: &mut TcpStream, status: &str, ctype: &str, body: &[u8], head_only: bool) -> io::Result<()> {
    let head = format!(
        "HTTP/1.1 {status}\r\nContent-Type: {ctype}\r\nContent-Length: {}\r\nCache-Control: no-cache\r\n\
         X-Content-Type-Options: nosniff\r\nReferrer-Policy: no-referrer\r\nConnection: close\r\n\r\n",
        body.len()
    );
    stream.write_all(head.as_bytes())?;
    if !head_only {
        stream.write_all(body)?;
    }
    stream.flush()
}

fn handle(mut stream: TcpStream, shared: &Shared, stop: &AtomicBool, mut conn: Conn) -> io::Result<()> {
    stream.set_nonblocking(false)?;
    stream.set_write_timeout(Some(Duration::from_secs(10)))?;
    let _ = stream.set_nodelay(true);
    // Read the request head (bounded).
    let mut head = Vec::with_capacity(1024);
    let mut buf = [0u8; 2048];
    let end = loop {
        if let Some(end) = inbound::request_head_end(&head) {
            break end;
        }
        if head.len() > MAX_REQUEST_HEAD {
            return respond(
                &mut stream,
                "431 Request Header Fields Too Large",
                "text/plain",
                b"request head too large\n",
                false,
            );
        }
        // The whole head must arrive by the login deadline (no slow drip of bytes).
        stream.set_read_timeout(Some(conn.left()?))?;
        let n = stream.read(&mut buf)?;
        if n == 0 {
            return Ok(());
        }
        head.extend_from_slice(&buf[..n]);
    };
    let request = inbound::parse_request_head(&head[..end]);
    let url_token = match inbound::route(&request, shared.token.as_deref()) {
        Route::MethodNotAllowed => {
            return respond(&mut stream, "405 Method Not Allowed", "text/plain", b"GET only\n", false)
        }
        Route::Page { path, head_only } => {
            return match shared.files.get(&path) {
                Some((body, ctype)) => respond(&mut stream, "200 OK", ctype, body, head_only),
                None => respond(&mut stream, "404 Not Found", "text/plain", b"not found\n", head_only),
            }
        }
        Route::UpgradeRequired => {
            return respond(&mut stream, "426 Upgrade Required", "text/plain", b"WebSocket endpoint\n", false)
        }
        Route::HostNotLoopback => {
            return respond(&mut stream, "403 Forbidden", "text/plain", b"Host must be a loopback name\n", false)
        }
        Route::CrossOrigin => {
            // A wrong URL token is one reason for this answer: count it as a failed login,
            // or the 403 would be a guessing oracle without back-off.
            if shared.token.is_some() && inbound::query_param(&request.query, "token").is_some() {
                shared.admission.failed_login(conn.peer.ip(), Instant::now());
                shared.note(Event::LoginFailed, "cross-origin request with a wrong token");
            }
            return respond(&mut stream, "403 Forbidden", "text/plain", b"cross-origin WebSocket refused\n", false);
        }
        Route::Ingest if shared.ingest.is_none() => {
            return respond(
                &mut stream,
                "404 Not Found",
                "text/plain",
                b"ingest is off (occlude serve --ingest)\n",
                false,
            )
        }
        Route::Ingest => {
            let replay = Replay { prefix: head, pos: 0, inner: stream.try_clone()? };
            stream.set_read_timeout(Some(conn.left()?))?;
            let ws = tungstenite::accept_hdr_with_config(
                replay,
                |_: &Request, r: Response| Ok(r),
                Some(inbound::client_ws_config()),
            )
            .map_err(|e| io::Error::other(format!("handshake: {e}")))?;
            let mut client = Client { ws, stream };
            if let Err(reason) = client.run_device(shared, &mut conn, stop) {
                if !matches!(reason.0, CloseCode::Away | CloseCode::Policy | CloseCode::Again) {
                    shared.note(Event::Error, &format!("{} (device): closed ({}): {}", conn.peer, reason.0, reason.1));
                }
                client.close(reason.0, &reason.1);
            }
            return Ok(());
        }
        Route::WebSocket { url_token } => url_token,
    };
    let extras = Extras {
        marks: inbound::query_param(&request.query, "marks") == Some("1"),
        stats: inbound::query_param(&request.query, "stats") == Some("1"),
    };
    // Without a token everyone is let in; a URL token is checked now. A client let in
    // takes a session place before the handshake, so a full server says 503 in plain HTTP.
    let login = match (&shared.token, &url_token) {
        (None, _) => Login::In,
        (Some(expected), Some(given)) if token_eq(expected, given) => {
            shared.admission.logged_in(conn.peer.ip());
            Login::In
        }
        (Some(_), Some(_)) => {
            shared.admission.failed_login(conn.peer.ip(), Instant::now());
            shared.note(Event::LoginFailed, "wrong token");
            Login::Refused
        }
        (Some(_), None) => Login::AuthMessage,
    };
    let authed = login == Login::In;
    if authed && !conn.ticket.promote() {
        shared.note(Event::RefusedBusy, "every session place is taken");
        return respond(&mut stream, "503 Service Unavailable", "text/plain", b"too many connections\n", false);
    }
    let config = inbound::client_ws_config();
    let replay = Replay { prefix: head, pos: 0, inner: stream.try_clone()? };
    stream.set_read_timeout(Some(if authed { Duration::from_secs(10) } else { conn.left()? }))?;
    let ws = tungstenite::accept_hdr_with_config(replay, |_: &Request, r: Response| Ok(r), Some(config))
        .map_err(|e| io::Error::other(format!("handshake: {e}")))?;
    let mut client = Client { ws, stream };
    let result = match login {
        Login::Refused => Err((CloseCode::Policy, "wrong token".into())),
        _ => client.run(shared, &mut conn, authed, extras, stop),
    };
    if let Err(reason) = &result {
        match reason.0 {
            CloseCode::Away => {}
            CloseCode::Policy => {}
            CloseCode::Again => {}
            _ => shared.note(Event::Error, &format!("{}: closed ({}): {}", conn.peer, reason.0, reason.1)),
        }
        client.close(reason.0, &reason.1);
    }
    Ok(())
}

struct Client {
    ws: WebSocket<Replay>,
    stream: TcpStream,
}

fn io_close(e: impl std::fmt::Display) -> CloseReason {
    (CloseCode::Away, format!("{e}"))
}

impl Client {
    fn close(&mut self, code: CloseCode, reason: &str) {
        let mut reason = reason.to_owned();
        reason.truncate(100);
        let _ = self.stream.set_read_timeout(Some(Duration::from_millis(500)));
        let _ = self.ws.close(Some(CloseFrame { code, reason: reason.into() }));
        // Let the close handshake finish (bounded), then drop the socket.
        let t0 = Instant::now();
        while t0.elapsed() < Duration::from_secs(1) {
            if self.ws.read().is_err() {
                break;
            }
        }
    }

    fn send(&mut self, bytes: &[u8]) -> Result<(), CloseReason> {
        self.ws.write(tungstenite::Message::Binary(bytes.to_vec())).map_err(io_close)
    }

    fn send_batch(&mut self, batch: &Batch) -> Result<(), CloseReason> {
        for m in &batch.messages {
            self.send(m)?;
        }
        self.ws.flush().map_err(io_close)
    }

    /// Read what the client sent within `wait`. Ok(Some(msg)) for a protocol message.
    fn poll(&mut self, wait: Duration) -> Result<Option<Message>, CloseReason> {
        self.stream.set_read_timeout(Some(wait.max(Duration::from_millis(1)))).map_err(io_close)?;
        inbound::client_input(self.ws.read())
    }

    /// Hello and a full snapshot; returns the sequence number it is current at.
    fn send_snapshot(&mut self, hub: &Hub) -> Result<u64, CloseReason> {
        self.send(&protocol::encode(&Message::Hello(hub.hello())).map_err(io_close)?)?;
        let snap = hub.snapshot();
        let begin = Message::SnapshotBegin { sectors: snap.sectors, cameras: snap.cameras, seq: snap.seq };
        self.send(&protocol::encode(&begin).map_err(io_close)?)?;
        self.send_batch(&snap)?;
        self.send(&protocol::encode(&Message::SnapshotEnd { seq: snap.seq }).map_err(io_close)?)?;
        self.ws.flush().map_err(io_close)?;
        Ok(snap.seq)
    }

    fn run(
        &mut self,
        shared: &Shared,
        conn: &mut Conn,
        authed: bool,
        extras: Extras,
        stop: &AtomicBool,
    ) -> Result<(), CloseReason> {
        if let (false, Some(expected)) = (authed, &shared.token) {
            let ip = conn.peer.ip();
            loop {
                let Ok(left) = conn.left() else {
                    shared.note(Event::TimedOut, "");
                    return Err((CloseCode::Policy, "token required".into()));
                };
                match self.poll(left) {
                    Ok(Some(Message::Auth { token })) if token_eq(expected, &token) => break,
                    Ok(None) => {}
                    // Gone before logging in: not a guess.
                    Err(e) if e.0 == CloseCode::Away => return Err(e),
                    Ok(Some(_)) | Err(_) => {
                        shared.admission.failed_login(ip, Instant::now());
                        shared.note(Event::LoginFailed, "wrong or missing token");
                        return Err((CloseCode::Policy, "wrong or missing token".into()));
                    }
                }
            }
            shared.admission.logged_in(ip);
            if !conn.ticket.promote() {
                shared.note(Event::RefusedBusy, "every session place is taken");
                return Err((CloseCode::Again, "too many connections".into()));
            }
        }
        let hub = &shared.hub;
        let mut seq = self.send_snapshot(hub)?;
        loop {
            if stop.load(Ordering::Relaxed) {
                return Err((CloseCode::Away, "server stopping".into()));
            }
            // Client messages (pings, close, anything oversize) between updates.
            if let Some(m) = self.poll(Duration::from_millis(5))? {
                if !matches!(m, Message::Auth { .. }) {
                    return Err((CloseCode::Protocol, "unexpected message from client".into()));
                }
            }
            match hub.changes_since_with(seq, Duration::from_millis(50), extras) {
                None => return Err((CloseCode::Away, "server stopping".into())),
                Some(batch) => {
                    seq = batch.seq;
                    if !batch.messages.is_empty() {
                        self.send_batch(&batch)?;
                    }
                }
            }
        }
    }
}

impl Client {
    /// A device connection: `DeviceHello` with a device token by the login deadline
    /// (else 1008), then `DeviceWelcome`, the viewer stream (Hello, snapshot, deltas) and,
    /// in between, the device's frames in and its acks out.
    fn run_device(&mut self, shared: &Shared, conn: &mut Conn, stop: &AtomicBool) -> Result<(), CloseReason> {
        let Some((ingest, map, fusion)) = &shared.ingest else {
            return Err((CloseCode::Policy, "ingest is off".into()));
        };
        let ip = conn.peer.ip();
        let device = loop {
            let Ok(left) = conn.left() else {
                shared.note(Event::TimedOut, "");
                return Err((CloseCode::Policy, "DeviceHello required".into()));
            };
            self.stream.set_read_timeout(Some(left)).map_err(io_close)?;
            match inbound::device_input(self.ws.read()) {
                Ok(Some(DeviceMessage::Hello { token })) => match ingest.find(&token) {
                    Some(d) => break d,
                    None => {
                        shared.admission.failed_login(ip, Instant::now());
                        shared.note(Event::LoginFailed, "wrong device token");
                        return Err((CloseCode::Policy, "wrong device token".into()));
                    }
                },
                Ok(None) => {}
                Err(e) if e.0 == CloseCode::Away => return Err(e),
                // Oversized or malformed: its own code, and a failed login all the same.
                Err(e) => {
                    shared.admission.failed_login(ip, Instant::now());
                    shared.note(Event::LoginFailed, "bad message before DeviceHello");
                    return Err(e);
                }
                Ok(Some(_)) => {
                    shared.admission.failed_login(ip, Instant::now());
                    shared.note(Event::LoginFailed, "no DeviceHello");
                    return Err((CloseCode::Policy, "the first message must be DeviceHello".into()));
                }
            }
        };
        shared.admission.logged_in(ip);
        if !conn.ticket.promote() {
            shared.note(Event::RefusedBusy, "every session place is taken");
            return Err((CloseCode::Again, "too many connections".into()));
        }
        // Logged in: frames may now be as large as a device message.
        self.ws.set_config(|c| {
            c.max_message_size = Some(MAX_DEVICE_MESSAGE);
            c.max_frame_size = Some(MAX_DEVICE_MESSAGE);
        });
        let epoch = device.connect();
        eprintln!(
            "occlude serve: device {} (camera {}) connected from {}",
            device.name(),
            device.camera_id(),
            conn.peer
        );
        let result = self.device_loop(shared, &device, epoch, map, fusion, stop);
        device.disconnect(epoch);
        let why = result.as_ref().err().map(|r| format!(" ({}: {})", r.0, r.1)).unwrap_or_default();
        eprintln!("occlude serve: device {} disconnected{why}", device.name());
        result
    }

    fn device_loop(
        &mut self,
        shared: &Shared,
        device: &Device,
        epoch: u64,
        map: &occlude_core::MapConfig,
        fusion: &occlude_core::FusionConfig,
        stop: &AtomicBool,
    ) -> Result<(), CloseReason> {
        let hub = &shared.hub;
        let welcome = DeviceMessage::Welcome {
            session: hub.hello().session,
            camera_id: device.camera_id(),
            max_message: MAX_DEVICE_MESSAGE as u32,
        };
        self.send(&crate::device::encode(&welcome).map_err(io_close)?)?;
        let mut seq = self.send_snapshot(hub)?;
        loop {
            if stop.load(Ordering::Relaxed) {
                return Err((CloseCode::Away, "server stopping".into()));
            }
            if !device.is_current(epoch) {
                return Err((CloseCode::Library(4000), "replaced by a newer connection of this device".into()));
            }
            // Everything the device sent by now (bounded, so acks and meshes still go out).
            for _ in 0..64 {
                self.stream.set_read_timeout(Some(Duration::from_millis(2))).map_err(io_close)?;
                let Some(m) = inbound::device_input(self.ws.read())? else { break };
                match m {
                    DeviceMessage::Intrinsics(k) => device.set_intrinsics(k),
                    DeviceMessage::Depth(d) => {
                        let bytes = d.data.len();
                        let f = inbound::depth_frame(&d, device.intrinsics(), device.camera_id(), map, fusion)?;
                        device.push(d.frame_id, d.sent_unix_us, Input::Depth(f), bytes);
                    }
                    DeviceMessage::Points(p) => {
                        let bytes = 12 * p.points.len();
                        let c = inbound::point_cloud(&p, map, fusion)?;
                        device.push(p.frame_id, p.sent_unix_us, Input::Points(c), bytes);
                    }
                    _ => return Err((CloseCode::Protocol, "unexpected message from a device".into())),
                }
            }
            for ack in device.take_acks() {
                self.send(&crate::device::encode(&ack).map_err(io_close)?)?;
            }
            match hub.changes_since_with(seq, Duration::from_millis(1), Extras { marks: true, stats: false }) {
                None => return Err((CloseCode::Away, "server stopping".into())),
                Some(batch) => {
                    seq = batch.seq;
                    self.send_batch(&batch)?;
                }
            }
        }
    }
}

#[cfg(test)]
#[allow(clippy::unwrap_used)]
mod tests {
    use super::*;

    #[test]
    fn non_loopback_needs_token() {
        let mut c = ServerConfig { bind: "0.0.0.0:0".parse().unwrap(), token: None, files: StaticFiles::default() };
        assert!(matches!(c.validate(), Err(ServeError::TokenRequired(_))));
        c.bind = "[::]:0".parse().unwrap();
        assert!(matches!(c.validate(), Err(ServeError::TokenRequired(_))));
        c.token = Some("abc".into());
        assert!(matches!(c.validate(), Err(ServeError::BadToken(_))), "under 128 bits");
        c.token = Some("a".repeat(40));
        assert!(matches!(c.validate(), Err(ServeError::BadToken(_))), "one character repeated");
        c.token = Some("0123456789abcdef0123456789abcdef".into());
        assert!(c.validate().is_ok());
        c.token = Some("0123456789abcdef 0123456789abcdef".into());
        assert!(matches!(c.validate(), Err(ServeError::BadToken(_))));
        // Generated tokens: 32 hex digits, fresh every time, always valid.
        let (a, b) = (generate_token().unwrap(), generate_token().unwrap());
        assert_ne!(a, b);
        assert!(a.len() == 32 && a.bytes().all(|x| x.is_ascii_hexdigit()));
        c.token = Some(a);
        assert!(c.validate().is_ok());
        let ok = ServerConfig { bind: "127.0.0.1:0".parse().unwrap(), token: None, files: StaticFiles::default() };
        assert!(ok.validate().is_ok());
        let v6 = ServerConfig { bind: "[::1]:0".parse().unwrap(), ..ok };
        assert!(v6.validate().is_ok());
    }
}

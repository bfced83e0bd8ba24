//! Occlude's network viewer back end: sector mesh events streamed to browsers.
//!
//! - [`protocol`]: the versioned little-endian binary messages (`PROTOCOL.md`).
//! - [`inbound`]: everything parsed from the network (request head, routing, client
//!   messages), as pure functions; fuzzed by `fuzz/fuzz_targets/viewer_*.rs`.
//! - [`limits`]: connection quotas, the thread cap, back-off after failed logins, and
//!   the summary log that replaces one line per refused or timed-out connection.
//! - [`hub`]: the latest version of every sector and camera, shared by all clients,
//!   so a (re)connecting client gets a full snapshot and then live deltas.
//! - [`server`]: HTTP (the page) and WebSocket (`/ws`) on std::net threads, loopback by
//!   default, a token for anything else, bounded message sizes.
//! - [`live`]: a source of depth frames (the CLI's simulated room walk) run through the
//!   engine.
//! - [`ingest`]: devices streaming depth frames to `/ingest`, fused into one engine.

pub mod device;
pub mod hub;
pub mod inbound;
pub mod ingest;
pub mod limits;
pub mod live;
pub mod protocol;
pub mod server;

pub use hub::{Extras, Hub, HubStats};
pub use limits::Limits;
pub use live::{run_live, spawn_live, LiveConfig, LiveStep};
pub use server::{generate_token, ServeError, Server, ServerConfig, ServerStats, StaticFiles};

use std::path::PathBuf;

/// Where the built page is looked for when no folder is given: `$OCCLUDE_WEB_DIR`,
/// `./web/dist`, then the source tree's `web/dist` (as built by `npm run build`).
pub fn default_web_dir() -> Option<PathBuf> {
    let candidates = [
        std::env::var_os("OCCLUDE_WEB_DIR").map(PathBuf::from),
        Some(PathBuf::from("web/dist")),
        Some(PathBuf::from(concat!(env!("CARGO_MANIFEST_DIR"), "/../../web/dist"))),
    ];
    candidates.into_iter().flatten().find(|p| p.join("index.html").is_file())
}

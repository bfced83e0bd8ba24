//! `occlude serve`: the built-in room walk-through run through the engine, its sector
//! meshes streamed over WebSocket to the browser viewer (`web/`); with `--ingest`, the
//! map is fused from the depth frames devices stream to `/ws`'s sibling `/ingest`.

use anyhow::{Context, Result};
use clap::Args;
use occlude_core::{FusionConfig, MapConfig};
use occlude_engine::EngineConfig;
use occlude_serve::ingest::{self, DeviceSpec, Ingest};
use occlude_serve::{default_web_dir, live, Hub, Limits, LiveConfig, LiveStep, Server, ServerConfig, StaticFiles};
use occlude_sim::scenario;
use std::net::SocketAddr;
use std::path::PathBuf;
use std::sync::atomic::AtomicBool;
use std::sync::Arc;

#[derive(Copy, Clone, Debug, PartialEq, Eq, clap::ValueEnum)]
pub enum SceneArg {
    /// The built-in synthetic room (6 × 2.7 × 5 m).
    Room,
}

#[derive(Args, Debug)]
pub struct ServeArgs {
    /// Address to listen on. Anything but loopback needs a token: --token, or one is
    /// generated and printed.
    #[arg(long, default_value = "127.0.0.1:8765")]
    pub bind: SocketAddr,
    /// Access token clients must present (`?token=` on the page URL or the socket): 32 to
    /// 256 printable characters (128 bits or more). Without it a non-loopback server
    /// generates a random 128-bit token and prints the page URL with it.
    #[arg(long)]
    pub token: Option<String>,
    /// Scene to scan.
    #[arg(long, value_enum, default_value_t = SceneArg::Room)]
    pub scene: SceneArg,
    /// Length of the walk-through in seconds (30 stereo frames per second). Range: 0.1 to 3600.
    #[arg(long, value_parser = crate::args::f32_in(0.1, 3600.0), default_value_t = 12.0)]
    pub seconds: f32,
    /// Start the walk again when it ends.
    #[arg(long = "loop")]
    pub looping: bool,
    /// Voxel edge length in metres. Range: 0.001 to 1.
    #[arg(long, value_parser = crate::args::f32_in(0.001, 1.0), default_value_t = 0.03)]
    pub voxel_size: f32,
    /// Render the simulated cameras at 1/K of 640×480. Range: 1 to 16.
    #[arg(long, value_parser = crate::args::int_in(1u32, 16), default_value_t = 2)]
    pub downscale: u32,
    /// Engine tick budget in milliseconds. Range: 0.1 to 1000.
    #[arg(long, value_parser = crate::args::f64_in(0.1, 1000.0), default_value_t = 8.0)]
    pub budget_ms: f64,
    /// Run the walk as fast as the machine renders instead of at 30 Hz.
    #[arg(long)]
    pub fast: bool,
    /// Folder with the built page (default: $OCCLUDE_WEB_DIR, ./web/dist, or the source
    /// tree's web/dist; build it with `npm ci && npm run build` in web/).
    #[arg(long)]
    pub web_dir: Option<PathBuf>,
    /// Stop after serving this many seconds (default: until interrupted). Range: 0 to 1e9.
    #[arg(long, value_parser = crate::args::f64_in(0.0, 1e9))]
    pub exit_after: Option<f64>,
    /// Build the map from what devices stream to ws://HOST:PORT/ingest (see `occlude
    /// stream`) instead of the room walk-through. Needs at least one --device-token.
    #[arg(long)]
    pub ingest: bool,
    /// A device allowed to stream, as NAME=TOKEN (token rules as for --token), or NAME
    /// alone to have a token generated and printed. Repeatable; devices get camera ids
    /// 0, 1, ... in this order.
    #[arg(long = "device-token", value_name = "NAME[=TOKEN]")]
    pub device_tokens: Vec<String>,
    /// Frames queued per device with --ingest; a newer frame replaces the oldest beyond
    /// it (counted as dropped). Range: 1 to 64.
    #[arg(long, value_parser = crate::args::int_in(1usize, 64), default_value_t = ingest::DEFAULT_QUEUE_PER_DEVICE)]
    pub queue_per_device: usize,
    /// With --ingest: depths beyond this many metres are ignored. Range: 0.2 to 100.
    #[arg(long, value_parser = crate::args::f32_in(0.2, 100.0), default_value_t = 5.0)]
    pub max_depth: f32,
}

/// `NAME=TOKEN` or `NAME` (token generated); the generated ones are returned for printing.
fn device_specs(args: &[String]) -> Result<(Vec<DeviceSpec>, Vec<DeviceSpec>)> {
    let (mut all, mut generated) = (Vec::new(), Vec::new());
    for a in args {
        let spec = match a.split_once('=') {
            Some((name, token)) => DeviceSpec { name: name.to_owned(), token: token.to_owned() },
            None => {
                let s = DeviceSpec { name: a.clone(), token: occlude_serve::generate_token()? };
                generated.push(s.clone());
                s
            }
        };
        all.push(spec);
    }
    Ok((all, generated))
}

pub fn run(a: ServeArgs) -> Result<()> {
    let SceneArg::Room = a.scene;
    let live_config = LiveConfig { looping: a.looping, tick_budget_ms: a.budget_ms, realtime: !a.fast };
    let map = MapConfig::with_voxel_size(a.voxel_size);
    let files = match a.web_dir.clone().or_else(default_web_dir) {
        Some(dir) => StaticFiles::load(&dir).with_context(|| format!("loading the page from {}", dir.display()))?,
        None => {
            eprintln!("occlude serve: the viewer page is not built (npm ci && npm run build in web/); serving a stub");
            StaticFiles::default()
        }
    };
    if a.ingest && a.device_tokens.is_empty() {
        anyhow::bail!("--ingest needs at least one --device-token NAME[=TOKEN]");
    }
    if !a.ingest && !a.device_tokens.is_empty() {
        anyhow::bail!("--device-token is for --ingest");
    }
    let sector_size_m = map.voxel_size_m * (map.sector_bricks * occlude_core::keys::BRICK_SIDE) as f32;
    let hub = Arc::new(Hub::new(map.voxel_size_m, sector_size_m, occlude_serve::protocol::DEFAULT_MAX_SECTOR_MESSAGE));
    // A server reachable from other machines always has a token: generate one if needed.
    let (token, generated) = match &a.token {
        Some(t) => (Some(t.clone()), false),
        None if !a.bind.ip().is_loopback() => (Some(occlude_serve::generate_token()?), true),
        None => (None, false),
    };
    let engine_config = EngineConfig {
        map,
        fusion: FusionConfig { max_depth_m: a.max_depth, ..Default::default() },
        ..Default::default()
    };
    let devices = if a.ingest {
        let (specs, generated) = device_specs(&a.device_tokens)?;
        let ing = Arc::new(Ingest::new(&specs, a.queue_per_device)?);
        for s in &generated {
            println!("occlude serve: device {} token {} (generated)", s.name, s.token);
        }
        Some(ing)
    } else {
        None
    };
    let config = ServerConfig { bind: a.bind, token: token.clone(), files };
    let with = devices.as_ref().map(|d| (d.clone(), engine_config.map, engine_config.fusion));
    let mut server = Server::start_ingest(config, hub.clone(), Limits::default(), with)?;
    let addr = server.local_addr();
    let query = match (&token, generated) {
        (Some(t), true) => format!("?token={t}"),
        (Some(_), false) => "?token=<token>".to_owned(),
        (None, _) => String::new(),
    };
    if generated {
        println!("occlude serve: no --token given for a non-loopback address; generated one (in the URL below)");
    }
    println!("occlude serve: http://{addr}/{query}  (WebSocket at ws://{addr}/ws)");
    let stop = Arc::new(AtomicBool::new(false));
    let engine = match &devices {
        Some(d) => {
            let names: Vec<String> = d.stats().iter().map(|s| format!("{} (camera {})", s.name, s.camera_id)).collect();
            println!("occlude serve: ingest at ws://{addr}/ingest for {}", names.join(", "));
            ingest::spawn_ingest(hub.clone(), d.clone(), engine_config, a.budget_ms, stop.clone())?
        }
        None => {
            // The room walk (depth beyond 4 m ignored); each pass draws fresh noise.
            let room = scenario::room_scan(a.seconds, a.downscale, true);
            let seeds_per_pass = 2 * room.path.len() as u64;
            let steps = move |pass: u64| {
                room.steps_seeded(pass * seeds_per_pass).map(|s| LiveStep { t_s: s.t_s, frames: s.into_frames() })
            };
            let fusion = FusionConfig { max_depth_m: 4.0, ..Default::default() };
            let config = EngineConfig { fusion, ..engine_config };
            live::spawn_live(hub.clone(), config, live_config, steps, stop.clone()).context("starting the engine")?
        }
    };
    let exit_after = a.exit_after.map(std::time::Duration::from_secs_f64);
    let watched = watch(engine, exit_after, &stop, || {
        let s = hub.stats();
        println!("occlude serve: walk-through done, {} sectors, {} triangles (still serving)", s.sectors, s.triangles);
    });
    hub.close();
    server.stop();
    watched
}

/// Serve until `exit_after` (or forever), but stop at once with the engine's error if the
/// engine thread fails or panics: a server must not go on serving an empty or stale map
/// and report the failure only at exit. `done` runs once when the walk ends normally. At
/// exit, `stop` is raised and the engine thread joined.
fn watch(
    engine: std::thread::JoinHandle<Result<(), occlude_engine::EngineError>>,
    exit_after: Option<std::time::Duration>,
    stop: &AtomicBool,
    done: impl FnOnce(),
) -> Result<()> {
    let t0 = std::time::Instant::now();
    let mut engine = Some(engine);
    let mut done = Some(done);
    loop {
        if engine.as_ref().is_some_and(|h| h.is_finished()) {
            if let Some(h) = engine.take() {
                match h.join() {
                    Ok(Ok(())) => {
                        if let Some(d) = done.take() {
                            d();
                        }
                    }
                    Ok(Err(e)) => return Err(e).context("the engine failed; stopping the server"),
                    Err(_) => anyhow::bail!("the engine thread panicked; stopping the server"),
                }
            }
        }
        if exit_after.is_some_and(|d| t0.elapsed() >= d) {
            break;
        }
        std::thread::sleep(std::time::Duration::from_millis(50));
    }
    // At exit: stop the engine, then report a failure it had meanwhile.
    stop.store(true, std::sync::atomic::Ordering::Relaxed);
    match engine.map(|h| h.join()) {
        None | Some(Ok(Ok(()))) => Ok(()),
        Some(Ok(Err(e))) => Err(e).context("engine"),
        Some(Err(_)) => anyhow::bail!("the engine thread panicked"),
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use std::time::Duration;

    fn spawn(
        r: Result<(), occlude_engine::EngineError>,
    ) -> std::thread::JoinHandle<Result<(), occlude_engine::EngineError>> {
        std::thread::spawn(move || r)
    }

    /// Issue 17 item 7: an engine failure used to show only at exit (after serving an
    /// empty map for as long as --exit-after said). It must end the server at once.
    #[test]
    fn engine_errors_and_panics_stop_the_server_at_once() {
        let err = occlude_engine::EngineError::InvalidConfig("voxel size".into());
        let stop = AtomicBool::new(false);
        let r = watch(spawn(Err(err)), Some(Duration::from_secs(3600)), &stop, || panic!("not done"));
        let msg = format!("{:#}", r.unwrap_err());
        assert!(msg.contains("engine failed") && msg.contains("voxel size"), "{msg}");
        let r = watch(std::thread::spawn(|| panic!("boom")), Some(Duration::from_secs(3600)), &stop, || {});
        assert!(format!("{:#}", r.unwrap_err()).contains("panicked"));
        // (Before the fix each call served the whole hour: the test hung.)
    }

    #[test]
    fn a_finished_walk_keeps_serving_until_exit_after() {
        let mut called = 0;
        let stop = AtomicBool::new(false);
        watch(spawn(Ok(())), Some(Duration::from_millis(200)), &stop, || called += 1).unwrap();
        assert_eq!(called, 1);
    }

    #[test]
    fn exit_after_stops_a_running_engine() {
        // A looping walk runs until told to stop: exit must raise `stop`, not wait for it.
        let stop = Arc::new(AtomicBool::new(false));
        let s2 = stop.clone();
        let engine = std::thread::spawn(move || {
            while !s2.load(std::sync::atomic::Ordering::Relaxed) {
                std::thread::sleep(Duration::from_millis(1));
            }
            Ok(())
        });
        let mut called = 0;
        watch(engine, Some(Duration::from_millis(100)), &stop, || called += 1).unwrap();
        assert_eq!(called, 0, "the walk never finished on its own");
    }
}

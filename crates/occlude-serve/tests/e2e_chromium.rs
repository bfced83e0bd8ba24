//! End to end: the room walk-through served on 127.0.0.1 (a free port), Debian's headless
//! Chromium loads the page (three.js from web/dist), and the screenshot must show mesh.
//!
//! The server is the `occlude serve` binary when `OCCLUDE_BIN` names it (CI), else the
//! same library calls in-process. Skips with a message when Chromium or the built page
//! is missing, unless `OCCLUDE_REQUIRE_CHROMIUM=1` (CI), where that fails instead.
//! A control run against an empty map checks that the pixel test does fail without mesh.
#![allow(clippy::unwrap_used)]

use occlude_core::{FusionConfig, MapConfig};
use occlude_engine::EngineConfig;
use occlude_serve::{default_web_dir, run_live, Hub, LiveConfig, LiveStep, Server, ServerConfig, StaticFiles};
use occlude_sim::scenario::room_scan;
use std::io::{BufRead, BufReader};
use std::path::{Path, PathBuf};
use std::process::{Child, Command, Stdio};
use std::sync::atomic::AtomicBool;
use std::sync::Arc;
use std::time::{Duration, Instant};

const WIDTH: u32 = 800;
const HEIGHT: u32 = 600;
/// Background of the page (#16181d).
const BACKGROUND: [u8; 3] = [0x16, 0x18, 0x1d];
/// The status panel's corner, left out of the count.
const HUD: (u32, u32) = (320, 100);
/// Share of the view that must be mesh.
const MIN_MESH_SHARE: f64 = 0.05;

fn required() -> bool {
    std::env::var("OCCLUDE_REQUIRE_CHROMIUM").is_ok_and(|v| v == "1")
}

fn skip_or_fail(why: &str) {
    if required() {
        panic!("{why} (OCCLUDE_REQUIRE_CHROMIUM=1)");
    }
    eprintln!("SKIPPED e2e_chromium: {why}");
}

fn find_chromium() -> Option<PathBuf> {
    if let Some(p) = std::env::var_os("OCCLUDE_CHROMIUM") {
        return Some(PathBuf::from(p));
    }
    let path = std::env::var_os("PATH")?;
    for dir in std::env::split_paths(&path) {
        for name in ["chromium", "chromium-browser"] {
            let p = dir.join(name);
            if p.is_file() {
                return Some(p);
            }
        }
    }
    None
}

struct KillOnDrop(Child);
impl Drop for KillOnDrop {
    fn drop(&mut self) {
        let _ = self.0.kill();
        let _ = self.0.wait();
    }
}

fn screenshot(chromium: &Path, url: &str, out: &Path, budget_ms: u32) {
    let profile = tempdir(&format!("profile-{budget_ms}"));
    let _ = std::fs::remove_file(out);
    let mut cmd = Command::new(chromium);
    cmd.args([
        "--headless",
        "--no-sandbox",
        "--disable-gpu",
        "--use-angle=swiftshader",
        "--enable-unsafe-swiftshader",
        "--disable-quic",
        "--no-first-run",
        "--disable-background-networking",
        "--disable-component-update",
        "--disable-sync",
        "--disable-extensions",
        "--hide-scrollbars",
    ]);
    cmd.arg(format!("--user-data-dir={}", profile.display()))
        .arg(format!("--window-size={WIDTH},{HEIGHT}"))
        .arg(format!("--virtual-time-budget={budget_ms}"))
        .arg(format!("--screenshot={}", out.display()))
        .arg(url)
        .stdin(Stdio::null())
        .stdout(Stdio::null())
        .stderr(Stdio::piped());
    let child = cmd.spawn().expect("starting chromium");
    let mut child = KillOnDrop(child);
    let t0 = Instant::now();
    loop {
        if let Some(status) = child.0.try_wait().expect("waiting for chromium") {
            let mut err = String::new();
            if let Some(mut e) = child.0.stderr.take() {
                let _ = std::io::Read::read_to_string(&mut e, &mut err);
            }
            assert!(out.is_file(), "chromium ({status}) wrote no screenshot; stderr:\n{err}");
            break;
        }
        // Hang guard, not a speed check: a wedged browser must not stall CI.
        if t0.elapsed() > Duration::from_secs(120) {
            panic!("chromium did not finish within the 120 s hang guard");
        }
        std::thread::sleep(Duration::from_millis(100));
    }
    let _ = std::fs::remove_dir_all(&profile);
}

fn tempdir(name: &str) -> PathBuf {
    let d = std::env::temp_dir().join(format!("occlude-e2e-{}-{name}", std::process::id()));
    let _ = std::fs::remove_dir_all(&d);
    std::fs::create_dir_all(&d).expect("temp dir");
    d
}

/// Share of non-background pixels outside the status panel.
fn mesh_share(png_path: &Path) -> f64 {
    let decoder = png::Decoder::new(std::fs::File::open(png_path).expect("open png"));
    let mut reader = decoder.read_info().expect("png header");
    let mut buf = vec![0u8; reader.output_buffer_size()];
    let info = reader.next_frame(&mut buf).expect("png data");
    let channels = match info.color_type {
        png::ColorType::Rgb => 3,
        png::ColorType::Rgba => 4,
        other => panic!("unexpected PNG colour type {other:?}"),
    };
    assert_eq!(info.bit_depth, png::BitDepth::Eight);
    let (w, h) = (info.width, info.height);
    let (mut mesh, mut total) = (0u64, 0u64);
    for y in 0..h {
        for x in 0..w {
            if x < HUD.0 && y < HUD.1 {
                continue;
            }
            let i = (y as usize * w as usize + x as usize) * channels;
            let d: i32 = (0..3).map(|c| (buf[i + c] as i32 - BACKGROUND[c] as i32).abs()).sum();
            total += 1;
            if d > 60 {
                mesh += 1;
            }
        }
    }
    mesh as f64 / total.max(1) as f64
}

/// Start the server: the binary if OCCLUDE_BIN is set, else in-process. Returns its URL.
enum Running {
    Binary { _child: KillOnDrop },
    InProcess { _server: Server, _hub: Arc<Hub> },
}

fn start_room() -> (Running, String) {
    if let Some(bin) = std::env::var_os("OCCLUDE_BIN") {
        let child = Command::new(bin)
            .args(["serve", "--bind", "127.0.0.1:0", "--seconds", "5", "--fast", "--exit-after", "600"])
            .stdout(Stdio::piped())
            .stderr(Stdio::inherit())
            .spawn()
            .expect("starting occlude serve");
        let mut child = KillOnDrop(child);
        let stdout = child.0.stdout.take().expect("stdout");
        let mut url = None;
        for line in BufReader::new(stdout).lines() {
            let line = line.expect("reading occlude serve output");
            eprintln!("{line}");
            if let Some(rest) = line.strip_prefix("occlude serve: http://") {
                url = rest.split_whitespace().next().map(|u| format!("http://{u}"));
            }
            if line.contains("walk-through done") {
                break;
            }
        }
        let url = url.expect("occlude serve printed no URL");
        assert!(url.starts_with("http://127.0.0.1:"), "{url}");
        return (Running::Binary { _child: child }, url);
    }
    let dir = default_web_dir().expect("web/dist");
    // What `occlude serve --seconds 5 --fast` runs.
    let map = MapConfig::with_voxel_size(0.03);
    let hub = Arc::new(Hub::new(map.voxel_size_m, map.voxel_size_m * (map.sector_bricks * 8) as f32, 8 << 20));
    let server = Server::start(
        ServerConfig {
            bind: "127.0.0.1:0".parse().expect("addr"),
            token: None,
            files: StaticFiles::load(&dir).expect("loading web/dist"),
        },
        hub.clone(),
    )
    .expect("server");
    let engine =
        EngineConfig { map, fusion: FusionConfig { max_depth_m: 4.0, ..Default::default() }, ..Default::default() };
    let room = room_scan(5.0, 2, true);
    let steps = |_| room.steps().map(|s| LiveStep { t_s: s.t_s, frames: s.into_frames() });
    let config = LiveConfig { realtime: false, ..Default::default() };
    run_live(&hub, engine, config, steps, &AtomicBool::new(false)).expect("room walk-through");
    let s = hub.stats();
    eprintln!("room served: {} sectors, {} triangles", s.sectors, s.triangles);
    assert!(s.sectors > 10 && s.triangles > 10_000, "{s:?}");
    let url = format!("http://{}/", server.local_addr());
    (Running::InProcess { _server: server, _hub: hub }, url)
}

#[test]
fn chromium_renders_streamed_room_mesh() {
    let Some(chromium) = find_chromium() else {
        return skip_or_fail("chromium not found (apt-get install chromium)");
    };
    if default_web_dir().is_none() {
        return skip_or_fail("web/dist not built (npm ci && npm run build in web/)");
    }
    let out_dir = std::env::var_os("OCCLUDE_E2E_OUT").map(PathBuf::from).unwrap_or_else(|| tempdir("shots"));
    std::fs::create_dir_all(&out_dir).expect("screenshot folder");

    // Control: the same page with an empty map must not pass the pixel test.
    {
        let hub = Arc::new(Hub::new(0.03, 1.92, 8 << 20));
        let files = StaticFiles::load(&default_web_dir().expect("web/dist")).expect("loading web/dist");
        let server =
            Server::start(ServerConfig { bind: "127.0.0.1:0".parse().expect("addr"), token: None, files }, hub)
                .expect("server");
        let shot = out_dir.join("empty.png");
        screenshot(&chromium, &format!("http://{}/?frusta=off", server.local_addr()), &shot, 4000);
        let share = mesh_share(&shot);
        eprintln!("empty map: {:.1} % non-background", share * 100.0);
        assert!(share < MIN_MESH_SHARE / 5.0, "empty map shows {:.1} % non-background pixels", share * 100.0);
    }

    let (running, url) = start_room();
    let shot = out_dir.join("room.png");
    let mut share = 0.0;
    for budget in [8000, 15000, 30000] {
        screenshot(&chromium, &url, &shot, budget);
        share = mesh_share(&shot);
        eprintln!("room ({url}, budget {budget} ms): {:.1} % mesh pixels, {}", share * 100.0, shot.display());
        if share >= MIN_MESH_SHARE {
            break;
        }
    }
    drop(running);
    assert!(
        share >= MIN_MESH_SHARE,
        "the page shows {:.1} % mesh pixels (need {:.0} %); screenshot {}",
        share * 100.0,
        MIN_MESH_SHARE * 100.0,
        shot.display()
    );
}

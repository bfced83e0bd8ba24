//! Crash-safety harness (issue 9, part 4): a child process saves the map over and over,
//! or evicts and spills sectors to the disk store over and over, while this driver kills
//! it with SIGKILL after a random delay; after every kill the driver checks that the
//! previous map file loads and matches its recorded digest, and that every evicted
//! sector the child had committed to disk is still in the store, bit-exact.
//!
//! ```text
//! cargo run --release -p occlude-engine --example crash_harness -- --seconds 45 --seed 7
//! crash_harness child save|evict DIR SEED     # what the driver runs (killed at random)
//! ```
//!
//! Journal: before each save (or spill) the child durably writes `intent.json` (what the
//! file or store will hold once the operation completes), after it `committed.json`. A
//! kill can land anywhere, so after a kill the map file must equal `committed` or, when
//! the kill fell between the rename and the journal write, `intent`; the store must hold
//! every committed sector the next operation did not legitimately take back into RAM.
//!
//! Scope: SIGKILL tests process death (the kernel keeps written pages); power loss also
//! relies on the `fsync`s in `persist` and redb's commits, which this harness cannot cut.

#![allow(clippy::unwrap_used, dead_code)]

use glam::{Mat3, Quat, Vec3};
use occlude_core::keys::SectorKey;
use occlude_core::{FusionConfig, MapConfig, Pose};
use occlude_engine::{codec, Aabb, CameraView, Engine, EngineConfig};
use occlude_sim::scene::ShapeScene;
use occlude_sim::sensor::DepthCamera;
use std::collections::BTreeMap;
use std::path::{Path, PathBuf};
use std::process::Command;
use std::time::{Duration, Instant};

/// What the child does until it is killed.
#[derive(Copy, Clone, Debug, PartialEq, Eq)]
pub enum Mode {
    /// Fuse a frame, save the whole map atomically, repeat.
    Save,
    /// Fuse a frame, evict every sector, spill them all to the redb store, repeat.
    Evict,
}

impl Mode {
    pub fn name(self) -> &'static str {
        match self {
            Mode::Save => "save",
            Mode::Evict => "evict",
        }
    }
    pub fn parse(s: &str) -> Option<Mode> {
        match s {
            "save" => Some(Mode::Save),
            "evict" => Some(Mode::Evict),
            _ => None,
        }
    }
}

/// The journal record written around every save / spill.
#[derive(Clone, Debug, Default, PartialEq, serde::Serialize, serde::Deserialize)]
pub struct Journal {
    /// Operation number within this child.
    pub op: u64,
    /// Engine content digest (save mode).
    pub digest: u64,
    /// Sectors on disk with the CRC of their raw content (evict mode).
    pub sectors: BTreeMap<String, u32>,
    /// Sectors the operation took back into RAM before writing (evict mode): a kill may
    /// legitimately leave them absent from the store, since their data was in RAM.
    pub touched: Vec<String>,
}

fn key_name(k: SectorKey) -> String {
    format!("{},{},{}", k.0.x, k.0.y, k.0.z)
}

struct Rng(u64);
impl Rng {
    fn next(&mut self) -> u64 {
        self.0 = self.0.wrapping_mul(6_364_136_223_846_793_005).wrapping_add(1_442_695_040_888_963_407);
        let x = self.0;
        (x ^ (x >> 33)).wrapping_mul(0xff51_afd7_ed55_8ccd) ^ (x >> 29)
    }
    fn unit(&mut self) -> f32 {
        (self.next() >> 40) as f32 / (1u64 << 24) as f32
    }
}

fn config(dir: &Path) -> EngineConfig {
    EngineConfig {
        map: MapConfig { voxel_size_m: 0.04, sector_bricks: 2 },
        fusion: FusionConfig { max_depth_m: 4.0, ..Default::default() },
        active_range_m: 6.0,
        // Every evicted sector spills to disk at once.
        ram_cache_bytes: 0,
        store_path: Some(dir.join("store.redb")),
        // No range-driven moves: sectors come back only when a frame looks at them, so
        // the child knows before each tick which stored sectors it may take back.
        max_residency_moves_per_tick: 0,
        ..Default::default()
    }
}

fn random_pose(rng: &mut Rng) -> Pose {
    let eye = Vec3::new(-2.0 + 4.0 * rng.unit(), 0.8 + 1.2 * rng.unit(), -1.5 + 3.0 * rng.unit());
    let yaw = rng.unit() * std::f32::consts::TAU;
    let pitch = -0.6 + 0.8 * rng.unit();
    let q = Quat::from_rotation_y(yaw) * Quat::from_rotation_x(pitch);
    Pose { rotation: Mat3::from_quat(q), translation: eye }
}

/// Write a small file durably and atomically (temp file, fsync, rename, fsync folder).
fn write_durable(path: &Path, bytes: &[u8]) {
    use std::io::Write;
    let tmp = path.with_extension("part");
    let mut f = std::fs::File::create(&tmp).unwrap();
    f.write_all(bytes).unwrap();
    f.sync_all().unwrap();
    drop(f);
    std::fs::rename(&tmp, path).unwrap();
    if let Some(d) = path.parent() {
        if let Ok(d) = std::fs::File::open(d) {
            let _ = d.sync_all();
        }
    }
}

fn read_journal(path: &Path) -> Option<Journal> {
    let b = std::fs::read(path).ok()?;
    Some(serde_json::from_slice(&b).expect("journal files are written atomically and must parse"))
}

/// The child: loops until killed. Never returns.
pub fn run_child(mode: Mode, dir: &Path, seed: u64) -> ! {
    let scene = ShapeScene::room();
    let cam = DepthCamera { intrinsics: DepthCamera::kinect().intrinsics.downscaled(8), ..DepthCamera::kinect() };
    let mut rng = Rng(seed ^ 0x9e37_79b9_7f4a_7c15);
    let cfg = config(dir);
    let map = dir.join("map.occl");
    let mut engine = match mode {
        // Continue from the previous map: the map file grows across kills, and every start
        // is one more load of a file that survived a kill.
        Mode::Save if map.exists() => Engine::load_cpu(&map, cfg.clone()).unwrap(),
        _ => {
            // Evict mode starts a fresh store (the driver verified the old one).
            let _ = std::fs::remove_file(dir.join("store.redb"));
            let _ = std::fs::remove_file(dir.join("intent.json"));
            let _ = std::fs::remove_file(dir.join("committed.json"));
            let _ = std::fs::remove_file(dir.join("touched.json"));
            Engine::cpu(cfg.clone()).unwrap()
        }
    };
    println!("child {} ready", mode.name());
    let mut op = 0u64;
    loop {
        op += 1;
        let pose = random_pose(&mut rng);
        let frame = cam.capture(&scene, pose, op as f64 / 30.0, 0, seed.wrapping_add(op)).0;
        // Evict mode: before the tick, journal the stored sectors this frame may restore
        // (a superset: every cold sector its frustum, 100 m deep, touches).
        let mut touched = Vec::new();
        if mode == Mode::Evict {
            let fr = CameraView { camera_id: 0, intrinsics: cam.intrinsics, pose, far_m: 100.0 }.frustum();
            touched = engine
                .cold_sectors()
                .into_iter()
                .filter(|k| fr.intersects(&Aabb::of_sector(*k, &cfg.map)))
                .map(key_name)
                .collect();
            let j = Journal { op, touched: touched.clone(), ..Default::default() };
            write_durable(&dir.join("touched.json"), &serde_json::to_vec(&j).unwrap());
        }
        engine.submit(frame).unwrap();
        engine.tick(f64::INFINITY);
        match mode {
            Mode::Save => {
                let digest = engine.content_digest().unwrap();
                let j = Journal { op, digest, ..Default::default() };
                write_durable(&dir.join("intent.json"), &serde_json::to_vec(&j).unwrap());
                engine.save(&map).unwrap();
                write_durable(&dir.join("committed.json"), &serde_json::to_vec(&j).unwrap());
            }
            Mode::Evict => {
                for k in engine.resident_sectors() {
                    engine.evict_sector(k);
                }
                let mut sectors = BTreeMap::new();
                for k in engine.cold_sectors() {
                    let v = engine.sector_voxels(k).unwrap().unwrap();
                    sectors.insert(key_name(k), codec::raw_crc(&v));
                }
                let j = Journal { op, digest: 0, sectors, touched };
                write_durable(&dir.join("intent.json"), &serde_json::to_vec(&j).unwrap());
                engine.spill_all().unwrap();
                write_durable(&dir.join("committed.json"), &serde_json::to_vec(&j).unwrap());
            }
        }
    }
}

/// What one verification found.
#[derive(Copy, Clone, Debug, Default)]
pub struct Verified {
    /// A committed save or spill existed to check.
    pub had_commit: bool,
    /// The file / store held the state of the operation that was in flight (the kill
    /// fell between its completion and the journal write).
    pub matched_intent: bool,
    /// A `.tmp` file of an interrupted save was left behind.
    pub interrupted_save: bool,
    /// Sectors checked bit-exact in the store.
    pub sectors_checked: usize,
}

/// Check the child's directory after a kill.
pub fn verify(mode: Mode, dir: &Path) -> Result<Verified, String> {
    let committed = read_journal(&dir.join("committed.json"));
    let intent = read_journal(&dir.join("intent.json"));
    let mut v = Verified { had_commit: committed.is_some(), ..Default::default() };
    let Some(committed) = committed else { return Ok(v) };
    match mode {
        Mode::Save => {
            let map = dir.join("map.occl");
            // Temp files are `map.occl.<pid>-<n>.tmp` (one per save; see occlude_core::atomic).
            v.interrupted_save = std::fs::read_dir(dir).is_ok_and(|mut es| {
                es.any(|e| {
                    e.ok()
                        .and_then(|e| e.file_name().into_string().ok())
                        .is_some_and(|n| n.starts_with("map.occl.") && n.ends_with(".tmp"))
                })
            });
            let e = Engine::load_cpu(&map, config(dir)).map_err(|e| format!("previous map does not load: {e}"))?;
            let d = e.content_digest().map_err(|e| e.to_string())?;
            if d == committed.digest {
            } else if intent.as_ref().is_some_and(|i| i.digest == d) {
                v.matched_intent = true;
            } else {
                return Err(format!(
                    "map digest {d:#x} matches neither the committed save ({:#x}) nor the one in flight",
                    committed.digest
                ));
            }
        }
        Mode::Evict => {
            let db = redb::Database::open(dir.join("store.redb")).map_err(|e| format!("store does not open: {e}"))?;
            let table: redb::TableDefinition<u64, &[u8]> = redb::TableDefinition::new("sectors");
            let r = db.begin_read().map_err(|e| e.to_string())?;
            let t = r.open_table(table).map_err(|e| e.to_string())?;
            let mut found = BTreeMap::new();
            use redb::ReadableTable;
            for item in t.iter().map_err(|e| e.to_string())? {
                let (k, blob) = item.map_err(|e| e.to_string())?;
                let data =
                    codec::decode(blob.value()).map_err(|e| format!("stored sector {} is damaged: {e}", k.value()))?;
                found.insert(key_name(data.key), codec::raw_crc(&data));
            }
            let intent = intent.unwrap_or_default();
            let touched = read_journal(&dir.join("touched.json")).unwrap_or_default();
            // The operation after the last commit had started: the sectors it journaled
            // as possibly restored may be gone from the store (their data was in RAM).
            let in_flight = touched.op > committed.op;
            for (k, crc) in &found {
                let ok = committed.sectors.get(k) == Some(crc) || intent.sectors.get(k) == Some(crc);
                if !ok {
                    return Err(format!("stored sector {k} holds content no journal recorded"));
                }
            }
            for (k, crc) in &committed.sectors {
                if in_flight && touched.touched.contains(k) {
                    continue;
                }
                match found.get(k) {
                    Some(c) if c == crc => v.sectors_checked += 1,
                    Some(c) if in_flight && intent.sectors.get(k) == Some(c) => {
                        v.matched_intent = true;
                        v.sectors_checked += 1;
                    }
                    Some(_) => return Err(format!("evicted sector {k} changed on disk")),
                    None => return Err(format!("evicted sector {k} is missing from the store")),
                }
            }
            if !in_flight && found.len() != committed.sectors.len() {
                return Err(format!("store holds {} sectors, journal {}", found.len(), committed.sectors.len()));
            }
        }
    }
    Ok(v)
}

/// Totals of a harness run.
#[derive(Clone, Debug, Default)]
pub struct Summary {
    pub kills: [usize; 2],
    pub verified_commits: [usize; 2],
    pub matched_intent: [usize; 2],
    pub interrupted_saves: usize,
    pub sectors_checked: usize,
    pub failures: Vec<String>,
    pub seconds: f64,
}

/// Kill children at random delays, alternating modes, until `seconds` or `iterations`.
/// `spawn(mode, dir, seed)` builds the child command.
pub fn drive(
    spawn: &dyn Fn(Mode, &Path, u64) -> Command,
    root: &Path,
    seconds: f64,
    iterations: usize,
    seed: u64,
) -> Summary {
    let mut rng = Rng(seed);
    let mut s = Summary::default();
    let t0 = Instant::now();
    let dirs = [root.join("save"), root.join("evict")];
    for d in &dirs {
        std::fs::create_dir_all(d).unwrap();
    }
    let mut it = 0;
    while it < iterations && t0.elapsed().as_secs_f64() < seconds {
        let (mi, mode) = if it % 2 == 0 { (0, Mode::Save) } else { (1, Mode::Evict) };
        let dir = &dirs[mi];
        let mut cmd = spawn(mode, dir, seed.wrapping_add(it as u64));
        cmd.stdout(std::process::Stdio::null());
        let mut child = cmd.spawn().unwrap();
        // Random delay: most kills land mid-loop (inside a save, a spill or a commit).
        let delay_ms = 150 + rng.next() % 1200;
        std::thread::sleep(Duration::from_millis(delay_ms));
        let _ = child.kill();
        let status = child.wait().unwrap();
        if status.success() {
            s.failures.push(format!("{} child exited by itself: {status}", mode.name()));
        }
        s.kills[mi] += 1;
        match verify(mode, dir) {
            Ok(v) => {
                s.verified_commits[mi] += v.had_commit as usize;
                s.matched_intent[mi] += v.matched_intent as usize;
                s.interrupted_saves += v.interrupted_save as usize;
                s.sectors_checked += v.sectors_checked;
            }
            Err(e) => s.failures.push(format!("kill {it} ({} mode, after {delay_ms} ms): {e}", mode.name())),
        }
        it += 1;
    }
    s.seconds = t0.elapsed().as_secs_f64();
    s
}

pub fn print_summary(s: &Summary) {
    println!(
        "crash harness: {:.1} s, {} kills during save ({} with a committed save verified, {} matched the save in flight, {} left an interrupted .tmp), {} kills during eviction/spill ({} verified, {} matched the spill in flight), {} evicted sectors checked bit-exact, {} failures",
        s.seconds,
        s.kills[0],
        s.verified_commits[0],
        s.matched_intent[0],
        s.interrupted_saves,
        s.kills[1],
        s.verified_commits[1],
        s.matched_intent[1],
        s.sectors_checked,
        s.failures.len()
    );
    for f in &s.failures {
        println!("  FAILURE: {f}");
    }
}

fn main() {
    let args: Vec<String> = std::env::args().skip(1).collect();
    if args.first().map(String::as_str) == Some("child") {
        let mode = Mode::parse(&args[1]).expect("mode: save or evict");
        run_child(mode, Path::new(&args[2]), args[3].parse().unwrap());
    }
    let (mut seconds, mut iterations, mut seed, mut dir) = (45.0, usize::MAX, 1u64, None::<PathBuf>);
    let mut it = args.iter();
    while let Some(k) = it.next() {
        let v = it.next().unwrap_or_else(|| panic!("{k} needs a value"));
        match k.as_str() {
            "--seconds" => seconds = v.parse().unwrap(),
            "--iterations" => iterations = v.parse().unwrap(),
            "--seed" => seed = v.parse().unwrap(),
            "--dir" => dir = Some(PathBuf::from(v)),
            _ => panic!("unknown argument {k} (--seconds S --iterations N --seed X --dir D)"),
        }
    }
    let tmp = tempfile::tempdir().unwrap();
    let root = dir.unwrap_or_else(|| tmp.path().to_path_buf());
    let exe = std::env::current_exe().unwrap();
    let spawn = |mode: Mode, dir: &Path, seed: u64| {
        let mut c = Command::new(&exe);
        c.arg("child").arg(mode.name()).arg(dir).arg(seed.to_string());
        c
    };
    let s = drive(&spawn, &root, seconds, iterations, seed);
    print_summary(&s);
    if !s.failures.is_empty() || s.verified_commits.iter().sum::<usize>() == 0 {
        std::process::exit(1);
    }
}

//! `occlude bench`: named, versioned benchmark scenarios written as JSON, optionally run
//! side by side with Open3D 0.20 (`bench/open3d_baseline.py`) on the same frames, plus
//! scaling sweeps and an HTML report with SVG plots.

use crate::plot::{line_plot, Frame, Series};
use crate::report::{open_backend, progress, BackendArg};
use anyhow::{bail, Context, Result};
use clap::{Args, ValueEnum};
use glam::Vec3;
use occlude_core::stats::{percentiles, Percentiles};
use occlude_core::{DepthData, DepthFrame, FusionConfig, MapConfig, MemoryReport, Pose, Reconstruction};
use occlude_sim::datasets::{replica_poses, write_depth_png, write_replica_cam_params, Dataset, DatasetFormat};
use occlude_sim::eval::{evaluate, Coverage, MeshScene, SurfaceMetrics};
use occlude_sim::mesh_io::TriMesh;
use occlude_sim::scenario;
use occlude_sim::scene::ShapeScene;
use occlude_sim::sensor::{DepthCamera, NoiseModel, RaySensor};
use occlude_sim::trajectory::orbit;
use serde::Serialize;
use std::collections::BTreeMap;
use std::path::{Path, PathBuf};
use std::process::Command;
use std::time::Instant;

/// Scenario version: bump when a scenario's definition changes, so old JSON is not
/// compared with new. 2: Replica views rendered with the renders' pixel centres (the
/// principal point moved half a pixel), Open3D given intrinsics in its own convention and a
/// mesh weight threshold that keeps the same voxels as ours.
const SUITE_VERSION: u32 = 2;

#[derive(Copy, Clone, Debug, PartialEq, Eq, PartialOrd, Ord, ValueEnum)]
pub enum Scenario {
    /// 7-Scenes RedKitchen, first 50 frames, 1 cm voxels.
    #[value(name = "7scenes-1cm")]
    SevenScenes1cm,
    /// 7-Scenes RedKitchen, first 50 frames, 2 cm voxels.
    #[value(name = "7scenes-2cm")]
    SevenScenes2cm,
    /// Replica office0: 100 noise-free 1200×680 renders of the shared mesh, 1 cm.
    #[value(name = "replica-1cm")]
    Replica1cm,
    /// The same renders at 2 cm.
    #[value(name = "replica-2cm")]
    Replica2cm,
    /// The demo's stereo walk through the synthetic room, 2 cm, Kinect noise.
    DemoWalk,
    /// Ray sensor point clouds at 10⁴–10⁷ rays per second (30 Hz), 2 cm.
    Rays,
    /// Fusion and meshing time and memory against voxel size (7-Scenes).
    SweepVoxelSize,
    /// Against image resolution (7-Scenes at 1, 1/2, 1/4 size, 1 cm).
    SweepResolution,
    /// Against number of cameras (synthetic room, 1–4 cameras, 2 cm).
    SweepCameras,
    /// Meshing against sector size (7-Scenes, 2 cm).
    SweepSectorSize,
    /// Per-frame cost and memory as the map grows (7-Scenes, all 300 frames, 2 cm).
    SweepMapSize,
    /// The shared-map server on loopback: two devices stream 7-Scenes at 30 Hz, 2 cm; a
    /// viewer times frame send → mesh event (p50 / p95 / max).
    IngestLatency,
}

impl Scenario {
    fn name(self) -> String {
        self.to_possible_value().map(|v| v.get_name().to_string()).unwrap_or_default()
    }
}

#[derive(Args, Debug)]
pub struct BenchArgs {
    /// Scenarios to run (repeatable); default: all.
    #[arg(long = "scenario", value_enum)]
    pub scenarios: Vec<Scenario>,
    /// Folder for the JSON results (`suite.json`).
    #[arg(long, default_value = "bench-results")]
    pub out: PathBuf,
    /// Also write an HTML report with plots into this folder.
    #[arg(long)]
    pub report: Option<PathBuf>,
    /// Run Open3D 0.20's CPU VoxelBlockGrid on the same frames (needs `pip install -r
    /// bench/requirements.txt`) and report ratios.
    #[arg(long)]
    pub open3d: bool,
    /// Fewer frames and views: a smoke run in seconds, not minutes.
    #[arg(long)]
    pub quick: bool,
    /// Backend to measure.
    #[arg(long, value_enum, default_value_t = BackendArg::Cpu)]
    pub backend: BackendArg,
    /// The shared data folder (7-Scenes, Replica).
    #[arg(long, default_value = "../shared/data")]
    pub data: PathBuf,
}

/// One measured run of a scenario.
#[derive(Debug, Serialize, Default)]
pub struct Measured {
    pub frames: usize,
    pub voxel_size_m: f32,
    pub timings_ms: BTreeMap<String, Percentiles>,
    pub memory_bytes: MemoryReport,
    pub bricks: usize,
    pub triangles: usize,
    pub surface_area_m2: f64,
    pub voxel_bytes_per_m2: f64,
    #[serde(skip_serializing_if = "Option::is_none")]
    pub surface: Option<SurfaceMetrics>,
}

/// Open3D's figures for the same frames, and the ratios.
#[derive(Debug, Serialize, Default)]
pub struct Open3dSide {
    pub fusion_p50_ms: f64,
    pub voxel_bytes_per_m2: f64,
    pub surface_area_m2: f64,
    #[serde(skip_serializing_if = "Option::is_none")]
    pub surface: Option<SurfaceMetrics>,
    /// Open3D time ÷ Occlude time (> 1: Occlude faster).
    pub fusion_speedup: f64,
    /// Open3D bytes per m² ÷ Occlude's (> 1: Occlude smaller).
    pub memory_ratio: f64,
}

#[derive(Debug, Serialize)]
pub struct ScenarioResult {
    pub scenario: String,
    pub version: u32,
    pub description: String,
    #[serde(skip_serializing_if = "Option::is_none")]
    pub measured: Option<Measured>,
    #[serde(skip_serializing_if = "Option::is_none")]
    pub open3d: Option<Open3dSide>,
    /// Sweeps: named series of (x, y) points.
    #[serde(skip_serializing_if = "BTreeMap::is_empty")]
    pub series: BTreeMap<String, Vec<(f64, f64)>>,
    #[serde(skip_serializing_if = "Option::is_none")]
    pub latency: Option<crate::bench_ingest::IngestLatency>,
    pub wall_s: f64,
}

#[derive(Debug, Serialize)]
pub struct Suite {
    pub suite_version: u32,
    pub date: String,
    pub machine: String,
    pub threads: usize,
    pub backend: String,
    pub git_commit: String,
    pub quick: bool,
    /// 1-minute load average at the start and the end of the run: above the thread count
    /// the machine was shared, so read ratios from the same run, not absolute times.
    pub load_average: [f64; 2],
    pub results: Vec<ScenarioResult>,
}

fn load_average() -> f64 {
    std::fs::read_to_string("/proc/loadavg")
        .ok()
        .and_then(|s| s.split_whitespace().next().and_then(|v| v.parse().ok()))
        .unwrap_or(f64::NAN)
}

fn shell(cmd: &str, args: &[&str]) -> String {
    Command::new(cmd)
        .args(args)
        .output()
        .ok()
        .map(|o| String::from_utf8_lossy(&o.stdout).trim().to_string())
        .unwrap_or_default()
}

fn machine() -> String {
    let cpu = std::fs::read_to_string("/proc/cpuinfo")
        .ok()
        .and_then(|s| {
            s.lines()
                .find(|l| l.starts_with("model name"))
                .map(|l| l.split(':').nth(1).unwrap_or("").trim().to_string())
        })
        .unwrap_or_else(|| std::env::consts::ARCH.to_string());
    let mem_gib = std::fs::read_to_string("/proc/meminfo")
        .ok()
        .and_then(|s| s.lines().next().and_then(|l| l.split_whitespace().nth(1)).and_then(|k| k.parse::<f64>().ok()))
        .map(|kb| kb / 1024.0 / 1024.0)
        .unwrap_or(0.0);
    format!(
        "{cpu}, {} cores, {mem_gib:.0} GiB, {}",
        std::thread::available_parallelism().map_or(1, |n| n.get()),
        std::env::consts::OS
    )
}

fn measured(recon: &Reconstruction, surface: Option<SurfaceMetrics>) -> Result<Measured> {
    let mesh = recon.mesh();
    let area = mesh.area_m2();
    let mem = recon.memory();
    Ok(Measured {
        frames: recon.frames(),
        voxel_size_m: recon.map_config().voxel_size_m,
        timings_ms: recon.all_times().summary().into_iter().collect(),
        memory_bytes: mem,
        bricks: recon.brick_count(),
        triangles: mesh.triangle_count(),
        surface_area_m2: area,
        voxel_bytes_per_m2: if area > 0.0 { mem.live_voxels_bytes as f64 / area } else { 0.0 },
        surface,
    })
}

fn fuse(
    b: BackendArg,
    frames: &[DepthFrame],
    map: MapConfig,
    fusion: FusionConfig,
    mesh_every: usize,
) -> Result<Reconstruction> {
    let mut recon = open_backend(b, map, fusion)?;
    for (i, f) in frames.iter().enumerate() {
        match recon.integrate(f) {
            Ok(_) | Err(occlude_core::Error::NoValidDepth { .. }) => {}
            Err(e) => return Err(e.into()),
        }
        if mesh_every > 0 && (i + 1) % mesh_every == 0 {
            recon.update_mesh()?;
        }
    }
    recon.update_mesh()?;
    Ok(recon)
}

fn fusion_cfg(max_depth_m: f32) -> FusionConfig {
    FusionConfig { max_depth_m, ..Default::default() }
}

/// Open3D's `extract_triangle_mesh(weight_threshold)` keeps voxels with weight *above* the
/// threshold, ours those with weight ≥ `min_weight_for_mesh`. Its weights count
/// observations, so min − 0.5 meshes the same voxels (a threshold equal to our minimum
/// would ask Open3D for one observation more).
fn open3d_weight_threshold(cfg: &FusionConfig) -> String {
    (cfg.min_weight_for_mesh - 0.5).to_string()
}

/// Nearest-neighbour downscale of a depth frame (every `f`-th pixel).
fn downscale(frame: &DepthFrame, f: u32) -> DepthFrame {
    let k = frame.intrinsics;
    let small = k.downscaled(f);
    let mut data = Vec::with_capacity(small.pixels());
    for v in 0..small.height {
        for u in 0..small.width {
            data.push(frame.depth.metres(((v * f) * k.width + u * f) as usize));
        }
    }
    DepthFrame { intrinsics: small, depth: DepthData::F32(data), ..frame.clone() }
}

struct Ctx<'a> {
    args: &'a BenchArgs,
    seven: Option<Vec<DepthFrame>>,
    replica: Option<(Vec<DepthFrame>, Coverage, MeshScene, PathBuf)>,
}

impl Ctx<'_> {
    fn seven_scenes(&mut self, n: usize) -> Result<&[DepthFrame]> {
        let have = self.seven.as_ref().map_or(0, Vec::len);
        if have < n {
            let dir = self.args.data.join("7scenes-redkitchen");
            let ds = Dataset::open(DatasetFormat::SevenScenes, &dir)
                .with_context(|| format!("7-Scenes data at {} (use --data)", dir.display()))?;
            let n = n.min(ds.frames.len());
            let pb = progress(n as u64, "loading");
            let mut frames = Vec::with_capacity(n);
            for i in 0..n {
                frames.push(ds.load_frame(i)?);
                pb.inc(1);
            }
            pb.finish_and_clear();
            self.seven = Some(frames);
        }
        let frames = self.seven.as_deref().unwrap_or(&[]);
        Ok(&frames[..n.min(frames.len())])
    }

    /// Render (once) the Replica views, quantised exactly like the PNGs Open3D reads.
    fn replica(&mut self) -> Result<&(Vec<DepthFrame>, Coverage, MeshScene, PathBuf)> {
        if self.replica.is_none() {
            let root = self.args.data.join("replica-office0");
            let (k, poses) = replica_poses(&root)?;
            let (views, ds) = if self.args.quick { (20, 2) } else { (100, 1) };
            let k = k.downscaled(ds);
            let gt = MeshScene::new(TriMesh::load(&root.join("office0_mesh.ply"))?);
            let cam = DepthCamera { intrinsics: k, noise: NoiseModel::None, max_range_m: 10.0 };
            let mut coverage = Coverage::new(&gt, 200_000, 7);
            let dir = self.args.out.join("replica_renders");
            let results = dir.join("scene").join("results");
            if self.args.open3d {
                std::fs::create_dir_all(&results)?;
            }
            let scale = 6553.5f32;
            let mut traj = String::new();
            let mut frames = Vec::new();
            let pb = progress(views as u64, "rendering");
            for (i, pose) in poses.iter().step_by(20).take(views).enumerate() {
                let clean = cam.render_clean(&gt, pose);
                let data: Vec<u16> = clean.iter().map(|&d| (d * scale).round().clamp(0.0, 65535.0) as u16).collect();
                let metres: Vec<f32> = data.iter().map(|&v| v as f32 / scale).collect();
                coverage.observe(&k, pose, &metres, 5.0, 0.01);
                if self.args.open3d {
                    write_depth_png(&results.join(format!("depth{i:06}.png")), k.width, k.height, &data)?;
                    let m = pose.to_mat4().transpose().to_cols_array();
                    traj.push_str(&m.iter().map(|v| format!("{v:.9e}")).collect::<Vec<_>>().join(" "));
                    traj.push('\n');
                }
                frames.push(DepthFrame {
                    intrinsics: k,
                    depth: DepthData::U16 { data, scale_m: 1.0 / scale },
                    world_from_camera: *pose,
                    timestamp_s: i as f64 / 30.0,
                    camera_id: 0,
                });
                pb.inc(1);
            }
            pb.finish_and_clear();
            if self.args.open3d {
                std::fs::write(dir.join("scene").join("traj.txt"), traj)?;
                // The renders use integer pixel centres (like all our intrinsics); the file
                // states them in the Replica convention, which Open3D's integration shares.
                write_replica_cam_params(&dir.join("cam_params.json"), &k, scale)?;
            }
            self.replica = Some((frames, coverage, gt, dir));
        }
        self.replica.as_ref().context("replica renders")
    }
}

fn open3d(args: &[String]) -> Result<serde_json::Value> {
    let script = Path::new(env!("CARGO_MANIFEST_DIR")).join("../../bench/open3d_baseline.py");
    let status =
        Command::new("python3").arg(&script).args(args).status().context("running python3 bench/open3d_baseline.py")?;
    if !status.success() {
        bail!("Open3D baseline failed ({status}); install it with `pip install -r bench/requirements.txt`");
    }
    let json_path = args.iter().skip_while(|a| *a != "--out-json").nth(1).context("--out-json")?;
    Ok(serde_json::from_str(&std::fs::read_to_string(json_path)?)?)
}

fn o3d_side(json: &serde_json::Value, ours: &Measured, surface: Option<SurfaceMetrics>) -> Open3dSide {
    let p50 = json["timing_ms"]["per_frame_all"]["p50"].as_f64().unwrap_or(f64::NAN);
    let bpm = json["memory"]["bytes_per_m2_active"].as_f64().unwrap_or(f64::NAN);
    let ours_p50 = ours.timings_ms.get("fusion").map_or(f64::NAN, |p| p.p50);
    Open3dSide {
        fusion_p50_ms: p50,
        voxel_bytes_per_m2: bpm,
        surface_area_m2: json["mesh"]["surface_area_m2"].as_f64().unwrap_or(f64::NAN),
        surface,
        fusion_speedup: p50 / ours_p50,
        memory_ratio: bpm / ours.voxel_bytes_per_m2,
    }
}

fn run_scenario(ctx: &mut Ctx, s: Scenario) -> Result<ScenarioResult> {
    let t0 = Instant::now();
    let args = ctx.args;
    let be = args.backend;
    let q = args.quick;
    let out = args.out.clone();
    let mut r = ScenarioResult {
        scenario: s.name(),
        version: SUITE_VERSION,
        description: String::new(),
        measured: None,
        open3d: None,
        series: BTreeMap::new(),
        latency: None,
        wall_s: 0.0,
    };
    match s {
        Scenario::SevenScenes1cm | Scenario::SevenScenes2cm => {
            let voxel = if s == Scenario::SevenScenes1cm { 0.01 } else { 0.02 };
            let n = if q { 10 } else { 50 };
            r.description = format!("7-Scenes RedKitchen frames 0–{}, 640×480, {:.0} cm voxels, truncation 4 voxels, mesh after every frame", n - 1, voxel * 100.0);
            let frames = ctx.seven_scenes(n)?.to_vec();
            let cfg = fusion_cfg(5.0);
            let recon = fuse(be, &frames, MapConfig::with_voxel_size(voxel), cfg, 1)?;
            let m = measured(&recon, None)?;
            if ctx.args.open3d {
                let json = out.join(format!("open3d_{}.json", s.name()));
                let v = open3d(&[
                    "fuse-7scenes".into(),
                    "--input".into(),
                    ctx.args.data.join("7scenes-redkitchen").display().to_string(),
                    "--voxel-size".into(),
                    voxel.to_string(),
                    "--trunc-m".into(),
                    (4.0 * voxel).to_string(),
                    "--frames".into(),
                    n.to_string(),
                    "--weight-threshold".into(),
                    open3d_weight_threshold(&cfg),
                    "--block-count".into(),
                    "20000".into(),
                    "--out-json".into(),
                    json.display().to_string(),
                ])?;
                r.open3d = Some(o3d_side(&v, &m, None));
            }
            r.measured = Some(m);
        }
        Scenario::Replica1cm | Scenario::Replica2cm => {
            let voxel = if s == Scenario::Replica1cm { 0.01 } else { 0.02 };
            let (frames, coverage, gt, dir) = ctx.replica()?;
            r.description = format!(
                "Replica office0: {} noise-free {}×{} renders of the shared mesh (every 20th traj.txt pose), {:.0} cm voxels; accuracy/completeness at threshold = voxel",
                frames.len(),
                frames[0].intrinsics.width,
                frames[0].intrinsics.height,
                voxel * 100.0
            );
            let cfg = fusion_cfg(10.0);
            let recon = fuse(be, frames, MapConfig::with_voxel_size(voxel), cfg, 10)?;
            let surface = evaluate(&recon.mesh(), gt, coverage, voxel);
            let m = measured(&recon, Some(surface))?;
            if args.open3d {
                let json = out.join(format!("open3d_{}.json", s.name()));
                let mesh_path = out.join(format!("open3d_{}.ply", s.name()));
                let v = open3d(&[
                    "fuse-replica".into(),
                    "--input".into(),
                    dir.display().to_string(),
                    "--voxel-size".into(),
                    voxel.to_string(),
                    "--trunc-m".into(),
                    (4.0 * voxel).to_string(),
                    "--weight-threshold".into(),
                    open3d_weight_threshold(&cfg),
                    "--block-count".into(),
                    "20000".into(),
                    "--out-mesh".into(),
                    mesh_path.display().to_string(),
                    "--out-json".into(),
                    json.display().to_string(),
                ])?;
                let theirs = TriMesh::load(&mesh_path)?;
                let theirs = occlude_core::Mesh {
                    colours: Vec::new(),
                    normals: vec![Vec3::Z; theirs.positions.len()],
                    indices: theirs.triangles.iter().flatten().copied().collect(),
                    positions: theirs.positions,
                };
                let their_surface = evaluate(&theirs, gt, coverage, voxel);
                r.open3d = Some(o3d_side(&v, &m, Some(their_surface)));
            }
            r.measured = Some(m);
        }
        Scenario::DemoWalk => {
            let secs = if q { 1.0 } else { 4.0 };
            r.description = format!("synthetic room, stereo rig 2×640×480 at 30 Hz, Kinect noise, {secs} s walk, 2 cm, mesh after every stereo pair");
            let scene = ShapeScene::room();
            let walk = scenario::RigWalk::new(
                std::sync::Arc::new(scene.clone()),
                scenario::kinect(1, true),
                scenario::room_centre_walk(secs),
            );
            let mut recon = open_backend(be, MapConfig::with_voxel_size(0.02), fusion_cfg(4.0))?;
            let mut coverage = Coverage::new(&scene, 100_000, 7);
            for step in walk.steps() {
                for shot in step.shots {
                    recon.integrate(&shot.frame)?;
                    coverage.observe(&walk.camera.intrinsics, &shot.pose, &shot.clean, 4.0, 0.01);
                }
                recon.update_mesh()?;
            }
            let surface = evaluate(&recon.mesh(), &scene, &coverage, 0.02);
            r.measured = Some(measured(&recon, Some(surface))?);
        }
        Scenario::Rays => {
            r.description = "ray sensor (random rays through a 640×480 view) in the synthetic room, 30 clouds per second for 1 s, 2 cm; x = rays per second".into();
            let scene = ShapeScene::room();
            let rates: &[f32] = if q { &[1e4, 1e5, 1e6] } else { &[1e4, 1e5, 1e6, 1e7] };
            let (mut per_cloud, mut throughput) = (Vec::new(), Vec::new());
            for &rate in rates {
                let sensor = RaySensor { camera: DepthCamera::kinect(), rays_per_second: rate, rate_hz: 30.0 };
                let mut recon = open_backend(be, MapConfig::with_voxel_size(0.02), fusion_cfg(5.0))?;
                let mut times = Vec::new();
                for (i, tp) in orbit(Vec3::new(0.0, 0.8, 0.0), 1.5, 1.6, 30, 30.0, 0.25).iter().enumerate() {
                    let cloud = sensor.capture(&scene, &tp.pose, tp.t_s, i as u64);
                    let st = recon.integrate_points(&cloud)?;
                    times.push(st.allocate_ms + st.integrate_ms);
                }
                let p = percentiles(&times);
                per_cloud.push((rate as f64, p.p50));
                throughput.push((rate as f64, (rate as f64 / 30.0) / (p.p50 / 1e3)));
            }
            r.series.insert("integrate_ms_per_cloud_p50".into(), per_cloud);
            r.series.insert("rays_integrated_per_second".into(), throughput);
        }
        Scenario::SweepVoxelSize => {
            let n = if q { 5 } else { 20 };
            r.description = format!("7-Scenes frames 0–{}: x = voxel size in mm", n - 1);
            let frames = ctx.seven_scenes(n)?.to_vec();
            let voxels: &[f32] = if q { &[0.01, 0.02, 0.04] } else { &[0.005, 0.01, 0.02, 0.04] };
            for &v in voxels {
                let recon = fuse(be, &frames, MapConfig::with_voxel_size(v), fusion_cfg(5.0), 1)?;
                let m = measured(&recon, None)?;
                let x = (v as f64 * 1e4).round() / 10.0;
                push(&mut r, "fusion_ms_p50", x, m.timings_ms["fusion"].p50);
                push(&mut r, "meshing_ms_p50", x, m.timings_ms["meshing"].p50);
                push(&mut r, "voxel_mib", x, m.memory_bytes.live_voxels_bytes as f64 / 1048576.0);
                push(&mut r, "voxel_bytes_per_m2", x, m.voxel_bytes_per_m2);
            }
        }
        Scenario::SweepResolution => {
            let n = if q { 5 } else { 20 };
            r.description =
                format!("7-Scenes frames 0–{}, 1 cm: x = image width in pixels (nearest-neighbour downscale)", n - 1);
            let frames = ctx.seven_scenes(n)?.to_vec();
            for f in [4u32, 2, 1] {
                let small: Vec<DepthFrame> = frames.iter().map(|fr| downscale(fr, f)).collect();
                let recon = fuse(be, &small, MapConfig::with_voxel_size(0.01), fusion_cfg(5.0), 1)?;
                let m = measured(&recon, None)?;
                let x = (640 / f) as f64;
                push(&mut r, "fusion_ms_p50", x, m.timings_ms["fusion"].p50);
                push(&mut r, "meshing_ms_p50", x, m.timings_ms["meshing"].p50);
            }
        }
        Scenario::SweepCameras => {
            let steps = if q { 5 } else { 20 };
            r.description = format!("synthetic room, {steps} time steps, 2 cm: x = cameras (spread around the room, 640×480 each); y per time step");
            let scene = ShapeScene::room();
            let cam = DepthCamera::kinect();
            for n in 1..=4usize {
                let mut recon = open_backend(be, MapConfig::with_voxel_size(0.02), fusion_cfg(5.0))?;
                let mut step_ms = Vec::new();
                let mut mesh_ms = Vec::new();
                for t in 0..steps {
                    let mut ms = 0.0;
                    for c in 0..n {
                        let a = std::f32::consts::TAU * (c as f32 / n as f32) + 0.02 * t as f32;
                        let eye = Vec3::new(2.0 * a.cos(), 1.6, 1.7 * a.sin());
                        let pose = Pose::look_at(eye, Vec3::new(-eye.x, 0.4, -eye.z), Vec3::Y);
                        let (f, _) = cam.capture(&scene, pose, t as f64 / 30.0, c as u32, (t * 8 + c) as u64);
                        let st = recon.integrate(&f)?;
                        ms += st.allocate_ms + st.integrate_ms;
                    }
                    step_ms.push(ms);
                    mesh_ms.push(recon.update_mesh()?.ms);
                }
                push(&mut r, "fusion_ms_per_step_p50", n as f64, percentiles(&step_ms).p50);
                push(&mut r, "meshing_ms_per_step_p50", n as f64, percentiles(&mesh_ms).p50);
            }
        }
        Scenario::SweepSectorSize => {
            let n = if q { 10 } else { 50 };
            r.description = format!("7-Scenes frames 0–{}, 2 cm: x = sector edge in bricks", n - 1);
            let frames = ctx.seven_scenes(n)?.to_vec();
            for sb in [2, 4, 8, 16] {
                let recon = fuse(be, &frames, MapConfig { voxel_size_m: 0.02, sector_bricks: sb }, fusion_cfg(5.0), 1)?;
                let m = measured(&recon, None)?;
                push(&mut r, "meshing_ms_p50", sb as f64, m.timings_ms["meshing"].p50);
                push(&mut r, "sectors", sb as f64, recon.sector_keys().len() as f64);
            }
        }
        Scenario::IngestLatency => {
            let l = crate::bench_ingest::run(&args.data, q)?;
            r.description = format!(
                "occlude serve --ingest in-process on loopback: {} devices stream {} 7-Scenes frames each at {} Hz, {} cm; latency = device send → mesh event at a viewer",
                l.devices, l.frames_per_device, l.fps, l.voxel_size_m * 100.0
            );
            r.latency = Some(l);
        }
        Scenario::SweepMapSize => {
            let n = if q { 60 } else { 300 };
            r.description =
                format!("7-Scenes frames 0–{}, 2 cm, mesh after every frame: x = frames fused so far", n - 1);
            let frames = ctx.seven_scenes(n)?.to_vec();
            let mut recon = open_backend(be, MapConfig::with_voxel_size(0.02), fusion_cfg(5.0))?;
            for (i, f) in frames.iter().enumerate() {
                let st = recon.integrate(f)?;
                let up = recon.update_mesh()?;
                let x = (i + 1) as f64;
                push(&mut r, "fusion_ms", x, st.allocate_ms + st.integrate_ms);
                push(&mut r, "meshing_ms", x, up.ms);
                let mem = recon.memory();
                push(&mut r, "voxel_mib", x, mem.live_voxels_bytes as f64 / 1048576.0);
                push(&mut r, "mesh_mib", x, mem.mesh_bytes as f64 / 1048576.0);
            }
        }
    }
    r.wall_s = t0.elapsed().as_secs_f64();
    Ok(r)
}

fn push(r: &mut ScenarioResult, series: &str, x: f64, y: f64) {
    r.series.entry(series.to_string()).or_default().push((x, y));
}

pub fn run(a: BenchArgs) -> Result<()> {
    std::fs::create_dir_all(&a.out).with_context(|| format!("creating {}", a.out.display()))?;
    let scenarios: Vec<Scenario> =
        if a.scenarios.is_empty() { Scenario::value_variants().to_vec() } else { a.scenarios.clone() };
    let t0 = Instant::now();
    let load_at_start = load_average();
    let mut ctx = Ctx { args: &a, seven: None, replica: None };
    let mut results = Vec::new();
    for s in scenarios {
        println!("occlude bench: {} ...", s.name());
        let r = run_scenario(&mut ctx, s).with_context(|| format!("scenario {}", s.name()))?;
        summarise(&r);
        results.push(r);
    }
    let suite = Suite {
        suite_version: SUITE_VERSION,
        date: shell("date", &["-u", "+%Y-%m-%d"]),
        machine: machine(),
        threads: rayon::current_num_threads(),
        backend: format!("{:?}", a.backend).to_lowercase(),
        git_commit: shell("git", &["rev-parse", "--short", "HEAD"]),
        quick: a.quick,
        load_average: [load_at_start, load_average()],
        results,
    };
    let json = a.out.join("suite.json");
    std::fs::write(&json, serde_json::to_string_pretty(&suite)?)
        .with_context(|| format!("writing {}", json.display()))?;
    println!("wrote {} ({:.0} s)", json.display(), t0.elapsed().as_secs_f64());
    if let Some(dir) = &a.report {
        write_report(&suite, dir)?;
        println!("wrote {}", dir.join("index.html").display());
    }
    Ok(())
}

fn summarise(r: &ScenarioResult) {
    if let Some(m) = &r.measured {
        for (stage, p) in &m.timings_ms {
            println!("  {stage:<18} p50 {:>8.2} ms  p95 {:>8.2}  p99 {:>8.2}  max {:>8.2}", p.p50, p.p95, p.p99, p.max);
        }
        println!(
            "  voxels {:.1} MiB ({:.0} B/m²), {} triangles",
            m.memory_bytes.live_voxels_bytes as f64 / 1048576.0,
            m.voxel_bytes_per_m2,
            m.triangles
        );
        if let Some(s) = m.surface {
            println!("  accuracy {:.2} mm, completeness {:.1} %", s.accuracy_mean_m * 1e3, s.completeness * 100.0);
        }
    }
    if let Some(o) = &r.open3d {
        println!(
            "  Open3D: fusion p50 {:.2} ms ({:.2}× slower), {:.0} B/m² ({:.2}× more){}",
            o.fusion_p50_ms,
            o.fusion_speedup,
            o.voxel_bytes_per_m2,
            o.memory_ratio,
            o.surface
                .map(|s| format!(
                    ", accuracy {:.2} mm, completeness {:.1} %",
                    s.accuracy_mean_m * 1e3,
                    s.completeness * 100.0
                ))
                .unwrap_or_default()
        );
    }
    if let Some(l) = &r.latency {
        println!(
            "  latency send → mesh p50 {:.1} ms  p95 {:.1}  max {:.1}  ({} frames timed; {} fused, {} dropped)",
            l.p50_ms, l.p95_ms, l.max_ms, l.timed, l.fused, l.dropped
        );
    }
    for (name, pts) in &r.series {
        let s: Vec<String> = pts.iter().take(8).map(|(x, y)| format!("{x}: {y:.3}")).collect();
        println!("  {name}: {}{}", s.join(", "), if pts.len() > 8 { ", …" } else { "" });
    }
}

fn esc(s: &str) -> String {
    s.replace('&', "&amp;").replace('<', "&lt;").replace('>', "&gt;")
}

fn write_report(suite: &Suite, dir: &Path) -> Result<()> {
    std::fs::create_dir_all(dir).with_context(|| format!("creating {}", dir.display()))?;
    let mut html = String::new();
    html.push_str("<!doctype html><html><head><meta charset=\"utf-8\"><title>Occlude benchmark report</title><style>body{font-family:sans-serif;max-width:1100px;margin:2em auto;color:#222}table{border-collapse:collapse;margin:1em 0}td,th{border:1px solid #ccc;padding:4px 8px;text-align:right}td:first-child,th:first-child{text-align:left}img{max-width:100%}</style></head><body>");
    html.push_str(&format!(
        "<h1>Occlude benchmark report</h1><p>{} · {} · {} threads · backend {} · commit {}{}</p>",
        esc(&suite.date),
        esc(&suite.machine),
        suite.threads,
        esc(&suite.backend),
        esc(&suite.git_commit),
        if suite.quick { " · <b>quick run</b>" } else { "" }
    ));
    let [l0, l1] = suite.load_average;
    let busy = l0.max(l1) > suite.threads as f64;
    html.push_str(&format!(
        "<p>1-minute load average {l0:.1} at the start, {l1:.1} at the end{}</p>",
        if busy {
            ": <b>a shared machine</b> — absolute times are inflated; read the ratios, which come from the same run"
        } else {
            ": a quiet machine"
        }
    ));
    html.push_str("<h2>Scenarios</h2><table><tr><th>scenario</th><th>fusion p50 ms</th><th>fusion p99 ms</th><th>meshing p50 ms</th><th>voxel B/m²</th><th>accuracy mm</th><th>completeness</th><th>Open3D fusion p50 ms</th><th>Open3D B/m²</th><th>Open3D accuracy mm</th><th>Open3D completeness</th></tr>");
    let cell = |v: Option<f64>, d: usize| v.filter(|x| x.is_finite()).map_or("–".to_string(), |x| format!("{x:.d$}"));
    for r in &suite.results {
        let Some(m) = &r.measured else { continue };
        let t = |s: &str, f: fn(&Percentiles) -> f64| m.timings_ms.get(s).map(f);
        let o = r.open3d.as_ref();
        html.push_str(&format!(
            "<tr><td title=\"{}\">{}</td><td>{}</td><td>{}</td><td>{}</td><td>{}</td><td>{}</td><td>{}</td><td>{}</td><td>{}</td><td>{}</td><td>{}</td></tr>",
            esc(&r.description),
            esc(&r.scenario),
            cell(t("fusion", |p| p.p50), 2),
            cell(t("fusion", |p| p.p99), 2),
            cell(t("meshing", |p| p.p50), 2),
            cell(Some(m.voxel_bytes_per_m2), 0),
            cell(m.surface.map(|s| s.accuracy_mean_m * 1e3), 2),
            cell(m.surface.map(|s| s.completeness * 100.0), 1),
            cell(o.map(|o| o.fusion_p50_ms), 2),
            cell(o.map(|o| o.voxel_bytes_per_m2), 0),
            cell(o.and_then(|o| o.surface).map(|s| s.accuracy_mean_m * 1e3), 2),
            cell(o.and_then(|o| o.surface).map(|s| s.completeness * 100.0), 1),
        ));
    }
    html.push_str("</table>");
    let foot = format!("{} · {} · {} threads · commit {}", suite.date, suite.machine, suite.threads, suite.git_commit);
    // Side-by-side bars: Occlude vs Open3D fusion time per scenario, and their ratio.
    let with_o3d: Vec<&ScenarioResult> = suite.results.iter().filter(|r| r.open3d.is_some()).collect();
    if !with_o3d.is_empty() {
        let ours: Vec<(f64, f64)> = with_o3d
            .iter()
            .enumerate()
            .map(|(i, r)| {
                (i as f64, r.measured.as_ref().and_then(|m| m.timings_ms.get("fusion")).map_or(0.0, |p| p.p50))
            })
            .collect();
        let theirs: Vec<(f64, f64)> = with_o3d
            .iter()
            .enumerate()
            .map(|(i, r)| (i as f64, r.open3d.as_ref().map_or(0.0, |o| o.fusion_p50_ms)))
            .collect();
        let speedup: Vec<(f64, f64)> = with_o3d
            .iter()
            .enumerate()
            .map(|(i, r)| (i as f64, r.open3d.as_ref().map_or(0.0, |o| o.fusion_speedup)))
            .collect();
        let memory: Vec<(f64, f64)> = with_o3d
            .iter()
            .enumerate()
            .map(|(i, r)| (i as f64, r.open3d.as_ref().map_or(0.0, |o| o.memory_ratio)))
            .collect();
        let names: Vec<String> = with_o3d.iter().map(|r| r.scenario.clone()).collect();
        let frame = Frame {
            title: "Depth fusion per frame, median",
            x_label: "scenario (same frames for both)",
            y_label: "time per frame (ms)",
            footer: &foot,
        };
        crate::plot::bar_plot(
            &dir.join("open3d_fusion.svg"),
            &frame,
            &names,
            &[("Occlude", ours), ("Open3D 0.20", theirs)],
        )?;
        let frame = Frame {
            title: "Occlude against Open3D 0.20 (ratios above 1 favour Occlude)",
            x_label: "scenario",
            y_label: "ratio (×)",
            footer: &foot,
        };
        crate::plot::bar_plot(
            &dir.join("open3d_ratio.svg"),
            &frame,
            &names,
            &[
                ("fusion speed-up (Open3D time ÷ ours)", speedup),
                ("memory saving (Open3D bytes per m² ÷ ours)", memory),
            ],
        )?;
        html.push_str(
            "<h2>Occlude vs Open3D, same frames</h2><img src=\"open3d_ratio.svg\"><img src=\"open3d_fusion.svg\">",
        );
    }
    html.push_str("<h2>Scaling</h2>");
    for r in &suite.results {
        if r.series.is_empty() {
            continue;
        }
        let file = format!("{}.svg", r.scenario);
        let labelled: Vec<Labelled> = r
            .series
            .iter()
            .map(|(k, v)| {
                let (label, unit) = quantity(k);
                (label, unit.to_string(), v)
            })
            .collect();
        let log_x = r.scenario == "rays";
        // Series with different units get plots of their own.
        let mut groups: BTreeMap<&str, Vec<Series>> = BTreeMap::new();
        for (label, unit, v) in &labelled {
            groups.entry(unit.as_str()).or_default().push((label.as_str(), (*v).clone()));
        }
        for (gi, (unit, g)) in groups.iter().enumerate() {
            let name = if groups.len() == 1 { file.clone() } else { format!("{}-{gi}.svg", r.scenario) };
            let y_label = match *unit {
                "ms" => "time (ms)".to_string(),
                "MiB" => "memory (MiB)".to_string(),
                u if g.len() == 1 => format!("{} ({u})", g[0].0),
                u => u.to_string(),
            };
            let frame = Frame {
                title: scenario_title(&r.scenario),
                x_label: x_label(&r.scenario),
                y_label: &y_label,
                footer: &foot,
            };
            line_plot(&dir.join(&name), &frame, g, log_x)?;
            html.push_str(&format!(
                "<h3>{}</h3><p>{}</p><img src=\"{}\">",
                esc(scenario_title(&r.scenario)),
                esc(&r.description),
                name
            ));
        }
    }
    html.push_str("<h2>Raw results</h2><p><a href=\"suite.json\">suite.json</a></p></body></html>");
    std::fs::write(dir.join("index.html"), html)?;
    std::fs::write(dir.join("suite.json"), serde_json::to_string_pretty(suite)?)?;
    Ok(())
}

/// A series with its human label and unit.
type Labelled<'a> = (String, String, &'a Vec<(f64, f64)>);

fn x_label(scenario: &str) -> &'static str {
    match scenario {
        "rays" => "rays offered per second (log scale)",
        "sweep-voxel-size" => "voxel size (mm)",
        "sweep-resolution" => "image width (px)",
        "sweep-cameras" => "cameras",
        "sweep-sector-size" => "sector edge (bricks)",
        "sweep-map-size" => "frames fused",
        _ => "x",
    }
}

/// A series name as a quantity people read, and its unit.
fn quantity(series: &str) -> (String, &'static str) {
    let (label, unit) = match series {
        "fusion_ms" | "fusion_ms_p50" => ("fusion per frame, median", "ms"),
        "meshing_ms" | "meshing_ms_p50" => ("meshing per frame, median", "ms"),
        "fusion_ms_per_step_p50" => ("fusion per step, median", "ms"),
        "meshing_ms_per_step_p50" => ("meshing per step, median", "ms"),
        "integrate_ms_per_cloud_p50" => ("integration per cloud, median", "ms"),
        "rays_integrated_per_second" => ("rays integrated per second", "rays/s"),
        "voxel_bytes_per_m2" => ("voxel memory per m² of surface", "bytes/m²"),
        "voxel_mib" => ("voxel memory", "MiB"),
        "mesh_mib" => ("mesh memory", "MiB"),
        "sectors" => ("sectors", "count"),
        other => return (other.replace('_', " "), "value"),
    };
    (label.to_string(), unit)
}

fn scenario_title(scenario: &str) -> &str {
    match scenario {
        "rays" => "Ray-sensor input (point clouds at 30 Hz, 2 cm)",
        "sweep-voxel-size" => "Voxel size (7-Scenes)",
        "sweep-resolution" => "Depth image resolution",
        "sweep-cameras" => "Number of cameras",
        "sweep-sector-size" => "Sector size",
        "sweep-map-size" => "Map growth over a long walk",
        other => other,
    }
}

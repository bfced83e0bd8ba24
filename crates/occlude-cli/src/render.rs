//! `occlude render`: scan the built-in room (or fuse a dataset folder), place holograms,
//! render AR views (optical and video see-through, occlusion mask, error map, debug
//! views) and measure occlusion correctness against the ground truth.
//!
//! Ground truth: for the room the analytic scene, ray cast at the rendered pixel centres;
//! for a dataset with a ground-truth mesh (Replica's `*_mesh.ply`, or `--gt-mesh`) that
//! mesh, ray cast the same way; for any other dataset the dataset's own depth frame at
//! the rendered pose, i.e. the sensor, which has noise and holes (pixels without a depth
//! reading are left out of the metrics).

use anyhow::{bail, Context, Result};
use clap::{Args, ValueEnum};
use glam::Vec3;
use occlude_core::{FusionConfig, Intrinsics, MapConfig, Pose, Reconstruction};
use occlude_render::demo::room_holograms;
use occlude_render::image::{synthetic_colour, write_png};
use occlude_render::metrics::{error_rgba, truth_depth};
use occlude_render::{
    Camera, DebugView, Hologram, Occluder, OcclusionMetrics, RenderSettings, Renderer, SeeThrough, ViewInput,
};
use occlude_sim::datasets::{Dataset, DatasetFormat};
use occlude_sim::eval::MeshScene;
use occlude_sim::mesh_io::TriMesh;
use occlude_sim::scenario::{room_ar_eyes, room_ar_scan, room_live_depth};
use occlude_sim::scene::{Scene, ShapeScene};
use occlude_sim::sensor::DepthCamera;
use occlude_sim::trajectory::orbit;
use serde::Serialize;
use std::path::{Path, PathBuf};

#[derive(Copy, Clone, Debug, PartialEq, Eq, ValueEnum)]
pub enum RenderBackend {
    /// CPU rasteriser.
    Cpu,
    /// wgpu (falls back to the CPU with a message when no adapter opens).
    Gpu,
}

#[derive(Copy, Clone, Debug, PartialEq, Eq, ValueEnum)]
pub enum Trajectory {
    /// Both eyes of a stereo rig at the two built-in head poses (table, cabinet).
    Heads,
    /// Left eye on an orbit around the room centre (`--frames` views).
    Orbit,
}

#[derive(Copy, Clone, Debug, PartialEq, Eq, ValueEnum)]
pub enum OcclusionMode {
    /// The reconstructed mesh's depth only.
    Mesh,
    /// The view's live depth frame decides wherever it differs from the mesh by more than
    /// --hybrid-tolerance (fast movers, hands, and the mesh's rounded silhouettes).
    Hybrid,
}

impl OcclusionMode {
    fn name(self) -> &'static str {
        match self {
            OcclusionMode::Mesh => "mesh",
            OcclusionMode::Hybrid => "hybrid",
        }
    }
}

#[derive(Args, Debug)]
#[command(
    after_help = "Datasets: with --format/--input the dataset's frames are fused into a mesh (every --stride-th, \
the first --frames), holograms are placed on surfaces seen by a few of the frames, and views are rendered at every \
--render-every-th fused pose at the dataset's resolution. The ground truth is the dataset's ground-truth mesh when \
there is one (Replica's *_mesh.ply, or --gt-mesh), otherwise the dataset's own depth frame at that pose: the metrics \
then measure agreement with the sensor (noisy, with holes; pixels without depth are left out), not with the true \
geometry."
)]
pub struct RenderArgs {
    /// Built-in scene (only `room` for now). Not with --format.
    #[arg(long, default_value = "room", conflicts_with = "format")]
    pub scene: String,
    /// Dataset layout instead of the built-in scene: 7scenes, replica, icl or tum.
    #[arg(long, requires = "input")]
    pub format: Option<DatasetFormat>,
    /// Dataset folder (as for `occlude reconstruct`; replica: the folder holding
    /// cam_params.json and the scene folder).
    #[arg(long, requires = "format")]
    pub input: Option<PathBuf>,
    /// Renderer backend.
    #[arg(long, value_enum, default_value_t = RenderBackend::Cpu)]
    pub backend: RenderBackend,
    /// Folder for the PNG frames.
    #[arg(long, default_value = "occlude-render")]
    pub out: PathBuf,
    /// Write the JSON report here too.
    #[arg(long)]
    pub report: Option<PathBuf>,
    /// Room: render width in pixels (the focal length scales with it: 585 px at 640).
    /// Datasets render at their own resolution. Range: 16 to 4096.
    #[arg(long, value_parser = crate::args::int_in(16u32, 4096), default_value_t = 640, conflicts_with = "format")]
    pub width: u32,
    /// Room: render height in pixels. Range: 16 to 4096.
    #[arg(long, value_parser = crate::args::int_in(16u32, 4096), default_value_t = 480, conflicts_with = "format")]
    pub height: u32,
    /// Room: seconds of scanning at 30 Hz before rendering. Range: 0.1 to 600.
    #[arg(long, value_parser = crate::args::f32_in(0.1, 600.0), default_value_t = 2.0, conflicts_with = "format")]
    pub seconds: f32,
    /// Voxel size of the reconstruction, metres. Range: 0.001 to 1.
    #[arg(long, value_parser = crate::args::f32_in(0.001, 1.0), default_value_t = 0.02)]
    pub voxel_size: f32,
    /// Room: scan at 1/K of 640×480. Range: 1 to 16.
    #[arg(long, value_parser = crate::args::int_in(1u32, 16), default_value_t = 2, conflicts_with = "format")]
    pub scan_downscale: u32,
    /// Room: noise-free depth for the scan and the live frames (default: Kinect noise, 1 %
    /// dropouts).
    #[arg(long, conflicts_with = "format")]
    pub clean: bool,
    /// Room: which views to render.
    #[arg(long, value_enum, default_value_t = Trajectory::Heads, conflicts_with = "format")]
    pub trajectory: Trajectory,
    /// Room orbit: number of views (default 8). Datasets: use only the first N frames
    /// (after --stride). Range: 1 to 10000000.
    #[arg(long, value_parser = crate::args::int_in(1usize, 10_000_000))]
    pub frames: Option<usize>,
    /// Datasets: fuse every K-th frame. Range: 1 to 1000000.
    #[arg(long, value_parser = crate::args::int_in(1usize, 1_000_000), default_value_t = 1)]
    pub stride: usize,
    /// Datasets: render a view at every N-th fused frame (the first one included). Range: 1 to 1000000.
    #[arg(long, value_parser = crate::args::int_in(1usize, 1_000_000), default_value_t = 10)]
    pub render_every: usize,
    /// Occlusion: `hybrid` takes each view's live depth frame (room: the eye's own depth
    /// camera, noisy like the scan; dataset: its depth frame) where it disagrees with the
    /// mesh. Default: hybrid for the room; mesh for datasets, where the depth frame is also
    /// the ground truth unless there is a ground-truth mesh (hybrid is refused then: its
    /// metrics would compare the sensor with itself).
    #[arg(long, value_enum)]
    pub occlusion: Option<OcclusionMode>,
    /// Hybrid occlusion: live depth decides where it differs from the mesh by more than
    /// this, metres. Range: 0.001 to 1.
    #[arg(long, value_parser = crate::args::f32_in(0.001, 1.0), default_value_t = occlude_render::view::DEFAULT_HYBRID_TOLERANCE_M)]
    pub hybrid_tolerance: f32,
    /// Datasets: ground-truth mesh (.ply/.obj); for replica `*_mesh.ply` in the input
    /// folder is used when present.
    #[arg(long, requires = "format")]
    pub gt_mesh: Option<PathBuf>,
    /// Datasets: depths beyond this many metres are not fused. Range: 0.2 to 100.
    #[arg(long, value_parser = crate::args::f32_in(0.2, 100.0), default_value_t = 5.0)]
    pub max_depth: f32,
    /// Skip the PNG files (timing runs).
    #[arg(long)]
    pub no_images: bool,
}

/// Occlusion figures of one mode, merged over all views.
#[derive(Serialize)]
struct Summary {
    visibility_correct: f64,
    false_visible: f64,
    false_hidden: f64,
    edge_error_p50_px: f64,
    edge_error_p95_px: f64,
    edge_error_p99_px: f64,
    edge_within_2px: f64,
}

impl Summary {
    fn of(m: &OcclusionMetrics) -> Summary {
        Summary {
            visibility_correct: m.visibility_correct,
            false_visible: m.false_visible,
            false_hidden: m.false_hidden,
            edge_error_p50_px: m.edges.p50_px,
            edge_error_p95_px: m.edges.p95_px,
            edge_error_p99_px: m.edges.p99_px,
            edge_within_2px: m.edges.within_2px,
        }
    }
}

#[derive(Serialize)]
struct ViewReport {
    view: usize,
    /// Dataset frame number (datasets only).
    #[serde(skip_serializing_if = "Option::is_none")]
    frame: Option<usize>,
    width: u32,
    height: u32,
    render_ms: f64,
    #[serde(flatten)]
    metrics: OcclusionMetrics,
}

#[derive(Serialize)]
struct Report {
    scene: String,
    #[serde(skip_serializing_if = "Option::is_none")]
    input: Option<PathBuf>,
    backend: String,
    occlusion: &'static str,
    #[serde(skip_serializing_if = "Option::is_none")]
    hybrid_tolerance_m: Option<f32>,
    ground_truth: String,
    scan_frames: usize,
    voxel_size_m: f32,
    triangles: usize,
    sectors: usize,
    holograms: usize,
    visibility_correct: f64,
    false_visible: f64,
    false_hidden: f64,
    edge_error_p50_px: f64,
    edge_error_p95_px: f64,
    edge_error_p99_px: f64,
    edge_within_2px: f64,
    /// The same views with the mesh only (hybrid runs), for comparison.
    #[serde(skip_serializing_if = "Option::is_none")]
    mesh_only: Option<Summary>,
    render_ms_per_view: Vec<f64>,
    render_ms_mean: f64,
    total: OcclusionMetrics,
    views: Vec<ViewReport>,
    images: Vec<PathBuf>,
}

fn intrinsics(w: u32, h: u32) -> Intrinsics {
    let f = 585.0 * w as f32 / 640.0;
    Intrinsics { width: w, height: h, fx: f, fy: f, cx: (w as f32 - 1.0) / 2.0, cy: (h as f32 - 1.0) / 2.0 }
}

/// Everything one view needs besides the renderer.
struct ViewData {
    camera: Camera,
    /// Dataset frame number.
    frame: Option<usize>,
    /// z-depth, metres; infinity = nothing, NaN = unknown.
    truth: Vec<f32>,
    /// Live depth for hybrid occlusion (0 = invalid).
    live: Option<Vec<f32>>,
    /// The camera image behind video see-through, RGBA8 (when images are written).
    colour: Option<Vec<u8>>,
}

/// What a scenario hands to the shared render-and-measure loop.
struct Scenario {
    scene: String,
    input: Option<PathBuf>,
    ground_truth: String,
    scan_frames: usize,
    occluders: Vec<Occluder>,
    holograms: Vec<Hologram>,
    cameras: Vec<Camera>,
    /// Produces view `i` (truth, live depth, and the colour image when asked) on demand.
    view: Box<dyn Fn(usize, bool) -> Result<ViewData>>,
}

pub fn run(a: RenderArgs) -> Result<()> {
    if a.voxel_size.is_nan() || a.voxel_size <= 0.0 {
        bail!("--voxel-size must be positive");
    }
    if a.hybrid_tolerance.is_nan() || a.hybrid_tolerance <= 0.0 {
        bail!("--hybrid-tolerance must be positive");
    }
    let (scenario, mode) = match (a.format, &a.input) {
        (Some(format), Some(input)) => dataset_scenario(&a, format, input)?,
        _ => room_scenario(&a)?,
    };
    std::fs::create_dir_all(&a.out).with_context(|| format!("creating {}", a.out.display()))?;
    render_and_measure(&a, scenario, mode)
}

fn room_scenario(a: &RenderArgs) -> Result<(Scenario, OcclusionMode)> {
    if a.scene != "room" {
        bail!("unknown scene {:?} (available: room; datasets with --format/--input)", a.scene);
    }
    let mode = a.occlusion.unwrap_or(OcclusionMode::Hybrid);
    let frames = (a.seconds * 30.0).round() as usize;
    if frames == 0 {
        bail!("--seconds must give at least one frame at 30 Hz");
    }
    let scan_k = DepthCamera::kinect().intrinsics.downscaled(a.scan_downscale.max(1));
    eprintln!("scanning the room: {frames} frames {}×{} at {} m", scan_k.width, scan_k.height, a.voxel_size);
    let recon = room_ar_scan(frames, scan_k, a.voxel_size, !a.clean).context("scanning")?;
    let k = intrinsics(a.width, a.height);
    let cameras: Vec<Camera> = match a.trajectory {
        Trajectory::Heads => room_ar_eyes().into_iter().map(|p| Camera::new(k, p)).collect(),
        Trajectory::Orbit => orbit(Vec3::new(0.0, 0.7, 0.0), 2.0, 1.6, a.frames.unwrap_or(8).max(1), 30.0, 1.0)
            .into_iter()
            .map(|tp| Camera::new(k, Pose { ..tp.pose }))
            .collect(),
    };
    let noisy = !a.clean;
    let cams = cameras.clone();
    let view = move |i: usize, want_colour: bool| -> Result<ViewData> {
        let camera = cams[i];
        let scene = ShapeScene::room();
        let truth = truth_depth(|o, d, t| scene.raycast(o, d, t), &camera, 50.0);
        // Each eye is one of the rig's depth cameras: its current frame is the live depth.
        let live = (mode == OcclusionMode::Hybrid)
            .then(|| room_live_depth(camera.intrinsics, camera.world_from_camera, noisy, 90_000 + i as u64));
        let colour =
            want_colour.then(|| synthetic_colour(|o, d, t| scene.raycast(o, d, t), |p| scene.sdf(p), &camera, 50.0).0);
        Ok(ViewData { camera, frame: None, truth, live, colour })
    };
    let scenario = Scenario {
        scene: "room".into(),
        input: None,
        ground_truth: "analytic scene, ray cast at the rendered pixel centres".into(),
        scan_frames: frames,
        occluders: Occluder::from_reconstruction(&recon),
        holograms: room_holograms(),
        cameras,
        view: Box::new(view),
    };
    Ok((scenario, mode))
}

fn find_gt(format: DatasetFormat, input: &Path) -> Option<PathBuf> {
    if format != DatasetFormat::Replica {
        return None;
    }
    std::fs::read_dir(input)
        .ok()?
        .flatten()
        .map(|e| e.path())
        .find(|p| p.file_name().and_then(|n| n.to_str()).is_some_and(|n| n.ends_with("_mesh.ply")))
}

fn depth_metres(frame: &occlude_core::DepthFrame) -> Vec<f32> {
    (0..frame.depth.len()).map(|j| frame.depth.metres(j)).collect()
}

/// Holograms for a dataset, fixed in the world, placed from a few anchor views:
/// - a sphere of 0.12 m radius centred on the surface (half sunk into it) where the ray
///   through a pixel of the middle row (at 50 %, 30 % or 70 % of the width, in turn) meets
///   it (median of the valid depth in a small window): contact edges;
/// - a box straddling the strongest depth edge of the anchor view's central region (a jump
///   of at least 0.25 m between neighbouring valid pixels), centred on the near side's
///   pixel at the middle depth, sized to fit between the two surfaces: part of it is
///   behind the near object's silhouette, the rest in front of the background.
fn place_holograms(anchors: &[(Camera, Vec<f32>)]) -> Vec<Hologram> {
    const COLOURS: [Vec3; 4] =
        [Vec3::new(0.2, 0.6, 1.0), Vec3::new(1.0, 0.45, 0.1), Vec3::new(0.9, 0.2, 0.8), Vec3::new(0.3, 0.95, 0.3)];
    let mut out = Vec::new();
    for (j, (cam, depth)) in anchors.iter().enumerate() {
        let k = cam.intrinsics;
        let (w, h) = (k.width as i64, k.height as i64);
        let valid = |x: i64, y: i64| {
            let z = depth[(y * w + x) as usize];
            (z > 0.0 && z.is_finite()).then_some(z)
        };
        let at = |u: i64, v: i64, z: f32| cam.world_from_camera.transform_point(k.unproject(u as f32, v as f32) * z);
        // Sphere on the surface.
        let (u, v) = ((w as f32 * [0.5, 0.3, 0.7][j % 3]) as i64, h / 2);
        let r = (w / 40).max(2);
        let mut zs: Vec<f32> = ((v - r).max(0)..(v + r + 1).min(h))
            .flat_map(|y| ((u - r).max(0)..(u + r + 1).min(w)).filter_map(move |x| valid(x, y)))
            .collect();
        if !zs.is_empty() {
            zs.sort_by(f32::total_cmp);
            out.push(Hologram::sphere(at(u, v, zs[zs.len() / 2]), 0.12, COLOURS[(2 * j) % 4]));
        }
        // Box across the strongest depth edge of the central 60 % (every 2nd row/column).
        let mut best: Option<(f32, i64, i64, f32, f32)> = None; // jump, u, v, near z, far z
        for y in (h / 5..h * 4 / 5).step_by(2) {
            for x in (w / 5..w * 4 / 5).step_by(2) {
                let Some(z) = valid(x, y) else { continue };
                for (dx, dy) in [(2, 0), (0, 2)] {
                    let Some(z2) = valid(x + dx, y + dy) else { continue };
                    let (jump, near) = ((z2 - z).abs(), if z < z2 { (x, y) } else { (x + dx, y + dy) });
                    if jump >= 0.25 && !matches!(best, Some(b) if b.0 >= jump) {
                        best = Some((jump, near.0, near.1, z.min(z2), z.max(z2)));
                    }
                }
            }
        }
        if let Some((jump, bu, bv, zn, zf)) = best {
            let half = (0.3 * jump).clamp(0.04, 0.15);
            out.push(Hologram::box_yaw(at(bu, bv, 0.5 * (zn + zf)), Vec3::splat(half), 0.4, COLOURS[(2 * j + 1) % 4]));
        }
    }
    out
}

/// A grey camera image from a depth frame (near bright, far dark, no reading black): the
/// video see-through background for datasets (their colour images are JPEG, and 7-Scenes
/// colour is not registered to depth).
fn depth_shaded(depth: &[f32], far_m: f32) -> Vec<u8> {
    depth
        .iter()
        .flat_map(|&z| {
            let g =
                if z > 0.0 && z.is_finite() { (40.0 + 200.0 * (1.0 - (z / far_m).clamp(0.0, 1.0))) as u8 } else { 0 };
            [g, g, g, 255]
        })
        .collect()
}

fn dataset_scenario(a: &RenderArgs, format: DatasetFormat, input: &Path) -> Result<(Scenario, OcclusionMode)> {
    if a.stride == 0 || a.render_every == 0 {
        bail!("--stride and --render-every must be at least 1");
    }
    let ds = Dataset::open(format, input).with_context(|| format!("opening {format} dataset {}", input.display()))?;
    let indices: Vec<usize> = (0..ds.len()).step_by(a.stride).take(a.frames.unwrap_or(usize::MAX)).collect();
    if indices.is_empty() {
        bail!("no frames selected from {} (--frames 0?)", input.display());
    }
    let gt_path = a.gt_mesh.clone().or_else(|| find_gt(format, input));
    let gt: Option<MeshScene> = match &gt_path {
        Some(p) => Some(MeshScene::new(
            TriMesh::load(p).with_context(|| format!("loading ground-truth mesh {}", p.display()))?,
        )),
        None => None,
    };
    let mode = match (a.occlusion, &gt) {
        (Some(OcclusionMode::Hybrid), None) => bail!(
            "--occlusion hybrid needs a ground-truth mesh (--gt-mesh) for a dataset: without one the dataset's depth \
             frame is both the live depth and the ground truth, and the metrics would compare the sensor with itself"
        ),
        (Some(m), _) => m,
        (None, _) => OcclusionMode::Mesh,
    };
    eprintln!(
        "fusing {} frames of {} ({}×{}) at {} m",
        indices.len(),
        input.display(),
        ds.intrinsics.width,
        ds.intrinsics.height,
        a.voxel_size
    );
    let fusion = FusionConfig { max_depth_m: a.max_depth, ..Default::default() };
    let mut recon = Reconstruction::new(MapConfig::with_voxel_size(a.voxel_size), fusion)?;
    // Positions (in `indices`) of the views to render, and the depth of the anchor views
    // the holograms are placed from (up to three, spread over the rendered ones).
    let render_at: Vec<usize> = (0..indices.len()).step_by(a.render_every).collect();
    let n_anchor = render_at.len().min(3);
    let anchor_at: Vec<usize> = (0..n_anchor).map(|j| render_at[j * render_at.len() / n_anchor]).collect();
    let mut anchors = Vec::new();
    for (n, &i) in indices.iter().enumerate() {
        let frame = ds.load_frame(i).with_context(|| format!("frame {i}"))?;
        match recon.integrate(&frame) {
            Ok(_) => {}
            Err(occlude_core::Error::NoValidDepth { .. }) => eprintln!("  frame {i}: no valid depth, skipped"),
            Err(e) => return Err(e).with_context(|| format!("frame {i}")),
        }
        if anchor_at.contains(&n) {
            anchors.push((Camera::new(frame.intrinsics, frame.world_from_camera), depth_metres(&frame)));
        }
    }
    recon.update_mesh()?;
    let holograms = place_holograms(&anchors);
    if holograms.is_empty() {
        bail!("no valid depth near the image centre of the anchor frames to place holograms on");
    }
    let cameras: Vec<Camera> =
        render_at.iter().map(|&n| Camera::new(ds.intrinsics, ds.frames[indices[n]].world_from_camera)).collect();
    let frame_of: Vec<usize> = render_at.iter().map(|&n| indices[n]).collect();
    let ground_truth = match &gt_path {
        Some(p) => format!("ground-truth mesh {}, ray cast at the rendered pixel centres", p.display()),
        None => format!(
            "the {format} depth frame at each rendered pose (sensor depth: noisy, with holes; pixels without a \
             reading are left out), not the true geometry"
        ),
    };
    let far = a.max_depth;
    let view = move |v: usize, want_colour: bool| -> Result<ViewData> {
        let i = frame_of[v];
        let frame = ds.load_frame(i).with_context(|| format!("frame {i}"))?;
        let camera = Camera::new(frame.intrinsics, frame.world_from_camera);
        let sensor = depth_metres(&frame);
        let truth = match &gt {
            Some(scene) => truth_depth(|o, d, t| scene.raycast(o, d, t), &camera, 50.0),
            None => sensor.iter().map(|&z| if z > 0.0 { z } else { f32::NAN }).collect(),
        };
        let colour = want_colour.then(|| depth_shaded(&sensor, far));
        let live = (mode == OcclusionMode::Hybrid).then_some(sensor);
        Ok(ViewData { camera, frame: Some(i), truth, live, colour })
    };
    let scenario = Scenario {
        scene: format.name().to_string(),
        input: Some(input.to_path_buf()),
        ground_truth,
        scan_frames: indices.len(),
        occluders: Occluder::from_reconstruction(&recon),
        holograms,
        cameras,
        view: Box::new(view),
    };
    Ok((scenario, mode))
}

fn render_and_measure(a: &RenderArgs, sc: Scenario, mode: OcclusionMode) -> Result<()> {
    let triangles: usize = sc.occluders.iter().map(|o| o.mesh.triangle_count()).sum();
    if triangles == 0 {
        bail!("the reconstruction has no triangles (too few frames, or no depth within --max-depth?)");
    }
    let (mut renderer, _) = Renderer::open(a.backend == RenderBackend::Gpu);
    renderer.set_occluders(&sc.occluders);
    renderer.set_holograms(&sc.holograms);
    let k = sc.cameras[0].intrinsics;
    eprintln!(
        "rendering {} views {}×{} on {}, {} occlusion",
        sc.cameras.len(),
        k.width,
        k.height,
        renderer.name(),
        mode.name()
    );
    let tolerance = (mode == OcclusionMode::Hybrid).then_some(a.hybrid_tolerance);
    let timed = RenderSettings { hybrid_tolerance_m: tolerance, ..Default::default() };
    let mesh_only = RenderSettings { hybrid_tolerance_m: None, ..Default::default() };
    // Warm-up (first-use allocations), then the timed pass: occluder pre-pass, holograms,
    // composite, one readback per view.
    renderer.render(&[ViewInput::new(sc.cameras[0])], &timed)?;
    let mut views = Vec::new();
    let mut total = OcclusionMetrics::default();
    let mut total_mesh = OcclusionMetrics::default();
    let mut images = Vec::new();
    for i in 0..sc.cameras.len() {
        // A view's truth, live depth and colour are made when it is reached (datasets read
        // the depth frame again) and dropped after it.
        let vd = (sc.view)(i, !a.no_images)?;
        let cam = vd.camera;
        let input = ViewInput { camera: cam, live_depth: vd.live.as_deref(), colour: None };
        let out = renderer.render(&[input], &timed)?.remove(0);
        let (w, h) = (out.width as usize, out.height as usize);
        let m = OcclusionMetrics::evaluate(&out.hologram_depth, &out.occluder_depth, &vd.truth, w, h);
        if mode == OcclusionMode::Hybrid {
            let mo = renderer.render(&[ViewInput::new(cam)], &mesh_only)?.remove(0);
            let mm = OcclusionMetrics::evaluate(&mo.hologram_depth, &mo.occluder_depth, &vd.truth, w, h);
            total_mesh.merge(&mm);
        }
        total.merge(&m);
        if let Some(colour) = &vd.colour {
            let video = RenderSettings {
                mode: SeeThrough::Video,
                debug: vec![DebugView::Normal, DebugView::Lod, DebugView::Sector],
                ..timed.clone()
            };
            let vin = ViewInput { camera: cam, live_depth: vd.live.as_deref(), colour: Some(colour) };
            let vout = renderer.render(&[vin], &video)?.remove(0);
            let mut put = |name: String, rgba: &[u8]| -> Result<()> {
                let p = a.out.join(name);
                write_png(&p, out.width, out.height, rgba)?;
                images.push(p);
                Ok(())
            };
            put(format!("view{i:02}_optical.png"), &out.composite)?;
            put(format!("view{i:02}_video.png"), &vout.composite)?;
            put(format!("view{i:02}_mask.png"), &out.mask_rgba())?;
            put(format!("view{i:02}_errors.png"), &error_rgba(&out.hologram_depth, &out.occluder_depth, &vd.truth))?;
            put(format!("view{i:02}_camera.png"), colour)?;
            for (dv, img) in &vout.debug {
                put(format!("view{i:02}_{}.png", dv.name()), img)?;
            }
        }
        eprintln!(
            "view {i}{}: {:.1} ms, visibility correct {:.2} %, edges within 2 px {:.1} %",
            vd.frame.map(|f| format!(" (frame {f})")).unwrap_or_default(),
            out.render_ms,
            m.visibility_correct * 100.0,
            m.edges.within_2px * 100.0
        );
        views.push(ViewReport {
            view: i,
            frame: vd.frame,
            width: out.width,
            height: out.height,
            render_ms: out.render_ms,
            metrics: m,
        });
    }
    let ms: Vec<f64> = views.iter().map(|v| v.render_ms).collect();
    let report = Report {
        scene: sc.scene,
        input: sc.input,
        backend: renderer.name(),
        occlusion: mode.name(),
        hybrid_tolerance_m: tolerance,
        ground_truth: sc.ground_truth,
        scan_frames: sc.scan_frames,
        voxel_size_m: a.voxel_size,
        triangles,
        sectors: sc.occluders.len(),
        holograms: sc.holograms.len(),
        visibility_correct: total.visibility_correct,
        false_visible: total.false_visible,
        false_hidden: total.false_hidden,
        edge_error_p50_px: total.edges.p50_px,
        edge_error_p95_px: total.edges.p95_px,
        edge_error_p99_px: total.edges.p99_px,
        edge_within_2px: total.edges.within_2px,
        mesh_only: (mode == OcclusionMode::Hybrid).then(|| Summary::of(&total_mesh)),
        render_ms_mean: ms.iter().sum::<f64>() / ms.len().max(1) as f64,
        render_ms_per_view: ms,
        total,
        views,
        images,
    };
    let json = serde_json::to_string_pretty(&report)?;
    std::fs::write(a.out.join("render-report.json"), &json)?;
    if let Some(p) = &a.report {
        std::fs::write(p, &json).with_context(|| format!("writing {}", p.display()))?;
    }
    if let Some(m) = &report.mesh_only {
        println!(
            "mesh only: visibility correct {:.2} %  edge p50/p95/p99 {:.1}/{:.1}/{:.1} px  within 2 px {:.1} %",
            m.visibility_correct * 100.0,
            m.edge_error_p50_px,
            m.edge_error_p95_px,
            m.edge_error_p99_px,
            m.edge_within_2px * 100.0
        );
    }
    println!(
        "{}: visibility correct {:.2} %  false visible {:.2} %  false hidden {:.2} %  edge p50/p95/p99 {:.1}/{:.1}/{:.1} px  within 2 px {:.1} %  render {:.1} ms/view ({})",
        report.occlusion,
        report.visibility_correct * 100.0,
        report.false_visible * 100.0,
        report.false_hidden * 100.0,
        report.edge_error_p50_px,
        report.edge_error_p95_px,
        report.edge_error_p99_px,
        report.edge_within_2px * 100.0,
        report.render_ms_mean,
        report.backend
    );
    Ok(())
}

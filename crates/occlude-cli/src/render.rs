//! `occlude render`: scan the built-in room, place holograms, render AR views (optical and
//! video see-through, occlusion mask, error map, debug views) and measure occlusion
//! correctness against the ground truth.

use anyhow::{bail, Context, Result};
use clap::{Args, ValueEnum};
use glam::Vec3;
use occlude_core::{Intrinsics, Pose};
use occlude_render::demo::{room_holograms, room_views, scan_room};
use occlude_render::image::{synthetic_colour, write_png};
use occlude_render::metrics::{error_rgba, truth_depth};
use occlude_render::{Camera, DebugView, Occluder, OcclusionMetrics, RenderSettings, Renderer, SeeThrough, ViewInput};
use occlude_sim::scene::ShapeScene;
use occlude_sim::sensor::DepthCamera;
use occlude_sim::trajectory::orbit;
use serde::Serialize;
use std::path::PathBuf;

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

#[derive(Args, Debug)]
pub struct RenderArgs {
    /// Scene (only the built-in `room` for now).
    #[arg(long, default_value = "room")]
    pub scene: String,
    /// Renderer backend.
    #[arg(long, value_enum, default_value_t = RenderBackend::Cpu)]
    pub backend: RenderBackend,
    /// Folder for the PNG frames.
    #[arg(long, default_value = "occlude-render")]
    pub out: PathBuf,
    /// Write the JSON report here too.
    #[arg(long)]
    pub report: Option<PathBuf>,
    /// Render width in pixels (the focal length scales with it: 585 px at 640).
    #[arg(long, default_value_t = 640)]
    pub width: u32,
    /// Render height in pixels.
    #[arg(long, default_value_t = 480)]
    pub height: u32,
    /// Seconds of scanning at 30 Hz before rendering.
    #[arg(long, default_value_t = 2.0)]
    pub seconds: f32,
    /// Voxel size of the reconstruction, metres.
    #[arg(long, default_value_t = 0.02)]
    pub voxel_size: f32,
    /// Scan at 1/K of 640×480.
    #[arg(long, default_value_t = 2)]
    pub scan_downscale: u32,
    /// Noise-free depth for the scan (default: Kinect noise, 1 % dropouts).
    #[arg(long)]
    pub clean: bool,
    /// Which views to render.
    #[arg(long, value_enum, default_value_t = Trajectory::Heads)]
    pub trajectory: Trajectory,
    /// Views on the orbit trajectory.
    #[arg(long, default_value_t = 8)]
    pub frames: usize,
    /// Skip the PNG files (timing runs).
    #[arg(long)]
    pub no_images: bool,
}

#[derive(Serialize)]
struct ViewReport {
    view: usize,
    width: u32,
    height: u32,
    render_ms: f64,
    #[serde(flatten)]
    metrics: OcclusionMetrics,
}

#[derive(Serialize)]
struct Report {
    scene: String,
    backend: String,
    scan_frames: usize,
    voxel_size_m: f32,
    triangles: usize,
    sectors: usize,
    visibility_correct: f64,
    false_visible: f64,
    false_hidden: f64,
    edge_error_p50_px: f64,
    edge_error_p95_px: f64,
    edge_error_p99_px: f64,
    edge_within_2px: f64,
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

pub fn run(a: RenderArgs) -> Result<()> {
    if a.scene != "room" {
        bail!("unknown scene {:?} (available: room)", a.scene);
    }
    std::fs::create_dir_all(&a.out).with_context(|| format!("creating {}", a.out.display()))?;
    let scene = ShapeScene::room();
    let frames = (a.seconds * 30.0).round() as usize;
    let scan_k = DepthCamera::kinect().intrinsics.downscaled(a.scan_downscale.max(1));
    eprintln!("scanning the room: {frames} frames {}×{} at {} m", scan_k.width, scan_k.height, a.voxel_size);
    let recon = scan_room(frames, scan_k, a.voxel_size, !a.clean).context("scanning")?;
    let occluders = Occluder::from_reconstruction(&recon);
    let triangles: usize = occluders.iter().map(|o| o.mesh.triangle_count()).sum();
    let (mut renderer, _) = Renderer::open(a.backend == RenderBackend::Gpu);
    renderer.set_occluders(&occluders);
    renderer.set_holograms(&room_holograms());
    let k = intrinsics(a.width, a.height);
    let cams: Vec<Camera> = match a.trajectory {
        Trajectory::Heads => room_views(k),
        Trajectory::Orbit => orbit(Vec3::new(0.0, 0.7, 0.0), 2.0, 1.6, a.frames.max(1), 30.0, 1.0)
            .into_iter()
            .map(|tp| Camera::new(k, Pose { ..tp.pose }))
            .collect(),
    };
    eprintln!("rendering {} views {}×{} on {}", cams.len(), k.width, k.height, renderer.name());
    let timed = RenderSettings::default();
    // Warm-up (first-use allocations), then the timed pass: occluder pre-pass, holograms,
    // composite, one readback per view.
    renderer.render(&[ViewInput::new(cams[0])], &timed)?;
    let mut views = Vec::new();
    let mut total = OcclusionMetrics::default();
    let mut images = Vec::new();
    for (i, cam) in cams.iter().enumerate() {
        let out = renderer.render(&[ViewInput::new(*cam)], &timed)?.remove(0);
        let truth = truth_depth(&scene, cam, 50.0);
        let m = OcclusionMetrics::evaluate(
            &out.hologram_depth,
            &out.occluder_depth,
            &truth,
            out.width as usize,
            out.height as usize,
        );
        if i == 0 {
            total = m.clone();
        } else {
            total.merge(&m);
        }
        if !a.no_images {
            let (colour, _) = synthetic_colour(&scene, cam, 50.0);
            let video = RenderSettings {
                mode: SeeThrough::Video,
                debug: vec![DebugView::Normal, DebugView::Lod, DebugView::Sector],
                ..Default::default()
            };
            let vout = renderer
                .render(&[ViewInput { camera: *cam, live_depth: None, colour: Some(&colour) }], &video)?
                .remove(0);
            let mut put = |name: String, rgba: &[u8]| -> Result<()> {
                let p = a.out.join(name);
                write_png(&p, out.width, out.height, rgba)?;
                images.push(p);
                Ok(())
            };
            put(format!("view{i:02}_optical.png"), &out.composite)?;
            put(format!("view{i:02}_video.png"), &vout.composite)?;
            put(format!("view{i:02}_mask.png"), &out.mask_rgba())?;
            put(format!("view{i:02}_errors.png"), &error_rgba(&out.hologram_depth, &out.occluder_depth, &truth))?;
            put(format!("view{i:02}_camera.png"), &colour)?;
            for (dv, img) in &vout.debug {
                put(format!("view{i:02}_{}.png", dv.name()), img)?;
            }
        }
        eprintln!(
            "view {i}: {:.1} ms, visibility correct {:.2} %, edges within 2 px {:.1} %",
            out.render_ms,
            m.visibility_correct * 100.0,
            m.edges.within_2px * 100.0
        );
        views.push(ViewReport { view: i, width: out.width, height: out.height, render_ms: out.render_ms, metrics: m });
    }
    let ms: Vec<f64> = views.iter().map(|v| v.render_ms).collect();
    let report = Report {
        scene: a.scene.clone(),
        backend: renderer.name(),
        scan_frames: frames,
        voxel_size_m: a.voxel_size,
        triangles,
        sectors: occluders.len(),
        visibility_correct: total.visibility_correct,
        false_visible: total.false_visible,
        false_hidden: total.false_hidden,
        edge_error_p50_px: total.edges.p50_px,
        edge_error_p95_px: total.edges.p95_px,
        edge_error_p99_px: total.edges.p99_px,
        edge_within_2px: total.edges.within_2px,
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
    println!(
        "visibility correct {:.2} %  false visible {:.2} %  false hidden {:.2} %  edge p50/p95/p99 {:.1}/{:.1}/{:.1} px  within 2 px {:.1} %  render {:.1} ms/view ({})",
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

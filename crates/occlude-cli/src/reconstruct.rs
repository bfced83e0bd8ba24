//! `occlude reconstruct`: fuse a dataset folder and write the mesh and a report.

use crate::report::{open_backend, progress, BackendArg, RunReport};
use anyhow::{bail, Context, Result};
use clap::Args;
use occlude_core::{export, FusionConfig, MapConfig, Weighting};
use occlude_sim::datasets::{Dataset, DatasetFormat};
use occlude_sim::eval::{evaluate, ghost_area_against, Coverage, MeshScene};
use occlude_sim::mesh_io::TriMesh;
use std::path::{Path, PathBuf};

#[derive(Args, Debug)]
pub struct ReconstructArgs {
    /// Dataset layout: 7scenes, replica, icl or tum.
    #[arg(long)]
    pub format: DatasetFormat,
    /// Dataset folder (replica: the folder holding cam_params.json and the scene folder).
    #[arg(long)]
    pub input: PathBuf,
    /// Voxel edge length in metres. Range: 0.001 to 1.
    #[arg(long, value_parser = crate::args::f32_in(0.001, 1.0), default_value_t = 0.02)]
    pub voxel_size: f32,
    /// Output mesh; format from the extension (.ply, .obj, .glb).
    #[arg(long)]
    pub out: PathBuf,
    /// Use only the first N frames (after --stride). Range: 1 to 10000000.
    #[arg(long, value_parser = crate::args::int_in(1usize, 10_000_000))]
    pub frames: Option<usize>,
    /// Use every K-th frame. Range: 1 to 1000000.
    #[arg(long, value_parser = crate::args::int_in(1usize, 1_000_000), default_value_t = 1)]
    pub stride: usize,
    /// Write a JSON report here.
    #[arg(long)]
    pub report: Option<PathBuf>,
    /// Truncation distance in voxels. Range: 1 to 32.
    #[arg(long, value_parser = crate::args::f32_in(1.0, 32.0), default_value_t = 4.0)]
    pub truncation_voxels: f32,
    /// Depths beyond this many metres are ignored. Range: 0.2 to 100.
    #[arg(long, value_parser = crate::args::f32_in(0.2, 100.0), default_value_t = 5.0)]
    pub max_depth: f32,
    /// Weight observations by 1/z² instead of equally.
    #[arg(long)]
    pub depth_weighting: bool,
    /// Re-mesh dirty sectors after every N frames (0: only at the end). Range: 0 to 1000000.
    #[arg(long, value_parser = crate::args::int_in(0usize, 1_000_000), default_value_t = 1)]
    pub mesh_every: usize,
    /// Ground-truth mesh for accuracy and completeness. For replica, `*_mesh.ply` in
    /// the input folder is used when present.
    #[arg(long)]
    pub gt_mesh: Option<PathBuf>,
    /// Compute backend.
    #[arg(long, value_enum, default_value_t = BackendArg::Cpu)]
    pub backend: BackendArg,
    /// Fuse the dataset's colour images too and write a coloured mesh (vertex colours in
    /// PLY, OBJ and glTF). CPU backend only: with --backend gpu it is refused.
    #[arg(long)]
    pub colour: bool,
    /// Skip frames that cannot be read or fused (a damaged depth PNG, a bad pose) instead
    /// of stopping; they are listed on stderr and in the report (`skipped_frames`).
    #[arg(long)]
    pub skip_bad_frames: bool,
}

/// A frame left out of the fusion, and why.
#[derive(Debug, serde::Serialize)]
struct Skipped {
    frame: usize,
    reason: String,
}

/// Refuse an output path before any work: a mesh format we cannot write or a folder
/// that does not exist would otherwise fail only after the whole fusion.
fn check_output(what: &str, path: &Path) -> Result<()> {
    let dir = match path.parent() {
        Some(d) if !d.as_os_str().is_empty() => d,
        _ => Path::new("."),
    };
    if !dir.is_dir() {
        bail!("{what} {}: folder {} does not exist", path.display(), dir.display());
    }
    if path.is_dir() {
        bail!("{what} {} is a folder", path.display());
    }
    Ok(())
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

pub fn run(a: ReconstructArgs) -> Result<()> {
    if a.stride == 0 {
        bail!("--stride must be at least 1");
    }
    export::Format::from_path(&a.out).with_context(|| format!("--out {}", a.out.display()))?;
    check_output("--out", &a.out)?;
    if let Some(r) = &a.report {
        check_output("--report", r)?;
    }
    if a.colour && a.backend == BackendArg::Gpu {
        bail!("--colour needs --backend cpu: the GPU backend has no colour layer yet");
    }
    let ds = Dataset::open(a.format, &a.input)
        .with_context(|| format!("opening {} dataset {}", a.format, a.input.display()))?;
    if a.colour && ds.frames.iter().all(|f| f.color_path.is_none()) {
        bail!("--colour: {} has no colour images", a.input.display());
    }
    let indices: Vec<usize> = (0..ds.frames.len()).step_by(a.stride).take(a.frames.unwrap_or(usize::MAX)).collect();
    if indices.is_empty() {
        bail!("no frames found in {}", a.input.display());
    }
    let fusion = FusionConfig {
        truncation_voxels: a.truncation_voxels,
        max_depth_m: a.max_depth,
        weighting: if a.depth_weighting { Weighting::InverseDepthSquared } else { Weighting::Constant },
        ..Default::default()
    };
    let mut recon = open_backend(a.backend, MapConfig::with_voxel_size(a.voxel_size), fusion)?;
    let gt_path = a.gt_mesh.clone().or_else(|| find_gt(a.format, &a.input));
    let gt = match &gt_path {
        Some(p) => {
            Some(MeshScene::new(TriMesh::load(p).with_context(|| format!("loading ground truth {}", p.display()))?))
        }
        None => None,
    };
    let mut coverage = gt.as_ref().map(|s| Coverage::new(s, 200_000, 7));
    println!(
        "occlude reconstruct: {} frames of {} ({}×{}), {:.0} mm voxels{}",
        indices.len(),
        a.input.display(),
        ds.intrinsics.width,
        ds.intrinsics.height,
        a.voxel_size * 1e3,
        gt_path.as_ref().map(|p| format!(", ground truth {}", p.display())).unwrap_or_default()
    );
    let pb = progress(indices.len() as u64, "fusing");
    let ghost_dist = occlude_sim::dynamic::GHOST_DIST_VOXELS * a.voxel_size;
    let mut ghosts: Vec<(usize, f64)> = Vec::new();
    let mut metres = Vec::new();
    let (mut fused, mut no_depth) = (0usize, 0usize);
    let mut skipped: Vec<Skipped> = Vec::new();
    // Warnings go to stderr whether or not it is a terminal (the bar is hidden otherwise).
    let warn = |pb: &indicatif::ProgressBar, msg: String| pb.suspend(|| eprintln!("warning: {msg}"));
    for (n, &i) in indices.iter().enumerate() {
        let frame = match ds.load_frame(i) {
            Ok(f) => f,
            Err(e) if a.skip_bad_frames => {
                warn(&pb, format!("frame {i}: {e}; skipped"));
                skipped.push(Skipped { frame: i, reason: e.to_string() });
                pb.inc(1);
                continue;
            }
            Err(e) => {
                return Err(e).with_context(|| format!("frame {i} (pass --skip-bad-frames to leave such frames out)"))
            }
        };
        let colour = if a.colour {
            match ds.load_colour(i) {
                Ok(c) => c,
                Err(e) if a.skip_bad_frames => {
                    warn(&pb, format!("frame {i}: {e}; fused without colour"));
                    None
                }
                Err(e) => {
                    return Err(e)
                        .with_context(|| format!("frame {i} colour (pass --skip-bad-frames to fuse it without)"))
                }
            }
        } else {
            None
        };
        let result = match &colour {
            Some(c) => recon.integrate_with_colour(&frame, &c.view()),
            None => recon.integrate(&frame),
        };
        match result {
            Ok(_) => fused += 1,
            Err(occlude_core::Error::NoValidDepth { .. }) => {
                no_depth += 1;
                warn(&pb, format!("frame {i}: no valid depth, skipped"));
            }
            Err(e) if a.skip_bad_frames => {
                warn(&pb, format!("frame {i}: {e}; skipped"));
                skipped.push(Skipped { frame: i, reason: e.to_string() });
            }
            Err(e) => {
                return Err(e).with_context(|| format!("frame {i} (pass --skip-bad-frames to leave such frames out)"))
            }
        }
        if let Some(c) = coverage.as_mut() {
            metres.clear();
            metres.extend((0..frame.depth.len()).map(|j| frame.depth.metres(j)));
            c.observe(&frame.intrinsics, &frame.world_from_camera, &metres, a.max_depth, 0.01);
        }
        if a.mesh_every > 0 && (n + 1) % a.mesh_every == 0 {
            recon.update_mesh()?;
            if let Some(s) = &gt {
                ghosts.push((n + 1, ghost_area_against(&recon.mesh(), s, ghost_dist)));
            }
        }
        pb.inc(1);
    }
    pb.finish_and_clear();
    if fused == 0 {
        bail!(
            "no frame was fused: of {} frames, {no_depth} had no valid depth (within --max-depth {} m) and {} could \
             not be used",
            indices.len(),
            a.max_depth,
            skipped.len()
        );
    }
    if !skipped.is_empty() || no_depth > 0 {
        eprintln!(
            "warning: fused {fused} of {} frames; {no_depth} without valid depth, {} skipped as bad{}",
            indices.len(),
            skipped.len(),
            if skipped.is_empty() {
                String::new()
            } else {
                format!(" (frames {})", skipped.iter().map(|s| s.frame.to_string()).collect::<Vec<_>>().join(", "))
            }
        );
    }
    recon.update_mesh()?;
    let mesh = recon.mesh();
    let metrics = gt.as_ref().zip(coverage.as_ref()).map(|(s, c)| evaluate(&mesh, s, c, a.voxel_size));
    let mut report = RunReport::new("reconstruct", &recon, &mesh, metrics);
    report.ghost_area_m2 = gt.as_ref().map(|s| ghost_area_against(&mesh, s, ghost_dist));
    report.ghost_area_per_update_m2 = ghosts;
    export::save(&mesh, &a.out)?;
    report.mesh_file = Some(a.out.display().to_string());
    report.print_table();
    if let Some(r) = &a.report {
        let mut v = serde_json::to_value(&report)?;
        v["frames_fused"] = fused.into();
        v["frames_without_depth"] = no_depth.into();
        v["skipped_frames"] = serde_json::to_value(&skipped)?;
        std::fs::write(r, serde_json::to_string_pretty(&v)?)
            .with_context(|| format!("writing report {}", r.display()))?;
    }
    Ok(())
}

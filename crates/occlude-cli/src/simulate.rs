//! `occlude simulate`: render noise-free depth from a ground-truth mesh at the poses of a
//! Replica-layout folder, writing a new Replica-layout folder (for fusion by us and by
//! other libraries on identical input). `occlude eval`: measure any mesh file.

use crate::report::progress;
use anyhow::{bail, Context, Result};
use clap::Args;
use occlude_core::Mesh;
use occlude_sim::datasets::{replica_poses, Dataset, DatasetFormat};
use occlude_sim::eval::{evaluate, Coverage, MeshScene};
use occlude_sim::mesh_io::TriMesh;
use occlude_sim::sensor::{DepthCamera, NoiseModel};
use std::io::Write;
use std::path::PathBuf;

#[derive(Args, Debug)]
pub struct SimulateArgs {
    /// Ground-truth mesh to render (PLY or OBJ).
    #[arg(long)]
    pub gt_mesh: PathBuf,
    /// Replica-layout folder whose cam_params.json and traj.txt give camera and poses.
    #[arg(long)]
    pub poses_from: PathBuf,
    /// Number of views to render. Range: 1 to 10000000.
    #[arg(long, value_parser = crate::args::int_in(1usize, 10_000_000), default_value_t = 100)]
    pub frames: usize,
    /// Take every K-th pose of traj.txt. Range: 1 to 1000000.
    #[arg(long, value_parser = crate::args::int_in(1usize, 1_000_000), default_value_t = 20)]
    pub stride: usize,
    /// Render at 1/K resolution. Range: 1 to 16.
    #[arg(long, value_parser = crate::args::int_in(1u32, 16), default_value_t = 1)]
    pub downscale: u32,
    /// Output folder (Replica layout).
    #[arg(long)]
    pub out: PathBuf,
}

pub fn run(a: SimulateArgs) -> Result<()> {
    if a.stride == 0 {
        bail!("--stride must be at least 1");
    }
    let (k, poses) = replica_poses(&a.poses_from)?;
    let full = k;
    let k = k.downscaled(a.downscale.max(1));
    if k.width < 8 || k.height < 8 {
        bail!(
            "--downscale {} leaves a {}×{} image of the {}×{} camera: use a smaller factor",
            a.downscale,
            k.width,
            k.height,
            full.width,
            full.height
        );
    }
    let scene = MeshScene::new(TriMesh::load(&a.gt_mesh).with_context(|| format!("loading {}", a.gt_mesh.display()))?);
    let chosen: Vec<_> = poses.iter().step_by(a.stride).take(a.frames).collect();
    let scene_dir = a.out.join("scene");
    let results = scene_dir.join("results");
    std::fs::create_dir_all(&results).with_context(|| format!("creating {}", results.display()))?;
    let scale = 6553.5f32;
    // In the Replica pixel-centre convention, so the Replica reader gets `k` back.
    occlude_sim::datasets::write_replica_cam_params(&a.out.join("cam_params.json"), &k, scale)?;
    let camera = DepthCamera { intrinsics: k, noise: NoiseModel::None, max_range_m: 10.0 };
    let mut traj = std::fs::File::create(scene_dir.join("traj.txt"))?;
    let pb = progress(chosen.len() as u64, "rendering");
    for (i, pose) in chosen.iter().enumerate() {
        let depth = camera.render_clean(&scene, pose);
        let data: Vec<u16> = depth.iter().map(|&d| (d * scale).round().clamp(0.0, 65535.0) as u16).collect();
        let path = results.join(format!("depth{i:06}.png"));
        occlude_sim::datasets::write_depth_png(&path, k.width, k.height, &data)?;
        let m = pose.to_mat4().transpose().to_cols_array();
        let line: Vec<String> = m.iter().map(|v| format!("{v:.9e}")).collect();
        writeln!(traj, "{}", line.join(" "))?;
        pb.inc(1);
    }
    pb.finish_and_clear();
    println!("wrote {} views ({}×{}) to {}", chosen.len(), k.width, k.height, a.out.display());
    Ok(())
}

#[derive(Args, Debug)]
pub struct EvalArgs {
    /// Reconstructed mesh (PLY or OBJ).
    #[arg(long)]
    pub mesh: PathBuf,
    /// Ground-truth mesh.
    #[arg(long)]
    pub gt_mesh: PathBuf,
    /// Replica-layout folder of the views the reconstruction used (for completeness:
    /// only ground-truth surface these views saw counts).
    #[arg(long)]
    pub views: PathBuf,
    /// Distance threshold for completeness, precision and F-score, metres. Range: 0.001 to 1.
    #[arg(long, value_parser = crate::args::f32_in(0.001, 1.0), default_value_t = 0.02)]
    pub threshold: f32,
    /// Depths beyond this many metres count as unobserved. Range: 0.2 to 100.
    #[arg(long, value_parser = crate::args::f32_in(0.2, 100.0), default_value_t = 5.0)]
    pub max_depth: f32,
    /// Write the metrics as JSON here.
    #[arg(long)]
    pub report: Option<PathBuf>,
}

pub fn eval(a: EvalArgs) -> Result<()> {
    let recon = TriMesh::load(&a.mesh).with_context(|| format!("loading {}", a.mesh.display()))?;
    let gt = MeshScene::new(TriMesh::load(&a.gt_mesh).with_context(|| format!("loading {}", a.gt_mesh.display()))?);
    let ds = Dataset::open(DatasetFormat::Replica, &a.views)?;
    let mut coverage = Coverage::new(&gt, 200_000, 7);
    let mut metres = Vec::new();
    for i in 0..ds.frames.len() {
        let f = ds.load_frame(i)?;
        metres.clear();
        metres.extend((0..f.depth.len()).map(|j| f.depth.metres(j)));
        coverage.observe(&f.intrinsics, &f.world_from_camera, &metres, a.max_depth, 0.01);
    }
    let mesh = Mesh {
        colours: Vec::new(),
        normals: vec![glam::Vec3::Z; recon.positions.len()],
        positions: recon.positions,
        indices: recon.triangles.iter().flatten().copied().collect(),
    };
    let m = evaluate(&mesh, &gt, &coverage, a.threshold);
    println!(
        "accuracy mean {:.3} mm, p90 {:.3} mm; completeness {:.2} %; precision {:.2} %; F-score {:.2} % (threshold {:.0} mm, {} observed samples)",
        m.accuracy_mean_m * 1e3,
        m.accuracy_p90_m * 1e3,
        m.completeness * 100.0,
        m.precision * 100.0,
        m.fscore * 100.0,
        m.threshold_m * 1e3,
        m.observed_samples
    );
    if let Some(r) = a.report {
        std::fs::write(&r, serde_json::to_string_pretty(&m)?).with_context(|| format!("writing {}", r.display()))?;
    }
    Ok(())
}

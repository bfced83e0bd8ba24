//! The room occlusion target (issue 5) under sub-voxel shifts of the voxel grid.
//!
//! The synthetic room has round-number faces, so at 2 cm voxels they lie on voxel-centre
//! planes; where the grid falls relative to the geometry changes the mesh's silhouettes
//! by up to a voxel. This shifts the whole world (scene, scan, holograms, views) by each
//! offset, scans 2 s at 30 Hz (320×240, Kinect noise) at 2 cm, and prints mesh-only and
//! hybrid occlusion (live depth from each eye's own depth camera) at 320×240 and 640×480.
//! With `--cabinet` it also prints the TSDF column under the cabinet top (y = 1.2 m),
//! which the scan sees only at grazing angles.
//!
//! `--offsets N` runs the first N offsets only, `--mesh-only` skips hybrid occlusion, and
//! `--min-cos C` fuses with the band measured along the normal (`normal_band_min_cos`,
//! e.g. 0.2; the default is the projective band). The last line gives each column's minimum and maximum.
//!
//! `cargo run --release -p occlude-render --example room_edge_sweep [-- --cabinet]`

use glam::Vec3;
use occlude_core::keys::{brick_local_index, BrickKey, VoxelIndex};
use occlude_core::{FusionConfig, Intrinsics, MapConfig, Pose, Reconstruction};
use occlude_render::demo::room_holograms;
use occlude_render::metrics::truth_depth;
use occlude_render::{Camera, CpuRenderer, Occluder, OcclusionMetrics, RenderSettings, ViewInput};
use occlude_sim::scenario::{room_ar_eyes, room_ar_scan_poses};
use occlude_sim::scene::{Scene, ShapeScene};
use occlude_sim::sensor::{DepthCamera, NoiseModel};

/// A scene moved by `off`.
struct Shifted {
    inner: ShapeScene,
    off: Vec3,
}

impl Scene for Shifted {
    fn raycast(&self, o: Vec3, d: Vec3, t: f32) -> Option<f32> {
        self.inner.raycast(o - self.off, d, t)
    }
    fn distance(&self, p: Vec3) -> f32 {
        self.inner.distance(p - self.off)
    }
    fn sample_surface(&self, n: usize, seed: u64) -> Vec<Vec3> {
        self.inner.sample_surface(n, seed).into_iter().map(|p| p + self.off).collect()
    }
    fn bounds(&self) -> (Vec3, Vec3) {
        let (a, b) = self.inner.bounds();
        (a + self.off, b + self.off)
    }
}

fn kinect(w: u32) -> Intrinsics {
    DepthCamera::kinect().intrinsics.downscaled(640 / w)
}

fn sensor(k: Intrinsics) -> DepthCamera {
    DepthCamera { intrinsics: k, noise: NoiseModel::Kinect { dropout: 0.01 }, ..DepthCamera::kinect() }
}

fn main() {
    let args: Vec<String> = std::env::args().collect();
    let flag = |f: &str| args.iter().any(|a| a == f);
    let cabinet = flag("--cabinet");
    let mesh_only = flag("--mesh-only");
    let value = |f: &str| args.iter().position(|a| a == f).and_then(|i| args.get(i + 1));
    let count = value("--offsets").and_then(|n| n.parse::<usize>().ok());
    let min_cos = value("--min-cos").and_then(|c| c.parse::<f32>().ok());
    let offsets = [
        Vec3::ZERO,
        Vec3::splat(0.005),
        Vec3::splat(0.01),
        Vec3::splat(0.015),
        Vec3::new(0.0, 0.01, 0.0),
        Vec3::new(0.01, 0.0, 0.01),
        Vec3::new(0.003, 0.007, 0.013),
        Vec3::new(0.017, 0.004, 0.009),
    ];
    let count = count.unwrap_or(offsets.len()).min(offsets.len());
    // Per column: (min, max) of visibility and edge score.
    let mut range = [(f64::MAX, f64::MIN, f64::MAX, f64::MIN); 4];
    println!("offset (m)              | mesh 320 corr / edge | mesh 640 corr / edge | hybrid 320 corr / edge | hybrid 640 corr / edge");
    for off in offsets.into_iter().take(count) {
        let scene = Shifted { inner: ShapeScene::room(), off };
        let shift = |p: Pose| Pose { translation: p.translation + off, ..p };
        let scan = sensor(kinect(320));
        let mut fusion = FusionConfig { max_depth_m: 5.0, ..Default::default() };
        if let Some(c) = min_cos {
            fusion.normal_band_min_cos = c;
        }
        let mut recon = Reconstruction::new(MapConfig::with_voxel_size(0.02), fusion).expect("config");
        for (i, pose) in room_ar_scan_poses(60).into_iter().enumerate() {
            let (frame, _) = scan.capture(&scene, shift(pose), i as f64 / 30.0, 0, 1000 + i as u64);
            recon.integrate(&frame).expect("integrate");
        }
        recon.update_mesh().expect("mesh");
        if cabinet {
            print_cabinet_column(&recon, off);
        }
        let holos: Vec<_> = room_holograms()
            .into_iter()
            .map(|mut h| {
                h.mesh.positions.iter_mut().for_each(|p| *p += off);
                h
            })
            .collect();
        let mut r = CpuRenderer::new();
        r.set_occluders(&Occluder::from_reconstruction(&recon));
        r.set_holograms(&holos);
        let mut cells = Vec::new();
        for hybrid in [false, true] {
            for w in [320u32, 640] {
                if hybrid && mesh_only {
                    cells.push("-".into());
                    continue;
                }
                let mut total = OcclusionMetrics::default();
                for (i, eye) in room_ar_eyes().into_iter().enumerate() {
                    let cam = Camera::new(kinect(w), shift(eye));
                    let (live, _) =
                        sensor(cam.intrinsics).capture(&scene, cam.world_from_camera, 0.0, 0, 77 + i as u64);
                    let live: Vec<f32> = (0..live.depth.len()).map(|j| live.depth.metres(j)).collect();
                    let s = RenderSettings { hybrid_tolerance_m: hybrid.then_some(0.05), ..Default::default() };
                    let input = ViewInput { camera: cam, live_depth: hybrid.then_some(&live[..]), colour: None };
                    let o = r.render(&[input], &s).expect("render").remove(0);
                    let truth = truth_depth(|o, d, t| scene.raycast(o, d, t), &cam, 50.0);
                    let (w, h) = (o.width as usize, o.height as usize);
                    total.merge(&OcclusionMetrics::evaluate(&o.hologram_depth, &o.occluder_depth, &truth, w, h));
                }
                let (c, e) = (total.visibility_correct, total.edges.within_2px);
                let r = &mut range[cells.len()];
                *r = (r.0.min(c), r.1.max(c), r.2.min(e), r.3.max(e));
                cells.push(format!("{c:.4} / {e:.3}"));
            }
        }
        println!(
            "({:.3}, {:.3}, {:.3})   |    {}   |    {}   |     {}     |     {}",
            off.x, off.y, off.z, cells[0], cells[1], cells[2], cells[3]
        );
    }
    let span = |r: (f64, f64, f64, f64)| format!("{:.4}-{:.4} / {:.3}-{:.3}", r.0, r.1, r.2, r.3);
    println!("min-max: mesh 320 {} | mesh 640 {}", span(range[0]), span(range[1]));
    if !mesh_only {
        println!("min-max: hybrid 320 {} | hybrid 640 {}", span(range[2]), span(range[3]));
    }
}

/// TSDF (normalised) / weight of the voxels from 3 below to 2 above the cabinet top at a
/// few points of it (the back edge is local z = −0.3).
fn print_cabinet_column(recon: &Reconstruction, off: Vec3) {
    let vs = recon.map().voxel_size_m();
    let rot = glam::Mat3::from_rotation_y(0.5);
    for lz in [-0.25f32, -0.1, 0.1, 0.25] {
        for lx in [-0.2f32, 0.0, 0.2] {
            let p = off + Vec3::new(-2.2, 0.6, -1.6) + rot * Vec3::new(lx, 0.6, lz);
            let mut line = format!("  cabinet top at local ({lx:+.2}, {lz:+.2}):");
            for dy in -3i32..=2 {
                let vi = (p / vs).round().as_ivec3() + glam::IVec3::new(0, dy, 0);
                let key = BrickKey::of_voxel(VoxelIndex(vi));
                let l = vi - key.origin_voxel().0;
                let y = vi.y as f32 * vs - off.y;
                line += &match recon.map().brick(key) {
                    Some(b) => {
                        let v = b[brick_local_index(l.x as usize, l.y as usize, l.z as usize)];
                        format!(" y{y:.2} {:+.2}/{:.0}", occlude_core::voxel::tsdf(v), occlude_core::voxel::weight(v))
                    }
                    None => format!(" y{y:.2} --"),
                };
            }
            println!("{line}");
        }
    }
}

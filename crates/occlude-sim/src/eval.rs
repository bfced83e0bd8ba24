//! Reconstruction metrics against ground truth: accuracy (mesh vertex → true surface),
//! completeness (observed true-surface samples → reconstructed mesh), precision and
//! F-score at a distance threshold.

use crate::bvh::Bvh;
use crate::mesh_io::TriMesh;
use crate::scene::Scene;
use glam::Vec3;
use occlude_core::{Intrinsics, Mesh, Pose};
use rayon::prelude::*;

/// Ground-truth surface samples and which of them any sensor view has seen.
#[derive(Clone, Debug)]
pub struct Coverage {
    /// Area-uniform samples of the true surface.
    pub samples: Vec<Vec3>,
    /// Whether each sample was visible in some view.
    pub observed: Vec<bool>,
}

impl Coverage {
    /// `n` samples of the scene's surface, none observed yet.
    pub fn new(scene: &dyn Scene, n: usize, seed: u64) -> Self {
        let samples = scene.sample_surface(n, seed);
        let observed = vec![false; samples.len()];
        Coverage { samples, observed }
    }
    /// Mark samples visible in a clean (noise-free) depth image: they project inside the
    /// image, closer than `max_depth_m`, and within `tolerance_m` of the rendered depth.
    /// `k` is in the core's convention (integer pixel centres: a sample lands in the pixel
    /// its projection rounds to).
    pub fn observe(
        &mut self,
        k: &Intrinsics,
        world_from_camera: &Pose,
        clean_depth: &[f32],
        max_depth_m: f32,
        tolerance_m: f32,
    ) {
        let cam = world_from_camera.inverse();
        let w = k.width as usize;
        self.samples.par_iter().zip(self.observed.par_iter_mut()).for_each(|(p, seen)| {
            if *seen {
                return;
            }
            let q = cam.transform_point(*p);
            if q.z <= 0.05 || q.z > max_depth_m {
                return;
            }
            let u = (k.fx * q.x / q.z + k.cx).round();
            let v = (k.fy * q.y / q.z + k.cy).round();
            if u < 0.0 || v < 0.0 || u >= k.width as f32 || v >= k.height as f32 {
                return;
            }
            let d = clean_depth[v as usize * w + u as usize];
            if d > 0.0 && (d - q.z).abs() <= tolerance_m {
                *seen = true;
            }
        });
    }
    /// Number of observed samples.
    pub fn observed_count(&self) -> usize {
        self.observed.iter().filter(|&&o| o).count()
    }
}

/// Surface metrics of a reconstruction.
#[derive(Copy, Clone, Debug, Default, PartialEq, serde::Serialize)]
pub struct SurfaceMetrics {
    /// Mean distance from mesh vertices to the true surface, metres.
    pub accuracy_mean_m: f64,
    /// 90th percentile of that distance, metres.
    pub accuracy_p90_m: f64,
    /// Share of observed true-surface samples within `threshold_m` of the mesh.
    pub completeness: f64,
    /// Share of mesh vertices within `threshold_m` of the true surface.
    pub precision: f64,
    /// Harmonic mean of precision and completeness.
    pub fscore: f64,
    /// The distance threshold, metres.
    pub threshold_m: f64,
    /// Observed ground-truth samples the completeness is computed over.
    pub observed_samples: usize,
}

/// Evaluate a mesh against a scene.
pub fn evaluate(mesh: &Mesh, scene: &dyn Scene, coverage: &Coverage, threshold_m: f32) -> SurfaceMetrics {
    let mut dist: Vec<f32> = mesh.positions.par_iter().map(|p| scene.distance(*p)).collect();
    let precision = if dist.is_empty() {
        0.0
    } else {
        dist.iter().filter(|&&d| d <= threshold_m).count() as f64 / dist.len() as f64
    };
    let accuracy_mean_m =
        if dist.is_empty() { 0.0 } else { dist.iter().map(|&d| d as f64).sum::<f64>() / dist.len() as f64 };
    dist.sort_by(|a, b| a.total_cmp(b));
    let accuracy_p90_m =
        dist.get(((dist.len() as f64 * 0.9) as usize).min(dist.len().saturating_sub(1))).copied().unwrap_or(0.0) as f64;
    let observed: Vec<Vec3> =
        coverage.samples.iter().zip(&coverage.observed).filter(|(_, &o)| o).map(|(p, _)| *p).collect();
    let completeness = if observed.is_empty() || mesh.indices.is_empty() {
        0.0
    } else {
        let tri = TriMesh {
            positions: mesh.positions.clone(),
            triangles: mesh.indices.chunks_exact(3).map(|t| [t[0], t[1], t[2]]).collect(),
        };
        let bvh = Bvh::build(&tri);
        let near = observed.par_iter().filter(|p| bvh.closest_point(**p, threshold_m).is_some()).count();
        near as f64 / observed.len() as f64
    };
    let fscore =
        if precision + completeness > 0.0 { 2.0 * precision * completeness / (precision + completeness) } else { 0.0 };
    SurfaceMetrics {
        accuracy_mean_m,
        accuracy_p90_m,
        completeness,
        precision,
        fscore,
        threshold_m: threshold_m as f64,
        observed_samples: observed.len(),
    }
}

/// Ghost area against any ground-truth scene: the area of mesh triangles whose centroid
/// is farther than `max_dist_m` from every truth surface (the dynamic worlds' metric,
/// [`crate::dynamic::ghost_area_m2`], for scenes given as meshes, e.g. datasets with a
/// ground-truth mesh). On a static dataset it measures spurious surfaces: sensor
/// artefacts and anything that moved while it was recorded.
pub fn ghost_area_against(mesh: &Mesh, scene: &dyn Scene, max_dist_m: f32) -> f64 {
    mesh.indices
        .par_chunks_exact(3)
        .map(|t| {
            let [a, b, c] = [t[0], t[1], t[2]].map(|i| mesh.positions[i as usize]);
            if scene.distance((a + b + c) / 3.0) > max_dist_m {
                0.5 * (b - a).cross(c - a).length() as f64
            } else {
                0.0
            }
        })
        .sum()
}

/// A triangle-mesh world (e.g. the Replica office or the Stanford bunny).
#[derive(Debug)]
pub struct MeshScene {
    /// The mesh.
    pub mesh: TriMesh,
    bvh: Bvh,
}

impl MeshScene {
    /// Build the acceleration structure.
    pub fn new(mesh: TriMesh) -> Self {
        let bvh = Bvh::build(&mesh);
        MeshScene { mesh, bvh }
    }
}

impl Scene for MeshScene {
    fn raycast(&self, origin: Vec3, dir: Vec3, t_max: f32) -> Option<f32> {
        self.bvh.raycast(origin, dir, t_max).map(|h| h.t)
    }
    fn distance(&self, p: Vec3) -> f32 {
        self.bvh.closest_point(p, f32::INFINITY).map_or(f32::INFINITY, |(d, _)| d)
    }
    fn sample_surface(&self, n: usize, seed: u64) -> Vec<Vec3> {
        self.mesh.sample_surface(n, seed).into_iter().map(|(p, _)| p).collect()
    }
    fn bounds(&self) -> (Vec3, Vec3) {
        self.mesh.bounds()
    }
}

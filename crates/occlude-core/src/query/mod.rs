//! Spatial queries against the TSDF map for AR and robotics clients: hit tests
//! ([`MapQuery::raycast`]) and signed distances inside the truncation band
//! ([`MapQuery::distance`]). Both read the voxels the mesher reads, interpolated
//! trilinearly between voxel centres, so a hit lies on (within interpolation error of)
//! the surface the mesh shows. Plane anchors come from the mesh ([`planes`]). Voxels under a weight threshold count as unknown: a ray
//! passes through unknown space and a point there has no distance. Beyond the band,
//! [`Esdf`] keeps a Euclidean signed distance field over a requested box, updated
//! incrementally from the sectors that changed.

mod esdf;
pub mod planes;
mod raycast;
mod sampler;

pub use esdf::{Esdf, EsdfStats, MAX_ESDF_AXIS_CELLS, MAX_ESDF_CELLS};
pub use planes::{detect_planes, Plane, PlaneConfig, PlaneKind};
pub use raycast::RayHit;

use crate::keys::{BrickKey, SectorKey, VoxelIndex};
use crate::map::TsdfMap;
use crate::pipeline::Reconstruction;
use glam::Vec3;
use rayon::prelude::*;
use sampler::Sampler;
use std::sync::OnceLock;

/// Bad query input. Queries never panic; an empty map or a ray that hits nothing is a
/// regular "no hit" (`Ok(None)`), not an error.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum QueryError {
    /// A ray had a non-finite origin or a NaN, infinite or zero direction.
    #[error("invalid ray {index}: {reason}")]
    InvalidRay {
        /// Position of the ray in its batch (0 for a single query).
        index: usize,
        /// What is wrong.
        reason: String,
    },
    /// A query point had NaN or infinite coordinates.
    #[error("invalid point {index}: {reason}")]
    InvalidPoint {
        /// Position of the point in its batch (0 for a single query).
        index: usize,
        /// What is wrong.
        reason: String,
    },
    /// A parameter (maximum distance, weight threshold, truncation) is out of range.
    #[error("invalid query parameter: {0}")]
    InvalidParameter(String),
}

/// Signed distance to the reconstructed surface at a point inside the truncation band.
#[derive(Copy, Clone, Debug, PartialEq)]
pub struct DistanceSample {
    /// Signed distance, metres: positive in free space, negative behind the surface.
    pub distance_m: f32,
    /// Unit direction of increasing distance (away from the surface, into free space).
    pub gradient: Vec3,
}

/// Read-only query view of a map. Its first hit test indexes which bricks exist (one
/// pass over the brick keys), so keep one view for many queries; borrow a [`Reconstruction`] through
/// [`Reconstruction::query`].
#[derive(Clone, Debug)]
pub struct MapQuery<'a> {
    map: &'a TsdfMap,
    truncation_voxels: f32,
    /// Built by the first hit test (distance queries don't need it).
    occupancy: OnceLock<Option<raycast::Occupancy>>,
}

impl<'a> MapQuery<'a> {
    /// A query view of `map` whose TSDF was fused with a truncation of
    /// `truncation_voxels` (the fusion config's; it converts stored values to metres).
    pub fn new(map: &'a TsdfMap, truncation_voxels: f32) -> Result<Self, QueryError> {
        if !(truncation_voxels.is_finite() && truncation_voxels >= 1.0) {
            return Err(QueryError::InvalidParameter(format!(
                "truncation_voxels must be finite and >= 1, got {truncation_voxels}"
            )));
        }
        Ok(MapQuery { map, truncation_voxels, occupancy: OnceLock::new() })
    }

    /// The map queried.
    pub fn map(&self) -> &'a TsdfMap {
        self.map
    }

    fn occupancy(&self) -> Option<&raycast::Occupancy> {
        self.occupancy.get_or_init(|| raycast::Occupancy::of(self.map)).as_ref()
    }

    /// First surface crossing (free space to inside) along a ray from `origin` in
    /// `direction` (any length; normalised here) within `max_distance_m`, through voxels
    /// with at least `min_weight` accumulated weight (1.0 = observed once; 0 accepts
    /// any observed voxel). `Ok(None)`: no surface in range, or an empty map.
    pub fn raycast(
        &self,
        origin: Vec3,
        direction: Vec3,
        max_distance_m: f32,
        min_weight: f32,
    ) -> Result<Option<RayHit>, QueryError> {
        check_params(max_distance_m, min_weight)?;
        let dir = check_ray(0, origin, direction)?;
        let mut s = Sampler::new(self.map, min_weight);
        Ok(raycast::march(&mut s, self.occupancy(), self.truncation_voxels, origin, dir, max_distance_m))
    }

    /// [`Self::raycast`] for many rays `(origin, direction)`, in parallel. Results are in
    /// input order and identical for any thread count (each ray is independent). Every
    /// ray is validated first; the first bad one is reported with its index.
    pub fn raycast_batch(
        &self,
        rays: &[(Vec3, Vec3)],
        max_distance_m: f32,
        min_weight: f32,
    ) -> Result<Vec<Option<RayHit>>, QueryError> {
        check_params(max_distance_m, min_weight)?;
        let dirs: Vec<Vec3> =
            rays.iter().enumerate().map(|(i, &(o, d))| check_ray(i, o, d)).collect::<Result<_, _>>()?;
        let trunc = self.truncation_voxels;
        Ok(rays
            .par_iter()
            .zip(dirs.par_iter())
            .with_min_len(64)
            .map_init(
                || Sampler::new(self.map, min_weight),
                |s, (&(o, _), &d)| raycast::march(s, self.occupancy(), trunc, o, d, max_distance_m),
            )
            .collect())
    }

    /// Signed distance and its direction at `point`, trilinear between voxel centres.
    /// `Ok(None)` ("unknown") where any of the 8 surrounding voxels is unobserved, under
    /// `min_weight`, or truncated (the point is not inside the truncation band), and
    /// outside the map's addressable extent.
    ///
    /// Fusion stores projective distances (along camera rays), which overestimate the
    /// Euclidean distance on surfaces seen obliquely by the factor the field's gradient
    /// magnitude measures, so the value is divided by that magnitude (when above 1).
    pub fn distance(&self, point: Vec3, min_weight: f32) -> Result<Option<DistanceSample>, QueryError> {
        check_weight(min_weight)?;
        check_point(0, point)?;
        let mut s = Sampler::new(self.map, min_weight);
        Ok(distance_at(&mut s, self.truncation_voxels, point))
    }

    /// [`Self::distance`] for many points, in parallel, in input order.
    pub fn distance_batch(&self, points: &[Vec3], min_weight: f32) -> Result<Vec<Option<DistanceSample>>, QueryError> {
        check_weight(min_weight)?;
        for (i, &p) in points.iter().enumerate() {
            check_point(i, p)?;
        }
        let trunc = self.truncation_voxels;
        Ok(points
            .par_iter()
            .with_min_len(256)
            .map_init(|| Sampler::new(self.map, min_weight), |s, &p| distance_at(s, trunc, p))
            .collect())
    }

    /// Sector holding the voxel nearest to a world point.
    pub fn sector_at(&self, p: Vec3) -> SectorKey {
        self.map.sector_of(BrickKey::of_voxel(VoxelIndex::nearest(p, self.map.voxel_size_m())))
    }
}

impl Reconstruction {
    /// Query view of this reconstruction's map (hit tests, distances): on a GPU
    /// reconstruction the host copy [`Reconstruction::sync_map`] last read back.
    pub fn query(&self) -> MapQuery<'_> {
        MapQuery {
            map: self.map(),
            truncation_voxels: self.fusion_config().truncation_voxels,
            occupancy: OnceLock::new(),
        }
    }
}

fn distance_at(s: &mut Sampler<'_>, trunc_vox: f32, p: Vec3) -> Option<DistanceSample> {
    if !s.map().config().within_extent(p, 2.0 * s.map().voxel_size_m()) {
        return None;
    }
    let corners = s.corners(p)?;
    // 1.0 is the clamp fusion writes beyond the band: such a voxel only says "at least
    // the truncation distance", so interpolating it would understate the distance.
    if corners.values.iter().any(|v| v.abs() >= 0.999) {
        return None;
    }
    let vs = s.map().voxel_size_m();
    let trunc_m = trunc_vox * vs;
    // Gradient of the stored field in metres per metre.
    let g = s.gradient(p).unwrap_or_else(|| corners.gradient() / vs) * trunc_m;
    let len = g.length();
    if len < 1e-6 {
        return Some(DistanceSample { distance_m: corners.value() * trunc_m, gradient: Vec3::ZERO });
    }
    let n = g / len;
    // First estimate: the stored value scaled by the gradient magnitude.
    let mut d = corners.value() * trunc_m / len.max(1.0);
    // On curved surfaces the views averaged into a voxel overestimate by different
    // factors, which the gradient cannot undo; so follow the gradient line to the zero
    // crossing of the fused field (where the mesh is) with a few Newton steps and report
    // the distance to it. A step that leaves known space keeps the last estimate.
    for _ in 0..4 {
        let Some(v) = s.value(p - n * d) else { break };
        let r = v * trunc_m / len.max(1.0);
        d += r;
        if r.abs() < 1e-3 * vs {
            break;
        }
    }
    Some(DistanceSample { distance_m: d, gradient: n })
}

fn check_params(max_distance_m: f32, min_weight: f32) -> Result<(), QueryError> {
    if max_distance_m.is_nan() || max_distance_m < 0.0 {
        return Err(QueryError::InvalidParameter(format!("max_distance must be >= 0 m, got {max_distance_m}")));
    }
    check_weight(min_weight)
}

fn check_weight(min_weight: f32) -> Result<(), QueryError> {
    if !(min_weight.is_finite() && min_weight >= 0.0) {
        return Err(QueryError::InvalidParameter(format!("min_weight must be finite and >= 0, got {min_weight}")));
    }
    Ok(())
}

fn check_point(index: usize, p: Vec3) -> Result<(), QueryError> {
    if !p.is_finite() {
        return Err(QueryError::InvalidPoint { index, reason: format!("non-finite coordinates {p}") });
    }
    Ok(())
}

fn check_ray(index: usize, origin: Vec3, dir: Vec3) -> Result<Vec3, QueryError> {
    if !origin.is_finite() {
        return Err(QueryError::InvalidRay { index, reason: format!("non-finite origin {origin}") });
    }
    if !dir.is_finite() {
        return Err(QueryError::InvalidRay { index, reason: format!("non-finite direction {dir}") });
    }
    let len = dir.length();
    if !(len > 1e-12 && len.is_finite()) {
        return Err(QueryError::InvalidRay { index, reason: format!("zero-length direction {dir}") });
    }
    Ok(dir / len)
}

#[cfg(test)]
#[allow(clippy::unwrap_used)]
mod tests {
    use super::*;
    use crate::{DepthData, DepthFrame, FusionConfig, Intrinsics, MapConfig, Pose};

    /// A wall at z = 0 seen from 1 m (the crate docs' example).
    fn wall() -> Reconstruction {
        let k = Intrinsics { width: 64, height: 48, fx: 50.0, fy: 50.0, cx: 31.5, cy: 23.5 };
        let frame = DepthFrame {
            intrinsics: k,
            depth: DepthData::F32(vec![1.0; k.pixels()]),
            world_from_camera: Pose::look_at(Vec3::new(0.0, 0.0, -1.0), Vec3::ZERO, Vec3::Y),
            timestamp_s: 0.0,
            camera_id: 0,
        };
        let mut r = Reconstruction::new(MapConfig::with_voxel_size(0.02), FusionConfig::default()).unwrap();
        r.integrate(&frame).unwrap();
        r
    }

    #[test]
    fn hit_on_a_wall() {
        let r = wall();
        let q = r.query();
        let h = q.raycast(Vec3::new(0.05, -0.03, -1.0), Vec3::new(0.0, 0.0, 2.0), 5.0, 1.0).unwrap().unwrap();
        assert!(h.position.z.abs() < 1e-3, "{h:?}");
        assert!((h.distance_m - 1.0).abs() < 1e-3);
        assert!(h.normal.dot(-Vec3::Z) > 0.999, "normal into free space: {:?}", h.normal);
        assert_eq!(h.sector, q.sector_at(h.position));
        // Out of range, behind the origin, or above the observed weight: no hit.
        assert_eq!(q.raycast(Vec3::new(0.0, 0.0, -1.0), Vec3::Z, 0.9, 1.0).unwrap(), None);
        assert_eq!(q.raycast(Vec3::new(0.0, 0.0, -1.0), -Vec3::Z, 5.0, 1.0).unwrap(), None);
        assert_eq!(q.raycast(Vec3::new(0.0, 0.0, -1.0), Vec3::Z, 5.0, 2.0).unwrap(), None);
        // An infinite range is fine.
        assert!(q.raycast(Vec3::new(0.0, 0.0, -1.0), Vec3::Z, f32::INFINITY, 0.0).unwrap().is_some());
        // Distances in the band, unknown outside it.
        let d = q.distance(Vec3::new(0.0, 0.0, -0.03), 1.0).unwrap().unwrap();
        assert!((d.distance_m - 0.03).abs() < 0.002 && d.gradient.dot(-Vec3::Z) > 0.99, "{d:?}");
        let d = q.distance(Vec3::new(0.0, 0.0, 0.025), 1.0).unwrap().unwrap();
        assert!((d.distance_m + 0.025).abs() < 0.002, "{d:?}");
        assert_eq!(q.distance(Vec3::new(0.0, 0.0, -0.5), 1.0).unwrap(), None);
    }

    #[test]
    fn bad_input_is_an_error_and_empty_map_has_no_hit() {
        let r = wall();
        let q = r.query();
        let o = Vec3::new(0.0, 0.0, -1.0);
        let bad_ray = |e: Result<Option<RayHit>, QueryError>| matches!(e, Err(QueryError::InvalidRay { .. }));
        assert!(bad_ray(q.raycast(o, Vec3::ZERO, 5.0, 1.0)));
        assert!(bad_ray(q.raycast(o, Vec3::new(f32::NAN, 0.0, 1.0), 5.0, 1.0)));
        assert!(bad_ray(q.raycast(o, Vec3::new(0.0, f32::INFINITY, 1.0), 5.0, 1.0)));
        assert!(bad_ray(q.raycast(Vec3::new(f32::NAN, 0.0, 0.0), Vec3::Z, 5.0, 1.0)));
        assert!(bad_ray(q.raycast(o, Vec3::splat(1e-30), 5.0, 1.0)));
        for (max_d, min_w) in [(-1.0, 1.0), (f32::NAN, 1.0), (5.0, -1.0), (5.0, f32::NAN)] {
            assert!(matches!(q.raycast(o, Vec3::Z, max_d, min_w), Err(QueryError::InvalidParameter(_))));
        }
        let e = q.raycast_batch(&[(o, Vec3::Z), (o, Vec3::ZERO)], 5.0, 1.0).unwrap_err();
        assert!(matches!(e, QueryError::InvalidRay { index: 1, .. }), "{e}");
        let e = q.distance_batch(&[Vec3::ZERO, Vec3::new(0.0, f32::NAN, 0.0)], 1.0).unwrap_err();
        assert!(matches!(e, QueryError::InvalidPoint { index: 1, .. }), "{e}");
        // Far outside the addressable map: no hit, no panic.
        assert_eq!(q.raycast(Vec3::splat(3e38), Vec3::ONE, f32::INFINITY, 1.0).unwrap(), None);
        assert_eq!(q.distance(Vec3::splat(-3e38), 1.0).unwrap(), None);
        assert!(MapQuery::new(r.map(), f32::NAN).is_err());

        let empty = Reconstruction::new(MapConfig::default(), FusionConfig::default()).unwrap();
        let q = empty.query();
        assert_eq!(q.raycast(o, Vec3::Z, 5.0, 1.0).unwrap(), None);
        assert_eq!(q.raycast_batch(&[(o, Vec3::Z)], 5.0, 1.0).unwrap(), vec![None]);
        assert_eq!(q.distance(Vec3::ZERO, 1.0).unwrap(), None);
    }
}

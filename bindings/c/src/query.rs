//! Spatial queries on an `OccludeReconstruction`: batched hit tests and signed distances
//! (`occlude_core::query`), caller arrays in and out, one call per batch so the per-call
//! cost (indexing which bricks exist) is paid once.

use crate::ffi::{slice, slice_mut, OccludeSectorKey, OccludeVec3};
use crate::reconstruction::{with_handle, OccludeReconstruction};
use crate::status::{invalid, Fail, OccludeStatus};
use glam::Vec3;
use occlude_core::QueryError;

/// One hit test's result.
#[repr(C)]
#[derive(Copy, Clone, Debug, Default, PartialEq)]
pub struct OccludeRayHit {
    /// 1 when the ray met a surface within range, else 0 (the other fields are then 0).
    pub hit: u32,
    /// Distance from the origin along the normalised direction, metres.
    pub distance_m: f32,
    /// Hit point on the surface (trilinear zero crossing), world frame, metres.
    pub position: OccludeVec3,
    /// Unit surface normal pointing into free space (towards the ray's origin side).
    pub normal: OccludeVec3,
    /// Sector whose mesh shows the hit.
    pub sector: OccludeSectorKey,
}

/// One distance query's result.
#[repr(C)]
#[derive(Copy, Clone, Debug, Default, PartialEq)]
pub struct OccludeDistance {
    /// 1 when the point lies inside the observed truncation band, else 0 (unknown).
    pub known: u32,
    /// Signed distance to the surface, metres: positive in free space.
    pub distance_m: f32,
    /// Unit direction of increasing distance.
    pub gradient: OccludeVec3,
}

fn query_fail(e: QueryError) -> Fail {
    invalid(e.to_string())
}

/// Borrow `count` xyz triples.
///
/// # Safety
/// `ptr` null or valid for `3 * count` floats.
unsafe fn points(ptr: *const f32, count: usize, what: &str) -> Result<Vec<Vec3>, Fail> {
    let n = count.checked_mul(3).ok_or_else(|| invalid(format!("{what}: count {count} overflows")))?;
    // SAFETY: caller's contract.
    let flat = unsafe { slice(ptr, n, what)? };
    Ok(flat.chunks_exact(3).map(|c| Vec3::new(c[0], c[1], c[2])).collect())
}

/// Cast `count` rays (`origins` and `directions`: 3 floats each; directions of any
/// non-zero length) against the map and write one `OccludeRayHit` per ray to `hits`, in
/// order. Only voxels fused with at least `min_weight` (1 = observed once; 0 accepts any
/// observed voxel) count; `max_distance_m` may be `INFINITY`. A NaN or zero direction, a
/// non-finite origin or a bad parameter is `OCCLUDE_STATUS_INVALID_ARGUMENT` naming the
/// ray's index, and writes nothing. An empty map gives no hits. Runs on all cores.
///
/// # Safety
/// `handle` from `occlude_create`/`occlude_load`; `origins`/`directions` valid for
/// `3 * count` floats; `hits` valid for `count` writes.
#[no_mangle]
pub unsafe extern "C" fn occlude_raycast(
    handle: *mut OccludeReconstruction,
    origins: *const f32,
    directions: *const f32,
    count: usize,
    max_distance_m: f32,
    min_weight: f32,
    hits: *mut OccludeRayHit,
) -> OccludeStatus {
    // SAFETY: caller's contract.
    unsafe {
        with_handle(handle, |h| {
            let o = points(origins, count, "origins")?;
            let d = points(directions, count, "directions")?;
            let out = slice_mut(hits, count, "hits")?;
            let rays: Vec<(Vec3, Vec3)> = o.into_iter().zip(d).collect();
            // A GPU reconstruction's voxels are read back first (changed sectors only).
            h.recon.sync_map()?;
            let found = h.recon.query().raycast_batch(&rays, max_distance_m, min_weight).map_err(query_fail)?;
            for (slot, r) in out.iter_mut().zip(found) {
                *slot = match r {
                    Some(hit) => OccludeRayHit {
                        hit: 1,
                        distance_m: hit.distance_m,
                        position: hit.position.into(),
                        normal: hit.normal.into(),
                        sector: OccludeSectorKey::of(hit.sector),
                    },
                    None => OccludeRayHit::default(),
                };
            }
            Ok(())
        })
    }
}

/// Signed distance at `count` points (3 floats each) inside the truncation band: one
/// `OccludeDistance` per point in `out`, `known = 0` where the point is not in observed
/// space within the band. A non-finite point is `OCCLUDE_STATUS_INVALID_ARGUMENT`
/// naming its index, and writes nothing.
///
/// # Safety
/// `handle` from `occlude_create`/`occlude_load`; `points_xyz` valid for `3 * count`
/// floats; `out` valid for `count` writes.
#[no_mangle]
pub unsafe extern "C" fn occlude_distance(
    handle: *mut OccludeReconstruction,
    points_xyz: *const f32,
    count: usize,
    min_weight: f32,
    results: *mut OccludeDistance,
) -> OccludeStatus {
    // SAFETY: caller's contract.
    unsafe {
        with_handle(handle, |h| {
            let p = points(points_xyz, count, "points")?;
            let out = slice_mut(results, count, "results")?;
            h.recon.sync_map()?;
            let found = h.recon.query().distance_batch(&p, min_weight).map_err(query_fail)?;
            for (slot, r) in out.iter_mut().zip(found) {
                *slot = match r {
                    Some(s) => OccludeDistance { known: 1, distance_m: s.distance_m, gradient: s.gradient.into() },
                    None => OccludeDistance::default(),
                };
            }
            Ok(())
        })
    }
}

//! Ray marching through the sparse map: unallocated bricks are skipped whole; inside
//! allocated ones the ray samples the trilinear TSDF with steps sized by the stored
//! distance, and the first free-to-inside sign change is refined by false position.

use super::sampler::Sampler;
use crate::keys::{BrickKey, SectorKey, VoxelIndex, BRICK_SIDE};
use glam::{IVec3, Vec3};

/// The first surface a ray meets.
#[derive(Copy, Clone, Debug, PartialEq)]
pub struct RayHit {
    /// Hit point, metres (world frame), on the trilinear zero crossing.
    pub position: Vec3,
    /// Unit surface normal from the TSDF gradient, pointing into free space (towards
    /// the side the ray came from).
    pub normal: Vec3,
    /// Distance from the origin along the normalised direction, metres.
    pub distance_m: f32,
    /// Sector holding the hit (whose mesh shows it).
    pub sector: SectorKey,
}

/// Smallest step, voxels: half a voxel keeps sign changes inside one sampling interval
/// for surfaces at least a voxel thick.
const MIN_STEP_VOXELS: f32 = 0.5;
/// Fraction of the stored distance stepped: projective TSDFs overestimate the
/// Euclidean distance on oblique surfaces, so the step stays well short of it.
const STEP_FRACTION: f32 = 0.5;

pub(super) fn march(s: &mut Sampler<'_>, trunc_vox: f32, origin: Vec3, dir: Vec3, max_m: f32) -> Option<RayHit> {
    let map = s.map();
    if map.brick_count() == 0 {
        return None;
    }
    let vs = map.voxel_size_m();
    // Never march past the addressable map (also bounds an infinite max_distance).
    let reach = 2.0 * map.config().extent_m();
    let t_max = max_m.min(reach);
    let go = s.to_grid(origin);
    let gd = s.to_grid(dir);
    let mut t = 0.0f32;
    let mut prev: Option<(f32, f32)> = None;
    // Hard cap on iterations so that degenerate float behaviour can never hang a query.
    let mut budget = 1_000_000u32;
    while t <= t_max && budget > 0 {
        budget -= 1;
        let g = go + gd * t;
        if !g.is_finite() || g.abs().max_element() > (1 << 20) as f32 {
            return None;
        }
        let base = g.floor().as_ivec3();
        let bk = BrickKey(base.div_euclid(IVec3::splat(BRICK_SIDE)));
        if !s.has_brick(bk) {
            // No sample whose cell starts in this brick can be valid: jump past it.
            prev = None;
            let exit = box_exit(go, gd, bk.0 * BRICK_SIDE, bk.0 * BRICK_SIDE + BRICK_SIDE);
            t = exit.max(t) + 1e-3 * vs;
            continue;
        }
        let p = origin + dir * t;
        let Some(v) = s.value(p) else {
            prev = None;
            t += MIN_STEP_VOXELS * vs;
            continue;
        };
        if let Some((tp, vp)) = prev {
            if vp > 0.0 && v <= 0.0 {
                return Some(hit(s, origin, dir, (tp, vp), (t, v)));
            }
        }
        prev = Some((t, v));
        t += (STEP_FRACTION * v.abs() * trunc_vox).max(MIN_STEP_VOXELS) * vs;
    }
    None
}

/// Ray parameter where the ray leaves the grid box `[lo, hi)` (voxel units).
fn box_exit(go: Vec3, gd: Vec3, lo: IVec3, hi: IVec3) -> f32 {
    let mut t = f32::INFINITY;
    for a in 0..3 {
        if gd[a] > 0.0 {
            t = t.min((hi[a] as f32 - go[a]) / gd[a]);
        } else if gd[a] < 0.0 {
            t = t.min((lo[a] as f32 - go[a]) / gd[a]);
        }
    }
    t
}

/// Refine a bracketed crossing (`a` in free space, `b` inside) and build the hit.
fn hit(s: &mut Sampler<'_>, origin: Vec3, dir: Vec3, a: (f32, f32), b: (f32, f32)) -> RayHit {
    let ((mut ta, mut va), (mut tb, mut vb)) = (a, b);
    for _ in 0..8 {
        let tm = ta + (tb - ta) * (va / (va - vb));
        let Some(vm) = s.value(origin + dir * tm) else { break };
        if vm.abs() < 1e-6 {
            ta = tm;
            tb = tm;
            break;
        }
        if vm > 0.0 {
            (ta, va) = (tm, vm);
        } else {
            (tb, vb) = (tm, vm);
        }
        if tb - ta < 1e-4 * s.map().voxel_size_m() {
            break;
        }
    }
    let t = if tb > ta { ta + (tb - ta) * (va / (va - vb)) } else { ta };
    let position = origin + dir * t;
    let normal = s
        .gradient(position)
        .or_else(|| s.corners(position).map(|c| c.gradient()))
        .and_then(|g| g.try_normalize())
        .unwrap_or(-dir);
    let vs = s.map().voxel_size_m();
    let sector = s.map().sector_of(BrickKey::of_voxel(VoxelIndex::nearest(position, vs)));
    RayHit { position, normal, distance_m: t, sector }
}

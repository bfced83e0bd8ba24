//! Ray marching through the sparse map: unallocated bricks are skipped whole; inside
//! allocated ones the ray samples the trilinear TSDF with steps sized by the stored
//! distance, and the first free-to-inside sign change is refined by false position.

use super::sampler::{brick_of, floor, Sampler};
use crate::keys::{BrickKey, SectorKey, VoxelIndex, BRICK_SIDE};
use crate::map::TsdfMap;
use glam::{IVec3, Vec3};
use rustc_hash::FxHashMap;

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

/// Which bricks exist, as one bit per brick per occupied sector, and the grid-space box
/// (voxel units, `[lo, hi)`) of the occupied sectors. A ray is clipped to the box before
/// marching (a ray that misses the map costs one slab test), and crosses empty bricks
/// with a bit test instead of a hash lookup (most of a hit test's steps cross empty
/// bricks).
#[derive(Clone, Debug)]
pub(crate) struct Occupancy {
    lo: Vec3,
    hi: Vec3,
    sector_bricks: i32,
    /// `log2(sector_bricks)` when that is a power of two (the default 8): a brick's sector
    /// is then a shift, not an integer division (a tenth of the march's time).
    sector_shift: Option<u32>,
    masks: FxHashMap<SectorKey, Box<[u64]>>,
}

impl Occupancy {
    /// `None` for a map without bricks. O(bricks).
    pub fn of(map: &TsdfMap) -> Option<Occupancy> {
        let n = map.config().sector_bricks;
        let words = ((n * n * n) as usize).div_ceil(64);
        let mut masks: FxHashMap<SectorKey, Box<[u64]>> = FxHashMap::default();
        let (mut lo, mut hi) = (IVec3::MAX, IVec3::MIN);
        for key in map.brick_keys() {
            let sk = key.sector(n);
            lo = lo.min(sk.0);
            hi = hi.max(sk.0);
            let bit = Self::bit(key, sk, n);
            masks.entry(sk).or_insert_with(|| vec![0u64; words].into_boxed_slice())[bit / 64] |= 1 << (bit % 64);
        }
        if masks.is_empty() {
            return None;
        }
        let side = n * BRICK_SIDE;
        let sector_shift = (n as u32).is_power_of_two().then(|| n.trailing_zeros());
        Some(Occupancy {
            lo: (lo * side).as_vec3(),
            hi: ((hi + 1) * side).as_vec3(),
            sector_bricks: n,
            sector_shift,
            masks,
        })
    }

    #[inline]
    fn sector_of(&self, key: BrickKey) -> SectorKey {
        match self.sector_shift {
            Some(s) => SectorKey(IVec3::new(key.0.x >> s, key.0.y >> s, key.0.z >> s)),
            None => key.sector(self.sector_bricks),
        }
    }

    #[inline]
    fn bit(key: BrickKey, sk: SectorKey, n: i32) -> usize {
        let l = key.0 - sk.0 * n;
        (l.x + n * (l.y + n * l.z)) as usize
    }

    /// Ray parameters `(enter, exit)` of the ray `go + gd * t` (grid units) in the box,
    /// `None` when it misses.
    fn clip(&self, go: Vec3, gd: Vec3) -> Option<(f32, f32)> {
        let (mut t0, mut t1) = (f32::NEG_INFINITY, f32::INFINITY);
        for a in 0..3 {
            if gd[a] == 0.0 {
                if go[a] < self.lo[a] || go[a] >= self.hi[a] {
                    return None;
                }
                continue;
            }
            let (ta, tb) = ((self.lo[a] - go[a]) / gd[a], (self.hi[a] - go[a]) / gd[a]);
            t0 = t0.max(ta.min(tb));
            t1 = t1.min(ta.max(tb));
        }
        (t0 <= t1).then_some((t0, t1))
    }
}

pub(super) fn march(
    s: &mut Sampler<'_>,
    occupancy: Option<&Occupancy>,
    trunc_vox: f32,
    origin: Vec3,
    dir: Vec3,
    max_m: f32,
) -> Option<RayHit> {
    let map = s.map();
    let occ = occupancy?;
    let vs = map.voxel_size_m();
    let n = occ.sector_bricks;
    let go = s.to_grid(origin);
    let gd = s.to_grid(dir);
    // Never march past the occupied box (which also bounds an infinite max_distance).
    let (enter, exit) = occ.clip(go, gd)?;
    let t_max = max_m.min(exit);
    let mut t = enter.max(0.0);
    let mut prev: Option<(f32, f32)> = None;
    // The sector of the previous step and its brick bits (`None`: no brick).
    let mut sector: Option<(SectorKey, Option<&[u64]>)> = None;
    // Hard cap on iterations so that degenerate float behaviour can never hang a query.
    let mut budget = 1_000_000u32;
    while t <= t_max && budget > 0 {
        budget -= 1;
        let g = go + gd * t;
        if !g.is_finite() || g.abs().max_element() > (1 << 20) as f32 {
            return None;
        }
        let bk = brick_of(floor(g));
        let sk = occ.sector_of(bk);
        let mask = match sector {
            Some((k, m)) if k == sk => m,
            _ => {
                let m = occ.masks.get(&sk).map(|m| &m[..]);
                sector = Some((sk, m));
                m
            }
        };
        let present = mask.is_some_and(|m| {
            let bit = Occupancy::bit(bk, sk, n);
            m[bit / 64] >> (bit % 64) & 1 == 1
        });
        if !present {
            // No sample whose cell starts in this brick can be valid: jump past it, or
            // past its whole sector when that holds no brick at all.
            prev = None;
            let (lo, side) =
                if mask.is_some() { (bk.0 * BRICK_SIDE, BRICK_SIDE) } else { (sk.0 * n * BRICK_SIDE, n * BRICK_SIDE) };
            t = box_exit(go, gd, lo, lo + side).max(t) + 1e-3 * vs;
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

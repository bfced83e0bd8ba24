//! Trilinear TSDF sampling with a one-brick cache (most lookups along a ray or in a
//! batch of nearby points hit the same brick as the previous one).

use crate::keys::{BrickKey, BRICK_SIDE};
use crate::map::TsdfMap;
use crate::voxel;
use glam::{IVec3, Vec3};

/// The 8 voxel values around a point (corner `c` at offset `(c&1, c>>1&1, c>>2)`) and
/// the point's fractional position in that cell.
pub(crate) struct Corners {
    pub values: [f32; 8],
    pub frac: Vec3,
}

impl Corners {
    /// Trilinear value.
    pub fn value(&self) -> f32 {
        let v = &self.values;
        let f = self.frac;
        let x00 = v[0] + (v[1] - v[0]) * f.x;
        let x10 = v[2] + (v[3] - v[2]) * f.x;
        let x01 = v[4] + (v[5] - v[4]) * f.x;
        let x11 = v[6] + (v[7] - v[6]) * f.x;
        let y0 = x00 + (x10 - x00) * f.y;
        let y1 = x01 + (x11 - x01) * f.y;
        y0 + (y1 - y0) * f.z
    }
    /// Analytic gradient of the trilinear interpolant, per voxel.
    pub fn gradient(&self) -> Vec3 {
        let v = &self.values;
        let f = self.frac;
        let lerp = |a: f32, b: f32, t: f32| a + (b - a) * t;
        let gx = lerp(lerp(v[1] - v[0], v[3] - v[2], f.y), lerp(v[5] - v[4], v[7] - v[6], f.y), f.z);
        let gy = lerp(lerp(v[2] - v[0], v[3] - v[1], f.x), lerp(v[6] - v[4], v[7] - v[5], f.x), f.z);
        let gz = lerp(lerp(v[4] - v[0], v[5] - v[1], f.x), lerp(v[6] - v[2], v[7] - v[3], f.x), f.y);
        Vec3::new(gx, gy, gz)
    }
}

// Bricks are 8 voxels a side, so a voxel's brick and offset are a shift and a mask
// (arithmetic shift floors negative coordinates, as `div_euclid` does, at a fraction of
// its cost: integer division was a tenth of a hit test's time).
const _: () = assert!(BRICK_SIDE == 8);

/// Brick holding a global voxel.
#[inline]
pub(crate) fn brick_of(v: IVec3) -> BrickKey {
    BrickKey(IVec3::new(v.x >> 3, v.y >> 3, v.z >> 3))
}

/// Offset of a global voxel inside its brick.
#[inline]
fn local(v: IVec3) -> IVec3 {
    IVec3::new(v.x & 7, v.y & 7, v.z & 7)
}

/// `floor` by conversion (libm's `floorf` is a call without SSE4.1; this is a tenth of
/// the cost). Exact for |x| < 2^31 (far beyond the
/// addressable map; larger values saturate and find no brick).
#[inline]
pub(crate) fn floor(g: Vec3) -> IVec3 {
    let i = g.as_ivec3();
    i - IVec3::new((g.x < i.x as f32) as i32, (g.y < i.y as f32) as i32, (g.z < i.z as f32) as i32)
}

pub(crate) struct Sampler<'a> {
    map: &'a TsdfMap,
    inv_voxel: f32,
    min_raw: u32,
    cached: Option<(BrickKey, Option<u32>)>,
}

impl<'a> Sampler<'a> {
    pub fn new(map: &'a TsdfMap, min_weight: f32) -> Self {
        // Same integer test as the mesher: at least `min_weight`, and never a voxel that
        // was never observed (weight 0).
        let min_raw = ((min_weight * voxel::WEIGHT_SCALE).ceil() as u32).max(1);
        Sampler { map, inv_voxel: 1.0 / map.voxel_size_m(), min_raw, cached: None }
    }

    pub fn map(&self) -> &'a TsdfMap {
        self.map
    }

    /// Point in voxel units (voxel centres at integers).
    #[inline]
    pub fn to_grid(&self, p: Vec3) -> Vec3 {
        p * self.inv_voxel
    }

    #[inline]
    fn slot(&mut self, key: BrickKey) -> Option<u32> {
        if let Some((k, s)) = self.cached {
            if k == key {
                return s;
            }
        }
        let s = self.map.slot(key);
        self.cached = Some((key, s));
        s
    }

    /// Normalised TSDF of a voxel, if observed with enough weight.
    #[inline]
    fn voxel(&mut self, v: IVec3) -> Option<f32> {
        let slot = self.slot(brick_of(v))?;
        let l = local(v);
        let word = self.map.slot_voxels(slot)[(l.x + 8 * (l.y + 8 * l.z)) as usize];
        ((word >> 16) >= self.min_raw).then(|| voxel::tsdf(word))
    }

    /// The 8 voxels around a world point, if all are valid.
    pub fn corners(&mut self, p: Vec3) -> Option<Corners> {
        let g = self.to_grid(p);
        let b = floor(g);
        let frac = g - b.as_vec3();
        let mut values = [0.0f32; 8];
        let l = local(b);
        if l.max_element() < BRICK_SIDE - 1 {
            // The whole cell lies in one brick: one lookup.
            let slot = self.slot(brick_of(b))?;
            let vox = self.map.slot_voxels(slot);
            for (c, val) in values.iter_mut().enumerate() {
                let (x, y, z) = (l.x + (c as i32 & 1), l.y + (c as i32 >> 1 & 1), l.z + (c as i32 >> 2));
                let word = vox[(x + 8 * (y + 8 * z)) as usize];
                if (word >> 16) < self.min_raw {
                    return None;
                }
                *val = voxel::tsdf(word);
            }
        } else {
            for (c, val) in values.iter_mut().enumerate() {
                *val = self.voxel(b + IVec3::new(c as i32 & 1, c as i32 >> 1 & 1, c as i32 >> 2))?;
            }
        }
        Some(Corners { values, frac })
    }

    /// Trilinear normalised TSDF at a world point.
    #[inline]
    pub fn value(&mut self, p: Vec3) -> Option<f32> {
        self.corners(p).map(|c| c.value())
    }

    /// Central-difference gradient (per metre, of the normalised TSDF) over one voxel
    /// each way; smoother across cells than the trilinear cell gradient. `None` when a
    /// stencil sample is unknown.
    pub fn gradient(&mut self, p: Vec3) -> Option<Vec3> {
        let h = self.map.voxel_size_m();
        let mut g = Vec3::ZERO;
        for axis in 0..3 {
            let mut d = Vec3::ZERO;
            d[axis] = h;
            g[axis] = (self.value(p + d)? - self.value(p - d)?) / (2.0 * h);
        }
        Some(g)
    }
}

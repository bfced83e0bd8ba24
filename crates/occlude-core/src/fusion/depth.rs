//! The projective kernel of the static path: one brick per task, a row of 8 voxels
//! projected and fused in lane form so the compiler keeps it in SIMD registers.

use super::{observation_weight, Projection};
use crate::config::{FusionConfig, Weighting};
use crate::keys::BrickKey;
use crate::voxel;
use glam::Vec3;

/// Projective update of one brick. The camera-space position is stepped incrementally
/// (one rotation column per voxel) rather than transformed per voxel. `depth` is the
/// masked image, followed by the band scale image when the band follows the normal.
pub(super) fn integrate_brick(
    vox: &mut [u32],
    key: BrickKey,
    vs: f32,
    trunc: f32,
    p: &Projection,
    depth: &[f32],
    cfg: &FusionConfig,
) -> bool {
    let origin = key.origin_voxel().0.as_vec3() * vs;
    let pc0 = p.rot * origin + p.trans;
    let (ax, ay, az) = (p.rot.x_axis * vs, p.rot.y_axis * vs, p.rot.z_axis * vs);
    // Cull bricks entirely behind the camera or outside the image.
    let mut umin = f32::MAX;
    let mut umax = f32::MIN;
    let mut vmin = f32::MAX;
    let mut vmax = f32::MIN;
    let mut any_front = false;
    for c in 0..8 {
        let q = pc0
            + ax * if c & 1 != 0 { 7.5 } else { -0.5 }
            + ay * if c & 2 != 0 { 7.5 } else { -0.5 }
            + az * if c & 4 != 0 { 7.5 } else { -0.5 };
        if q.z > cfg.min_depth_m {
            any_front = true;
            let u = p.fx * q.x / q.z + p.cx;
            let v = p.fy * q.y / q.z + p.cy;
            umin = umin.min(u);
            umax = umax.max(u);
            vmin = vmin.min(v);
            vmax = vmax.max(v);
        } else {
            // A corner behind the camera: projected bounds are unbounded.
            umin = f32::MIN;
            umax = f32::MAX;
            vmin = f32::MIN;
            vmax = f32::MAX;
        }
    }
    if !any_front || umax < -0.5 || vmax < -0.5 || umin > p.width as f32 - 0.5 || vmin > p.height as f32 - 0.5 {
        return false;
    }
    let inv_trunc = 1.0 / trunc;
    let carve = cfg.carve_weight > 0.0;
    let (depth, scale) = depth.split_at((p.width * p.height).min(depth.len()));
    let scaled = !scale.is_empty();
    let (wmax, hmax) = (p.width as f32 - 0.5, p.height as f32 - 0.5);
    // Homogeneous pixel coordinates (u·z, v·z, z) are linear in the voxel position, so
    // stepping one voxel along x adds a constant: one division per voxel remains.
    let lin = |q: Vec3| Vec3::new(p.fx * q.x + p.cx * q.z, p.fy * q.y + p.cy * q.z, q.z);
    let (hx, hy, hz) = (lin(ax), lin(ay), lin(az));
    let h0 = lin(pc0);
    let constant_weight = matches!(cfg.weighting, Weighting::Constant);
    let (width, min_depth) = (p.width as i32, cfg.min_depth_m);
    let max_w = cfg.max_weight;
    let mut changed = false;
    let mut zs = [0.0f32; 8];
    let mut ds = [0.0f32; 8];
    let mut ss = [1.0f32; 8];
    let mut pix = [0usize; 8];
    let mut seen = [false; 8];
    for z in 0..8 {
        for y in 0..8 {
            let h = h0 + hz * z as f32 + hy * y as f32;
            // Project the row of 8 voxels lane by lane in straight-line code (non-short-
            // circuit tests, casts that need no saturation), so the compiler keeps it in
            // SIMD registers; only the depth loads stay scalar.
            for i in 0..8 {
                let c = h + hx * i as f32;
                zs[i] = c.z;
                let inv = 1.0 / c.z;
                let (u, v) = (c.x * inv, c.y * inv);
                seen[i] = (c.z > min_depth) & (u >= -0.5) & (v >= -0.5) & (u < wmax) & (v < hmax);
                // Only read where `seen`: then u + 0.5 and v + 0.5 lie in [0, size).
                pix[i] = trunc_small(v + 0.5).wrapping_mul(width).wrapping_add(trunc_small(u + 0.5)) as usize;
            }
            for i in 0..8 {
                ds[i] = if seen[i] { depth[pix[i]] } else { 0.0 };
            }
            if scaled {
                for i in 0..8 {
                    ss[i] = if seen[i] { scale[pix[i]] } else { 1.0 };
                }
            }
            let row = &mut vox[8 * y + 64 * z..][..8];
            if carve {
                changed |= fuse_row_carving(row, &ds, &ss, &zs, trunc, cfg);
                continue;
            }
            // Branch-free update: every voxel computes its fused value and keeps it only
            // when it saw valid depth within the band (mispredicted branches on the
            // band test used to cost more than the arithmetic).
            let mut diff = false;
            for i in 0..8 {
                let (d, old) = (ds[i], row[i]);
                let sdf = (d - zs[i]) * ss[i];
                let w = if constant_weight { 1.0 } else { observation_weight(d, cfg.weighting) };
                let fused = fuse_word(old, (sdf * inv_trunc).min(1.0), w, max_w);
                let keep = (d > 0.0) & (sdf >= -trunc);
                let new = if keep { fused } else { old };
                diff |= new != old;
                row[i] = new;
            }
            changed |= diff;
        }
    }
    changed
}

/// `x as i32` for |x| < 2²² (and NaN → 0): truncation by float adds and a bit
/// reinterpretation, which vectorise on baseline x86-64, where the saturating `as`
/// cast does not.
#[inline(always)]
fn trunc_small(x: f32) -> i32 {
    const ROUND: f32 = 8_388_608.0; // 2²³: adding it rounds [0, 2²³) to an integer
    const BIAS: f32 = 12_582_912.0; // 1.5·2²³: an integer plus it has the integer in its low bits
    let a = x.abs();
    let r = (a + ROUND) - ROUND;
    let f = r - if r > a { 1.0 } else { 0.0 };
    let i = ((f + BIAS).to_bits() as i32).wrapping_sub(BIAS.to_bits() as i32);
    let i = if x < 0.0 { i.wrapping_neg() } else { i };
    if x.is_nan() {
        0
    } else {
        i
    }
}

/// [`voxel::fuse`] with its rounding done by [`trunc_small`] (its operands are at most
/// 2¹⁶ in magnitude): the same arithmetic, the same bits (tested), but vectorisable.
#[inline(always)]
fn fuse_word(v: u32, obs_tsdf: f32, obs_weight: f32, max_weight: f32) -> u32 {
    let round = |x: f32| trunc_small(x + 0.5f32.copysign(x));
    let w0 = (v >> 16) as f32;
    let t0 = (v as u16 as i16) as f32;
    let wo = obs_weight * voxel::WEIGHT_SCALE;
    let w1 = w0 + wo;
    let t1 = t0 + (obs_tsdf * voxel::TSDF_SCALE - t0) * (wo / w1);
    let t = round(t1.clamp(-voxel::TSDF_SCALE, voxel::TSDF_SCALE)) as u32 & 0xffff;
    let w = round(w1.min(max_weight * voxel::WEIGHT_SCALE)) as u32;
    t | (w << 16)
}

/// Row update with space carving: free-space voxels lose weight instead of being fused.
fn fuse_row_carving(
    row: &mut [u32],
    ds: &[f32; 8],
    ss: &[f32; 8],
    zs: &[f32; 8],
    trunc: f32,
    cfg: &FusionConfig,
) -> bool {
    let mut changed = false;
    for (i, cell) in row.iter_mut().enumerate() {
        let d = ds[i];
        let sdf = (d - zs[i]) * ss[i];
        if d <= 0.0 || sdf < -trunc {
            continue;
        }
        let w = observation_weight(d, cfg.weighting);
        let new = if sdf > trunc {
            if *cell == 0 {
                continue;
            }
            voxel::carve(*cell, cfg.carve_weight * w)
        } else {
            voxel::fuse(*cell, sdf / trunc, w, cfg.max_weight)
        };
        changed |= new != *cell;
        *cell = new;
    }
    changed
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn vectorisable_rounding_gives_the_casts_bits() {
        // trunc_small == `as i32` on |x| < 2²² (checked exhaustively once over every such
        // f32; here a stride over them and the neighbourhood of every half-integer).
        let check = |x: f32| assert_eq!(trunc_small(x), x as i32, "{x} ({:#x})", x.to_bits());
        for bits in (0..0x4A80_0000u32).step_by(997) {
            check(f32::from_bits(bits));
            check(-f32::from_bits(bits));
        }
        for k in -70_000..70_000 {
            let h = k as f32 + 0.5;
            for b in [h.to_bits() - 1, h.to_bits(), h.to_bits() + 1] {
                check(f32::from_bits(b));
            }
        }
        assert_eq!(trunc_small(f32::NAN), 0);
        // fuse_word == voxel::fuse over the word and observation ranges the kernel sees.
        for t0 in (i16::MIN..=i16::MAX).step_by(7) {
            for w0 in [0u32, 1, 255, 256, 3000, 16_383, 16_384, 65_535] {
                let v = (t0 as u16 as u32) | (w0 << 16);
                for obs in [-1.0f32, -0.37, -1e-4, 0.0, 0.001, 0.5, 0.99997, 1.0] {
                    for (ow, max_w) in [(1.0f32, 64.0f32), (0.05, 255.0), (4.0, 1.0), (0.3, 64.0), (1.0, 255.99)] {
                        assert_eq!(fuse_word(v, obs, ow, max_w), voxel::fuse(v, obs, ow, max_w), "{v:#x} {obs} {ow}");
                    }
                }
            }
        }
    }
}

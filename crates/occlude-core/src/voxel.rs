//! The 4-byte voxel: i16 normalised TSDF in the low half, u16 weight (8.8 fixed point)
//! in the high half of one u32. The same packing is read by the GPU shaders, which lack
//! f16, and a zero word means "never observed".

/// TSDF quantisation: ±1 (± truncation) maps to ±32767.
pub const TSDF_SCALE: f32 = 32767.0;
/// Weight fixed-point scale (8.8).
pub const WEIGHT_SCALE: f32 = 256.0;

/// Round to nearest by a truncating cast: `f32::round` is a libm call on baseline
/// x86-64 (no SSE4.1), which dominated the fusion kernel.
#[inline(always)]
fn round_i32(x: f32) -> i32 {
    (x + 0.5f32.copysign(x)) as i32
}

/// Pack a TSDF in [-1, 1] and a weight in [0, 255.99].
#[inline]
pub fn pack(tsdf: f32, weight: f32) -> u32 {
    let t = round_i32(tsdf.clamp(-1.0, 1.0) * TSDF_SCALE) as i16 as u16 as u32;
    let w = round_i32((weight * WEIGHT_SCALE).clamp(0.0, 65535.0)) as u32;
    t | (w << 16)
}

/// Normalised TSDF in [-1, 1].
#[inline]
pub fn tsdf(v: u32) -> f32 {
    (v as u16 as i16) as f32 * (1.0 / TSDF_SCALE)
}

/// Accumulated weight.
#[inline]
pub fn weight(v: u32) -> f32 {
    (v >> 16) as f32 * (1.0 / WEIGHT_SCALE)
}

/// Weighted running average of one observation into a voxel, with a weight cap.
/// Works in the packed fixed-point units to keep the kernel's inner loop short.
#[inline]
pub fn fuse(v: u32, obs_tsdf: f32, obs_weight: f32, max_weight: f32) -> u32 {
    let w0 = (v >> 16) as f32;
    let t0 = (v as u16 as i16) as f32;
    let wo = obs_weight * WEIGHT_SCALE;
    let w1 = w0 + wo;
    let t1 = t0 + (obs_tsdf * TSDF_SCALE - t0) * (wo / w1);
    let t = round_i32(t1.clamp(-TSDF_SCALE, TSDF_SCALE)) as i16 as u16 as u32;
    let w = round_i32(w1.min(max_weight * WEIGHT_SCALE)) as u32;
    t | (w << 16)
}

/// Remove `amount` of weight (space carving); a voxel that reaches zero is cleared.
#[inline]
pub fn carve(v: u32, amount: f32) -> u32 {
    let w = weight(v) - amount;
    if w <= 0.0 {
        0
    } else {
        pack(tsdf(v), w)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn roundtrip_and_fuse() {
        let v = pack(-0.25, 3.5);
        assert!((tsdf(v) + 0.25).abs() < 1e-4);
        assert!((weight(v) - 3.5).abs() < 1e-3);
        let f = fuse(v, 0.75, 1.0, 64.0);
        assert!((tsdf(f) - ((-0.25 * 3.5 + 0.75) / 4.5)).abs() < 1e-4);
        assert!((weight(f) - 4.5).abs() < 1e-3);
        assert_eq!(weight(fuse(pack(0.0, 64.0), 1.0, 1.0, 64.0)), 64.0);
        assert_eq!(carve(pack(0.1, 1.0), 2.0), 0);
        assert_eq!(pack(0.0, 0.0), 0);
    }
}

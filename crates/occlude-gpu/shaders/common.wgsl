// Shared voxel helpers, prepended to every kernel that reads or writes voxels.
// The voxel word is exactly occlude_core::voxel: i16 normalised TSDF (±32767 = ±truncation)
// in the low half, u16 weight in 8.8 fixed point in the high half; 0 = never observed.

const TSDF_SCALE: f32 = 32767.0;
const WEIGHT_SCALE: f32 = 256.0;
const BRICK_VOXELS: u32 = 512u;

// Round half away from zero through a truncating cast, like voxel::round_i32 on the CPU.
fn round_i(x: f32) -> i32 {
    return i32(x + select(0.5, -0.5, x < 0.0));
}

fn voxel_tsdf(v: u32) -> f32 {
    return f32(bitcast<i32>(v << 16u) >> 16u) * (1.0 / TSDF_SCALE);
}

fn voxel_weight(v: u32) -> f32 {
    return f32(v >> 16u) * (1.0 / WEIGHT_SCALE);
}

fn voxel_pack(t: f32, w: f32) -> u32 {
    let ti = u32(round_i(clamp(t, -1.0, 1.0) * TSDF_SCALE)) & 0xffffu;
    let wi = u32(round_i(clamp(w * WEIGHT_SCALE, 0.0, 65535.0)));
    return ti | (wi << 16u);
}

// Weighted running average in fixed-point units with a weight cap (voxel::fuse).
fn voxel_fuse(v: u32, obs_t: f32, obs_w: f32, max_w: f32) -> u32 {
    let w0 = f32(v >> 16u);
    let t0 = f32(bitcast<i32>(v << 16u) >> 16u);
    let wo = obs_w * WEIGHT_SCALE;
    let w1 = w0 + wo;
    let t1 = t0 + (obs_t * TSDF_SCALE - t0) * (wo / w1);
    let ti = u32(round_i(clamp(t1, -TSDF_SCALE, TSDF_SCALE))) & 0xffffu;
    let wi = u32(round_i(min(w1, max_w * WEIGHT_SCALE)));
    return ti | (wi << 16u);
}

// Space carving (voxel::carve): remove weight, clear at zero.
fn voxel_carve(v: u32, amount: f32) -> u32 {
    let w = voxel_weight(v) - amount;
    if w <= 0.0 {
        return 0u;
    }
    return voxel_pack(voxel_tsdf(v), w);
}

// Observation weight: constant, or 1/z² clamped to [0.05, 4] (fusion::observation_weight).
fn observation_weight(z: f32, inverse_depth_squared: bool) -> f32 {
    if inverse_depth_squared {
        return clamp(1.0 / (z * z), 0.05, 4.0);
    }
    return 1.0;
}

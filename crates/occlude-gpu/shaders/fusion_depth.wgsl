// Projective TSDF fusion of one depth frame: one workgroup per visited brick, 8×8 threads
// (one per voxel column x, y) looping over z. The math mirrors
// occlude_core::fusion::integrate_brick step for step (incremental homogeneous pixel
// coordinates, nearest pixel = floor(u + 0.5), same fixed-point rounding) so the CPU can
// serve as the oracle. Race-free: every voxel is written by exactly one invocation.

struct FuseParams {
    rot_x: vec4<f32>,      // camera_from_world rotation, column x (w unused)
    rot_y: vec4<f32>,
    rot_z: vec4<f32>,
    trans: vec4<f32>,      // camera_from_world translation (w unused)
    fx: f32,
    fy: f32,
    cx: f32,
    cy: f32,
    width: u32,
    height: u32,
    brick_count: u32,
    flags: u32,            // bit 0: carving, bit 1: inverse-depth-squared weighting,
                           // bit 2: band along the normal (scale image after the depth)
    voxel_size_m: f32,
    trunc_m: f32,
    min_depth_m: f32,
    max_weight: f32,
    carve_weight: f32,
    pad0: f32,
    pad1: f32,
    pad2: f32,
}

@group(0) @binding(0) var<uniform> P: FuseParams;
@group(0) @binding(1) var<storage, read> depth: array<f32>;
@group(0) @binding(2) var<storage, read_write> voxels: array<u32>;
@group(0) @binding(3) var<storage, read> visit: array<u32>;
@group(0) @binding(4) var<storage, read> slot_keys: array<vec4<i32>>;

fn lin(q: vec3<f32>) -> vec3<f32> {
    return vec3<f32>(P.fx * q.x + P.cx * q.z, P.fy * q.y + P.cy * q.z, q.z);
}

@compute @workgroup_size(8, 8, 1)
fn integrate_depth(
    @builtin(workgroup_id) wid: vec3<u32>,
    @builtin(num_workgroups) nwg: vec3<u32>,
    @builtin(local_invocation_id) lid: vec3<u32>,
) {
    let b = wid.x + wid.y * nwg.x;
    if b >= P.brick_count {
        return;
    }
    let slot = visit[b];
    let key = slot_keys[slot].xyz;
    let vs = P.voxel_size_m;
    let trunc = P.trunc_m;
    let origin = vec3<f32>(key * 8) * vs;
    let rx = P.rot_x.xyz;
    let ry = P.rot_y.xyz;
    let rz = P.rot_z.xyz;
    let pc0 = rx * origin.x + ry * origin.y + rz * origin.z + P.trans.xyz;
    let ax = rx * vs;
    let ay = ry * vs;
    let az = rz * vs;
    // Cull bricks entirely behind the camera or outside the image (same test as the CPU).
    var umin = 3.0e38;
    var umax = -3.0e38;
    var vmin = 3.0e38;
    var vmax = -3.0e38;
    var any_front = false;
    for (var c = 0u; c < 8u; c++) {
        let q = pc0 + ax * select(-0.5, 7.5, (c & 1u) != 0u) + ay * select(-0.5, 7.5, (c & 2u) != 0u)
            + az * select(-0.5, 7.5, (c & 4u) != 0u);
        if q.z > P.min_depth_m {
            any_front = true;
            let u = P.fx * q.x / q.z + P.cx;
            let v = P.fy * q.y / q.z + P.cy;
            umin = min(umin, u);
            umax = max(umax, u);
            vmin = min(vmin, v);
            vmax = max(vmax, v);
        } else {
            umin = -3.0e38;
            umax = 3.0e38;
            vmin = -3.0e38;
            vmax = 3.0e38;
        }
    }
    let wmax = f32(P.width) - 0.5;
    let hmax = f32(P.height) - 0.5;
    if !any_front || umax < -0.5 || vmax < -0.5 || umin > wmax || vmin > hmax {
        return;
    }
    let inv_trunc = 1.0 / trunc;
    let carve = (P.flags & 1u) != 0u;
    let inv_sq = (P.flags & 2u) != 0u;
    let scaled = (P.flags & 4u) != 0u;
    let hx = lin(ax);
    let hy = lin(ay);
    let hz = lin(az);
    let h0 = lin(pc0);
    let x = lid.x;
    let y = lid.y;
    for (var z = 0u; z < 8u; z++) {
        let h = h0 + hz * f32(z) + hy * f32(y);
        let c = h + hx * f32(x);
        let zs = c.z;
        let inv = 1.0 / c.z;
        let u = c.x * inv;
        let v = c.y * inv;
        var d = 0.0;
        var s = 1.0;
        if zs > P.min_depth_m && u >= -0.5 && v >= -0.5 && u < wmax && v < hmax {
            let pix = u32(v + 0.5) * P.width + u32(u + 0.5);
            d = depth[pix];
            if scaled {
                s = depth[P.width * P.height + pix];
            }
        }
        let idx = slot * BRICK_VOXELS + x + 8u * (y + 8u * z);
        let old = voxels[idx];
        let sdf = (d - zs) * s;
        if d <= 0.0 || sdf < -trunc {
            continue;
        }
        let w = observation_weight(d, inv_sq);
        var new_v = old;
        if carve {
            if sdf > trunc {
                if old != 0u {
                    new_v = voxel_carve(old, P.carve_weight * w);
                }
            } else {
                new_v = voxel_fuse(old, sdf / trunc, w, P.max_weight);
            }
        } else {
            new_v = voxel_fuse(old, min(sdf * inv_trunc, 1.0), w, P.max_weight);
        }
        if new_v != old {
            voxels[idx] = new_v;
        }
    }
}

// Projective TSDF fusion with the moving-object mechanisms (FusionConfig::dynamic):
// free-space carving, decay of in-view voxels without a depth return, and change
// detection. Compiled after common.wgsl and fusion_depth.wgsl (FuseParams, bindings 0–4).
// Mirrors occlude_core::fusion::integrate_brick_dynamic step for step: per-voxel
// projection (no incremental stepping, no brick cull), nearest pixel = floor(u + 0.5),
// FAR_DEPTH returns as free space up to max_depth_m, the 3×3 minimum of the depth image
// (0 at the image border or next to an invalid pixel) evaluated inline at the voxel's
// pixel, the same fixed-point rounding.
//
// One workgroup per visited brick, 8×8 threads looping over z. The brick-level decision
// (judged changed, or inside a change window: reset the contradicted voxels) needs the
// whole brick's counts, so the threads add them into workgroup atomics, meet at a
// barrier, and then every thread applies the decision to its own voxels. Thread 0 writes
// the brick's outcome (bit 0: triggered, bit 1: changed) for the CPU, which opens the
// change windows over the 3×3×3 brick neighbourhood exactly as the CPU path does.
// Race-free: every voxel is written by exactly one invocation.

struct DynParams {
    max_depth_m: f32,
    // truncation + confident_margin_voxels · voxel size, metres
    confident_m: f32,
    decay_weight: f32,
    reset_weight: f32,
    change_min_voxels: u32,
    // bit 0: change detection on
    flags: u32,
    pad0: u32,
    pad1: u32,
}

@group(0) @binding(5) var<storage, read_write> brick_out: array<u32>;
@group(0) @binding(6) var<uniform> D: DynParams;

// fusion::FAR_DEPTH: a return beyond max_depth_m.
const FAR_DEPTH: f32 = -1.0;
// Bit of a visit entry: the brick is inside a change window this frame.
const WINDOW_BIT: u32 = 0x80000000u;

var<workgroup> confident_count: atomic<u32>;
var<workgroup> clear_count: atomic<u32>;
var<workgroup> any_contradicted: atomic<u32>;
var<workgroup> any_changed: atomic<u32>;

// fusion::min_filter_3x3 at one pixel.
fn depth_min3(px: u32, py: u32) -> f32 {
    if px < 1u || py < 1u || px + 1u >= P.width || py + 1u >= P.height {
        return 0.0;
    }
    var m = 3.0e38;
    for (var dv = 0u; dv < 3u; dv++) {
        for (var du = 0u; du < 3u; du++) {
            let d = depth[(py + dv - 1u) * P.width + px + du - 1u];
            m = min(m, select(d, D.max_depth_m, d == FAR_DEPTH));
        }
    }
    return max(m, 0.0);
}

@compute @workgroup_size(8, 8, 1)
fn integrate_depth_dynamic(
    @builtin(workgroup_id) wid: vec3<u32>,
    @builtin(num_workgroups) nwg: vec3<u32>,
    @builtin(local_invocation_id) lid: vec3<u32>,
) {
    let b = wid.x + wid.y * nwg.x;
    if b >= P.brick_count {
        return;
    }
    if lid.x == 0u && lid.y == 0u {
        atomicStore(&confident_count, 0u);
        atomicStore(&clear_count, 0u);
        atomicStore(&any_contradicted, 0u);
        atomicStore(&any_changed, 0u);
    }
    workgroupBarrier();
    let entry = visit[b];
    let slot = entry & ~WINDOW_BIT;
    let in_window = (entry & WINDOW_BIT) != 0u;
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
    let wmax = f32(P.width) - 0.5;
    let hmax = f32(P.height) - 0.5;
    let carve = (P.flags & 1u) != 0u;
    let inv_sq = (P.flags & 2u) != 0u;
    let detect = (D.flags & 1u) != 0u;
    let confident = D.confident_m;
    let x = lid.x;
    let y = lid.y;
    // Per z: the value to write if the brick is judged changed (contradicted voxels).
    var reset_value: array<u32, 8>;
    var contradicted = 0u;
    var n_confident = 0u;
    var n_clear = 0u;
    var changed = false;
    for (var z = 0u; z < 8u; z++) {
        let q = pc0 + ax * f32(x) + ay * f32(y) + az * f32(z);
        if q.z <= P.min_depth_m {
            continue;
        }
        let u = P.fx * q.x / q.z + P.cx;
        let v = P.fy * q.y / q.z + P.cy;
        if !(u >= -0.5 && v >= -0.5 && u < wmax && v < hmax) {
            continue;
        }
        let px = u32(u + 0.5);
        let py = u32(v + 0.5);
        let raw = depth[py * P.width + px];
        // Band along the normal: the scale image follows the depth image.
        var s = 1.0;
        if (P.flags & 4u) != 0u {
            s = depth[P.width * P.height + py * P.width + px];
        }
        let far = raw == FAR_DEPTH;
        let d = select(raw, D.max_depth_m, far);
        let idx = slot * BRICK_VOXELS + x + 8u * (y + 8u * z);
        let old = voxels[idx];
        if d <= 0.0 {
            if D.decay_weight > 0.0 && old != 0u {
                let new_v = voxel_carve(old, D.decay_weight);
                if new_v != old {
                    changed = true;
                    voxels[idx] = new_v;
                }
            }
            continue;
        }
        let sdf = (d - q.z) * s;
        // Beyond range says nothing about surfaces, only free space in front of it.
        if sdf < -trunc || (far && sdf <= trunc) {
            continue;
        }
        let w = observation_weight(d, inv_sq);
        var new_v = old;
        if sdf > trunc && carve {
            if old == 0u {
                continue;
            }
            new_v = voxel_carve(old, P.carve_weight * w);
        } else {
            new_v = voxel_fuse(old, min(sdf / trunc, 1.0), w, P.max_weight);
        }
        // Seen in front of the measured surface while the map holds it as inside.
        if detect && sdf > 0.0 && (old >> 16u) != 0u && voxel_tsdf(old) < 0.0 {
            let reset = voxel_pack(voxel_tsdf(old), min(voxel_weight(old), D.reset_weight));
            reset_value[z] = voxel_fuse(reset, min(sdf / trunc, 1.0), w, P.max_weight);
            contradicted |= 1u << z;
            if sdf > confident {
                n_clear += 1u;
                if depth_min3(px, py) - q.z > confident {
                    n_confident += 1u;
                }
            }
        }
        if new_v != old {
            changed = true;
            voxels[idx] = new_v;
        }
    }
    if n_confident > 0u {
        atomicAdd(&confident_count, n_confident);
    }
    if n_clear > 0u {
        atomicAdd(&clear_count, n_clear);
    }
    if contradicted != 0u {
        atomicOr(&any_contradicted, 1u);
    }
    if changed {
        atomicOr(&any_changed, 1u);
    }
    workgroupBarrier();
    let cc = atomicLoad(&confident_count);
    let clr = atomicLoad(&clear_count);
    let need = D.change_min_voxels;
    let triggered = detect && (cc >= need || (in_window && clr >= need));
    let reset = (triggered || in_window) && atomicLoad(&any_contradicted) != 0u;
    if reset {
        for (var z = 0u; z < 8u; z++) {
            if (contradicted & (1u << z)) != 0u {
                voxels[slot * BRICK_VOXELS + x + 8u * (y + 8u * z)] = reset_value[z];
            }
        }
    }
    if x == 0u && y == 0u {
        let brick_changed = reset || atomicLoad(&any_changed) != 0u;
        brick_out[b] = select(0u, 1u, triggered) | select(0u, 2u, brick_changed);
    }
}

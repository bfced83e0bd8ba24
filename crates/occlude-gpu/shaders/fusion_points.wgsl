// Point-cloud (ray) fusion, mirroring occlude_core::fusion::integrate_ray_in_brick.
//
// Race-freedom by design: the CPU groups the (brick, ray) pairs by brick, so each
// visited brick appears exactly once in `groups`, and exactly one invocation owns it.
// That invocation applies all of the brick's rays sequentially, in ascending point order
// (the same order the CPU uses, so the running averages round identically). No two
// invocations ever touch the same voxel, so no atomics are needed and the result does not
// depend on scheduling.

struct PointParams {
    origin: vec4<f32>,     // sensor origin, world metres (w unused)
    voxel_size_m: f32,
    trunc_m: f32,
    max_weight: f32,
    group_count: u32,
    flags: u32,            // bit 1: inverse-depth-squared weighting
    inf_bits: u32,         // bit pattern of +infinity (WGSL has no infinity literal)
    pad0: u32,
    pad1: u32,
}

struct Group {
    slot: u32,
    start: u32,
    end: u32,
    pad: u32,
}

@group(0) @binding(0) var<uniform> P: PointParams;
@group(0) @binding(1) var<storage, read_write> voxels: array<u32>;
@group(0) @binding(2) var<storage, read> slot_keys: array<vec4<i32>>;
@group(0) @binding(3) var<storage, read> groups: array<Group>;
@group(0) @binding(4) var<storage, read> ray_points: array<u32>;
@group(0) @binding(5) var<storage, read> points: array<vec4<f32>>;

fn next_boundary(a: f32, c: i32, s: i32) -> f32 {
    if s > 0 {
        return f32(c + 1) - a;
    }
    return a - f32(c);
}

fn inv_abs(x: f32) -> f32 {
    if x != 0.0 {
        return 1.0 / abs(x);
    }
    return bitcast<f32>(P.inf_bits);
}

fn apply_ray(slot: u32, base: vec3<i32>, hit: vec3<f32>) {
    let o = P.origin.xyz;
    let vs = P.voxel_size_m;
    let trunc = P.trunc_m;
    let diff = hit - o;
    let r = sqrt(dot(diff, diff));
    let dir = diff / r;
    let pa = o + dir * max(r - trunc, 0.0);
    let pb = o + dir * (r + trunc);
    let w = observation_weight(r, (P.flags & 2u) != 0u);
    let inv_trunc = 1.0 / trunc;
    // Amanatides–Woo traversal in voxel units (voxel centres at integers), as traverse_grid.
    let a = pa / vs + 0.5;
    let b = pb / vs + 0.5;
    var cell = vec3<i32>(floor(a));
    let end = vec3<i32>(floor(b));
    let d = b - a;
    let step = vec3<i32>(select(-1, 1, d.x >= 0.0), select(-1, 1, d.y >= 0.0), select(-1, 1, d.z >= 0.0));
    let t_delta = vec3<f32>(inv_abs(d.x), inv_abs(d.y), inv_abs(d.z));
    var t_max = vec3<f32>(
        next_boundary(a.x, cell.x, step.x) * t_delta.x,
        next_boundary(a.y, cell.y, step.y) * t_delta.y,
        next_boundary(a.z, cell.z, step.z) * t_delta.z,
    );
    let span = abs(end - cell);
    let max_steps = span.x + span.y + span.z + 1;
    for (var i = 0; i <= max_steps; i++) {
        let l = cell - base;
        if all(l >= vec3<i32>(0)) && all(l < vec3<i32>(8)) {
            let centre = vec3<f32>(cell) * vs;
            let sdf = r - dot(centre - o, dir);
            let idx = slot * BRICK_VOXELS + u32(l.x + 8 * (l.y + 8 * l.z));
            voxels[idx] = voxel_fuse(voxels[idx], clamp(sdf * inv_trunc, -1.0, 1.0), w, P.max_weight);
        }
        if all(cell == end) {
            break;
        }
        if t_max.x < t_max.y && t_max.x < t_max.z {
            cell.x += step.x;
            t_max.x += t_delta.x;
        } else if t_max.y < t_max.z {
            cell.y += step.y;
            t_max.y += t_delta.y;
        } else {
            cell.z += step.z;
            t_max.z += t_delta.z;
        }
    }
}

@compute @workgroup_size(64, 1, 1)
fn integrate_points(@builtin(global_invocation_id) gid: vec3<u32>, @builtin(num_workgroups) nwg: vec3<u32>) {
    let g = gid.x + gid.y * nwg.x * 64u;
    if g >= P.group_count {
        return;
    }
    let grp = groups[g];
    let base = slot_keys[grp.slot].xyz * 8;
    for (var i = grp.start; i < grp.end; i++) {
        apply_ray(grp.slot, base, points[ray_points[i]].xyz);
    }
}

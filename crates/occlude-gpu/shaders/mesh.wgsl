// Marching cubes on the GPU, mirroring occlude_core::mesh (same generated case table, same
// corner and edge conventions, same interpolation clamp, same one-sided gradients).
// Three kernels over the bricks of all dirty sectors of one update, one dispatch each:
//   count: one workgroup per brick (8×8 threads × 8 z) that first gathers the brick and
//          its apron into workgroup memory; triangles per brick and per column of cubes;
//   scan:  one thread per sector, exclusive prefix sum of its bricks' counts, each
//          brick's sector, and the sector total (read back for all sectors in one copy);
//   emit:  one workgroup per brick over all dirty sectors, for the arena chunk of its
//          dispatch (one dispatch per chunk, in practice one), each sector written at its
//          range from the per-sector parameter array. It skips bricks count found empty
//          before their gather and takes the column counts from count, so it classifies
//          only the cubes of non-empty columns' bricks again; each brick writes at its
//          range start plus its scanned offset plus a workgroup prefix of its threads, so
//          the output order is deterministic (the same as one sector at a time). Writes
//          past a range's capacity are dropped; the host sees total > capacity and
//          re-emits that sector into a larger range before it is ever drawn.
// Vertices are not welded on the GPU: each triangle has its own three vertices (24-byte
// position + normal) and the indices are the identity (chunk vertex numbers);
// `GpuReconstruction::mesh` welds on readback (border and interior duplicates are
// bit-identical, as on the CPU).

struct MeshParams {
    voxel_size_m: f32,
    min_weight: f32,
    brick_count: u32,
    sector_count: u32,
}

struct MeshBrick {
    slot: u32,
    key_x: i32,
    key_y: i32,
    key_z: i32,
}

struct SectorParams {
    capacity_tris: u32,
    first_tri: u32,
    chunk: u32,
    flags: u32,
}

struct ChunkParams {
    chunk: u32,
    pad0: u32,
    pad1: u32,
    pad2: u32,
}

@group(0) @binding(0) var<uniform> P: MeshParams;
@group(0) @binding(1) var<storage, read> voxels: array<u32>;
// 27 slots per brick slot: neighbour (dx, dy, dz) ∈ {-1,0,1}³ at (dx+1) + 3(dy+1) + 9(dz+1);
// 0xffffffff where the neighbour brick is not allocated.
@group(0) @binding(2) var<storage, read> neighbours: array<u32>;
@group(0) @binding(3) var<storage, read> bricks: array<MeshBrick>;
// Per brick, BRICK_WORDS words: [0] triangle count, [1] offset inside its sector, [2] its
// sector, [3] unused, [4..68] the triangle count of each (x, y) column of cubes. Written by
// count and scan; emit reads it through `brick_data_in`, declared read-only, so that emit
// shares no writable binding with anything but its chunk's output.
@group(0) @binding(4) var<storage, read_write> brick_data: array<u32>;
@group(0) @binding(4) var<storage, read> brick_data_in: array<u32>;
// Per sector: (first brick, brick count).
@group(0) @binding(5) var<storage, read> sector_ranges: array<vec2<u32>>;
@group(0) @binding(6) var<storage, read_write> sector_counts: array<u32>;
// 256 rows × 16 edge indices (-1 terminated), then 12 × (corner a, corner b), then the
// triangle count of each of the 256 cases.
@group(0) @binding(7) var<storage, read> tables: array<i32>;
// Per sector of the update: its range, chunk and flags (bit 0: skip).
@group(0) @binding(8) var<storage, read> sectors: array<SectorParams>;

@group(1) @binding(0) var<uniform> C: ChunkParams;
@group(1) @binding(1) var<storage, read_write> out_vertices: array<f32>;
@group(1) @binding(2) var<storage, read_write> out_indices: array<u32>;

const BRICK_WORDS: u32 = 68u;
const SECTOR_SKIP: u32 = 1u;
const MISSING: f32 = 8.0;
const NO_SLOT: u32 = 0xffffffffu;

var<workgroup> wg_counts: array<u32, 64>;
var<workgroup> wg_base: array<u32, 64>;
// The brick plus its apron (voxels -1..=9 per axis), gathered once per workgroup.
var<workgroup> block: array<f32, 1331>;
var<workgroup> nbr_slots: array<u32, 27>;
var<workgroup> sign_bits: atomic<u32>;
var<workgroup> sign_flags: u32;

// TSDF of a voxel at brick-local coordinates p ∈ [-1, 9]³, MISSING when unallocated or
// under the weight threshold (mesh::gather).
fn fetch(p: vec3<i32>) -> f32 {
    let bo = (p + vec3<i32>(8)) / 8 - vec3<i32>(1);
    let l = p - bo * 8;
    let ni = u32((bo.x + 1) + 3 * ((bo.y + 1) + 3 * (bo.z + 1)));
    let s = nbr_slots[ni];
    if s == NO_SLOT {
        return MISSING;
    }
    let v = voxels[s * 512u + u32(l.x + 8 * (l.y + 8 * l.z))];
    if voxel_weight(v) < P.min_weight || (v >> 16u) == 0u {
        return MISSING;
    }
    return voxel_tsdf(v);
}

fn gi(p: vec3<i32>) -> u32 {
    return u32((p.x + 1) + 11 * ((p.y + 1) + 11 * (p.z + 1)));
}

fn val(p: vec3<i32>) -> f32 {
    return block[gi(p)];
}

// Gather the 11³ block cooperatively (64 threads) and return, uniformly across the
// workgroup, whether the cube corners (0..=8) hold both signs (bit 0: negative seen,
// bit 1: non-negative seen). A brick without a sign change is skipped, as on the CPU.
fn load_block(slot: u32, li: u32) -> u32 {
    // The brick's 27-neighbour row once per workgroup, not once per gathered voxel.
    if li < 27u {
        nbr_slots[li] = neighbours[slot * 27u + li];
    }
    workgroupBarrier();
    var bits = 0u;
    for (var i = li; i < 1331u; i += 64u) {
        let p = vec3<i32>(i32(i % 11u), i32((i / 11u) % 11u), i32(i / 121u)) - vec3<i32>(1);
        let v = fetch(p);
        block[i] = v;
        if v <= 2.0 && all(p >= vec3<i32>(0)) && all(p <= vec3<i32>(8)) {
            bits |= select(2u, 1u, v < 0.0);
        }
    }
    atomicOr(&sign_bits, bits);
    workgroupBarrier();
    if li == 0u {
        sign_flags = atomicLoad(&sign_bits);
    }
    return workgroupUniformLoad(&sign_flags);
}

fn corner(c: u32) -> vec3<i32> {
    return vec3<i32>(i32(c & 1u), i32((c >> 1u) & 1u), i32((c >> 2u) & 1u));
}

const CASE_TRIANGLES: u32 = 4120u;

fn row_triangles(case_index: u32) -> u32 {
    return u32(tables[CASE_TRIANGLES + case_index]);
}

// Case index of the cube at p, or 0 when a corner is missing (no triangles).
fn cube_case(p: vec3<i32>, vals: ptr<function, array<f32, 8>>) -> u32 {
    var case_index = 0u;
    for (var c = 0u; c < 8u; c++) {
        let v = val(p + corner(c));
        if v > 2.0 {
            return 0u;
        }
        (*vals)[c] = v;
        if v < 0.0 {
            case_index |= 1u << c;
        }
    }
    if case_index == 255u {
        return 0u;
    }
    return case_index;
}

fn gradient(p: vec3<i32>) -> vec3<f32> {
    var g = vec3<f32>(0.0);
    let c = val(p);
    for (var axis = 0; axis < 3; axis++) {
        var d = vec3<i32>(0);
        d[axis] = 1;
        let v1 = val(p + d);
        let v0 = val(p - d);
        let m1 = v1 > 2.0;
        let m0 = v0 > 2.0;
        var gv = 0.0;
        if !m1 && !m0 {
            gv = 0.5 * (v1 - v0);
        } else if !m1 {
            gv = v1 - c;
        } else if !m0 {
            gv = c - v0;
        }
        g[axis] = gv;
    }
    return g;
}

fn brick_index(wid: vec3<u32>, nwg: vec3<u32>) -> u32 {
    return wid.x + wid.y * nwg.x;
}

fn column_triangles(x: i32, y: i32) -> u32 {
    var n = 0u;
    var vals: array<f32, 8>;
    for (var z = 0; z < 8; z++) {
        n += row_triangles(cube_case(vec3<i32>(x, y, z), &vals));
    }
    return n;
}

@compute @workgroup_size(8, 8, 1)
fn count(
    @builtin(workgroup_id) wid: vec3<u32>,
    @builtin(num_workgroups) nwg: vec3<u32>,
    @builtin(local_invocation_index) li: u32,
    @builtin(local_invocation_id) lid: vec3<u32>,
) {
    let b = brick_index(wid, nwg);
    if b >= P.brick_count {
        return;
    }
    let slot = bricks[b].slot;
    if load_block(slot, li) != 3u {
        if li == 0u {
            brick_data[b * BRICK_WORDS] = 0u;
        }
        return;
    }
    let n = column_triangles(i32(lid.x), i32(lid.y));
    wg_counts[li] = n;
    brick_data[b * BRICK_WORDS + 4u + li] = n;
    workgroupBarrier();
    if li == 0u {
        var total = 0u;
        for (var i = 0u; i < 64u; i++) {
            total += wg_counts[i];
        }
        brick_data[b * BRICK_WORDS] = total;
    }
}

@compute @workgroup_size(64, 1, 1)
fn scan(@builtin(global_invocation_id) gid: vec3<u32>) {
    let s = gid.x;
    if s >= P.sector_count {
        return;
    }
    let r = sector_ranges[s];
    var running = 0u;
    for (var i = r.x; i < r.x + r.y; i++) {
        brick_data[i * BRICK_WORDS + 1u] = running;
        brick_data[i * BRICK_WORDS + 2u] = s;
        running += brick_data[i * BRICK_WORDS];
    }
    sector_counts[s] = running;
}

fn put_vertex(vi: u32, p: vec3<f32>, n: vec3<f32>) {
    let o = vi * 6u;
    out_vertices[o] = p.x;
    out_vertices[o + 1u] = p.y;
    out_vertices[o + 2u] = p.z;
    out_vertices[o + 3u] = n.x;
    out_vertices[o + 4u] = n.y;
    out_vertices[o + 5u] = n.z;
    out_indices[vi] = vi;
}

@compute @workgroup_size(8, 8, 1)
fn emit(
    @builtin(workgroup_id) wid: vec3<u32>,
    @builtin(num_workgroups) nwg: vec3<u32>,
    @builtin(local_invocation_index) li: u32,
    @builtin(local_invocation_id) lid: vec3<u32>,
) {
    let b = brick_index(wid, nwg);
    if b >= P.brick_count {
        return;
    }
    let base = b * BRICK_WORDS;
    // A brick without triangles (count's result) is skipped before its gather, as is a
    // brick of a sector not emitted into this dispatch's chunk.
    if brick_data_in[base] == 0u {
        return;
    }
    let sp = sectors[brick_data_in[base + 2u]];
    if (sp.flags & SECTOR_SKIP) != 0u || sp.chunk != C.chunk {
        return;
    }
    let br = bricks[b];
    let slot = br.slot;
    let x = i32(lid.x);
    let y = i32(lid.y);
    if load_block(slot, li) != 3u {
        return;
    }
    wg_counts[li] = brick_data_in[base + 4u + li];
    workgroupBarrier();
    if li == 0u {
        var running = brick_data_in[base + 1u];
        for (var i = 0u; i < 64u; i++) {
            wg_base[i] = running;
            running += wg_counts[i];
        }
    }
    workgroupBarrier();
    var tri = wg_base[li];
    // A column ends once its triangles (count's figure) are out; empty columns do nothing.
    let end = tri + wg_counts[li];
    let origin = vec3<i32>(br.key_x, br.key_y, br.key_z) * 8;
    let vs = P.voxel_size_m;
    var vals: array<f32, 8>;
    // Each intersected edge of a cube is computed once, though up to five triangles of
    // the cube may use it (same arithmetic, so the output is unchanged).
    var edge_pos: array<vec3<f32>, 12>;
    var edge_nrm: array<vec3<f32>, 12>;
    for (var z = 0; z < 8; z++) {
        if tri >= end {
            break;
        }
        let p = vec3<i32>(x, y, z);
        let case_index = cube_case(p, &vals);
        if case_index == 0u {
            continue;
        }
        var done = 0u;
        for (var i = 0u; i < 15u; i++) {
            let e = tables[case_index * 16u + i];
            if e < 0 {
                break;
            }
            // Past the capacity nothing is written: the host re-emits into a larger buffer.
            if tri < sp.capacity_tris {
                if (done & (1u << u32(e))) == 0u {
                    done |= 1u << u32(e);
                    let ca = u32(tables[4096 + 2 * e]);
                    let cb = u32(tables[4096 + 2 * e + 1]);
                    let owner = p + corner(ca);
                    let axis = e / 4;
                    let va = vals[ca];
                    let vb = vals[cb];
                    let t = clamp(va / (va - vb), 1e-3, 1.0 - 1e-3);
                    var pos = vec3<f32>(origin + owner);
                    pos[axis] += t;
                    let ga = gradient(owner);
                    let gb = gradient(p + corner(cb));
                    let g = ga * (1.0 - t) + gb * t;
                    let len = sqrt(dot(g, g));
                    var n = vec3<f32>(0.0, 0.0, 1.0);
                    if len > 0.0 {
                        n = g * (1.0 / len);
                    }
                    edge_pos[e] = pos * vs;
                    edge_nrm[e] = n;
                }
                put_vertex((sp.first_tri + tri) * 3u + i % 3u, edge_pos[e], edge_nrm[e]);
            }
            if i % 3u == 2u {
                tri += 1u;
            }
        }
    }
}

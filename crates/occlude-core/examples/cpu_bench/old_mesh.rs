//! The mesher as it was before the brick pre-skip, thread-local scratch and in-sector
//! parallelism (frozen copy of `occlude_core::mesh` at 2023f76), for timing the old and
//! new paths side by side and checking that their output is identical.
#![allow(dead_code)]

use glam::{IVec3, Vec3};
use occlude_core::keys::{BrickKey, SectorKey, BRICK_SIDE};
use occlude_core::mc_tables::{corner_offset, edge_axis, tri_table, EDGE_CORNERS};
use occlude_core::{voxel, Mesh, TsdfMap};
use rustc_hash::FxHashMap;

/// Mesh one sector with the old code.
pub fn mesh_sector(map: &TsdfMap, key: SectorKey, min_weight_for_mesh: f32) -> Mesh {
    mesh_sector_with(map, key, min_weight_for_mesh, &mut Scratch::default())
}

const G: usize = 11; // gathered block edge: voxels −1 ..= 9 around a brick
const NONE: f32 = f32::NAN;

/// Per-thread scratch for meshing one sector.
#[derive(Debug)]
struct Scratch {
    block: Vec<f32>,
    flags: Vec<u8>,
    verts: FxHashMap<u32, u32>,
}

impl Default for Scratch {
    fn default() -> Self {
        Scratch { block: vec![NONE; G * G * G], flags: vec![0; 9 * 9 * 9], verts: FxHashMap::default() }
    }
}

#[inline]
fn gi(x: i32, y: i32, z: i32) -> usize {
    ((x + 1) + G as i32 * ((y + 1) + G as i32 * (z + 1))) as usize
}

fn mesh_sector_with(map: &TsdfMap, key: SectorKey, min_w: f32, s: &mut Scratch) -> Mesh {
    let mut mesh = Mesh::default();
    if map.sector(key).is_none() {
        return mesh;
    }
    let n = map.config().sector_bricks;
    let vs = map.voxel_size_m();
    let sector_origin = key.origin_brick(n).0 * BRICK_SIDE;
    let mut bricks: Vec<BrickKey> = map.sector_brick_keys(key).collect();
    bricks.sort_unstable();
    s.verts.clear();
    let table = tri_table();
    let side = (n * BRICK_SIDE + 1) as u32;
    for bk in bricks {
        if !gather(map, bk, min_w, &mut s.block, &mut s.flags) {
            continue;
        }
        let b = &s.block;
        let f = &s.flags;
        let origin = bk.origin_voxel().0;
        // Corner offsets into the 9³ flag grid, in corner order.
        const FO: [usize; 8] = [0, 1, 9, 10, 81, 82, 90, 91];
        for z in 0..8 {
            for y in 0..8 {
                for x in 0..8 {
                    let base = x as usize + 9 * (y as usize + 9 * z as usize);
                    // flags: bit 0 = inside (tsdf < 0), bit 1 = valid.
                    let mut all = FLAG_VALID;
                    let mut case = 0usize;
                    for (c, &o) in FO.iter().enumerate() {
                        let fl = f[base + o];
                        all &= fl;
                        case |= ((fl & FLAG_INSIDE) as usize) << c;
                    }
                    if all == 0 || case == 0 || case == 255 {
                        continue;
                    }
                    let mut vals = [0.0f32; 8];
                    for (c, val) in vals.iter_mut().enumerate() {
                        let o = corner_offset(c as u8);
                        *val = b[gi(x + o[0], y + o[1], z + o[2])];
                    }
                    let row = &table[case];
                    let mut ids = [0u32; 3];
                    for (i, &e) in row.iter().take_while(|&&e| e >= 0).enumerate() {
                        let e = e as usize;
                        let (ca, cb) = EDGE_CORNERS[e];
                        let oa = corner_offset(ca);
                        let owner = IVec3::new(x + oa[0], y + oa[1], z + oa[2]);
                        let global = origin + owner;
                        let l = (global - sector_origin).as_uvec3();
                        let axis = edge_axis(e);
                        let vkey = ((l.z * side + l.y) * side + l.x) * 3 + axis as u32;
                        let next_id = mesh.positions.len() as u32;
                        let id = *s.verts.entry(vkey).or_insert(next_id);
                        if id == next_id {
                            let (va, vb) = (vals[ca as usize], vals[cb as usize]);
                            let t = (va / (va - vb)).clamp(1e-3, 1.0 - 1e-3);
                            let mut p = global.as_vec3();
                            p[axis] += t;
                            mesh.positions.push(p * vs);
                            let ob = corner_offset(cb);
                            let ga = gradient(b, owner);
                            let gb = gradient(b, IVec3::new(x + ob[0], y + ob[1], z + ob[2]));
                            mesh.normals.push(ga.lerp(gb, t).normalize_or(Vec3::Z));
                        }
                        ids[i % 3] = id;
                        if i % 3 == 2 {
                            mesh.indices.extend_from_slice(&ids);
                        }
                    }
                }
            }
        }
    }
    mesh
}

/// Central-difference gradient at a gathered voxel, one-sided where a neighbour is missing.
fn gradient(b: &[f32], p: IVec3) -> Vec3 {
    let mut g = Vec3::ZERO;
    let c = b[gi(p.x, p.y, p.z)];
    for axis in 0..3 {
        let mut d = IVec3::ZERO;
        d[axis] = 1;
        let (q1, q0) = (p + d, p - d);
        let v1 = b[gi(q1.x, q1.y, q1.z)];
        let v0 = b[gi(q0.x, q0.y, q0.z)];
        g[axis] = match (v1.is_nan(), v0.is_nan()) {
            (false, false) => 0.5 * (v1 - v0),
            (false, true) => v1 - c,
            (true, false) => c - v0,
            (true, true) => 0.0,
        };
    }
    g
}

/// Fill the 11³ block around a brick (voxels −1..=9) with TSDF values, NaN where a voxel
/// is unallocated or under the weight threshold, and the 9³ corner flags (inside, valid)
/// for the cubes. Returns false when the brick plus its +1 apron has no sign change, so
/// it cannot produce triangles.
fn gather(map: &TsdfMap, key: BrickKey, min_w: f32, block: &mut [f32], flags: &mut [u8]) -> bool {
    block.fill(NONE);
    // Integer weight test on the packed word: at least one observation's worth.
    let min_raw = ((min_w * voxel::WEIGHT_SCALE).ceil() as u32).max(1);
    let range = |d: i32| -> (i32, i32) {
        match d {
            -1 => (7, 7),
            0 => (0, 7),
            _ => (0, 1),
        }
    };
    for bz in -1..=1i32 {
        for by in -1..=1i32 {
            for bx in -1..=1i32 {
                let nk = BrickKey(key.0 + IVec3::new(bx, by, bz));
                let Some(vox) = map.brick(nk) else { continue };
                // Local voxel coords of the neighbour that fall in −1..=9.
                let (x0, x1) = range(bx);
                let (y0, y1) = range(by);
                let (z0, z1) = range(bz);
                for z in z0..=z1 {
                    for y in y0..=y1 {
                        let src = &vox[(8 * (y + 8 * z) + x0) as usize..=(8 * (y + 8 * z) + x1) as usize];
                        let d0 = gi(x0 + 8 * bx, y + 8 * by, z + 8 * bz);
                        for (dst, &v) in block[d0..d0 + src.len()].iter_mut().zip(src) {
                            *dst = if (v >> 16) >= min_raw { voxel::tsdf(v) } else { NONE };
                        }
                    }
                }
            }
        }
    }
    let (mut mn, mut mx) = (f32::INFINITY, f32::NEG_INFINITY);
    for z in 0..9 {
        for y in 0..9 {
            let row = &block[gi(0, y, z)..gi(0, y, z) + 9];
            let out = &mut flags[9 * (y as usize + 9 * z as usize)..][..9];
            for (fl, &v) in out.iter_mut().zip(row) {
                // f32::min/max ignore NaN, so invalid voxels drop out of the range.
                mn = mn.min(v);
                mx = mx.max(v);
                *fl = if v.is_nan() { 0 } else { FLAG_VALID | (v < 0.0) as u8 };
            }
        }
    }
    mn < 0.0 && mx >= 0.0
}

const FLAG_INSIDE: u8 = 1;
const FLAG_VALID: u8 = 2;

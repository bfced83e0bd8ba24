//! Marching cubes per sector. Each sector meshes the cubes whose minimum corner lies in
//! its bricks, reading a one-voxel apron (+1) from neighbour bricks and sectors for the
//! cube corners and one more (−1, +2) for central-difference normals. Vertices are
//! welded inside a sector by edge ownership (each voxel owns its +x/+y/+z edges); a
//! vertex on a sector border is computed from the same voxels by both sectors, so the
//! positions match bit for bit and the union is crack-free with no duplicated faces.

use crate::keys::{BrickKey, SectorKey, BRICK_SIDE};
use crate::map::TsdfMap;
use crate::mc_tables::{corner_offset, edge_axis, tri_table, EDGE_CORNERS};
use crate::voxel;
use glam::{IVec3, Vec3};
use rayon::prelude::*;
use rustc_hash::FxHashMap;
use std::cell::RefCell;

/// An indexed triangle mesh.
#[derive(Clone, Debug, Default, PartialEq)]
pub struct Mesh {
    /// Vertex positions, metres (world frame).
    pub positions: Vec<Vec3>,
    /// Unit normals from the TSDF gradient, pointing into free space.
    pub normals: Vec<Vec3>,
    /// Triangles, counter-clockwise seen from free space.
    pub indices: Vec<u32>,
    /// Per-vertex sRGB colour, one per position, or empty when the reconstruction has no
    /// colour layer (see [`crate::colour`]).
    pub colours: Vec<[u8; 3]>,
}

impl Mesh {
    /// Triangle count.
    pub fn triangle_count(&self) -> usize {
        self.indices.len() / 3
    }
    /// Whether every vertex carries a colour (false for a mesh without vertices).
    pub fn has_colours(&self) -> bool {
        !self.positions.is_empty() && self.colours.len() == self.positions.len()
    }
    /// Append another mesh. Colours survive only when both meshes have them (or one has no
    /// vertex): a half-coloured mesh would mislead every consumer.
    pub fn append(&mut self, other: &Mesh) {
        let base = self.positions.len() as u32;
        let colours = match (self.positions.is_empty(), other.positions.is_empty()) {
            (_, true) => self.has_colours(),
            (true, false) => other.has_colours(),
            (false, false) => self.has_colours() && other.has_colours(),
        };
        if colours {
            self.colours.extend_from_slice(&other.colours);
        } else {
            self.colours.clear();
        }
        self.positions.extend_from_slice(&other.positions);
        self.normals.extend_from_slice(&other.normals);
        self.indices.extend(other.indices.iter().map(|i| i + base));
    }
    /// Merge vertices with bit-identical positions (the duplicates on sector borders).
    pub fn welded(&self) -> Mesh {
        let mut map: FxHashMap<[u32; 3], u32> = FxHashMap::default();
        let mut out = Mesh::default();
        let mut remap = Vec::with_capacity(self.positions.len());
        let colours = self.has_colours();
        for (i, (p, n)) in self.positions.iter().zip(&self.normals).enumerate() {
            let key = [p.x.to_bits(), p.y.to_bits(), p.z.to_bits()];
            let id = *map.entry(key).or_insert_with(|| {
                out.positions.push(*p);
                out.normals.push(*n);
                if colours {
                    out.colours.push(self.colours[i]);
                }
                (out.positions.len() - 1) as u32
            });
            remap.push(id);
        }
        out.indices = self.indices.iter().map(|&i| remap[i as usize]).collect();
        out
    }
    /// Bytes held by the vertex and index buffers.
    pub fn bytes(&self) -> usize {
        (self.positions.capacity() + self.normals.capacity()) * 12
            + self.indices.capacity() * 4
            + self.colours.capacity() * 3
    }
    /// Total triangle area, m².
    pub fn area_m2(&self) -> f64 {
        self.indices
            .chunks_exact(3)
            .map(|t| {
                let (a, b, c) =
                    (self.positions[t[0] as usize], self.positions[t[1] as usize], self.positions[t[2] as usize]);
                0.5 * (b - a).cross(c - a).length() as f64
            })
            .sum()
    }
    /// Check that the mesh (as indexed; weld first for sector unions) is a closed,
    /// consistently oriented 2-manifold: no degenerate triangle, every half-edge used
    /// once and matched by its twin. Returns the Euler characteristic V − E + F, or what
    /// is wrong.
    pub fn closed_manifold_euler(&self) -> Result<i64, String> {
        let mut half: FxHashMap<(u32, u32), u32> = FxHashMap::default();
        for t in self.indices.chunks_exact(3) {
            for k in 0..3 {
                let (a, b) = (t[k], t[(k + 1) % 3]);
                if a == b {
                    return Err(format!("degenerate triangle {t:?}"));
                }
                *half.entry((a, b)).or_default() += 1;
            }
        }
        for (&(a, b), &n) in &half {
            if n != 1 {
                return Err(format!("half-edge {a}->{b} used {n} times (non-manifold)"));
            }
            if half.get(&(b, a)) != Some(&1) {
                return Err(format!("half-edge {a}->{b} has no twin: hole, crack or flipped face"));
            }
        }
        Ok(self.positions.len() as i64 - half.len() as i64 / 2 + self.triangle_count() as i64)
    }
    /// Axis-aligned bounds (min, max); `None` for an empty mesh.
    pub fn bounds(&self) -> Option<(Vec3, Vec3)> {
        let first = *self.positions.first()?;
        Some(self.positions.iter().fold((first, first), |(lo, hi), p| (lo.min(*p), hi.max(*p))))
    }
}

/// Result of one incremental mesh update.
#[derive(Clone, Debug, Default, PartialEq)]
pub struct MeshUpdate {
    /// Sectors whose mesh was rebuilt (and is non-empty), sorted.
    pub updated: Vec<SectorKey>,
    /// Sectors whose mesh disappeared, sorted.
    pub removed: Vec<SectorKey>,
    /// Wall time, ms.
    pub ms: f64,
}

const G: usize = 11; // gathered block edge: voxels −1 ..= 9 around a brick
/// A gathered word that is unallocated or under the weight threshold (a valid word has a
/// non-zero weight, so is never 0).
const NONE: u32 = 0;

/// TSDF of a gathered word, NaN where it is [`NONE`].
#[inline(always)]
fn value(w: u32) -> f32 {
    if w == NONE {
        f32::NAN
    } else {
        voxel::tsdf(w)
    }
}

/// Per-thread scratch for meshing one sector (or one run of its bricks).
#[derive(Debug)]
struct Scratch {
    block: Vec<u32>,
    /// Per row (y, z) of a brick's 9³ cube corners (index `y + 9 z`): bit x set where
    /// the voxel is valid, and where it is valid and inside.
    valid: [u16; 81],
    inside: [u16; 81],
    /// Vertex ids of the current brick's private edges (see [`private_edge`]), current
    /// where `stamps` holds `stamp`: no clearing per brick, no hashing.
    private_ids: Vec<u32>,
    stamps: Vec<u32>,
    stamp: u32,
    /// Vertex ids of edges another brick of the sector may also find, by edge key.
    verts: FxHashMap<u32, u32>,
    slots: SlotCache,
    bricks: Vec<BrickKey>,
}

impl Default for Scratch {
    fn default() -> Self {
        Scratch {
            block: vec![NONE; G * G * G],
            valid: [0; 81],
            inside: [0; 81],
            private_ids: vec![0; PRIVATE_EDGES],
            stamps: vec![0; PRIVATE_EDGES],
            stamp: 0,
            verts: FxHashMap::default(),
            slots: SlotCache::default(),
            bricks: Vec::new(),
        }
    }
}

impl Scratch {
    /// Start a brick: forget its predecessor's private edges.
    fn next_brick(&mut self) {
        self.stamp = self.stamp.wrapping_add(1);
        if self.stamp == 0 {
            self.stamps.fill(0);
            self.stamp = 1;
        }
    }
}

/// Edge slots of one brick's cubes: owners 0..=8 per axis, three axes.
const PRIVATE_EDGES: usize = 9 * 9 * 9 * 3;

/// Whether the edge of `owner` (brick-local, 0..=8) along `axis` belongs to this brick
/// alone: another brick's cubes hold it only where a coordinate across the edge is 0 or
/// 8 (a brick face), so interior edges need no sector-wide lookup.
#[inline]
fn private_edge(owner: IVec3, axis: usize) -> bool {
    let inner = |c: i32| (1..=7).contains(&c);
    inner(owner[(axis + 1) % 3]) && inner(owner[(axis + 2) % 3])
}

/// Slots of the bricks of one sector and a one-brick margin around it, each looked up
/// in the map's hash once per call instead of once per brick that reads it.
#[derive(Debug, Default)]
struct SlotCache {
    origin: IVec3,
    side: i32,
    slots: Vec<u32>,
}

const UNKNOWN: u32 = u32::MAX;
const ABSENT: u32 = u32::MAX - 1;

impl SlotCache {
    fn reset(&mut self, key: SectorKey, sector_bricks: i32) {
        self.origin = key.origin_brick(sector_bricks).0 - 1;
        self.side = sector_bricks + 2;
        self.slots.clear();
        self.slots.resize((self.side * self.side * self.side) as usize, UNKNOWN);
    }
    /// Voxels of a brick, if allocated (keys beyond the margin go to the map directly).
    #[inline]
    fn brick<'m>(&mut self, map: &'m TsdfMap, key: BrickKey) -> Option<&'m [u32]> {
        let l = key.0 - self.origin;
        if l.min_element() < 0 || l.max_element() >= self.side {
            return map.brick(key);
        }
        let i = (l.x + self.side * (l.y + self.side * l.z)) as usize;
        let mut s = self.slots[i];
        if s == UNKNOWN {
            s = map.slot(key).unwrap_or(ABSENT);
            self.slots[i] = s;
        }
        (s != ABSENT).then(|| map.slot_voxels(s))
    }
}

thread_local! {
    // Reused across calls so that meshing a sector does not allocate its scratch.
    static SCRATCH: RefCell<Scratch> = RefCell::new(Scratch::default());
}

/// Run `f` with this thread's scratch, or a fresh one if it is in use (a nested call
/// made while rayon ran other work on this thread).
fn with_scratch<T>(f: impl FnOnce(&mut Scratch) -> T) -> T {
    SCRATCH.with(|cell| match cell.try_borrow_mut() {
        Ok(mut s) => f(&mut s),
        Err(_) => f(&mut Scratch::default()),
    })
}

/// Flag on a run's vertex key: the vertex may also be found by another run.
const SHARED: u32 = 1 << 31;

/// Bricks per task when one sector's bricks are meshed in parallel.
const BRICKS_PER_TASK: usize = 32;

#[inline]
fn gi(x: i32, y: i32, z: i32) -> usize {
    ((x + 1) + G as i32 * ((y + 1) + G as i32 * (z + 1))) as usize
}

/// Mesh every sector of the map from scratch (the batch reference for incremental
/// updates); the map's dirty bits are left alone.
pub fn mesh_all(map: &TsdfMap, min_weight_for_mesh: f32) -> Mesh {
    let keys = map.sector_keys();
    let parts = mesh_sectors(map, &keys, min_weight_for_mesh);
    let mut out = Mesh::default();
    for p in &parts {
        out.append(p);
    }
    out
}

/// Mesh one sector (pure function of the map).
pub fn mesh_sector(map: &TsdfMap, key: SectorKey, min_weight_for_mesh: f32) -> Mesh {
    with_scratch(|s| {
        let mut bricks = std::mem::take(&mut s.bricks);
        sorted_bricks(map, key, &mut bricks);
        let mut mesh = Mesh::default();
        mesh_bricks(map, key, &bricks, min_weight_for_mesh, s, &mut mesh, None, true);
        s.bricks = bricks;
        mesh
    })
}

/// Mesh several sectors in parallel, one result per key in order, each equal to
/// [`mesh_sector`].
pub fn mesh_sectors(map: &TsdfMap, keys: &[SectorKey], min_weight_for_mesh: f32) -> Vec<Mesh> {
    keys.par_iter().map(|&k| mesh_sector(map, k, min_weight_for_mesh)).collect()
}

/// [`mesh_sectors`] with each sector's bricks split into runs of 32, all runs meshed in
/// parallel, then each sector's runs joined: for a caller with fewer sectors than idle
/// threads. Runs are contiguous in brick order and joined in that order, keeping a
/// vertex the first time its edge is seen, so indices and vertex order match
/// [`mesh_sector`] exactly; a vertex found by two runs is computed from the same voxels
/// by both, so it is bit-identical too. Not the default: on a machine whose cores are
/// shared with other work the join waits on descheduled workers (measured slower there
/// with `examples/cpu_bench`).
pub fn mesh_sectors_in_runs(map: &TsdfMap, keys: &[SectorKey], min_weight_for_mesh: f32) -> Vec<Mesh> {
    // One parallel region only: each one entered from outside the pool waits for
    // sleeping workers to wake, which costs more than sorting or joining a few sectors.
    let bricks: Vec<Vec<BrickKey>> = keys
        .iter()
        .map(|&k| {
            let mut v = Vec::new();
            sorted_bricks(map, k, &mut v);
            v
        })
        .collect();
    // (sector index, run) tasks in sector then brick order.
    let tasks: Vec<(usize, &[BrickKey])> =
        bricks.iter().enumerate().flat_map(|(i, b)| b.chunks(BRICKS_PER_TASK).map(move |run| (i, run))).collect();
    let parts: Vec<(Mesh, Vec<u32>)> = tasks
        .par_iter()
        .map(|&(i, run)| {
            with_scratch(|s| {
                let (mut mesh, mut vkeys) = (Mesh::default(), Vec::new());
                mesh_bricks(map, keys[i], run, min_weight_for_mesh, s, &mut mesh, Some(&mut vkeys), true);
                (mesh, vkeys)
            })
        })
        .collect();
    // Hand each sector its runs, in order.
    let mut parts = parts.into_iter();
    let groups: Vec<Vec<(Mesh, Vec<u32>)>> =
        bricks.iter().map(|b| parts.by_ref().take(b.len().div_ceil(BRICKS_PER_TASK)).collect()).collect();
    groups.into_iter().map(join_runs).collect()
}

/// Join a sector's runs (see [`mesh_sectors_in_runs`]).
fn join_runs(mut parts: Vec<(Mesh, Vec<u32>)>) -> Mesh {
    if parts.len() == 1 {
        return parts.pop().map(|(m, _)| m).unwrap_or_default();
    }
    let mut out = Mesh::default();
    let vertices: usize = parts.iter().map(|(m, _)| m.positions.len()).sum();
    out.positions.reserve(vertices);
    out.normals.reserve(vertices);
    out.indices.reserve(parts.iter().map(|(m, _)| m.indices.len()).sum());
    let mut ids: FxHashMap<u32, u32> = FxHashMap::default();
    ids.reserve(vertices);
    let mut remap = Vec::new();
    for (part, vkeys) in &parts {
        remap.clear();
        for (i, &vk) in vkeys.iter().enumerate() {
            let next = out.positions.len() as u32;
            let id = if vk & SHARED != 0 { *ids.entry(vk).or_insert(next) } else { next };
            if id == next {
                out.positions.push(part.positions[i]);
                out.normals.push(part.normals[i]);
            }
            remap.push(id);
        }
        out.indices.extend(part.indices.iter().map(|&i| remap[i as usize]));
    }
    out
}

/// The sector's brick keys, sorted (the order vertices are numbered in).
fn sorted_bricks(map: &TsdfMap, key: SectorKey, out: &mut Vec<BrickKey>) {
    out.clear();
    out.extend(map.sector_brick_keys(key));
    out.sort_unstable();
}

/// Marching cubes over `bricks` (all in sector `key`, sorted), appending to `mesh`;
/// with `vkeys`, also the edge key of each new vertex. `preskip` (off only in tests)
/// rejects bricks by [`may_have_triangles`] before gathering them.
#[allow(clippy::too_many_arguments)]
fn mesh_bricks(
    map: &TsdfMap,
    key: SectorKey,
    bricks: &[BrickKey],
    min_w: f32,
    s: &mut Scratch,
    mesh: &mut Mesh,
    mut vkeys: Option<&mut Vec<u32>>,
    preskip: bool,
) {
    let n = map.config().sector_bricks;
    let vs = map.voxel_size_m();
    let sector_origin = key.origin_brick(n).0 * BRICK_SIDE;
    s.verts.clear();
    let table = tri_table();
    let side = (n * BRICK_SIDE + 1) as u32;
    let min_raw = min_raw_weight(min_w);
    s.slots.reset(key, n);
    for &bk in bricks {
        if preskip && !may_have_triangles(map, &mut s.slots, bk, min_raw) {
            continue;
        }
        if !gather(map, &mut s.slots, bk, min_raw, &mut s.block, &mut s.valid, &mut s.inside) {
            continue;
        }
        s.next_brick();
        let Scratch { block: b, valid, inside, private_ids, stamps, stamp, verts, .. } = &mut *s;
        let origin = bk.origin_voxel().0;
        for z in 0..8i32 {
            for y in 0..8i32 {
                // Classify the row's 8 cubes at once from the corner rows' bit masks: a
                // cube counts when its 8 corners are valid and not all of one sign.
                let r = |dy: i32, dz: i32| (y + dy + 9 * (z + dz)) as usize;
                let (i00, i10, i01, i11) = (inside[r(0, 0)], inside[r(1, 0)], inside[r(0, 1)], inside[r(1, 1)]);
                let v = valid[r(0, 0)] & valid[r(1, 0)] & valid[r(0, 1)] & valid[r(1, 1)];
                let any = i00 | i10 | i01 | i11;
                let all = i00 & i10 & i01 & i11;
                let mut active = v & (v >> 1) & (any | (any >> 1)) & !(all & (all >> 1)) & 0xff;
                while active != 0 {
                    let x = active.trailing_zeros() as i32;
                    active &= active - 1;
                    let pair = |m: u16| ((m >> x) & 3) as usize;
                    let case = pair(i00) | pair(i10) << 2 | pair(i01) << 4 | pair(i11) << 6;
                    let mut vals = [0.0f32; 8];
                    for (c, val) in vals.iter_mut().enumerate() {
                        let o = corner_offset(c as u8);
                        *val = value(b[gi(x + o[0], y + o[1], z + o[2])]);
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
                        let id = if private_edge(owner, axis) {
                            let pi = (owner.x + 9 * (owner.y + 9 * owner.z)) as usize * 3 + axis;
                            if stamps[pi] != *stamp {
                                stamps[pi] = *stamp;
                                private_ids[pi] = next_id;
                            }
                            private_ids[pi]
                        } else {
                            *verts.entry(vkey).or_insert(next_id)
                        };
                        if id == next_id {
                            if let Some(v) = vkeys.as_deref_mut() {
                                // Only a vertex owned by a voxel on the brick's faces
                                // can be found by another brick, so by another run.
                                let face = owner.min_element() == 0 || owner.max_element() == 8;
                                v.push(vkey | if face { SHARED } else { 0 });
                            }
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
}

/// Central-difference gradient at a gathered voxel, one-sided where a neighbour is missing.
fn gradient(b: &[u32], p: IVec3) -> Vec3 {
    let mut g = Vec3::ZERO;
    let c = value(b[gi(p.x, p.y, p.z)]);
    for axis in 0..3 {
        let mut d = IVec3::ZERO;
        d[axis] = 1;
        let (q1, q0) = (p + d, p - d);
        let v1 = value(b[gi(q1.x, q1.y, q1.z)]);
        let v0 = value(b[gi(q0.x, q0.y, q0.z)]);
        g[axis] = match (v1.is_nan(), v0.is_nan()) {
            (false, false) => 0.5 * (v1 - v0),
            (false, true) => v1 - c,
            (true, false) => c - v0,
            (true, true) => 0.0,
        };
    }
    g
}

/// Integer weight threshold on the packed word: at least one observation's worth.
fn min_raw_weight(min_w: f32) -> u32 {
    ((min_w * voxel::WEIGHT_SCALE).ceil() as u32).max(1)
}

const NEG: u8 = 1;
const NONNEG: u8 = 2;

/// Which signs (bit [`NEG`]: TSDF < 0, bit [`NONNEG`]: TSDF ≥ 0) the valid voxels of a
/// brick's box `lo..=hi` (local coordinates) have, integer tests on the packed words.
#[inline]
fn signs(vox: &[u32], min_raw: u32, hi: [usize; 3]) -> u8 {
    let (mut neg, mut nonneg) = (0u32, 0u32);
    for z in 0..=hi[2] {
        for y in 0..=hi[1] {
            for &v in &vox[8 * (y + 8 * z)..][..=hi[0]] {
                let valid = ((v >> 16) >= min_raw) as u32;
                let inside = (v >> 15) & 1; // the i16 TSDF's sign bit
                neg |= valid & inside;
                nonneg |= valid & (inside ^ 1);
            }
        }
    }
    (neg as u8 * NEG) | (nonneg as u8 * NONNEG)
}

/// Cheap test before [`gather`]: false only when the brick's cubes cannot produce a
/// triangle. A brick's cubes have their corners in its voxels 0..=8 along each axis, i.e.
/// the brick itself plus the first voxel plane, line or corner of its +x, +y, +z, +xy,
/// +xz, +yz and +xyz neighbours. A triangle needs a cube with eight valid corners of
/// both signs, so the brick is skipped when (a) it has no valid voxel (every cube has
/// its minimum corner in it), or (b) those 9³ voxels hold valid voxels of one sign only
/// (the condition under which [`gather`] returns false), found here without filling the
/// 11³ block or looking up the −x/−y/−z neighbours.
fn may_have_triangles(map: &TsdfMap, slots: &mut SlotCache, key: BrickKey, min_raw: u32) -> bool {
    let Some(own) = slots.brick(map, key) else { return false };
    let mut seen = signs(own, min_raw, [7, 7, 7]);
    if seen == 0 {
        return false;
    }
    for d in 1..8 {
        if seen == NEG | NONNEG {
            return true;
        }
        let off = IVec3::new(d & 1, (d >> 1) & 1, (d >> 2) & 1);
        if let Some(vox) = slots.brick(map, BrickKey(key.0 + off)) {
            let hi = |a: i32| if a == 1 { 0 } else { 7 };
            seen |= signs(vox, min_raw, [hi(off.x), hi(off.y), hi(off.z)]);
        }
    }
    seen == NEG | NONNEG
}

/// Fill the 11³ block around a brick (voxels −1..=9) with packed words, [`NONE`] where a
/// voxel is unallocated or under the weight threshold (converted to TSDF values only
/// where a vertex needs them), and the bit masks of the 9³ cube corners (valid, inside)
/// per row. Returns false when the brick plus its +1 apron has no sign change, so
/// it cannot produce triangles.
fn gather(
    map: &TsdfMap,
    slots: &mut SlotCache,
    key: BrickKey,
    min_raw: u32,
    block: &mut [u32],
    valid: &mut [u16; 81],
    inside: &mut [u16; 81],
) -> bool {
    block.fill(NONE);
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
                let Some(vox) = slots.brick(map, nk) else { continue };
                // Local voxel coords of the neighbour that fall in −1..=9.
                let (x0, x1) = range(bx);
                let (y0, y1) = range(by);
                let (z0, z1) = range(bz);
                for z in z0..=z1 {
                    for y in y0..=y1 {
                        let src = &vox[(8 * (y + 8 * z) + x0) as usize..=(8 * (y + 8 * z) + x1) as usize];
                        let d0 = gi(x0 + 8 * bx, y + 8 * by, z + 8 * bz);
                        for (dst, &v) in block[d0..d0 + src.len()].iter_mut().zip(src) {
                            *dst = if (v >> 16) >= min_raw { v } else { NONE };
                        }
                    }
                }
            }
        }
    }
    // Integer tests on the words: inside is the i16 TSDF's sign bit.
    let (mut neg, mut nonneg) = (0u16, 0u16);
    for z in 0..9 {
        for y in 0..9 {
            let (mut vm, mut im) = (0u16, 0u16);
            for (x, &w) in block[gi(0, y, z)..][..9].iter().enumerate() {
                let v = (w != NONE) as u16;
                vm |= v << x;
                im |= (v & ((w >> 15) & 1) as u16) << x;
            }
            let r = (y + 9 * z) as usize;
            valid[r] = vm;
            inside[r] = im;
            neg |= im;
            nonneg |= vm & !im;
        }
    }
    neg != 0 && nonneg != 0
}

/// Convenience: the full mesh of a map, welded across sector borders.
pub fn extract_mesh(map: &TsdfMap, min_weight_for_mesh: f32) -> Mesh {
    mesh_all(map, min_weight_for_mesh).welded()
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::config::MapConfig;

    /// Write an analytic SDF straight into the map (no sensor) for mesher tests.
    pub(crate) fn fill_sdf(map: &mut TsdfMap, lo: Vec3, hi: Vec3, trunc: f32, sdf: impl Fn(Vec3) -> f32) {
        let vs = map.voxel_size_m();
        let vlo = (lo / vs).floor().as_ivec3();
        let vhi = (hi / vs).ceil().as_ivec3();
        let blo = BrickKey::of_voxel(crate::keys::VoxelIndex(vlo)).0;
        let bhi = BrickKey::of_voxel(crate::keys::VoxelIndex(vhi)).0;
        for bz in blo.z..=bhi.z {
            for by in blo.y..=bhi.y {
                for bx in blo.x..=bhi.x {
                    let key = BrickKey(IVec3::new(bx, by, bz));
                    let (slot, _) = map.allocate(key);
                    let o = key.origin_voxel().0;
                    let vox = map.slot_voxels_mut(slot);
                    for z in 0..8 {
                        for y in 0..8 {
                            for x in 0..8 {
                                let p = (o + IVec3::new(x, y, z)).as_vec3() * vs;
                                let d = sdf(p) / trunc;
                                vox[(x + 8 * (y + 8 * z)) as usize] = voxel::pack(d.clamp(-1.0, 1.0), 1.0);
                            }
                        }
                    }
                    map.mark_changed(key);
                }
            }
        }
    }

    #[test]
    fn sphere_across_sector_borders_is_closed_and_manifold() {
        let mut map = TsdfMap::new(MapConfig { voxel_size_m: 0.02, sector_bricks: 2 }).unwrap();
        // Centre on a sector corner (sectors are 0.32 m) so the sphere spans 8 sectors.
        let c = Vec3::splat(0.32);
        fill_sdf(&mut map, c - 0.3, c + 0.3, 0.08, |p| (p - c).length() - 0.2);
        let mesh = extract_mesh(&map, 0.5);
        assert!(mesh.triangle_count() > 500);
        // Closed and manifold, with the Euler characteristic of a sphere.
        assert_eq!(mesh.closed_manifold_euler(), Ok(2));
        for (p, n) in mesh.positions.iter().zip(&mesh.normals) {
            assert!(((*p - c).length() - 0.2).abs() < 0.002, "vertex off the sphere");
            assert!(n.dot((*p - c).normalize()) > 0.95, "normal points outward");
        }
    }

    /// Deterministic xorshift for random maps.
    struct Rng(u64);
    impl Rng {
        fn next(&mut self) -> u64 {
            self.0 ^= self.0 << 13;
            self.0 ^= self.0 >> 7;
            self.0 ^= self.0 << 17;
            self.0
        }
        fn below(&mut self, n: u64) -> u64 {
            self.next() % n
        }
    }

    /// A map of scattered bricks with random words: mostly one sign per brick (so the
    /// apron decides), some mixed, some empty or under the weight threshold.
    fn random_map(seed: u64, sector_bricks: i32) -> TsdfMap {
        let mut rng = Rng(seed);
        let mut map = TsdfMap::new(MapConfig { voxel_size_m: 0.02, sector_bricks }).unwrap();
        let span = 2 * sector_bricks as u64 + 2;
        for _ in 0..(span * span * span / 3) {
            let c = IVec3::new(rng.below(span) as i32, rng.below(span) as i32, rng.below(span) as i32) - 1;
            let key = BrickKey(c);
            let (slot, _) = map.allocate(key);
            let kind = rng.below(6);
            let vox = map.slot_voxels_mut(slot);
            for v in vox.iter_mut() {
                let r = rng.next();
                let t = match kind {
                    0 => 0.5,
                    1 => -0.5,
                    _ => (r % 2001) as f32 / 1000.0 - 1.0,
                };
                // A rare voxel of the other sign, a few light or unobserved ones.
                let t = if (r >> 20) & 63 == 0 { -t } else { t };
                let w = match (r >> 32) % 13 {
                    0 => 0.0,
                    1 => 0.4,
                    _ => 1.0 + ((r >> 40) % 8) as f32,
                };
                *v = if w == 0.0 { 0 } else { voxel::pack(t, w) };
            }
            if kind == 5 {
                vox.fill(0);
            }
        }
        map
    }

    fn reference_sector(map: &TsdfMap, key: SectorKey, min_w: f32) -> Mesh {
        let mut s = Scratch::default();
        let mut bricks = Vec::new();
        sorted_bricks(map, key, &mut bricks);
        let mut mesh = Mesh::default();
        mesh_bricks(map, key, &bricks, min_w, &mut s, &mut mesh, None, false);
        mesh
    }

    /// Every brick the pre-skip rejects has cubes that, meshed alone, give no triangle; the meshes with and without pre-skip, sequential
    /// or split into parallel runs, are identical.
    fn check_preskip_and_split(map: &TsdfMap, min_w: f32) -> usize {
        let min_raw = min_raw_weight(min_w);
        let mut s = Scratch::default();
        let mut skipped = 0;
        for bk in map.brick_keys() {
            s.slots.reset(map.sector_of(bk), map.config().sector_bricks);
            if !may_have_triangles(map, &mut s.slots, bk, min_raw) {
                skipped += 1;
                // Either the brick has no valid voxel, or its 9³ cube corners lack a sign.
                let own_valid = map.brick(bk).is_some_and(|v| signs(v, min_raw, [7, 7, 7]) != 0);
                if own_valid {
                    let has_change = gather(map, &mut s.slots, bk, min_raw, &mut s.block, &mut s.valid, &mut s.inside);
                    assert!(!has_change, "{bk:?} skipped, has a sign change");
                }
                let mut alone = Mesh::default();
                mesh_bricks(map, map.sector_of(bk), &[bk], min_w, &mut s, &mut alone, None, false);
                assert!(alone.indices.is_empty(), "{bk:?} skipped but has triangles");
            }
        }
        let keys = map.sector_keys();
        let mut triangles = 0;
        for &k in &keys {
            let want = reference_sector(map, k, min_w);
            triangles += want.triangle_count();
            assert_eq!(mesh_sector(map, k, min_w), want, "pre-skip changed sector {k:?}");
            assert_eq!(mesh_sectors_in_runs(map, &[k], min_w), [want], "split changed sector {k:?}");
        }
        let all: Vec<Mesh> = keys.iter().map(|&k| reference_sector(map, k, min_w)).collect();
        assert_eq!(mesh_sectors(map, &keys, min_w), all);
        assert_eq!(mesh_sectors_in_runs(map, &keys, min_w), all);
        assert_eq!(mesh_sectors(map, &keys[..1.min(keys.len())], min_w), all[..1.min(keys.len())]);
        assert!(triangles > 0, "the map should mesh to something");
        skipped
    }

    #[test]
    fn preskip_and_split_match_the_full_mesher_on_random_maps() {
        for seed in 1..=6u64 {
            let map = random_map(seed * 0x9e37_79b9, 4);
            let skipped = check_preskip_and_split(&map, 1.0);
            assert!(skipped > 0, "seed {seed}: the random map should have skippable bricks");
            check_preskip_and_split(&map, 0.3);
        }
    }

    #[test]
    fn preskip_and_split_match_the_full_mesher_on_a_fused_sphere() {
        let mut map = TsdfMap::new(MapConfig { voxel_size_m: 0.01, sector_bricks: 8 }).unwrap();
        let c = Vec3::splat(0.64);
        fill_sdf(&mut map, c - 0.35, c + 0.35, 0.04, |p| (p - c).length() - 0.3);
        assert!(check_preskip_and_split(&map, 0.5) > 0);
    }

    /// The real-data check: a few 7-Scenes RedKitchen frames fused at 2 cm (the data is
    /// in `../shared/data`; skipped only where it is absent).
    #[test]
    fn preskip_and_split_match_the_full_mesher_on_redkitchen() {
        let dir = std::path::Path::new(env!("CARGO_MANIFEST_DIR")).join("../../../shared/data/7scenes-redkitchen");
        if !dir.join("frame-000000.depth.png").exists() {
            eprintln!("skipped: {} missing", dir.display());
            return;
        }
        let k = crate::Intrinsics { width: 640, height: 480, fx: 585.0, fy: 585.0, cx: 320.0, cy: 240.0 };
        let mut map = TsdfMap::new(MapConfig::with_voxel_size(0.02)).unwrap();
        let mut integ = crate::Integrator::new(crate::FusionConfig::default()).unwrap();
        for i in [0, 20, 40] {
            let file = std::fs::File::open(dir.join(format!("frame-{i:06}.depth.png"))).unwrap();
            let mut dec = png::Decoder::new(std::io::BufReader::new(file));
            dec.set_transformations(png::Transformations::IDENTITY);
            let mut reader = dec.read_info().unwrap();
            let mut buf = vec![0u8; reader.output_buffer_size()];
            let info = reader.next_frame(&mut buf).unwrap();
            let data: Vec<u16> = buf[..info.buffer_size()]
                .chunks_exact(2)
                .map(|b| u16::from_be_bytes([b[0], b[1]]))
                .map(|d| if d == 65535 { 0 } else { d })
                .collect();
            let text = std::fs::read_to_string(dir.join(format!("frame-{i:06}.pose.txt"))).unwrap();
            let m: Vec<f64> = text.split_whitespace().map(|t| t.parse().unwrap()).collect();
            let frame = crate::DepthFrame {
                intrinsics: k,
                depth: crate::DepthData::U16 { data, scale_m: 0.001 },
                world_from_camera: crate::Pose::from_row_major(&m[..16].try_into().unwrap()).unwrap(),
                timestamp_s: 0.0,
                camera_id: 0,
            };
            integ.integrate_depth(&mut map, &frame).unwrap();
        }
        assert!(check_preskip_and_split(&map, 1.0) > 0);
    }
}

//! Meshing one coarse sector: the cells of its bricks that can hold surface, regular
//! cells through the generated table and transition cells contoured face by face (see
//! the module docs of [`crate::lod`]).

use super::pyramid::{Buffers, Pyramid};
use super::{nbr_index, MeshJob, ABSENT, MAX_LOD};
use crate::keys::BRICK_SIDE;
use crate::map::TsdfMap;
use crate::mc_tables::{corner_offset, edge_axis, tri_table, EDGE_CORNERS};
use crate::mesh::Mesh;
use glam::{IVec3, Vec3};
use rustc_hash::FxHashMap;
use std::cell::RefCell;

/// A crossing: the (sub-)edge from `lo` (local voxel coords) along `axis`, `2^len` long.
#[derive(Copy, Clone, Debug, PartialEq, Eq, Hash)]
struct Crossing {
    lo: IVec3,
    axis: u8,
    len: u8,
}

/// Per-thread storage reused across sectors.
#[derive(Debug, Default)]
struct Scratch {
    pyramid: Buffers,
    verts: FxHashMap<Crossing, u32>,
    /// Sign masks of each brick around the sector (see [`Ctx::brick_signs`]).
    signs: Vec<Option<(u64, u64)>>,
}

thread_local! {
    static SCRATCH: RefCell<Scratch> = RefCell::new(Scratch::default());
}

struct Ctx<'a> {
    pyr: Pyramid<'a>,
    map: &'a TsdfMap,
    job: &'a MeshJob,
    lod: u8,
    step: i32,
    side: i32,
    vs: f32,
    mesh: Mesh,
    verts: FxHashMap<Crossing, u32>,
    /// Sign masks of each brick of the sector and a one-brick margin, once computed.
    signs: Vec<Option<(u64, u64)>>,
    /// Per axis and neighbour offset −1 / 0 / +1: the sub-blocks of that neighbour next
    /// to the brick (its last layer, all, its first layer), as a mask over the k³ bits.
    layers: [[u64; 3]; 3],
    nb: i32,
}

/// [`Ctx::layers`] for sub-blocks of `k` per axis.
fn layers(k: usize) -> [[u64; 3]; 3] {
    let mut out = [[0u64; 3]; 3];
    for (axis, per) in out.iter_mut().enumerate() {
        for (di, m) in per.iter_mut().enumerate() {
            for i in 0..k * k * k {
                let c = [i % k, (i / k) % k, i / (k * k)][axis];
                if di == 1 || (di == 0 && c == k - 1) || (di == 2 && c == 0) {
                    *m |= 1 << i;
                }
            }
        }
    }
    out
}

/// Offsets (−1, 0 or +1 sectors) of the sectors whose closed extent along one axis
/// contains local coordinate `q` (a point), or the open interval `(q, q + len)`.
#[inline]
fn point_offsets(q: i32, side: i32) -> &'static [i32] {
    if q <= 0 {
        if q == 0 {
            &[-1, 0]
        } else {
            &[-1]
        }
    } else if q >= side {
        if q == side {
            &[0, 1]
        } else {
            &[1]
        }
    } else {
        &[0]
    }
}

impl Ctx<'_> {
    fn min_level(&self, ox: &[i32], oy: &[i32], oz: &[i32]) -> u8 {
        let mut m = ABSENT;
        for &z in oz {
            for &y in oy {
                for &x in ox {
                    m = m.min(self.job.neighbours[nbr_index(IVec3::new(x, y, z))]);
                }
            }
        }
        m
    }
    /// Pyramid level a sample point reads.
    #[inline]
    fn lambda(&self, q: IVec3) -> u8 {
        let s = self.side;
        if q.min_element() > 0 && q.max_element() < s {
            return self.lod;
        }
        let l = self.min_level(point_offsets(q.x, s), point_offsets(q.y, s), point_offsets(q.z, s));
        l.min(self.lod)
    }
    #[inline]
    fn sample(&mut self, q: IVec3) -> f32 {
        let l = self.lambda(q);
        self.pyr.sample(l, q)
    }
    /// Whether the cell edge from `q` along `axis` (length `step`) is split.
    fn edge_split(&self, q: IVec3, axis: usize) -> bool {
        let s = self.side;
        let mut o: [&[i32]; 3] = [point_offsets(q.x, s), point_offsets(q.y, s), point_offsets(q.z, s)];
        o[axis] = &[0];
        self.min_level(o[0], o[1], o[2]) < self.lod
    }
    /// Whether the cell face perpendicular to `axis` at coordinate `q[axis]` is subdivided.
    fn face_subdivided(&self, q: IVec3, axis: usize) -> bool {
        let s = self.side;
        let mut o: [&[i32]; 3] = [&[0], &[0], &[0]];
        o[axis] = point_offsets(q[axis], s);
        self.min_level(o[0], o[1], o[2]) < self.lod
    }

    fn gradient(&mut self, q: IVec3) -> Vec3 {
        let lv = self.lambda(q);
        let h = 1 << lv;
        let c = self.pyr.sample(lv, q);
        let mut g = Vec3::ZERO;
        for axis in 0..3 {
            let mut d = IVec3::ZERO;
            d[axis] = h;
            let v1 = self.pyr.sample(lv, q + d);
            let v0 = self.pyr.sample(lv, q - d);
            g[axis] = match (v1.is_nan(), v0.is_nan()) {
                (false, false) => 0.5 * (v1 - v0),
                (false, true) => v1 - c,
                (true, false) => c - v0,
                (true, true) => 0.0,
            } / h as f32;
        }
        g
    }

    /// Vertex id of the crossing on the (sub-)edge between sample points `a` and `b`.
    fn vertex(&mut self, a: IVec3, b: IVec3) -> u32 {
        let (lo, hi) = if a.to_array() < b.to_array() { (a, b) } else { (b, a) };
        let d = hi - lo;
        let axis = if d.x != 0 {
            0
        } else if d.y != 0 {
            1
        } else {
            2
        };
        let len = d[axis];
        let key = Crossing { lo, axis: axis as u8, len: len.trailing_zeros() as u8 };
        if let Some(&id) = self.verts.get(&key) {
            return id;
        }
        let (va, vb) = (self.sample(lo), self.sample(hi));
        let t = (va / (va - vb)).clamp(1e-3, 1.0 - 1e-3);
        let global = self.pyr.origin() + lo;
        let mut p = global.as_vec3();
        p[axis] += t * len as f32;
        let n = self.gradient(lo).lerp(self.gradient(hi), t).normalize_or(Vec3::Z);
        let id = self.mesh.positions.len() as u32;
        self.mesh.positions.push(p * self.vs);
        self.mesh.normals.push(n);
        self.verts.insert(key, id);
        id
    }

    /// Sign masks of brick `b` (local brick coordinates, −1..=nb): bit `i` of `.0` set
    /// where sub-block `i` (cubes of `step` voxels, `8 / step` per axis, x fastest) has
    /// a valid voxel with TSDF < 0, of `.1` where it has one with TSDF ≥ 0.
    fn brick_signs(&mut self, b: IVec3) -> (u64, u64) {
        let n = self.nb + 2;
        let l = b + 1;
        let i = (l.x + n * (l.y + n * l.z)) as usize;
        if let Some(s) = self.signs[i] {
            return s;
        }
        let key = crate::keys::BrickKey(self.pyr.origin() / BRICK_SIDE + b);
        let (min_raw, shift) = (self.pyr.min_raw(), self.lod as usize);
        let k = 8 >> shift;
        let s = self.map.brick(key).map_or((0, 0), |vox| {
            let (mut neg, mut nonneg) = (0u64, 0u64);
            for (r, row) in vox.chunks_exact(8).enumerate() {
                // The row's valid and inside bits (inside: the i16 TSDF's sign bit).
                let (mut vm, mut im) = (0u32, 0u32);
                for (x, &v) in row.iter().enumerate() {
                    let valid = ((v >> 16) >= min_raw) as u32;
                    vm |= valid << x;
                    im |= (valid & ((v >> 15) & 1)) << x;
                }
                let om = vm & !im;
                let (y, z) = (r % 8, r / 8);
                let base = k * ((y >> shift) + k * (z >> shift));
                for sx in 0..k {
                    let part = ((1u32 << (1 << shift)) - 1) << (sx << shift);
                    neg |= ((im & part != 0) as u64) << (base + sx);
                    nonneg |= ((om & part != 0) as u64) << (base + sx);
                }
            }
            (neg, nonneg)
        });
        self.signs[i] = Some(s);
        s
    }

    /// Whether the cells of brick `b` (local brick coordinates) can hold a triangle. Every
    /// sample they read (corners, transition midpoints) is a positive-weighted average of
    /// valid level-0 voxels within `step − 1` voxels of the brick's closed box, so inside
    /// the brick's sub-blocks and the neighbours' sub-blocks touching it: without valid
    /// voxels of both signs there, every sample has one sign and no cell has a crossing.
    fn may_have_triangles(&mut self, b: IVec3) -> bool {
        let (mut neg, mut nonneg) = (false, false);
        for dz in -1..=1 {
            for dy in -1..=1 {
                for dx in -1..=1 {
                    let (sn, so) = self.brick_signs(b + IVec3::new(dx, dy, dz));
                    if sn | so == 0 {
                        continue;
                    }
                    let l = &self.layers;
                    let m = l[0][(dx + 1) as usize] & l[1][(dy + 1) as usize] & l[2][(dz + 1) as usize];
                    neg |= sn & m != 0;
                    nonneg |= so & m != 0;
                    if neg && nonneg {
                        return true;
                    }
                }
            }
        }
        false
    }

    /// Mesh the cells whose minimum corner lies in brick `b` (local brick coordinates).
    fn brick(&mut self, b: IVec3) {
        let st = self.step;
        let n = (BRICK_SIDE / st) as usize;
        let m = n + 1;
        let base = b * BRICK_SIDE;
        // Corner samples of the brick's cells, (n + 1)³.
        let mut corners = [0.0f32; 125];
        for z in 0..m {
            for y in 0..m {
                for x in 0..m {
                    corners[x + m * (y + m * z)] = self.sample(base + IVec3::new(x as i32, y as i32, z as i32) * st);
                }
            }
        }
        let border = base.min_element() == 0 || base.max_element() + BRICK_SIDE == self.side;
        let table = tri_table();
        for z in 0..n {
            for y in 0..n {
                for x in 0..n {
                    let mut vals = [0.0f32; 8];
                    let mut case = 0usize;
                    let mut valid = true;
                    for (i, v) in vals.iter_mut().enumerate() {
                        let o = corner_offset(i as u8);
                        *v = corners[(x + o[0] as usize) + m * ((y + o[1] as usize) + m * (z + o[2] as usize))];
                        valid &= !v.is_nan();
                        case |= ((*v < 0.0) as usize) << i;
                    }
                    let c = base + IVec3::new(x as i32, y as i32, z as i32) * st;
                    if border && self.is_transition(c) {
                        self.transition_cell(c);
                        continue;
                    }
                    if !valid || case == 0 || case == 255 {
                        continue;
                    }
                    let mut ids = [0u32; 3];
                    for (i, &e) in table[case].iter().take_while(|&&e| e >= 0).enumerate() {
                        let (ca, cb) = EDGE_CORNERS[e as usize];
                        let qa = c + IVec3::from_array(corner_offset(ca)) * st;
                        let qb = c + IVec3::from_array(corner_offset(cb)) * st;
                        ids[i % 3] = self.vertex(qa, qb);
                        if i % 3 == 2 {
                            self.mesh.indices.extend_from_slice(&ids);
                        }
                    }
                }
            }
        }
    }

    /// Whether the cell at `c` (on the sector border) has a subdivided face or a split edge.
    fn is_transition(&self, c: IVec3) -> bool {
        let st = self.step;
        if c.min_element() > 0 && (c + st).max_element() < self.side {
            return false;
        }
        for axis in 0..3 {
            let mut far = c;
            far[axis] += st;
            if self.face_subdivided(c, axis) || self.face_subdivided(far, axis) {
                return true;
            }
        }
        EDGE_CORNERS.iter().enumerate().any(|(e, &(ca, _))| {
            let a = c + IVec3::from_array(corner_offset(ca)) * st;
            self.edge_split(a, edge_axis(e))
        })
    }

    /// A transition cell: contour each face polygon, chain, fan.
    fn transition_cell(&mut self, c: IVec3) {
        let st = self.step;
        let h = st / 2;
        // Face polygons, vertices counter-clockwise seen from outside the cell.
        let mut polys: Vec<Vec<IVec3>> = Vec::with_capacity(24);
        for axis in 0..3usize {
            let (u, v) = ((axis + 1) % 3, (axis + 2) % 3);
            let (mut eu, mut ev) = (IVec3::ZERO, IVec3::ZERO);
            eu[u] = 1;
            ev[v] = 1;
            for side in 0..2 {
                let mut base = c;
                base[axis] += side * st;
                // CCW seen from +axis is (0,0) (1,0) (1,1) (0,1) in (u, v).
                let mut quad = [IVec3::ZERO, eu, eu + ev, ev];
                if side == 0 {
                    quad.reverse();
                }
                if self.face_subdivided(base, axis) {
                    for (su, sv) in [(0, 0), (1, 0), (0, 1), (1, 1)] {
                        let o = base + (eu * su + ev * sv) * h;
                        polys.push(quad.iter().map(|&q| o + q * h).collect());
                    }
                } else {
                    let mut poly = Vec::with_capacity(8);
                    for i in 0..4 {
                        let a = base + quad[i] * st;
                        let b = base + quad[(i + 1) % 4] * st;
                        poly.push(a);
                        let lo = if a.to_array() < b.to_array() { a } else { b };
                        let ax = if (b - a).x != 0 {
                            0
                        } else if (b - a).y != 0 {
                            1
                        } else {
                            2
                        };
                        if self.edge_split(lo, ax) {
                            poly.push((a + b) / 2);
                        }
                    }
                    polys.push(poly);
                }
            }
        }
        // Samples; any invalid sample skips the cell (as the full-resolution mesher does).
        let mut vals: FxHashMap<[i32; 3], f32> = FxHashMap::default();
        let (mut any_in, mut any_out) = (false, false);
        for p in polys.iter().flatten() {
            if let std::collections::hash_map::Entry::Vacant(e) = vals.entry(p.to_array()) {
                let v = self.sample(*p);
                if v.is_nan() {
                    return;
                }
                any_in |= v < 0.0;
                any_out |= v >= 0.0;
                e.insert(v);
            }
        }
        if !(any_in && any_out) {
            return;
        }
        // Segments: each maximal run of inside vertices, entering crossing → leaving one.
        let mut next: FxHashMap<(IVec3, IVec3), (IVec3, IVec3)> = FxHashMap::default();
        let canon = |a: IVec3, b: IVec3| if a.to_array() < b.to_array() { (a, b) } else { (b, a) };
        for poly in &polys {
            let m = poly.len();
            let inside: Vec<bool> = poly.iter().map(|p| vals[&p.to_array()] < 0.0).collect();
            for i in 0..m {
                // Run starts at i: i inside, i−1 outside.
                if !inside[i] || inside[(i + m - 1) % m] {
                    continue;
                }
                let mut j = i;
                while inside[(j + 1) % m] {
                    j = (j + 1) % m;
                }
                let enter = canon(poly[(i + m - 1) % m], poly[i]);
                let leave = canon(poly[j], poly[(j + 1) % m]);
                next.insert(enter, leave);
            }
        }
        // Chain into loops (deterministic start order) and fan.
        let mut starts: Vec<(IVec3, IVec3)> = next.keys().copied().collect();
        starts.sort_unstable_by_key(|(a, b)| (a.to_array(), b.to_array()));
        let mut used: rustc_hash::FxHashSet<(IVec3, IVec3)> = Default::default();
        for s in starts {
            if used.contains(&s) {
                continue;
            }
            let mut lp = vec![s];
            used.insert(s);
            let mut e = next[&s];
            while e != s {
                if !used.insert(e) || lp.len() > 64 {
                    break;
                }
                lp.push(e);
                match next.get(&e) {
                    Some(&n) => e = n,
                    None => break,
                }
            }
            if lp.len() < 3 {
                continue;
            }
            let ids: Vec<u32> = lp.iter().map(|&(a, b)| self.vertex(a, b)).collect();
            for k in 1..ids.len() - 1 {
                self.mesh.indices.extend_from_slice(&[ids[0], ids[k], ids[k + 1]]);
            }
        }
    }
}

/// Mesh a sector at `job.lod` (≥ 1; level 0 is `crate::mesh::mesh_sector`) with
/// transition cells towards finer neighbours. Pure function of the map and the levels.
pub fn mesh_sector_lod(map: &TsdfMap, job: &MeshJob, min_weight_for_mesh: f32) -> Mesh {
    mesh_coarse(map, job, min_weight_for_mesh, true)
}

/// [`mesh_sector_lod`]; without `preskip` (tests) every brick position of the sector is
/// visited, allocated or not.
fn mesh_coarse(map: &TsdfMap, job: &MeshJob, min_weight_for_mesh: f32, preskip: bool) -> Mesh {
    if job.lod == 0 {
        return crate::mesh::mesh_sector(map, job.key, min_weight_for_mesh);
    }
    let Some(sector) = map.sector(job.key).filter(|s| !s.bricks.is_empty()) else {
        return Mesh::default();
    };
    let taken = SCRATCH.with(|cell| cell.try_borrow_mut().map(|mut s| std::mem::take(&mut *s)).ok());
    let mut scratch = taken.unwrap_or_default();
    let nb = map.config().sector_bricks;
    let pyr = Pyramid::with_buffers(map, job.key, min_weight_for_mesh, std::mem::take(&mut scratch.pyramid));
    scratch.verts.clear();
    scratch.signs.clear();
    scratch.signs.resize(((nb + 2) * (nb + 2) * (nb + 2)) as usize, None);
    let lod = job.lod.min(MAX_LOD);
    let mut ctx = Ctx {
        pyr,
        map,
        job,
        lod,
        step: 1 << lod,
        side: nb * BRICK_SIDE,
        vs: map.voxel_size_m(),
        mesh: Mesh::default(),
        verts: std::mem::take(&mut scratch.verts),
        signs: std::mem::take(&mut scratch.signs),
        layers: layers(8 >> lod),
        nb,
    };
    // Bricks in key order, so vertex numbering is deterministic.
    let first = job.key.origin_brick(nb).0;
    let mut bricks: Vec<IVec3> = if preskip {
        sector.bricks.iter().filter_map(|&s| map.index().slot_key(s)).map(|k| k.0 - first).collect()
    } else {
        (0..nb * nb * nb).map(|i| IVec3::new(i % nb, (i / nb) % nb, i / (nb * nb))).collect()
    };
    bricks.sort_unstable_by_key(|b| (b.z, b.y, b.x));
    for b in bricks {
        if !preskip || ctx.may_have_triangles(b) {
            ctx.brick(b);
        }
    }
    let Ctx { pyr, mesh, verts, signs, .. } = ctx;
    SCRATCH.with(|cell| {
        if let Ok(mut s) = cell.try_borrow_mut() {
            *s = Scratch { pyramid: pyr.into_buffers(), verts, signs };
        }
    });
    mesh
}

#[cfg(test)]
#[allow(clippy::unwrap_used)]
mod tests {
    use super::*;
    use crate::keys::BrickKey;
    use crate::{voxel, MapConfig};

    /// Scattered bricks: a wavy surface through some, one sign only in others, some
    /// under the weight threshold.
    fn patchy_map() -> TsdfMap {
        let mut map = TsdfMap::new(MapConfig { voxel_size_m: 0.02, sector_bricks: 3 }).unwrap();
        for i in 0..200 {
            let b = IVec3::new(i % 7 - 1, (i / 7) % 6 - 1, (i * 5) % 7 - 1);
            if (b.x * 3 + b.y * 5 + b.z) % 4 == 0 {
                continue;
            }
            let key = BrickKey(b);
            let (slot, _) = map.allocate(key);
            let o = key.origin_voxel().0;
            let vox = map.slot_voxels_mut(slot);
            for j in 0..512 {
                let g = o + IVec3::new(j % 8, (j / 8) % 8, j / 64);
                let d = (g.y as f32 - 10.0 - 3.0 * (g.x as f32 * 0.3).sin() - 2.0 * (g.z as f32 * 0.2).cos()) / 4.0;
                let w = if (g.x + 2 * g.y + 3 * g.z) % 11 == 0 { 0.2 } else { 1.0 + (j % 3) as f32 };
                vox[j as usize] = voxel::pack(d.clamp(-1.0, 1.0), w);
            }
        }
        map
    }

    #[test]
    fn brick_preskip_changes_nothing() {
        let map = patchy_map();
        let mut triangles = 0;
        for &k in &map.sector_keys() {
            for lod in 1..=2u8 {
                // Uniform, and with finer neighbours on the low sides (transition cells).
                let mut mixed = [lod; 27];
                for (i, n) in mixed.iter_mut().enumerate() {
                    if i % 3 == 0 || (i / 3) % 3 == 0 {
                        *n = lod - 1;
                    }
                }
                mixed[nbr_index(IVec3::ZERO)] = lod;
                for neighbours in [[lod; 27], mixed] {
                    let job = MeshJob { key: k, lod, neighbours };
                    let want = mesh_coarse(&map, &job, 0.5, false);
                    triangles += want.triangle_count();
                    assert_eq!(mesh_sector_lod(&map, &job, 0.5), want, "{k:?} at {lod}");
                }
            }
        }
        assert!(triangles > 100, "the map should mesh to something ({triangles})");
    }
}

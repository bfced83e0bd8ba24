//! Level of detail: a downsampled TSDF pyramid, crack-free meshing of coarse sectors,
//! and the distance rule with hysteresis that picks each sector's level.
//!
//! # Pyramid
//! Level `l` samples the TSDF on the lattice of voxels whose coordinates are multiples
//! of `2^l` (the lattices nest, so a coarse sample sits on a fine one). A level-`l`
//! sample at `p` is the weighted average of the 27 level-`l−1` samples
//! `p + d·2^(l−1)`, `d ∈ {−1, 0, 1}³`, with separable tent weights (1, 2, 1) times each
//! sample's observation weight, over the valid ones; it is valid exactly when the
//! centre sample is (so validity is the same at every level), and its weight is the
//! tent-weighted mean weight. Level 0 is the map (voxels under the mesh weight threshold
//! are invalid). The pyramid is computed from level 0 when a sector is meshed, for the
//! sector plus the apron its cells and normals read, so a LoD change never needs a
//! re-scan and never goes stale. Linear fields are reproduced exactly.
//!
//! # Crack-free borders (the documented equivalent of Transvoxel transition cells)
//! Sectors meshed at level `L` use cubic cells of `2^L` voxels. Neighbouring sectors
//! (26-neighbourhood) differ by at most one level ([`balance`] makes them so). Every
//! piece of the cell complex is defined by one global rule, so both sides of any shared
//! face see exactly the same samples:
//! - A sample point takes its value from pyramid level `λ(p)` = the finest level among
//!   the sectors whose closed box contains `p`.
//! - A cell edge is *split* at its midpoint when some sector containing the whole edge
//!   is finer than the cell; a cell face is *subdivided* into four when the sector on
//!   the other side of it is finer. (Only cells on a sector border can have either.)
//! - Each face of a cell is contoured on its own: a quad, a quad with midpoints on its
//!   split edges (5–8 vertices), or four quads for a subdivided face. The rule on a face
//!   is that of `crate::mc_tables`: every maximal run of inside vertices (in
//!   counter-clockwise order seen from outside the cell) is cut off by one segment, from
//!   the crossing entering the run to the one leaving it. On a plain quad this is the
//!   rule the full-resolution tables were generated with, so a coarse cell's subdivided
//!   face agrees with the four fine cells behind it.
//! - A cell's face segments are chained into loops and each loop is fanned into
//!   triangles — the same construct-the-contour-from-faces method that generated the
//!   marching-cubes tables, applied at run time to transition cells (regular cells use
//!   the generated table). A loop of two segments (an isolated inside midpoint on a
//!   split edge) yields no triangle; every cell around that edge sees the same pair.
//! - Vertices lie on (sub-)edges and are computed from the lower endpoint along +axis
//!   with the full-resolution mesher's formula, so a vertex shared by two sectors is
//!   bit-identical and welding by position closes the surface.
//!
//! Because a face's contour depends only on that face's samples and both cells sharing
//! it see the same face, every contour segment is shared by the two cells' surfaces:
//! the union is closed wherever the TSDF is observed (tested on a sphere straddling a
//! level border).

use crate::keys::{BrickKey, SectorKey, BRICK_SIDE};
use crate::map::TsdfMap;
use crate::mc_tables::{corner_offset, edge_axis, tri_table, EDGE_CORNERS};
use crate::mesh::Mesh;
use crate::voxel;
use glam::{IVec3, Vec3};
use rayon::prelude::*;
use rustc_hash::FxHashMap;

/// Level of a sector that holds no bricks (it constrains nothing).
pub const ABSENT: u8 = u8::MAX;
/// Coarsest level (cells of 4 voxels).
pub const MAX_LOD: u8 = 2;

/// Level-of-detail configuration.
#[derive(Copy, Clone, Debug, PartialEq, serde::Serialize, serde::Deserialize)]
pub struct LodConfig {
    /// Distance from the nearest camera to a sector's box at which the sector enters
    /// level 1 (cells of 2 voxels) and level 2 (4 voxels), metres; increasing.
    pub distances_m: [f32; 2],
    /// A sector leaves level `k` when its distance drops below `distances_m[k−1] ×
    /// leave_factor` (hysteresis), in (0, 1]. Default 0.9.
    pub leave_factor: f32,
}

impl Default for LodConfig {
    fn default() -> Self {
        LodConfig { distances_m: [3.0, 6.0], leave_factor: 0.9 }
    }
}

impl LodConfig {
    /// Check ranges.
    pub fn validate(&self) -> Result<(), String> {
        let [a, b] = self.distances_m;
        if !(a.is_finite() && b.is_finite() && a >= 0.0 && b > a) {
            return Err(format!("lod.distances_m must be finite, >= 0 and increasing, got {:?}", self.distances_m));
        }
        if !(self.leave_factor > 0.0 && self.leave_factor <= 1.0) {
            return Err(format!("lod.leave_factor must be in (0, 1], got {}", self.leave_factor));
        }
        Ok(())
    }

    /// Next level of a sector at distance `d_m` that is at `current` (`None`: new).
    /// Enter level k at `distances_m[k−1]`, leave it below `distances_m[k−1]·leave_factor`.
    pub fn next_level(&self, current: Option<u8>, d_m: f32) -> u8 {
        let enter = |k: u8| self.distances_m[k as usize - 1];
        match current {
            None => (1..=MAX_LOD).filter(|&k| d_m >= enter(k)).count() as u8,
            Some(mut l) => {
                l = l.min(MAX_LOD);
                while l < MAX_LOD && d_m >= enter(l + 1) {
                    l += 1;
                }
                while l > 0 && d_m < enter(l) * self.leave_factor {
                    l -= 1;
                }
                l
            }
        }
    }
}

/// One sector to mesh: its level of detail and the levels of its 26 neighbours.
#[derive(Copy, Clone, Debug, PartialEq, Eq)]
pub struct MeshJob {
    /// The sector.
    pub key: SectorKey,
    /// Level of detail: cells of `2^lod` voxels (0 = full resolution).
    pub lod: u8,
    /// Levels of the 3×3×3 block of sectors around `key` (index
    /// `(dx+1) + 3(dy+1) + 9(dz+1)`, see [`nbr_index`]; the centre is `lod`); [`ABSENT`]
    /// for sectors without bricks. Neighbours differ from `lod` by at most one.
    pub neighbours: [u8; 27],
}

impl MeshJob {
    /// A job at full resolution with every neighbour at full resolution.
    pub fn full(key: SectorKey) -> Self {
        MeshJob { key, lod: 0, neighbours: [0; 27] }
    }
    /// The job of sector `key` under a level assignment (sectors missing from `levels`
    /// are [`ABSENT`]; `key` itself defaults to level 0).
    pub fn from_levels(key: SectorKey, levels: &FxHashMap<SectorKey, u8>) -> Self {
        let mut neighbours = [ABSENT; 27];
        for dz in -1..=1 {
            for dy in -1..=1 {
                for dx in -1..=1 {
                    let d = IVec3::new(dx, dy, dz);
                    if let Some(&l) = levels.get(&SectorKey(key.0 + d)) {
                        neighbours[nbr_index(d)] = l;
                    }
                }
            }
        }
        let lod = levels.get(&key).copied().unwrap_or(0);
        neighbours[nbr_index(IVec3::ZERO)] = lod;
        MeshJob { key, lod, neighbours }
    }
}

/// One meshed sector, as a backend returns it.
#[derive(Clone, Debug)]
pub struct MeshedSector {
    /// The sector.
    pub key: SectorKey,
    /// Level of detail it was meshed at (0 = full resolution).
    pub lod: u8,
    /// Map version of the sector the mesh was built from.
    pub map_version: u64,
    /// The mesh (may be empty).
    pub mesh: Mesh,
    /// Time spent on this sector, ms (one thread's time; a backend meshing a batch at
    /// once splits the batch time).
    pub mesh_ms: f64,
}

/// Distance from `p` to the box a sector's voxel cells cover, metres (0 inside).
pub fn sector_distance_m(map: &crate::MapConfig, key: SectorKey, p: Vec3) -> f32 {
    let vs = map.voxel_size_m;
    let n = map.sector_bricks * BRICK_SIDE;
    let lo = (key.0 * n).as_vec3() * vs - 0.5 * vs;
    let hi = lo + Vec3::splat(n as f32 * vs);
    (lo - p).max(p - hi).max(Vec3::ZERO).length()
}

/// Levels of every sector of `map` seen from `viewpoint` (no hysteresis: a one-off
/// choice), balanced so that neighbours differ by at most one.
pub fn levels_from(map: &TsdfMap, config: &LodConfig, viewpoint: Vec3) -> FxHashMap<SectorKey, u8> {
    let desired = map
        .sector_keys()
        .into_iter()
        .map(|k| (k, config.next_level(None, sector_distance_m(map.config(), k, viewpoint))))
        .collect();
    balance(&desired)
}

/// Mesh every sector of `map` at the levels `levels` (sectors missing from it are at
/// level 0; levels are balanced first, see [`balance`], so the result is crack-free), in
/// parallel, welded into one mesh.
pub fn mesh_map_lod(map: &TsdfMap, levels: &FxHashMap<SectorKey, u8>, min_weight_for_mesh: f32) -> Mesh {
    let keys = map.sector_keys();
    // Every sector with bricks gets a level, so a coarse sector sees its finer
    // neighbours (an absent neighbour would constrain nothing and leave a crack), and
    // the levels are balanced (a no-op on balanced input).
    let levels = balance(&keys.iter().map(|&k| (k, levels.get(&k).copied().unwrap_or(0))).collect());
    let parts: Vec<Mesh> = keys
        .par_iter()
        .map(|&k| mesh_sector_lod(map, &MeshJob::from_levels(k, &levels), min_weight_for_mesh))
        .collect();
    let mut out = Mesh::default();
    for p in &parts {
        out.append(p);
    }
    out.welded()
}

/// Index of a neighbour offset in [`MeshJob::neighbours`].
#[inline]
pub fn nbr_index(d: IVec3) -> usize {
    ((d.x + 1) + 3 * (d.y + 1) + 9 * (d.z + 1)) as usize
}

/// Balance levels so that 26-neighbours differ by at most one: each level becomes
/// `min` over sectors `j` of `desired_j + chebyshev_distance` (computed by relaxation,
/// only lowering levels; deterministic).
pub fn balance(desired: &FxHashMap<SectorKey, u8>) -> FxHashMap<SectorKey, u8> {
    let mut cur = desired.clone();
    for _ in 0..MAX_LOD {
        let mut next = cur.clone();
        let mut changed = false;
        for (&k, l) in next.iter_mut() {
            for dz in -1..=1 {
                for dy in -1..=1 {
                    for dx in -1..=1 {
                        if let Some(&n) = cur.get(&SectorKey(k.0 + IVec3::new(dx, dy, dz))) {
                            if n + 1 < *l {
                                *l = n + 1;
                                changed = true;
                            }
                        }
                    }
                }
            }
        }
        cur = next;
        if !changed {
            break;
        }
    }
    cur
}

/// The TSDF pyramid around one sector (levels 0..=`levels`), values in normalised TSDF
/// units, NaN where invalid.
#[derive(Clone, Debug)]
pub struct Pyramid {
    origin: IVec3,
    side: i32,
    levels: Vec<Level>,
}

#[derive(Clone, Debug)]
struct Level {
    /// Local coordinate of the first sample (a multiple of the spacing, negative).
    lo: i32,
    /// Samples per axis.
    n: i32,
    shift: u32,
    value: Vec<f32>,
    weight: Vec<f32>,
}

impl Level {
    #[inline]
    fn index(&self, q: IVec3) -> Option<usize> {
        let s = (q - IVec3::splat(self.lo)) >> self.shift;
        let m = (1 << self.shift) - 1;
        let r = q - IVec3::splat(self.lo);
        if (r.x | r.y | r.z) & m != 0 || s.min_element() < 0 || s.max_element() >= self.n {
            return None;
        }
        Some((s.x + self.n * (s.y + self.n * s.z)) as usize)
    }
}

/// Apron of level-0 voxels gathered around a sector (covers every sample a level-2
/// sector's cells, transition midpoints and normals read).
const APRON: i32 = 7;

impl Pyramid {
    /// Build levels 0..=`levels` around sector `key` from the map.
    pub fn build(map: &TsdfMap, key: SectorKey, levels: u8, min_weight_for_mesh: f32) -> Self {
        let nb = map.config().sector_bricks;
        let side = nb * BRICK_SIDE;
        let origin = key.origin_brick(nb).0 * BRICK_SIDE;
        let min_raw = ((min_weight_for_mesh * voxel::WEIGHT_SCALE).ceil() as u32).max(1);
        // Level 0 over [−APRON, side + APRON].
        let n0 = side + 2 * APRON + 1;
        let cells = (n0 * n0 * n0) as usize;
        let mut l0 = Level { lo: -APRON, n: n0, shift: 0, value: vec![f32::NAN; cells], weight: vec![0.0; cells] };
        let b0 = BrickKey::of_voxel(crate::keys::VoxelIndex(origin - APRON)).0;
        let b1 = BrickKey::of_voxel(crate::keys::VoxelIndex(origin + side + APRON)).0;
        for bz in b0.z..=b1.z {
            for by in b0.y..=b1.y {
                for bx in b0.x..=b1.x {
                    let bk = BrickKey(IVec3::new(bx, by, bz));
                    let Some(vox) = map.brick(bk) else { continue };
                    // Brick voxels as block indices, clipped to the block.
                    let bo = bk.origin_voxel().0 - origin + IVec3::splat(APRON);
                    let lo = (-bo).max(IVec3::ZERO);
                    let hi = (IVec3::splat(n0) - bo).min(IVec3::splat(8));
                    for z in lo.z..hi.z {
                        for y in lo.y..hi.y {
                            let row = ((bo.x + lo.x) + n0 * ((bo.y + y) + n0 * (bo.z + z))) as usize;
                            let src = (8 * (y + 8 * z)) as usize;
                            for x in lo.x..hi.x {
                                let v = vox[src + x as usize];
                                if (v >> 16) >= min_raw {
                                    let i = row + (x - lo.x) as usize;
                                    l0.value[i] = voxel::tsdf(v);
                                    l0.weight[i] = (v >> 16) as f32;
                                }
                            }
                        }
                    }
                }
            }
        }
        let mut out = Pyramid { origin, side, levels: vec![l0] };
        for l in 1..=levels as u32 {
            let next = downsample(&out.levels[l as usize - 1], side, l);
            out.levels.push(next);
        }
        out
    }

    /// Whether the sector's cells (plus a one-sample apron) see both signs at level 0;
    /// a coarse mesh of a sector without a sign change is empty.
    fn has_sign_change(&self) -> bool {
        let l = &self.levels[0];
        let (mut neg, mut pos) = (false, false);
        let a = APRON - 1;
        for z in a..l.n - a {
            for y in a..l.n - a {
                let row = (l.n * (y + l.n * z)) as usize;
                for &v in &l.value[row + a as usize..row + (l.n - a) as usize] {
                    neg |= v < 0.0;
                    pos |= v >= 0.0;
                }
            }
            if neg && pos {
                return true;
            }
        }
        false
    }

    /// Value at level `level` at local voxel coordinate `q` (relative to the sector's
    /// first voxel); NaN where invalid or outside the gathered region.
    #[inline]
    pub fn value(&self, level: u8, q: IVec3) -> f32 {
        let l = &self.levels[level as usize];
        l.index(q).map_or(f32::NAN, |i| l.value[i])
    }
    /// Weight (in 1/256 observation units, as stored) at level `level`, 0 where invalid.
    pub fn weight(&self, level: u8, q: IVec3) -> f32 {
        let l = &self.levels[level as usize];
        l.index(q).map_or(0.0, |i| l.weight[i])
    }
    /// The sector's first voxel (global voxel coordinates).
    pub fn origin(&self) -> IVec3 {
        self.origin
    }
    /// Voxels per sector edge.
    pub fn side(&self) -> i32 {
        self.side
    }
}

/// Level `l` from level `l − 1` (see the module docs): separable tent filter (1, 2, 1)
/// of weight·value and weight over valid samples, valid where the centre is. The passes
/// run in a fixed order, so a sample's value depends only on its position and the map.
fn downsample(prev: &Level, side: i32, l: u32) -> Level {
    let spacing = 1i32 << l;
    // Reach of level l: APRON − (2^l − 1) rounded down to the spacing.
    let reach = ((APRON - (spacing - 1)) / spacing) * spacing;
    let n = (side + 2 * reach) / spacing + 1;
    let pn = prev.n as usize;
    // Index in prev of the first output sample along each axis (outputs every 2nd).
    let first = ((-reach - prev.lo) >> prev.shift) as usize;
    let nu = n as usize;
    let (mut wv, mut w) = (vec![0.0f32; prev.value.len()], vec![0.0f32; prev.value.len()]);
    for (i, (&v, &pw)) in prev.value.iter().zip(&prev.weight).enumerate() {
        if !v.is_nan() {
            w[i] = pw;
            wv[i] = pw * v;
        }
    }
    // Pass along x: outputs at prev x = first + 2i, all prev y, z.
    let fx = |a: &[f32], row: usize, x: usize| a[row + x - 1] + 2.0 * a[row + x] + a[row + x + 1];
    let mut ax = vec![0.0f32; nu * pn * pn];
    let mut bx = vec![0.0f32; nu * pn * pn];
    for z in 0..pn {
        for y in 0..pn {
            let row = pn * (y + pn * z);
            for i in 0..nu {
                let x = first + 2 * i;
                let o = i + nu * (y + pn * z);
                ax[o] = fx(&wv, row, x);
                bx[o] = fx(&w, row, x);
            }
        }
    }
    // Along y: layout [i + nu*(j + nu*z)].
    let mut ay = vec![0.0f32; nu * nu * pn];
    let mut by = vec![0.0f32; nu * nu * pn];
    for z in 0..pn {
        for j in 0..nu {
            let y = first + 2 * j;
            for i in 0..nu {
                let at = |yy: usize| i + nu * (yy + pn * z);
                let o = i + nu * (j + nu * z);
                ay[o] = ax[at(y - 1)] + 2.0 * ax[at(y)] + ax[at(y + 1)];
                by[o] = bx[at(y - 1)] + 2.0 * bx[at(y)] + bx[at(y + 1)];
            }
        }
    }
    let cells = nu * nu * nu;
    let mut out = Level { lo: -reach, n, shift: l, value: vec![f32::NAN; cells], weight: vec![0.0; cells] };
    for k in 0..nu {
        let z = first + 2 * k;
        for j in 0..nu {
            let y = first + 2 * j;
            for i in 0..nu {
                let x = first + 2 * i;
                if prev.value[x + pn * (y + pn * z)].is_nan() {
                    continue;
                }
                let at = |zz: usize| i + nu * (j + nu * zz);
                let num = ay[at(z - 1)] + 2.0 * ay[at(z)] + ay[at(z + 1)];
                let den = by[at(z - 1)] + 2.0 * by[at(z)] + by[at(z + 1)];
                let o = i + nu * (j + nu * k);
                out.value[o] = num / den;
                out.weight[o] = den / 64.0;
            }
        }
    }
    out
}

/// A crossing: the (sub-)edge from `lo` (local voxel coords) along `axis`, `2^len` long.
#[derive(Copy, Clone, Debug, PartialEq, Eq, Hash)]
struct Crossing {
    lo: IVec3,
    axis: u8,
    len: u8,
}

struct Ctx<'a> {
    pyr: &'a Pyramid,
    job: &'a MeshJob,
    lod: u8,
    step: i32,
    side: i32,
    vs: f32,
    mesh: Mesh,
    verts: FxHashMap<Crossing, u32>,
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
    fn lambda(&self, q: IVec3) -> u8 {
        let s = self.side;
        let l = self.min_level(point_offsets(q.x, s), point_offsets(q.y, s), point_offsets(q.z, s));
        l.min(self.lod)
    }
    fn sample(&self, q: IVec3) -> f32 {
        self.pyr.value(self.lambda(q), q)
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

    fn gradient(&self, q: IVec3) -> Vec3 {
        let lv = self.lambda(q);
        let h = 1 << lv;
        let c = self.pyr.value(lv, q);
        let mut g = Vec3::ZERO;
        for axis in 0..3 {
            let mut d = IVec3::ZERO;
            d[axis] = h;
            let v1 = self.pyr.value(lv, q + d);
            let v0 = self.pyr.value(lv, q - d);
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
        let global = self.pyr.origin + lo;
        let mut p = global.as_vec3();
        p[axis] += t * len as f32;
        let n = self.gradient(lo).lerp(self.gradient(hi), t).normalize_or(Vec3::Z);
        let id = self.mesh.positions.len() as u32;
        self.mesh.positions.push(p * self.vs);
        self.mesh.normals.push(n);
        self.verts.insert(key, id);
        id
    }

    /// A cell with no split edge and no subdivided face: the generated table.
    fn regular_cell(&mut self, c: IVec3) {
        let mut vals = [0.0f32; 8];
        let mut case = 0usize;
        for (i, v) in vals.iter_mut().enumerate() {
            let o = corner_offset(i as u8);
            *v = self.sample(c + IVec3::from_array(o) * self.step);
            if v.is_nan() {
                return;
            }
            case |= ((*v < 0.0) as usize) << i;
        }
        if case == 0 || case == 255 {
            return;
        }
        let row = &tri_table()[case];
        let mut ids = [0u32; 3];
        for (i, &e) in row.iter().take_while(|&&e| e >= 0).enumerate() {
            let (ca, cb) = EDGE_CORNERS[e as usize];
            let a = c + IVec3::from_array(corner_offset(ca)) * self.step;
            let b = c + IVec3::from_array(corner_offset(cb)) * self.step;
            ids[i % 3] = self.vertex(a, b);
            if i % 3 == 2 {
                self.mesh.indices.extend_from_slice(&ids);
            }
        }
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
    if job.lod == 0 {
        return crate::mesh::mesh_sector(map, job.key, min_weight_for_mesh);
    }
    if map.sector(job.key).is_none_or(|s| s.bricks.is_empty()) {
        return Mesh::default();
    }
    let lod = job.lod.min(MAX_LOD);
    let pyr = Pyramid::build(map, job.key, lod, min_weight_for_mesh);
    if !pyr.has_sign_change() {
        return Mesh::default();
    }
    let side = pyr.side();
    let step = 1 << lod;
    let mut ctx = Ctx {
        pyr: &pyr,
        job,
        lod,
        step,
        side,
        vs: map.voxel_size_m(),
        mesh: Mesh::default(),
        verts: FxHashMap::default(),
    };
    let cells = side / step;
    for z in 0..cells {
        for y in 0..cells {
            for x in 0..cells {
                let c = IVec3::new(x, y, z) * step;
                let border = c.min_element() == 0 || (c + step).max_element() == side;
                let transition = border && {
                    let mut t = false;
                    for axis in 0..3 {
                        let mut far = c;
                        far[axis] += step;
                        t |= ctx.face_subdivided(c, axis) || ctx.face_subdivided(far, axis);
                    }
                    if !t {
                        'edges: for (e, &(ca, _)) in EDGE_CORNERS.iter().enumerate() {
                            let a = c + IVec3::from_array(corner_offset(ca)) * step;
                            if ctx.edge_split(a, edge_axis(e)) {
                                t = true;
                                break 'edges;
                            }
                        }
                    }
                    t
                };
                if transition {
                    ctx.transition_cell(c);
                } else {
                    ctx.regular_cell(c);
                }
            }
        }
    }
    ctx.mesh
}

#[cfg(test)]
#[allow(clippy::unwrap_used)]
mod tests {
    use super::*;
    use crate::MapConfig;

    /// A sphere written straight into the map (normalised TSDF, weight 1).
    fn sphere_map(c: Vec3, r: f32) -> TsdfMap {
        let mut map = TsdfMap::new(MapConfig { voxel_size_m: 0.02, sector_bricks: 2 }).unwrap();
        let vs = map.voxel_size_m();
        let lo = BrickKey::of_voxel(crate::keys::VoxelIndex(((c - (r + 0.12)) / vs).floor().as_ivec3())).0;
        let hi = BrickKey::of_voxel(crate::keys::VoxelIndex(((c + (r + 0.12)) / vs).ceil().as_ivec3())).0;
        for bz in lo.z..=hi.z {
            for by in lo.y..=hi.y {
                for bx in lo.x..=hi.x {
                    let key = BrickKey(IVec3::new(bx, by, bz));
                    let (slot, _) = map.allocate(key);
                    let o = key.origin_voxel().0;
                    let vox = map.slot_voxels_mut(slot);
                    for i in 0..512 {
                        let g = o + IVec3::new(i % 8, (i / 8) % 8, i / 64);
                        let d = ((g.as_vec3() * vs - c).length() - r) / 0.1;
                        vox[i as usize] = voxel::pack(d.clamp(-1.0, 1.0), 1.0);
                    }
                    map.mark_changed(key);
                }
            }
        }
        map
    }

    #[test]
    fn levels_from_a_viewpoint_are_balanced_and_mesh_closed() {
        let c = Vec3::splat(0.3);
        let map = sphere_map(c, 0.22);
        // Seen from one side, the near half is fine and the far half coarse.
        let eye = c - Vec3::new(0.5, 0.0, 0.0);
        let cfg = LodConfig { distances_m: [0.35, 0.55], leave_factor: 0.9 };
        let levels = levels_from(&map, &cfg, eye);
        assert_eq!(levels.len(), map.sector_keys().len());
        let used: std::collections::BTreeSet<u8> = levels.values().copied().collect();
        assert_eq!(used.into_iter().collect::<Vec<_>>(), vec![0, 1, 2], "all three levels in use");
        for (&k, &l) in &levels {
            let d = sector_distance_m(map.config(), k, eye);
            assert!(l <= cfg.next_level(None, d), "balancing only lowers levels");
            for (&n, &ln) in &levels {
                if (n.0 - k.0).abs().max_element() == 1 {
                    assert!(l.abs_diff(ln) <= 1, "{k:?} at {l}, neighbour {n:?} at {ln}");
                }
            }
        }
        let mesh = mesh_map_lod(&map, &levels, 0.5);
        assert_eq!(mesh.closed_manifold_euler(), Ok(2), "a sphere across three levels is closed");
        let full = crate::Mesher::mesh_all(&map, 0.5).welded();
        assert!(mesh.triangle_count() < full.triangle_count());
        // Level 0 everywhere is the full-resolution mesh; missing sectors are level 0.
        assert_eq!(mesh_map_lod(&map, &FxHashMap::default(), 0.5), full);
    }

    #[test]
    fn job_from_levels_reads_the_neighbourhood() {
        let k = SectorKey(IVec3::new(1, 2, 3));
        let mut levels = FxHashMap::default();
        levels.insert(k, 1);
        levels.insert(SectorKey(k.0 + IVec3::X), 2);
        let j = MeshJob::from_levels(k, &levels);
        assert_eq!((j.key, j.lod), (k, 1));
        assert_eq!(j.neighbours[nbr_index(IVec3::ZERO)], 1);
        assert_eq!(j.neighbours[nbr_index(IVec3::X)], 2);
        assert_eq!(j.neighbours[nbr_index(-IVec3::X)], ABSENT);
    }
}

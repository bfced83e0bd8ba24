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
//! are invalid). The pyramid is computed from level 0 when a sector is meshed, so a LoD
//! change never needs a re-scan and never goes stale, and it is kept sparse
//! ([`Pyramid`]): one block of samples per brick, computed the first time the mesher
//! reads it, and only bricks whose voxels and the neighbours' sub-blocks next to them
//! hold valid voxels of both signs have their cells visited — a coarse sector costs work in proportion to its surface,
//! as level 0 does. Linear fields are reproduced exactly.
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

mod cells;
mod pyramid;

pub use cells::mesh_sector_lod;
pub use pyramid::Pyramid;

use crate::keys::{SectorKey, BRICK_SIDE};
use crate::map::TsdfMap;
use crate::mesh::Mesh;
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

#[cfg(test)]
#[allow(clippy::unwrap_used)]
mod tests {
    use super::*;
    use crate::keys::BrickKey;
    use crate::{voxel, MapConfig};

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
        let full = crate::mesh_all(&map, 0.5).welded();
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

//! Collision meshes for physics engines: each sector's render mesh simplified by
//! meshoptimizer (the `meshopt` crate) with the vertices on the sector's faces locked.
//! A sector's triangles come from the cubes it owns, so it meets its neighbours only on
//! those faces; locked vertices neither move nor disappear (nor, with the hole borders
//! next to a face also locked, lose a shared edge), so neighbouring colliders still meet
//! edge for edge and their union has no cracks. Hole borders inside a
//! sector (unobserved space) may simplify. The simplifier keeps a subset of the render
//! vertices, so no collider vertex is off the render surface; triangles deviate from it
//! by about the error bound (measured by [`deviation_m`]).

use glam::Vec3;
use meshopt::SimplifyOptions;
use occlude_core::keys::{SectorKey, BRICK_SIDE};
use occlude_core::{MapConfig, Mesh};
use rustc_hash::FxHashMap;
use serde::{Deserialize, Serialize};

/// How far colliders are simplified.
#[derive(Copy, Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct ColliderConfig {
    /// Aim for this fraction of the render mesh's triangles; the error bound and the
    /// locked sector faces may stop earlier (they do: the error
    /// bound is what usually ends it). Default 0.02.
    pub target_ratio: f32,
    /// Largest deviation from the render mesh the simplifier may introduce, in voxels.
    /// Default 1.
    pub max_error_voxels: f32,
}

impl Default for ColliderConfig {
    fn default() -> Self {
        ColliderConfig { target_ratio: 0.02, max_error_voxels: 1.0 }
    }
}

impl ColliderConfig {
    /// Check ranges: `target_ratio` in (0, 1], `max_error_voxels` in (0, 16].
    pub fn validate(&self) -> Result<(), String> {
        if !(self.target_ratio > 0.0 && self.target_ratio <= 1.0) {
            return Err(format!("colliders.target_ratio must be in (0, 1], got {}", self.target_ratio));
        }
        if !(self.max_error_voxels > 0.0 && self.max_error_voxels <= 16.0) {
            return Err(format!("colliders.max_error_voxels must be in (0, 16], got {}", self.max_error_voxels));
        }
        Ok(())
    }
}

/// The planes a sector meets its neighbours on (its cubes span voxel centres
/// `key * n` to `key * n + n`), as the low and high corner, metres.
pub fn sector_faces(key: SectorKey, map: &MapConfig) -> (Vec3, Vec3) {
    let n = map.sector_bricks * BRICK_SIDE;
    let lo = (key.0 * n).as_vec3() * map.voxel_size_m;
    (lo, ((key.0 + 1) * n).as_vec3() * map.voxel_size_m)
}

/// The collider of one sector mesh whose neighbours meet it on the planes of `faces`
/// (see [`sector_faces`]): a compact mesh of the kept vertices, with their render
/// normals (and colours). `voxel_size_m` is the mesh's own voxel (coarser for LoD).
pub fn build_collider(mesh: &Mesh, voxel_size_m: f32, faces: (Vec3, Vec3), config: &ColliderConfig) -> Mesh {
    if mesh.indices.len() < 3 || mesh.positions.is_empty() {
        return Mesh::default();
    }
    // Weld first: a vertex repeated at the same position would be a topological border
    // to the simplifier, and borders are locked.
    let mesh = &mesh.welded();
    let positions: Vec<[f32; 3]> = mesh.positions.iter().map(|p| p.to_array()).collect();
    // Lock the vertices on the face planes, where the neighbours meet this sector, and
    // the hole-border vertices within a voxel of a face: a border vertex next to the
    // face could otherwise collapse onto a face vertex and take a shared edge with it.
    // Hole borders further in may simplify.
    let (lo, hi) = faces;
    let face_distance = |p: Vec3| (p - lo).abs().min_element().min((p - hi).abs().min_element());
    let mut on_border = vec![false; mesh.positions.len()];
    let mut half: FxHashMap<(u32, u32), u32> = FxHashMap::default();
    for t in mesh.indices.chunks_exact(3) {
        for k in 0..3 {
            *half.entry((t[k], t[(k + 1) % 3])).or_default() += 1;
        }
    }
    for &(a, b) in half.keys() {
        if !half.contains_key(&(b, a)) {
            on_border[a as usize] = true;
            on_border[b as usize] = true;
        }
    }
    // Face vertices are computed on the plane itself (the same arithmetic on both
    // sides), so a small tolerance only absorbs rounding of the plane.
    let locked: Vec<bool> = mesh
        .positions
        .iter()
        .zip(&on_border)
        .map(|(p, &b)| {
            let d = face_distance(*p);
            d <= 1e-3 * voxel_size_m || (b && d <= 1.001 * voxel_size_m)
        })
        .collect();
    let target = ((mesh.indices.len() as f32 * config.target_ratio) as usize / 3 * 3).max(3);
    let kept = meshopt::simplify_with_locks_decoder(
        &mesh.indices,
        &positions,
        &locked,
        target,
        config.max_error_voxels * voxel_size_m,
        SimplifyOptions::ErrorAbsolute,
        None,
    );
    // Compact: the kept vertices in order of first use.
    let mut remap: FxHashMap<u32, u32> = FxHashMap::default();
    let mut out = Mesh::default();
    let with_normals = mesh.normals.len() == mesh.positions.len();
    let with_colours = mesh.colours.len() == mesh.positions.len();
    for &i in &kept {
        let next = remap.len() as u32;
        let id = *remap.entry(i).or_insert_with(|| {
            out.positions.push(mesh.positions[i as usize]);
            if with_normals {
                out.normals.push(mesh.normals[i as usize]);
            }
            if with_colours {
                out.colours.push(mesh.colours[i as usize]);
            }
            next
        });
        out.indices.push(id);
    }
    out
}

/// Largest distance from `from`'s vertices and triangle centroids to the surface of
/// `to`, metres: the one-sided deviation of `from` from `to`. Exact point-to-triangle
/// distances, with `to`'s triangles bucketed in a grid of `cell_m` cells; a point with
/// no triangle in its 27 neighbouring cells is at least `cell_m` away and counts as such.
pub fn deviation_m(from: &Mesh, to: &Mesh, cell_m: f32) -> f32 {
    if from.indices.is_empty() {
        return 0.0;
    }
    if to.indices.is_empty() || cell_m.is_nan() || cell_m <= 0.0 {
        return f32::INFINITY;
    }
    let cell = |p: Vec3| (p / cell_m).floor().as_ivec3().to_array();
    let mut grid: FxHashMap<[i32; 3], Vec<u32>> = FxHashMap::default();
    for (t, tri) in to.indices.chunks_exact(3).enumerate() {
        let [a, b, c] = [0, 1, 2].map(|k| to.positions[tri[k] as usize]);
        let (lo, hi) = (cell(a.min(b).min(c)), cell(a.max(b).max(c)));
        for z in lo[2]..=hi[2] {
            for y in lo[1]..=hi[1] {
                for x in lo[0]..=hi[0] {
                    grid.entry([x, y, z]).or_default().push(t as u32);
                }
            }
        }
    }
    let nearest = |p: Vec3| -> f32 {
        let c = cell(p);
        let mut best = cell_m;
        for dz in -1..=1 {
            for dy in -1..=1 {
                for dx in -1..=1 {
                    let Some(ts) = grid.get(&[c[0] + dx, c[1] + dy, c[2] + dz]) else { continue };
                    for &t in ts {
                        let i = 3 * t as usize;
                        let [a, b, c] = [0, 1, 2].map(|k| to.positions[to.indices[i + k] as usize]);
                        best = best.min(point_triangle_distance(p, a, b, c));
                    }
                }
            }
        }
        best
    };
    let mut worst = 0.0f32;
    for p in &from.positions {
        worst = worst.max(nearest(*p));
    }
    for tri in from.indices.chunks_exact(3) {
        let [a, b, c] = [0, 1, 2].map(|k| from.positions[tri[k] as usize]);
        worst = worst.max(nearest((a + b + c) / 3.0));
    }
    worst
}

/// Distance from `p` to triangle `abc` (closest-point regions of the triangle).
fn point_triangle_distance(p: Vec3, a: Vec3, b: Vec3, c: Vec3) -> f32 {
    let (ab, ac, ap) = (b - a, c - a, p - a);
    let (d1, d2) = (ab.dot(ap), ac.dot(ap));
    if d1 <= 0.0 && d2 <= 0.0 {
        return ap.length();
    }
    let bp = p - b;
    let (d3, d4) = (ab.dot(bp), ac.dot(bp));
    if d3 >= 0.0 && d4 <= d3 {
        return bp.length();
    }
    let vc = d1 * d4 - d3 * d2;
    if vc <= 0.0 && d1 >= 0.0 && d3 <= 0.0 {
        return (p - (a + ab * (d1 / (d1 - d3)))).length();
    }
    let cp = p - c;
    let (d5, d6) = (ab.dot(cp), ac.dot(cp));
    if d6 >= 0.0 && d5 <= d6 {
        return cp.length();
    }
    let vb = d5 * d2 - d1 * d6;
    if vb <= 0.0 && d2 >= 0.0 && d6 <= 0.0 {
        return (p - (a + ac * (d2 / (d2 - d6)))).length();
    }
    let va = d3 * d6 - d5 * d4;
    if va <= 0.0 && (d4 - d3) >= 0.0 && (d5 - d6) >= 0.0 {
        return (p - (b + (c - b) * ((d4 - d3) / ((d4 - d3) + (d5 - d6))))).length();
    }
    let denom = va + vb + vc;
    if denom.abs() < f32::MIN_POSITIVE {
        // Degenerate triangle: the nearest of its corners.
        return ap.length().min(bp.length()).min(cp.length());
    }
    let (v, w) = (vb / denom, vc / denom);
    (p - (a + ab * v + ac * w)).length()
}

#[cfg(test)]
mod tests {
    #![allow(clippy::unwrap_used)]
    use super::*;

    /// A flat grid of `n`×`n` quads in the z = 0 plane, `step` apart.
    fn plane(n: u32, step: f32) -> Mesh {
        let mut m = Mesh::default();
        for y in 0..=n {
            for x in 0..=n {
                m.positions.push(Vec3::new(x as f32 * step, y as f32 * step, 0.0));
                m.normals.push(Vec3::Z);
            }
        }
        let id = |x: u32, y: u32| y * (n + 1) + x;
        for y in 0..n {
            for x in 0..n {
                m.indices.extend_from_slice(&[id(x, y), id(x + 1, y), id(x + 1, y + 1)]);
                m.indices.extend_from_slice(&[id(x, y), id(x + 1, y + 1), id(x, y + 1)]);
            }
        }
        m
    }

    #[test]
    fn a_flat_patch_collapses_but_keeps_its_border() {
        // One sector face's worth of wall: 64 x 64 voxels of 2 cm.
        let m = plane(64, 0.02);
        let faces = (Vec3::new(0.0, 0.0, -1.0), Vec3::new(1.28, 1.28, 1.0));
        let c = build_collider(&m, 0.02, faces, &ColliderConfig::default());
        assert!(
            c.triangle_count() * 100 <= 15 * m.triangle_count(),
            "{} of {}",
            c.triangle_count(),
            m.triangle_count()
        );
        // Every border vertex of the patch survives, at its exact position.
        let on_border = |p: &Vec3| p.x == 0.0 || p.y == 0.0 || (p.x - 1.28).abs() < 1e-6 || (p.y - 1.28).abs() < 1e-6;
        let border: Vec<_> = m.positions.iter().filter(|p| on_border(p)).collect();
        for p in &border {
            assert!(c.positions.contains(p), "border vertex {p} lost");
        }
        let (there, back) = (deviation_m(&c, &m, 0.08), deviation_m(&m, &c, 0.08));
        // Exactly flat: what remains is float rounding on long, thin triangles.
        assert!(
            there < 1e-3 && back < 1e-3,
            "{there} {back}; {} triangles, area {} vs {}",
            c.triangle_count(),
            c.area_m2(),
            m.area_m2()
        );
        assert_eq!(c.normals.len(), c.positions.len());
    }

    #[test]
    fn deviation_is_measured_not_assumed() {
        let m = plane(4, 0.1);
        let mut lifted = m.clone();
        lifted.positions[12].z = 0.05; // the centre vertex of the 5x5 grid
        let d = deviation_m(&lifted, &m, 0.2);
        assert!((d - 0.05).abs() < 1e-6, "{d}");
        assert!((point_triangle_distance(Vec3::new(2.0, 0.0, 0.0), Vec3::ZERO, Vec3::X, Vec3::Y) - 1.0).abs() < 1e-6);
        assert_eq!(deviation_m(&m, &Mesh::default(), 0.1), f32::INFINITY);
    }

    #[test]
    fn bad_configs_are_refused() {
        for c in [
            ColliderConfig { target_ratio: 0.0, ..Default::default() },
            ColliderConfig { target_ratio: f32::NAN, ..Default::default() },
            ColliderConfig { max_error_voxels: -1.0, ..Default::default() },
        ] {
            assert!(c.validate().is_err(), "{c:?}");
        }
        assert!(ColliderConfig::default().validate().is_ok());
        let faces = (Vec3::ZERO, Vec3::ONE);
        assert_eq!(build_collider(&Mesh::default(), 0.02, faces, &ColliderConfig::default()), Mesh::default());
    }
}

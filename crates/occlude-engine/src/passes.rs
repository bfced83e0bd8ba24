//! Post-mesh passes: user stages run on every sector mesh after meshing and before the
//! mesh is published (simplification, collider export, attribute baking...). Passes run
//! in registration order, in parallel across sectors.

use crate::view::Aabb;
use glam::Vec3;
use occlude_core::keys::SectorKey;
use occlude_core::Mesh;
use rustc_hash::FxHashMap;

/// Where a mesh comes from.
#[derive(Copy, Clone, Debug, PartialEq)]
pub struct PassContext {
    /// The sector.
    pub key: SectorKey,
    /// Level of detail.
    pub lod: u8,
    /// Sector box.
    pub bounds: Aabb,
    /// Voxel size of the map, metres.
    pub voxel_size_m: f32,
}

/// A stage run on each sector mesh before publishing.
pub trait PostMeshPass: Send + Sync + std::fmt::Debug {
    /// Name for reports.
    fn name(&self) -> &str;
    /// Transform (or inspect) a sector mesh.
    fn apply(&self, ctx: &PassContext, mesh: Mesh) -> Mesh;
}

/// Example pass: simplification by vertex quantisation. Every vertex snaps to the
/// centre of a world-aligned grid cell of `cell_m`; vertices in one cell merge and
/// triangles that collapse are dropped. Because the grid is global, a vertex on a
/// sector border snaps identically in both sectors, so the simplified union stays
/// crack-free. Error per vertex ≤ half a cell diagonal.
#[derive(Copy, Clone, Debug, PartialEq)]
pub struct QuantizeSimplify {
    /// Grid cell edge, metres (e.g. 2 × voxel size).
    pub cell_m: f32,
}

impl PostMeshPass for QuantizeSimplify {
    fn name(&self) -> &str {
        "quantize-simplify"
    }
    fn apply(&self, _ctx: &PassContext, mesh: Mesh) -> Mesh {
        if !(self.cell_m.is_finite() && self.cell_m > 0.0) {
            return mesh;
        }
        let inv = 1.0 / self.cell_m;
        let mut cells: FxHashMap<[i32; 3], u32> = FxHashMap::default();
        let mut out = Mesh::default();
        let mut remap = Vec::with_capacity(mesh.positions.len());
        for (p, n) in mesh.positions.iter().zip(&mesh.normals) {
            let c = (*p * inv).floor().as_ivec3();
            let id = *cells.entry(c.to_array()).or_insert_with(|| {
                out.positions.push((c.as_vec3() + Vec3::splat(0.5)) * self.cell_m);
                out.normals.push(Vec3::ZERO);
                (out.positions.len() - 1) as u32
            });
            out.normals[id as usize] += *n;
            remap.push(id);
        }
        for n in &mut out.normals {
            *n = n.normalize_or(Vec3::Z);
        }
        for t in mesh.indices.chunks_exact(3) {
            let (a, b, c) = (remap[t[0] as usize], remap[t[1] as usize], remap[t[2] as usize]);
            if a != b && b != c && a != c {
                out.indices.extend_from_slice(&[a, b, c]);
            }
        }
        out
    }
}

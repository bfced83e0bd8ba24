//! Mesh events for renderers, physics and bindings: one per sector change, in the order
//! the engine produced them. Meshes are shared (`Arc`), never copied per consumer.

use crate::view::Aabb;
use occlude_core::keys::SectorKey;
use occlude_core::Mesh;
use std::sync::Arc;

/// What happened to a sector's mesh.
#[derive(Copy, Clone, Debug, PartialEq, Eq, serde::Serialize)]
pub enum MeshEventKind {
    /// The sector has a mesh for the first time (or again, after removal or eviction).
    Added,
    /// The sector's mesh was replaced (new data or another LoD).
    Updated,
    /// The sector's mesh is gone: it became empty, or the sector was evicted
    /// (`MeshEvent::evicted`); drop the handle.
    Removed,
}

/// One sector mesh change.
#[derive(Clone, Debug)]
pub struct MeshEvent {
    /// Added, updated or removed.
    pub kind: MeshEventKind,
    /// The sector.
    pub key: SectorKey,
    /// Revision of this sector's mesh, strictly increasing per sector over the engine's
    /// life (also across eviction and restore, and across save/load).
    pub version: u64,
    /// Map version of the sector the mesh was built from.
    pub map_version: u64,
    /// Level of detail (0 = full resolution).
    pub lod: u8,
    /// Sector box, metres.
    pub bounds: Aabb,
    /// Triangles in the mesh (0 for `Removed`).
    pub triangles: usize,
    /// The mesh (`None` for `Removed`).
    pub mesh: Option<Arc<Mesh>>,
    /// The sector's collider, built from `mesh` when `EngineConfig::colliders` is set
    /// (`None` otherwise and for `Removed`); it shares the event's `version`.
    pub collider: Option<Arc<Mesh>>,
    /// For `Removed`: the sector left for the RAM / disk tier (it comes back later).
    pub evicted: bool,
}

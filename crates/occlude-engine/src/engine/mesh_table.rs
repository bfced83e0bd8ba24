//! The mesh table: each resident sector's current mesh and revision, the dirty sectors
//! waiting for meshing (with the tick they became dirty), and the mesh events consumers
//! drain. Publishing and withdrawing are the only ways a mesh changes, so every change
//! produces exactly one event and revisions only grow.

use super::report::{DrawItem, LodStats};
use crate::events::{MeshEvent, MeshEventKind};
use crate::view::{Aabb, CameraView};
use occlude_core::keys::SectorKey;
use occlude_core::{MapConfig, Mesh};
use rustc_hash::FxHashMap;
use std::sync::Arc;

/// Mesh state of a resident sector.
#[derive(Clone, Debug, Default)]
pub(crate) struct SectorState {
    pub(crate) mesh: Option<Arc<Mesh>>,
    pub(crate) collider: Option<Arc<Mesh>>,
    pub(crate) revision: u64,
    lod: u8,
    map_version: u64,
    mesh_bytes: usize,
}

#[derive(Debug)]
pub(crate) struct MeshTable {
    map: MapConfig,
    sectors: FxHashMap<SectorKey, SectorState>,
    /// Dirty sectors → tick they became dirty.
    pending: FxHashMap<SectorKey, u64>,
    events: Vec<MeshEvent>,
    mesh_bytes: usize,
}

impl MeshTable {
    pub(crate) fn new(map: MapConfig) -> Self {
        MeshTable {
            map,
            sectors: FxHashMap::default(),
            pending: FxHashMap::default(),
            events: Vec::new(),
            mesh_bytes: 0,
        }
    }

    fn bounds(&self, key: SectorKey) -> Aabb {
        Aabb::of_sector(key, &self.map)
    }

    // --- dirty sectors ---

    /// Mark a sector dirty (keeps the tick it first became dirty).
    pub(crate) fn mark_dirty(&mut self, key: SectorKey, tick: u64) {
        self.pending.entry(key).or_insert(tick);
    }
    /// Put a sector back in the queue after a failed meshing attempt.
    pub(crate) fn requeue(&mut self, key: SectorKey, tick: u64) {
        self.pending.insert(key, tick);
    }
    /// Take a sector off the queue (it is being meshed).
    pub(crate) fn take_pending(&mut self, key: SectorKey) {
        self.pending.remove(&key);
    }
    pub(crate) fn is_pending(&self, key: SectorKey) -> bool {
        self.pending.contains_key(&key)
    }
    pub(crate) fn pending_len(&self) -> usize {
        self.pending.len()
    }
    /// Dirty sectors with the tick each became dirty (unordered).
    pub(crate) fn pending(&self) -> impl Iterator<Item = (SectorKey, u64)> + '_ {
        self.pending.iter().map(|(&k, &t)| (k, t))
    }

    // --- meshes ---

    pub(crate) fn has_mesh(&self, key: SectorKey) -> bool {
        self.sectors.get(&key).is_some_and(|s| s.mesh.is_some())
    }
    pub(crate) fn mesh(&self, key: SectorKey) -> Option<Arc<Mesh>> {
        self.sectors.get(&key).and_then(|s| s.mesh.clone())
    }
    /// Current revision (0 for a sector never meshed).
    pub(crate) fn revision(&self, key: SectorKey) -> u64 {
        self.sectors.get(&key).map_or(0, |s| s.revision)
    }
    /// Bytes of the meshes held.
    pub(crate) fn mesh_bytes(&self) -> usize {
        self.mesh_bytes
    }

    /// Store a new sector mesh (and its collider, if built) and emit its event (an empty
    /// mesh removes the old one).
    pub(crate) fn publish(&mut self, key: SectorKey, lod: u8, map_version: u64, mesh: Mesh, collider: Option<Mesh>) {
        let bounds = self.bounds(key);
        let st = self.sectors.entry(key).or_default();
        let had = st.mesh.is_some();
        self.mesh_bytes -= st.mesh_bytes;
        st.map_version = map_version;
        if mesh.indices.is_empty() {
            st.mesh_bytes = 0;
            if had {
                st.revision += 1;
                st.mesh = None;
                st.collider = None;
                self.events.push(MeshEvent {
                    kind: MeshEventKind::Removed,
                    key,
                    version: st.revision,
                    map_version,
                    lod,
                    bounds,
                    triangles: 0,
                    mesh: None,
                    collider: None,
                    evicted: false,
                });
            }
            return;
        }
        st.revision += 1;
        st.lod = lod;
        st.mesh_bytes = mesh.bytes() + collider.as_ref().map_or(0, Mesh::bytes);
        self.mesh_bytes += st.mesh_bytes;
        let triangles = mesh.triangle_count();
        let mesh = Arc::new(mesh);
        let collider = collider.map(Arc::new);
        st.mesh = Some(mesh.clone());
        st.collider = collider.clone();
        self.events.push(MeshEvent {
            kind: if had { MeshEventKind::Updated } else { MeshEventKind::Added },
            key,
            version: st.revision,
            map_version,
            lod,
            bounds,
            triangles,
            mesh: Some(mesh),
            collider,
            evicted: false,
        });
    }

    /// Forget a sector (pending meshing, its mesh) and, when it had a mesh, tell
    /// consumers with a `Removed` event. Returns the state it had.
    pub(crate) fn withdraw(&mut self, key: SectorKey, evicted: bool) -> SectorState {
        self.pending.remove(&key);
        let st = self.sectors.remove(&key).unwrap_or_default();
        self.mesh_bytes -= st.mesh_bytes;
        if st.mesh.is_some() {
            self.events.push(MeshEvent {
                kind: MeshEventKind::Removed,
                key,
                version: st.revision + 1,
                map_version: st.map_version,
                lod: st.lod,
                bounds: self.bounds(key),
                triangles: 0,
                mesh: None,
                collider: None,
                evicted,
            });
        }
        st
    }

    /// A sector came back from a cold tier at `revision`: it is dirty, without a mesh.
    pub(crate) fn restored(&mut self, key: SectorKey, revision: u64, tick: u64) {
        self.sectors.insert(key, SectorState { revision, ..Default::default() });
        self.mark_dirty(key, tick);
    }

    // --- consumers ---

    pub(crate) fn drain_events(&mut self) -> Vec<MeshEvent> {
        std::mem::take(&mut self.events)
    }
    /// Events produced and not drained yet.
    pub(crate) fn events_len(&self) -> usize {
        self.events.len()
    }

    /// Keys of sectors that currently have a mesh, sorted.
    pub(crate) fn meshed_keys(&self) -> Vec<SectorKey> {
        let mut v: Vec<SectorKey> = self.sectors.iter().filter(|(_, s)| s.mesh.is_some()).map(|(k, _)| *k).collect();
        v.sort_unstable();
        v
    }

    /// All current sector meshes merged (sector order; border vertices duplicated).
    pub(crate) fn merged(&self) -> Mesh {
        let mut out = Mesh::default();
        for k in self.meshed_keys() {
            if let Some(m) = self.sectors.get(&k).and_then(|s| s.mesh.as_ref()) {
                out.append(m);
            }
        }
        out
    }

    /// Visible sector meshes for a view, frustum-culled, nearest first.
    pub(crate) fn draw_list(&self, view: &CameraView) -> Vec<DrawItem> {
        let f = view.frustum();
        let mut v: Vec<DrawItem> = self
            .sectors
            .iter()
            .filter_map(|(&key, st)| {
                let mesh = st.mesh.as_ref()?;
                let b = self.bounds(key);
                f.intersects(&b).then(|| DrawItem {
                    key,
                    lod: st.lod,
                    version: st.revision,
                    distance_m: b.distance(view.position()),
                    mesh: mesh.clone(),
                })
            })
            .collect();
        v.sort_by(|a, b| a.distance_m.total_cmp(&b.distance_m).then(a.key.cmp(&b.key)));
        v
    }

    /// Sectors and triangles held per level (the per-tick meshing figures are kept).
    pub(crate) fn lod_stats(&self, mut l: [LodStats; 3]) -> [LodStats; 3] {
        for s in &mut l {
            s.sectors = 0;
            s.triangles = 0;
        }
        for st in self.sectors.values() {
            if let Some(m) = &st.mesh {
                let i = (st.lod as usize).min(2);
                l[i].sectors += 1;
                l[i].triangles += m.triangle_count();
            }
        }
        l
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use glam::{IVec3, Vec3};

    fn triangle() -> Mesh {
        Mesh {
            positions: vec![Vec3::ZERO, Vec3::X, Vec3::Y],
            normals: vec![Vec3::Z; 3],
            indices: vec![0, 1, 2],
            colours: Vec::new(),
        }
    }

    #[test]
    fn every_change_is_one_event_and_revisions_only_grow() {
        let mut t = MeshTable::new(MapConfig::default());
        let k = SectorKey(IVec3::new(1, 2, 3));
        t.mark_dirty(k, 5);
        t.mark_dirty(k, 9);
        assert_eq!(t.pending().collect::<Vec<_>>(), vec![(k, 5)], "the first dirty tick is kept");
        // An empty mesh for a sector without one says nothing.
        t.publish(k, 0, 1, Mesh::default(), None);
        assert_eq!(t.events_len(), 0);
        t.publish(k, 0, 2, triangle(), None);
        t.publish(k, 1, 3, triangle(), None);
        t.publish(k, 1, 4, Mesh::default(), None);
        t.publish(k, 0, 5, triangle(), None);
        assert!(t.mesh_bytes() > 0);
        let st = t.withdraw(k, true);
        assert_eq!(t.mesh_bytes(), 0);
        assert!(!t.is_pending(k));
        let ev = t.drain_events();
        let kinds: Vec<_> = ev.iter().map(|e| (e.kind, e.version)).collect();
        use MeshEventKind::*;
        assert_eq!(kinds, vec![(Added, 1), (Updated, 2), (Removed, 3), (Added, 4), (Removed, 5)]);
        assert!(ev[4].evicted && !ev[2].evicted);
        assert_eq!((ev[1].lod, ev[1].map_version), (1, 3));
        // Back from a cold tier the sector continues its revisions.
        t.restored(k, st.revision + 1, 10);
        assert!(t.is_pending(k) && !t.has_mesh(k));
        t.publish(k, 0, 6, triangle(), None);
        assert_eq!(t.drain_events()[0].version, 6);
        assert_eq!(t.meshed_keys(), vec![k]);
        assert_eq!(t.merged().triangle_count(), 1);
        assert_eq!(t.lod_stats(Default::default())[0].sectors, 1);
    }
}

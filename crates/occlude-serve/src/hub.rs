//! The server's view of the map: the latest encoded message per sector and per camera,
//! each stamped with a global change sequence number. A connecting client takes a
//! snapshot (every live sector and camera); afterwards it asks for everything with a
//! newer sequence number. A slow client therefore skips intermediate versions instead
//! of queueing them, and memory stays one message per sector whatever the clients do.

use crate::protocol::{self, CameraPose, EncodeError, Hello, Message};
use occlude_engine::{MeshEvent, MeshEventKind};
use std::collections::HashMap;
use std::sync::atomic::{AtomicU64, Ordering};
use std::sync::{Arc, Condvar, Mutex, MutexGuard};
use std::time::Duration;

/// One encoded message, shared by all clients.
pub type Bytes = Arc<Vec<u8>>;

#[derive(Debug)]
struct SectorEntry {
    version: u64,
    seq: u64,
    triangles: usize,
    /// `SectorMesh`, or `SectorRemoved` for a tombstone.
    message: Bytes,
    removed: bool,
}

#[derive(Debug)]
struct CameraEntry {
    seq: u64,
    message: Bytes,
}

#[derive(Debug, Default)]
struct State {
    seq: u64,
    sectors: HashMap<[i32; 3], SectorEntry>,
    cameras: HashMap<u32, CameraEntry>,
    /// Latest `FrameMeshed` marker per device camera (sent only to clients that ask).
    marks: HashMap<u32, CameraEntry>,
    /// Latest `ServerStats` (sent only to clients that ask).
    stats: Option<CameraEntry>,
    closed: bool,
}

/// What a client needs to send to catch up.
#[derive(Debug, Default)]
pub struct Batch {
    /// Sequence number the client has after sending `messages`.
    pub seq: u64,
    /// Live sector meshes (snapshot) or changed sectors and cameras (delta), in order.
    pub messages: Vec<Bytes>,
    /// Sector messages in `messages` (for `SnapshotBegin`).
    pub sectors: u32,
    /// Camera messages in `messages`.
    pub cameras: u32,
}

/// What a client gets beyond sectors and cameras.
#[derive(Copy, Clone, Debug, Default, PartialEq, Eq)]
pub struct Extras {
    /// `FrameMeshed` latency markers.
    pub marks: bool,
    /// `ServerStats`.
    pub stats: bool,
}

/// Counters, for logs and tests.
#[derive(Copy, Clone, Debug, Default, PartialEq, Eq)]
pub struct HubStats {
    /// Sectors with a live mesh.
    pub sectors: usize,
    /// Triangles over all live meshes.
    pub triangles: usize,
    /// Events accepted.
    pub accepted: u64,
    /// Events ignored as stale (version not newer than the one held).
    pub stale: u64,
    /// Meshes refused because their message would exceed the cap.
    pub refused_oversize: u64,
}

/// Shared state between the engine thread and the client threads.
#[derive(Debug)]
pub struct Hub {
    state: Mutex<State>,
    changed: Condvar,
    hello: Hello,
    max_sector_bytes: usize,
    accepted: AtomicU64,
    stale: AtomicU64,
    refused: AtomicU64,
}

impl Hub {
    /// A hub for a map with these voxel and sector sizes; sector messages over
    /// `max_sector_bytes` are refused (logged; the previous version stays).
    pub fn new(voxel_size_m: f32, sector_size_m: f32, max_sector_bytes: usize) -> Self {
        Hub {
            state: Mutex::new(State::default()),
            changed: Condvar::new(),
            hello: Hello { session: random_u64(), voxel_size_m, sector_size_m },
            max_sector_bytes,
            accepted: AtomicU64::new(0),
            stale: AtomicU64::new(0),
            refused: AtomicU64::new(0),
        }
    }

    /// The greeting sent to every client.
    pub fn hello(&self) -> Hello {
        self.hello
    }

    fn lock(&self) -> MutexGuard<'_, State> {
        // A panicking client thread must not take the server down with it.
        self.state.lock().unwrap_or_else(|e| e.into_inner())
    }

    /// Take in engine events. Evicted sectors keep their last mesh on the viewer (they
    /// come back later with a newer version); other removals become tombstones.
    pub fn publish(&self, events: &[MeshEvent]) {
        let mut encoded = Vec::with_capacity(events.len());
        for ev in events {
            let key = ev.key.0.to_array();
            match (ev.kind, &ev.mesh) {
                (MeshEventKind::Removed, _) if ev.evicted => {}
                (MeshEventKind::Removed, _) | (_, None) => {
                    let msg = Message::SectorRemoved { key, version: ev.version };
                    if let Ok(b) = protocol::encode(&msg) {
                        encoded.push((key, ev.version, 0, true, b));
                    }
                }
                (_, Some(mesh)) => {
                    let bounds = (ev.bounds.min, ev.bounds.max);
                    match protocol::encode_sector_mesh(key, ev.version, ev.lod, bounds, mesh, self.max_sector_bytes) {
                        Ok(b) => encoded.push((key, ev.version, mesh.triangle_count(), false, b)),
                        Err(e @ EncodeError::TooLarge { .. }) | Err(e @ EncodeError::InvalidMesh(_)) => {
                            self.refused.fetch_add(1, Ordering::Relaxed);
                            eprintln!(
                                "occlude serve: not sending sector {key:?} v{} ({} triangles): {e}",
                                ev.version,
                                mesh.triangle_count()
                            );
                        }
                        Err(e) => eprintln!("occlude serve: sector {key:?}: {e}"),
                    }
                }
            }
        }
        if encoded.is_empty() {
            return;
        }
        let mut st = self.lock();
        for (key, version, triangles, removed, message) in encoded {
            if st.sectors.get(&key).is_some_and(|e| e.version >= version) {
                self.stale.fetch_add(1, Ordering::Relaxed);
                continue;
            }
            st.seq += 1;
            let seq = st.seq;
            st.sectors.insert(key, SectorEntry { version, seq, triangles, message: Arc::new(message), removed });
            self.accepted.fetch_add(1, Ordering::Relaxed);
        }
        drop(st);
        self.changed.notify_all();
    }

    /// Set a camera's pose (for the frustum display).
    pub fn set_camera(&self, pose: CameraPose) {
        let Ok(b) = protocol::encode(&Message::CameraPose(pose)) else { return };
        let mut st = self.lock();
        st.seq += 1;
        let seq = st.seq;
        st.cameras.insert(pose.id, CameraEntry { seq, message: Arc::new(b) });
        drop(st);
        self.changed.notify_all();
    }

    /// Record that meshes built after device camera `camera_id`'s frame `frame_id` was
    /// fused have been published (a latency marker, ordered after those meshes).
    pub fn set_meshed(&self, camera_id: u32, frame_id: u64, sent_unix_us: u64) {
        let m = crate::device::DeviceMessage::Meshed { camera_id, frame_id, sent_unix_us };
        let Ok(b) = crate::device::encode(&m) else { return };
        let mut st = self.lock();
        st.seq += 1;
        let seq = st.seq;
        st.marks.insert(camera_id, CameraEntry { seq, message: Arc::new(b) });
        drop(st);
        self.changed.notify_all();
    }

    /// Replace the ingest figures sent to clients that ask for them (JSON).
    pub fn set_stats(&self, json: String) {
        let Ok(b) = crate::device::encode(&crate::device::DeviceMessage::Stats { json }) else { return };
        let mut st = self.lock();
        st.seq += 1;
        let seq = st.seq;
        st.stats = Some(CameraEntry { seq, message: Arc::new(b) });
        drop(st);
        self.changed.notify_all();
    }

    /// Every live sector mesh and camera, and the sequence number they are current at.
    pub fn snapshot(&self) -> Batch {
        let st = self.lock();
        let mut sectors: Vec<_> = st.sectors.values().filter(|e| !e.removed).collect();
        sectors.sort_by_key(|e| e.seq);
        let mut b = Batch {
            seq: st.seq,
            sectors: sectors.len() as u32,
            cameras: st.cameras.len() as u32,
            ..Default::default()
        };
        b.messages.extend(sectors.iter().map(|e| e.message.clone()));
        b.messages.extend(st.cameras.values().map(|c| c.message.clone()));
        b
    }

    /// Wait up to `timeout` for changes after `seq`; returns them (possibly none, on
    /// timeout) in change order. `None` once the hub is closed.
    pub fn changes_since(&self, seq: u64, timeout: Duration) -> Option<Batch> {
        self.changes_since_with(seq, timeout, Extras::default())
    }

    /// [`Hub::changes_since`], with the latency markers and / or the ingest figures too
    /// (counted in neither `sectors` nor `cameras`).
    pub fn changes_since_with(&self, seq: u64, timeout: Duration, extras: Extras) -> Option<Batch> {
        let mut st = self.lock();
        if st.seq <= seq && !st.closed {
            st = self.changed.wait_timeout(st, timeout).unwrap_or_else(|e| e.into_inner()).0;
        }
        if st.closed {
            return None;
        }
        let mut items: Vec<(u64, &Bytes, bool)> = Vec::new();
        items.extend(st.sectors.values().filter(|e| e.seq > seq).map(|e| (e.seq, &e.message, true)));
        items.extend(st.cameras.values().filter(|c| c.seq > seq).map(|c| (c.seq, &c.message, false)));
        let before = items.len();
        if extras.marks {
            items.extend(st.marks.values().filter(|c| c.seq > seq).map(|c| (c.seq, &c.message, false)));
        }
        if extras.stats {
            items.extend(st.stats.iter().filter(|c| c.seq > seq).map(|c| (c.seq, &c.message, false)));
        }
        let n_marks = items.len() - before;
        items.sort_by_key(|i| i.0);
        let mut b = Batch { seq: st.seq.max(seq), ..Default::default() };
        for (_, m, is_sector) in items {
            if is_sector {
                b.sectors += 1;
            } else {
                b.cameras += 1;
            }
            b.messages.push(m.clone());
        }
        b.cameras -= n_marks as u32;
        Some(b)
    }

    /// Wake and end every client loop.
    pub fn close(&self) {
        self.lock().closed = true;
        self.changed.notify_all();
    }

    /// Counters.
    pub fn stats(&self) -> HubStats {
        let st = self.lock();
        let live = st.sectors.values().filter(|e| !e.removed);
        HubStats {
            sectors: live.clone().count(),
            triangles: live.map(|e| e.triangles).sum(),
            accepted: self.accepted.load(Ordering::Relaxed),
            stale: self.stale.load(Ordering::Relaxed),
            refused_oversize: self.refused.load(Ordering::Relaxed),
        }
    }
}

/// A random 64-bit value (std's randomly keyed SipHash; no extra dependency).
pub fn random_u64() -> u64 {
    use std::hash::{BuildHasher, Hasher};
    let mut h = std::collections::hash_map::RandomState::new().build_hasher();
    h.write_u128(std::time::SystemTime::now().duration_since(std::time::UNIX_EPOCH).map(|d| d.as_nanos()).unwrap_or(0));
    h.finish()
}

#[cfg(test)]
#[allow(clippy::unwrap_used)]
mod tests {
    use super::*;
    use glam::{IVec3, Vec3};
    use occlude_core::keys::SectorKey;
    use occlude_core::Mesh;
    use occlude_engine::Aabb;

    fn ev(kind: MeshEventKind, k: i32, version: u64, tris: usize) -> MeshEvent {
        let mesh = (kind != MeshEventKind::Removed).then(|| {
            let mut m = Mesh::default();
            for t in 0..tris {
                let base = m.positions.len() as u32;
                m.positions.extend([Vec3::ZERO, Vec3::X, Vec3::Y].map(|v| v + Vec3::splat(t as f32)));
                m.normals.extend([Vec3::Z; 3]);
                m.indices.extend([base, base + 1, base + 2]);
            }
            Arc::new(m)
        });
        MeshEvent {
            kind,
            key: SectorKey(IVec3::new(k, 0, 0)),
            version,
            map_version: version,
            lod: 0,
            bounds: Aabb { min: Vec3::ZERO, max: Vec3::ONE },
            triangles: tris,
            mesh,
            collider: None,
            evicted: false,
        }
    }

    #[test]
    fn keeps_latest_version_and_tombstones() {
        let hub = Hub::new(0.02, 1.28, 1 << 20);
        hub.publish(&[ev(MeshEventKind::Added, 1, 1, 2), ev(MeshEventKind::Added, 2, 1, 1)]);
        hub.publish(&[ev(MeshEventKind::Updated, 1, 3, 3), ev(MeshEventKind::Updated, 1, 2, 9)]);
        let s = hub.stats();
        assert_eq!((s.sectors, s.triangles, s.stale), (2, 4, 1));
        let snap = hub.snapshot();
        assert_eq!((snap.sectors, snap.seq), (2, 3));
        hub.publish(&[ev(MeshEventKind::Removed, 2, 2, 0)]);
        let d = hub.changes_since(snap.seq, Duration::from_millis(1)).unwrap();
        assert_eq!((d.sectors, d.seq), (1, 4));
        assert!(matches!(protocol::decode(&d.messages[0], usize::MAX), Ok(Message::SectorRemoved { version: 2, .. })));
        assert_eq!(hub.snapshot().sectors, 1);
        assert_eq!(hub.changes_since(4, Duration::from_millis(1)).unwrap().messages.len(), 0);
    }

    #[test]
    fn oversize_mesh_is_refused_and_counted() {
        let hub = Hub::new(0.02, 1.28, 200);
        hub.publish(&[ev(MeshEventKind::Added, 1, 1, 1), ev(MeshEventKind::Added, 2, 1, 50)]);
        let s = hub.stats();
        assert_eq!((s.sectors, s.refused_oversize), (1, 1));
        hub.close();
        assert!(hub.changes_since(0, Duration::from_secs(5)).is_none());
    }
}

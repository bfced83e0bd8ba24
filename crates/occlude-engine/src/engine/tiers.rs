//! The cold tiers: sectors that left the backend, encoded (`persist::codec`) and kept
//! compressed in RAM or spilled to the disk store, each with the CRC that proves its
//! restore bit-exact; and the host mirror, compressed copies of a GPU backend's sectors
//! that bound what a device loss loses.

use crate::error::{EngineError, Result};
use crate::store::SectorStore;
use occlude_core::keys::SectorKey;
use rustc_hash::{FxHashMap, FxHashSet};
use std::path::PathBuf;
use std::sync::Arc;

/// Where an evicted sector lives.
#[derive(Clone, Debug)]
pub(crate) enum ColdTier {
    /// Encoded and compressed, in RAM.
    Ram(Arc<Vec<u8>>),
    /// In the disk store (`bytes` encoded).
    Disk { bytes: usize },
}

#[derive(Clone, Debug)]
pub(crate) struct ColdSector {
    pub(crate) tier: ColdTier,
    /// CRC of the raw voxels (`codec::raw_crc`) when evicted.
    pub(crate) crc: u32,
    /// Mesh revision to continue from when it comes back.
    pub(crate) revision: u64,
    since_tick: u64,
    /// Voxel bytes it takes once restored.
    pub(crate) raw_bytes: usize,
}

fn missing(key: SectorKey) -> EngineError {
    EngineError::Store(format!("sector {:?} missing from the store", key.0.to_array()))
}

/// The RAM tier and the disk store (opened on first spill).
#[derive(Debug)]
pub(crate) struct ColdTiers {
    cold: FxHashMap<SectorKey, ColdSector>,
    ram_bytes: usize,
    store: Option<SectorStore>,
    store_path: Option<PathBuf>,
}

impl ColdTiers {
    /// Tiers spilling to `store_path` (a temporary file when `None`).
    pub(crate) fn new(store_path: Option<PathBuf>) -> Self {
        ColdTiers { cold: FxHashMap::default(), ram_bytes: 0, store: None, store_path }
    }

    pub(crate) fn is_empty(&self) -> bool {
        self.cold.is_empty()
    }
    pub(crate) fn contains(&self, key: SectorKey) -> bool {
        self.cold.contains_key(&key)
    }
    pub(crate) fn get(&self, key: SectorKey) -> Option<&ColdSector> {
        self.cold.get(&key)
    }
    /// Cold sectors, unordered.
    pub(crate) fn keys(&self) -> impl Iterator<Item = SectorKey> + '_ {
        self.cold.keys().copied()
    }
    /// Cold sectors, sorted.
    pub(crate) fn sorted_keys(&self) -> Vec<SectorKey> {
        let mut v: Vec<SectorKey> = self.keys().collect();
        v.sort_unstable();
        v
    }

    /// Compressed bytes in the RAM tier.
    pub(crate) fn ram_bytes(&self) -> usize {
        self.ram_bytes
    }
    /// Store writes not committed yet, bytes.
    pub(crate) fn store_pending_bytes(&self) -> usize {
        self.store.as_ref().map_or(0, |s| s.pending_bytes())
    }
    /// (sectors, encoded bytes) on disk.
    pub(crate) fn disk_usage(&self) -> (usize, usize) {
        self.cold.values().fold((0, 0), |(n, b), c| match c.tier {
            ColdTier::Disk { bytes } => (n + 1, b + bytes),
            ColdTier::Ram(_) => (n, b),
        })
    }
    /// Cold sectors in all.
    pub(crate) fn len(&self) -> usize {
        self.cold.len()
    }

    /// Keep a sector's encoded blob in the RAM tier.
    pub(crate) fn put_ram(&mut self, key: SectorKey, blob: Vec<u8>, crc: u32, revision: u64, tick: u64, raw: usize) {
        self.ram_bytes += blob.len();
        let c = ColdSector { tier: ColdTier::Ram(Arc::new(blob)), crc, revision, since_tick: tick, raw_bytes: raw };
        if let Some(old) = self.cold.insert(key, c) {
            self.forget_ram(&old);
        }
    }

    fn forget_ram(&mut self, c: &ColdSector) {
        if let ColdTier::Ram(b) = &c.tier {
            self.ram_bytes -= b.len();
        }
    }

    /// A cold sector's blob, wherever it lives.
    pub(crate) fn blob(&self, key: SectorKey) -> Result<Option<Arc<Vec<u8>>>> {
        let Some(c) = self.cold.get(&key) else { return Ok(None) };
        match &c.tier {
            ColdTier::Ram(b) => Ok(Some(b.clone())),
            ColdTier::Disk { .. } => {
                let s = self.store.as_ref().ok_or_else(|| EngineError::Store("no store open".into()))?;
                s.get(key)?.map(|b| Some(Arc::new(b))).ok_or_else(|| missing(key))
            }
        }
    }

    /// Take a sector out of the tiers with its blob, to restore it. A store read error
    /// leaves it in place; a sector the store lost is gone (the error says so).
    pub(crate) fn take(&mut self, key: SectorKey) -> Result<Option<(ColdSector, Arc<Vec<u8>>)>> {
        let Some(cold) = self.cold.remove(&key) else { return Ok(None) };
        let blob = match &cold.tier {
            ColdTier::Ram(b) => b.clone(),
            ColdTier::Disk { .. } => {
                let store = self.store.as_ref().ok_or_else(|| EngineError::Store("no store open".into()))?;
                match store.get(key) {
                    Ok(Some(b)) => Arc::new(b),
                    Ok(None) => return Err(missing(key)),
                    Err(e) => {
                        self.cold.insert(key, cold);
                        return Err(e);
                    }
                }
            }
        };
        self.forget_ram(&cold);
        Ok(Some((cold, blob)))
    }

    /// Undo [`Self::take`]: the backend refused the sector, it stays cold.
    pub(crate) fn put_back(&mut self, key: SectorKey, cold: ColdSector) {
        if let ColdTier::Ram(b) = &cold.tier {
            self.ram_bytes += b.len();
        }
        self.cold.insert(key, cold);
    }

    /// The sector taken by [`Self::take`] is resident again: drop its disk copy.
    pub(crate) fn restored(&mut self, key: SectorKey, cold: &ColdSector) -> Result<()> {
        match (&cold.tier, &self.store) {
            (ColdTier::Disk { .. }, Some(s)) => s.remove(key),
            _ => Ok(()),
        }
    }

    fn store(&mut self) -> Result<&SectorStore> {
        if self.store.is_none() {
            let s = match &self.store_path {
                Some(p) => SectorStore::open(p, false)?,
                None => SectorStore::temporary()?,
            };
            self.store = Some(s);
        }
        self.store.as_ref().ok_or_else(|| EngineError::Store("store unavailable".into()))
    }

    /// Spill RAM-tier sectors to disk, oldest first, until the RAM tier holds at most
    /// `limit` bytes. Returns how many moved, and the error that stopped it, if any.
    pub(crate) fn spill_to(&mut self, limit: usize) -> (usize, Option<EngineError>) {
        if self.ram_bytes <= limit {
            return (0, None);
        }
        let mut ram: Vec<(u64, SectorKey)> = self
            .cold
            .iter()
            .filter(|(_, c)| matches!(c.tier, ColdTier::Ram(_)))
            .map(|(k, c)| (c.since_tick, *k))
            .collect();
        ram.sort_unstable();
        let mut spilled = 0;
        for (_, k) in ram {
            if self.ram_bytes <= limit {
                break;
            }
            let blob = match self.cold.get(&k).map(|c| &c.tier) {
                Some(ColdTier::Ram(b)) => b.clone(),
                _ => continue,
            };
            if let Err(e) = self.store().and_then(|s| s.put(k, blob.as_ref().clone())) {
                return (spilled, Some(e));
            }
            self.ram_bytes -= blob.len();
            if let Some(c) = self.cold.get_mut(&k) {
                c.tier = ColdTier::Disk { bytes: blob.len() };
            }
            spilled += 1;
        }
        (spilled, None)
    }

    /// Wait for the store's writes.
    pub(crate) fn flush(&self) -> Result<()> {
        self.store.as_ref().map_or(Ok(()), |s| s.flush())
    }
}

/// A sector's copy in the host mirror: the backend's version when copied, and the
/// compressed voxels (the RAM tier's codec).
#[derive(Clone, Debug)]
pub(crate) struct MirrorEntry {
    pub(crate) version: u64,
    pub(crate) blob: Arc<Vec<u8>>,
}

/// Host mirror of device-resident sectors (GPU backends with the mirror on).
#[derive(Debug, Default)]
pub(crate) struct HostMirror {
    entries: FxHashMap<SectorKey, MirrorEntry>,
    bytes: usize,
    /// `totals.frames_fused` at the last mirror point.
    pub(crate) frames_at_point: u64,
    /// Tick of the last mirror point.
    pub(crate) point_tick: u64,
}

impl HostMirror {
    pub(crate) fn get(&self, key: SectorKey) -> Option<&MirrorEntry> {
        self.entries.get(&key)
    }
    /// Bytes of the compressed copies.
    pub(crate) fn bytes(&self) -> usize {
        self.bytes
    }
    /// Whether the copy of `key` is missing or older than `version`.
    pub(crate) fn is_stale(&self, key: SectorKey, version: u64) -> bool {
        self.entries.get(&key).is_none_or(|m| m.version != version)
    }
    pub(crate) fn insert(&mut self, key: SectorKey, version: u64, blob: Arc<Vec<u8>>) {
        self.bytes += blob.len();
        if let Some(old) = self.entries.insert(key, MirrorEntry { version, blob }) {
            self.bytes -= old.blob.len();
        }
    }
    /// Forget a sector's copy (it left the backend).
    pub(crate) fn remove(&mut self, key: SectorKey) {
        if let Some(m) = self.entries.remove(&key) {
            self.bytes -= m.blob.len();
        }
    }
    /// Keep only the copies of `live` sectors.
    pub(crate) fn retain(&mut self, live: &FxHashSet<SectorKey>) {
        let mut freed = 0;
        self.entries.retain(|k, m| {
            let keep = live.contains(k);
            if !keep {
                freed += m.blob.len();
            }
            keep
        });
        self.bytes -= freed;
    }
    pub(crate) fn clear(&mut self) {
        self.entries.clear();
        self.bytes = 0;
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use glam::IVec3;

    fn key(x: i32) -> SectorKey {
        SectorKey(IVec3::new(x, 0, 0))
    }

    #[test]
    fn spilling_moves_the_oldest_first_and_restores_come_back_from_either_tier() {
        let mut t = ColdTiers::new(None);
        for i in 0..4 {
            t.put_ram(key(i), vec![i as u8; 100], i as u32, 7, 10 - i as u64, 4096);
        }
        assert_eq!(t.ram_bytes(), 400);
        // Sectors 3 and 2 went cold first (ticks 7 and 8).
        let (spilled, err) = t.spill_to(250);
        assert!(err.is_none(), "{err:?}");
        assert_eq!((spilled, t.ram_bytes(), t.disk_usage()), (2, 200, (2, 200)));
        assert!(matches!(t.get(key(3)).map(|c| &c.tier), Some(ColdTier::Disk { .. })));
        assert!(matches!(t.get(key(0)).map(|c| &c.tier), Some(ColdTier::Ram(_))));
        t.flush().expect("flush");
        // From disk: the blob is intact and the store copy goes once restored.
        let (cold, blob) = t.take(key(3)).expect("take").expect("cold");
        assert_eq!((blob.as_slice(), cold.crc), (&[3u8; 100][..], 3));
        t.restored(key(3), &cold).expect("restored");
        assert!(t.blob(key(3)).expect("blob").is_none());
        // From RAM, refused by the backend: put back, bytes and all.
        let (cold, _) = t.take(key(0)).expect("take").expect("cold");
        assert_eq!(t.ram_bytes(), 100);
        t.put_back(key(0), cold);
        assert_eq!((t.ram_bytes(), t.len(), t.sorted_keys()), (200, 3, vec![key(0), key(1), key(2)]));
    }

    #[test]
    fn the_mirror_counts_its_bytes() {
        let mut m = HostMirror::default();
        m.insert(key(0), 1, Arc::new(vec![0; 10]));
        m.insert(key(1), 1, Arc::new(vec![0; 20]));
        m.insert(key(0), 2, Arc::new(vec![0; 5]));
        assert_eq!(m.bytes(), 25);
        assert!(!m.is_stale(key(0), 2) && m.is_stale(key(0), 3) && m.is_stale(key(2), 0));
        m.retain(&[key(0)].into_iter().collect());
        assert_eq!(m.bytes(), 5);
        m.remove(key(0));
        assert_eq!(m.bytes(), 0);
    }
}

//! The sparse TSDF map: a slot pool of 8³ bricks (one contiguous array per attribute, so
//! the same slot index can address a GPU mirror), an authoritative hash map from
//! `BrickKey` to slot, and a sector index with per-consumer dirty bits.

use crate::config::MapConfig;
use crate::error::Result;
use crate::keys::{BrickKey, SectorKey, BRICK_VOXELS};
use glam::IVec3;
use rustc_hash::{FxHashMap, FxHashSet};

/// Consumers that track changes independently; fusion marks all, each clears its own.
#[derive(Copy, Clone, Debug, PartialEq, Eq)]
#[repr(u8)]
pub enum Consumer {
    /// The mesher.
    Mesh = 1,
    /// Network / event streaming.
    Stream = 2,
    /// Persistence (save / eviction).
    Persist = 4,
}

const ALL_CONSUMERS: u8 = 1 | 2 | 4;

/// Bookkeeping for one sector.
#[derive(Clone, Debug, Default)]
pub struct Sector {
    /// Slots of the bricks in this sector (unordered).
    pub bricks: Vec<u32>,
    /// Dirty bits, one per [`Consumer`].
    pub dirty: u8,
    /// Bumped whenever any brick this sector's mesh reads changes.
    pub version: u64,
}

/// Memory held by the map, in bytes, by kind.
#[derive(Copy, Clone, Debug, Default, PartialEq, Eq, serde::Serialize)]
pub struct MapMemory {
    /// Voxel storage of the pool (capacity, allocated or free).
    pub voxels_bytes: usize,
    /// Voxel storage of live bricks only.
    pub live_voxels_bytes: usize,
    /// Hash map, sector index, key and free lists.
    pub overhead_bytes: usize,
}

/// Brick storage with slot reuse.
#[derive(Clone, Debug, Default)]
pub struct BrickPool {
    /// `capacity × 512` packed voxels (see [`crate::voxel`]); slot `s` is `voxels[s*512..][..512]`.
    pub voxels: Vec<u32>,
    /// Key of each slot (meaningless for free slots).
    pub keys: Vec<BrickKey>,
    /// Whether each slot is in use.
    pub live: Vec<bool>,
    free: Vec<u32>,
}

impl BrickPool {
    /// Number of slots (live + free).
    pub fn capacity(&self) -> usize {
        self.keys.len()
    }
    fn alloc(&mut self, key: BrickKey) -> u32 {
        if let Some(s) = self.free.pop() {
            let i = s as usize;
            self.keys[i] = key;
            self.live[i] = true;
            self.voxels[i * BRICK_VOXELS..(i + 1) * BRICK_VOXELS].fill(0);
            s
        } else {
            let s = self.keys.len() as u32;
            self.keys.push(key);
            self.live.push(true);
            self.voxels.resize(self.voxels.len() + BRICK_VOXELS, 0);
            s
        }
    }
    fn release(&mut self, slot: u32) {
        self.live[slot as usize] = false;
        self.free.push(slot);
    }
    /// Voxels of a slot.
    #[inline]
    pub fn brick(&self, slot: u32) -> &[u32] {
        &self.voxels[slot as usize * BRICK_VOXELS..(slot as usize + 1) * BRICK_VOXELS]
    }
    /// Mutable voxels of a slot.
    #[inline]
    pub fn brick_mut(&mut self, slot: u32) -> &mut [u32] {
        &mut self.voxels[slot as usize * BRICK_VOXELS..(slot as usize + 1) * BRICK_VOXELS]
    }
}

/// The sparse TSDF volume.
#[derive(Clone, Debug)]
pub struct TsdfMap {
    config: MapConfig,
    /// Brick storage.
    pub pool: BrickPool,
    index: FxHashMap<BrickKey, u32>,
    sectors: FxHashMap<SectorKey, Sector>,
}

impl TsdfMap {
    /// Empty map; validates the config.
    pub fn new(config: MapConfig) -> Result<Self> {
        config.validate()?;
        Ok(TsdfMap { config, pool: BrickPool::default(), index: FxHashMap::default(), sectors: FxHashMap::default() })
    }
    /// The geometry config.
    pub fn config(&self) -> &MapConfig {
        &self.config
    }
    /// Voxel size in metres.
    pub fn voxel_size_m(&self) -> f32 {
        self.config.voxel_size_m
    }
    /// Live brick count.
    pub fn brick_count(&self) -> usize {
        self.index.len()
    }
    /// Slot of a brick, if allocated.
    #[inline]
    pub fn slot(&self, key: BrickKey) -> Option<u32> {
        self.index.get(&key).copied()
    }
    /// Voxels of a brick, if allocated.
    pub fn brick(&self, key: BrickKey) -> Option<&[u32]> {
        self.slot(key).map(|s| self.pool.brick(s))
    }
    /// Sector of a brick.
    #[inline]
    pub fn sector_of(&self, key: BrickKey) -> SectorKey {
        key.sector(self.config.sector_bricks)
    }
    /// Allocate a brick if absent; returns its slot and whether it was new.
    pub fn allocate(&mut self, key: BrickKey) -> (u32, bool) {
        if let Some(&s) = self.index.get(&key) {
            return (s, false);
        }
        let s = self.pool.alloc(key);
        self.index.insert(key, s);
        let sk = self.sector_of(key);
        self.sectors.entry(sk).or_default().bricks.push(s);
        (s, true)
    }
    /// One sector's voxels (bricks sorted by key), or `None` when it holds no brick: what
    /// residency tiers and map files store.
    pub fn sector_voxels(&self, key: SectorKey) -> Option<crate::persist::SectorVoxels> {
        let sec = self.sectors.get(&key).filter(|s| !s.bricks.is_empty())?;
        let mut slots: Vec<(BrickKey, u32)> = sec.bricks.iter().map(|&s| (self.pool.keys[s as usize], s)).collect();
        slots.sort_unstable();
        let mut voxels = Vec::with_capacity(slots.len() * crate::keys::BRICK_VOXELS);
        for &(_, s) in &slots {
            voxels.extend_from_slice(self.pool.brick(s));
        }
        Some(crate::persist::SectorVoxels { key, bricks: slots.into_iter().map(|(k, _)| k).collect(), voxels })
    }
    /// Write a sector's voxels (allocating its bricks; bricks already there are
    /// overwritten) and mark it and its neighbours changed. The shape is checked first, so
    /// a malformed sector leaves the map untouched.
    pub fn write_sector_voxels(&mut self, data: &crate::persist::SectorVoxels) -> crate::persist::Result<()> {
        data.check(self.config.sector_bricks)?;
        for (i, &bk) in data.bricks.iter().enumerate() {
            let (slot, _) = self.allocate(bk);
            let n = crate::keys::BRICK_VOXELS;
            self.pool.brick_mut(slot).copy_from_slice(&data.voxels[i * n..(i + 1) * n]);
            self.mark_changed(bk);
        }
        Ok(())
    }
    /// Remove a brick and free its slot; its sector and neighbours are marked dirty.
    pub fn remove(&mut self, key: BrickKey) -> bool {
        let Some(s) = self.index.remove(&key) else { return false };
        self.pool.release(s);
        let sk = self.sector_of(key);
        if let Some(sec) = self.sectors.get_mut(&sk) {
            sec.bricks.retain(|&b| b != s);
        }
        self.mark_changed(key);
        if self.sectors.get(&sk).is_some_and(|sec| sec.bricks.is_empty()) {
            // Keep an empty sector until its mesh consumer has seen it go.
            if let Some(sec) = self.sectors.get_mut(&sk) {
                sec.dirty = ALL_CONSUMERS;
            }
        }
        true
    }
    /// Mark every sector whose mesh reads `key` (its own, and the neighbours whose
    /// one-voxel apron or gradient stencil reaches into it) dirty for all consumers.
    pub fn mark_changed(&mut self, key: BrickKey) {
        let n = self.config.sector_bricks;
        let own = key.sector(n);
        let local = key.0 - own.0 * n;
        let on_border = local.min_element() == 0 || local.max_element() == n - 1;
        if !on_border {
            self.bump(own);
            return;
        }
        let mut seen: [Option<SectorKey>; 27] = [None; 27];
        let mut count = 0;
        for dz in -1..=1 {
            for dy in -1..=1 {
                for dx in -1..=1 {
                    let sk = BrickKey(key.0 + IVec3::new(dx, dy, dz)).sector(n);
                    if !seen[..count].contains(&Some(sk)) {
                        seen[count] = Some(sk);
                        count += 1;
                    }
                }
            }
        }
        for sk in seen[..count].iter().flatten() {
            self.bump(*sk);
        }
    }
    fn bump(&mut self, sk: SectorKey) {
        let sec = self.sectors.entry(sk).or_default();
        sec.dirty = ALL_CONSUMERS;
        sec.version += 1;
    }
    /// Sectors dirty for a consumer, sorted (deterministic), clearing that consumer's bit.
    pub fn take_dirty(&mut self, consumer: Consumer) -> Vec<SectorKey> {
        let bit = consumer as u8;
        let mut out: Vec<SectorKey> = Vec::new();
        for (k, s) in self.sectors.iter_mut() {
            if s.dirty & bit != 0 {
                s.dirty &= !bit;
                out.push(*k);
            }
        }
        out.sort_unstable();
        // Drop bookkeeping for sectors that are empty and seen by everyone.
        self.sectors.retain(|_, s| !(s.bricks.is_empty() && s.dirty == 0));
        out
    }
    /// Sectors dirty for a consumer, sorted, without clearing anything.
    pub fn dirty(&self, consumer: Consumer) -> Vec<SectorKey> {
        let bit = consumer as u8;
        let mut out: Vec<SectorKey> =
            self.sectors.iter().filter(|(_, s)| s.dirty & bit != 0).map(|(k, _)| *k).collect();
        out.sort_unstable();
        out
    }
    /// Clear one consumer's dirty bit of one sector (after it consumed the sector).
    pub fn clear_dirty(&mut self, key: SectorKey, consumer: Consumer) {
        if let Some(s) = self.sectors.get_mut(&key) {
            s.dirty &= !(consumer as u8);
            if s.bricks.is_empty() && s.dirty == 0 {
                self.sectors.remove(&key);
            }
        }
    }
    /// Sector bookkeeping.
    pub fn sector(&self, key: SectorKey) -> Option<&Sector> {
        self.sectors.get(&key)
    }
    /// All sector keys with at least one brick, sorted.
    pub fn sector_keys(&self) -> Vec<SectorKey> {
        let mut v: Vec<SectorKey> =
            self.sectors.iter().filter(|(_, s)| !s.bricks.is_empty()).map(|(k, _)| *k).collect();
        v.sort_unstable();
        v
    }
    /// All live brick keys, sorted.
    pub fn brick_keys(&self) -> Vec<BrickKey> {
        let mut v: Vec<BrickKey> = self.index.keys().copied().collect();
        v.sort_unstable();
        v
    }
    /// Exact bytes held, by kind.
    pub fn memory(&self) -> MapMemory {
        use std::mem::size_of;
        let voxels_bytes = self.pool.voxels.capacity() * size_of::<u32>();
        let live_voxels_bytes = self.index.len() * BRICK_VOXELS * size_of::<u32>();
        // hashbrown: one control byte per bucket plus the entry.
        let index_bytes = self.index.capacity() * (size_of::<(BrickKey, u32)>() + 1);
        let sector_bytes = self.sectors.capacity() * (size_of::<(SectorKey, Sector)>() + 1)
            + self.sectors.values().map(|s| s.bricks.capacity() * size_of::<u32>()).sum::<usize>();
        let lists = self.pool.keys.capacity() * size_of::<BrickKey>()
            + self.pool.live.capacity()
            + self.pool.free.capacity() * size_of::<u32>();
        MapMemory { voxels_bytes, live_voxels_bytes, overhead_bytes: index_bytes + sector_bytes + lists }
    }
    /// Order-independent digest of the map's content (keys and voxel words), for tests
    /// that check a map is bit-identical or unchanged.
    pub fn content_digest(&self) -> u64 {
        let mut h: u64 = 0xcbf2_9ce4_8422_2325;
        for key in self.brick_keys() {
            let mut mix = |x: u64| {
                h ^= x;
                h = h.wrapping_mul(0x0100_0000_01b3);
            };
            mix(key.packed());
            for &v in self.brick(key).unwrap_or(&[]) {
                mix(v as u64);
            }
        }
        h
    }
    /// Set of sectors with bricks, for tests and tools.
    pub fn sector_set(&self) -> FxHashSet<SectorKey> {
        self.sector_keys().into_iter().collect()
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn slots_are_reused_and_dirty_bits_per_consumer() {
        let mut m = TsdfMap::new(MapConfig::default()).unwrap();
        let a = BrickKey(IVec3::new(0, 0, 0));
        let b = BrickKey(IVec3::new(3, 3, 3));
        let (sa, new_a) = m.allocate(a);
        assert!(new_a);
        assert_eq!(m.allocate(a), (sa, false));
        let (sb, _) = m.allocate(b);
        m.pool.brick_mut(sb)[0] = 7;
        assert!(m.remove(b));
        let (sc, _) = m.allocate(BrickKey(IVec3::new(9, 9, 9)));
        assert_eq!(sc, sb, "freed slot is reused");
        assert_eq!(m.pool.brick(sc)[0], 0, "reused slot is cleared");
        m.mark_changed(a);
        let mesh = m.take_dirty(Consumer::Mesh);
        assert!(mesh.contains(&SectorKey(IVec3::ZERO)));
        assert!(mesh.contains(&SectorKey(IVec3::new(-1, -1, -1))), "apron neighbour marked");
        assert!(m.take_dirty(Consumer::Mesh).is_empty());
        assert!(!m.take_dirty(Consumer::Persist).is_empty(), "other consumers keep their bit");
    }

    #[test]
    fn memory_accounting_counts_pool() {
        let mut m = TsdfMap::new(MapConfig::default()).unwrap();
        for i in 0..10 {
            m.allocate(BrickKey(IVec3::new(i, 0, 0)));
        }
        let mem = m.memory();
        assert_eq!(mem.live_voxels_bytes, 10 * 512 * 4);
        assert!(mem.voxels_bytes >= mem.live_voxels_bytes);
        assert!(mem.overhead_bytes > 0);
    }
}

//! The sparse TSDF map in two parts. [`BrickIndex`] is the bookkeeping: an authoritative
//! hash map from `BrickKey` to slot, the key of each slot, the free list, and a sector
//! index with versions and dirty bits. [`TsdfMap`] is that index plus host voxel storage:
//! one contiguous array of 8³ words per slot, so fusion can split it into disjoint bricks
//! and the same slot index addresses a GPU mirror. The GPU backend holds only the index.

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

/// Bookkeeping for one sector (read-only outside the map).
#[derive(Clone, Debug, Default)]
pub struct Sector {
    /// Slots of the bricks in this sector (unordered).
    pub bricks: Vec<u32>,
    /// Bumped whenever any brick this sector's mesh reads changes.
    pub version: u64,
    /// Dirty bits, one per [`Consumer`].
    dirty: u8,
}

/// Memory held by the map, in bytes, by kind.
#[derive(Copy, Clone, Debug, Default, PartialEq, Eq, serde::Serialize)]
pub struct MapMemory {
    /// Voxel storage (capacity, allocated or free); 0 for an index alone.
    pub voxels_bytes: usize,
    /// Voxel storage of live bricks only; 0 for an index alone.
    pub live_voxels_bytes: usize,
    /// Hash map, sector index, key and free lists.
    pub overhead_bytes: usize,
}

/// Brick keys, slots and sectors without voxels: which brick lives in which slot (slots
/// are reused through a free list), and per sector its bricks, version and dirty bits.
#[derive(Clone, Debug)]
pub struct BrickIndex {
    config: MapConfig,
    slots: FxHashMap<BrickKey, u32>,
    /// Key of each slot (meaningless for free slots).
    keys: Vec<BrickKey>,
    /// Whether each slot is in use.
    live: Vec<bool>,
    free: Vec<u32>,
    sectors: FxHashMap<SectorKey, Sector>,
}

impl BrickIndex {
    /// Empty index; validates the config.
    pub fn new(config: MapConfig) -> Result<Self> {
        config.validate()?;
        Ok(BrickIndex {
            config,
            slots: FxHashMap::default(),
            keys: Vec::new(),
            live: Vec::new(),
            free: Vec::new(),
            sectors: FxHashMap::default(),
        })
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
        self.slots.len()
    }
    /// Number of slots (live + free): slot indices are below it.
    pub fn slot_capacity(&self) -> usize {
        self.keys.len()
    }
    /// Slot of a brick, if allocated.
    #[inline]
    pub fn slot(&self, key: BrickKey) -> Option<u32> {
        self.slots.get(&key).copied()
    }
    /// Key of a live slot; `None` for a free or out-of-range slot.
    #[inline]
    pub fn slot_key(&self, slot: u32) -> Option<BrickKey> {
        let i = slot as usize;
        self.live.get(i).copied().unwrap_or(false).then(|| self.keys[i])
    }
    /// Live slots and their keys, in slot order.
    pub fn live_slots(&self) -> impl Iterator<Item = (u32, BrickKey)> + '_ {
        self.keys.iter().zip(&self.live).enumerate().filter(|(_, (_, &l))| l).map(|(s, (&k, _))| (s as u32, k))
    }
    /// Sector of a brick.
    #[inline]
    pub fn sector_of(&self, key: BrickKey) -> SectorKey {
        key.sector(self.config.sector_bricks)
    }
    /// Allocate a brick if absent; returns its slot and whether it was new. A new brick
    /// takes the most recently freed slot, else the next one past the end.
    pub fn allocate(&mut self, key: BrickKey) -> (u32, bool) {
        if let Some(&s) = self.slots.get(&key) {
            return (s, false);
        }
        let s = if let Some(s) = self.free.pop() {
            self.keys[s as usize] = key;
            self.live[s as usize] = true;
            s
        } else {
            self.keys.push(key);
            self.live.push(true);
            (self.keys.len() - 1) as u32
        };
        self.slots.insert(key, s);
        let sk = self.sector_of(key);
        self.sectors.entry(sk).or_default().bricks.push(s);
        (s, true)
    }
    /// Remove a brick and free its slot (returned); its sector and neighbours are marked
    /// dirty.
    pub fn remove(&mut self, key: BrickKey) -> Option<u32> {
        let s = self.slots.remove(&key)?;
        self.live[s as usize] = false;
        self.free.push(s);
        let sk = self.sector_of(key);
        if let Some(sec) = self.sectors.get_mut(&sk) {
            sec.bricks.retain(|&b| b != s);
        }
        self.mark_changed(key);
        if let Some(sec) = self.sectors.get_mut(&sk).filter(|sec| sec.bricks.is_empty()) {
            // Keep an empty sector until its consumers have seen it go.
            sec.dirty = ALL_CONSUMERS;
        }
        Some(s)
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
    /// Sector bookkeeping (its brick slots and version).
    pub fn sector(&self, key: SectorKey) -> Option<&Sector> {
        self.sectors.get(&key)
    }
    /// Keys of a sector's bricks, in allocation order (empty for an unknown sector).
    pub fn sector_brick_keys(&self, key: SectorKey) -> impl Iterator<Item = BrickKey> + '_ {
        self.sectors.get(&key).into_iter().flat_map(|s| s.bricks.iter().map(|&sl| self.keys[sl as usize]))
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
        let mut v: Vec<BrickKey> = self.slots.keys().copied().collect();
        v.sort_unstable();
        v
    }
    /// Exact bytes held (all of it overhead: an index holds no voxels).
    pub fn memory(&self) -> MapMemory {
        use std::mem::size_of;
        // hashbrown: one control byte per bucket plus the entry.
        let index_bytes = self.slots.capacity() * (size_of::<(BrickKey, u32)>() + 1);
        let sector_bytes = self.sectors.capacity() * (size_of::<(SectorKey, Sector)>() + 1)
            + self.sectors.values().map(|s| s.bricks.capacity() * size_of::<u32>()).sum::<usize>();
        let lists = self.keys.capacity() * size_of::<BrickKey>()
            + self.live.capacity()
            + self.free.capacity() * size_of::<u32>();
        MapMemory { voxels_bytes: 0, live_voxels_bytes: 0, overhead_bytes: index_bytes + sector_bytes + lists }
    }
    /// Set of sectors with bricks, for tests and tools.
    pub fn sector_set(&self) -> FxHashSet<SectorKey> {
        self.sector_keys().into_iter().collect()
    }
}

/// The sparse TSDF volume: a [`BrickIndex`] and the voxels of its slots.
#[derive(Clone, Debug)]
pub struct TsdfMap {
    index: BrickIndex,
    /// `slot_capacity × 512` packed voxels (see [`crate::voxel`]); slot `s` is
    /// `voxels[s*512..][..512]`. Free slots are kept zeroed, so a reused slot starts empty.
    voxels: Vec<u32>,
}

impl TsdfMap {
    /// Empty map; validates the config.
    pub fn new(config: MapConfig) -> Result<Self> {
        Ok(TsdfMap { index: BrickIndex::new(config)?, voxels: Vec::new() })
    }
    /// The brick index (keys, slots, sectors) without the voxels.
    pub fn index(&self) -> &BrickIndex {
        &self.index
    }
    /// The geometry config.
    pub fn config(&self) -> &MapConfig {
        self.index.config()
    }
    /// Voxel size in metres.
    pub fn voxel_size_m(&self) -> f32 {
        self.index.voxel_size_m()
    }
    /// Live brick count.
    pub fn brick_count(&self) -> usize {
        self.index.brick_count()
    }
    /// Number of slots (live + free).
    pub fn slot_capacity(&self) -> usize {
        self.index.slot_capacity()
    }
    /// Slot of a brick, if allocated.
    #[inline]
    pub fn slot(&self, key: BrickKey) -> Option<u32> {
        self.index.slot(key)
    }
    /// Voxels of a brick, if allocated.
    pub fn brick(&self, key: BrickKey) -> Option<&[u32]> {
        self.slot(key).map(|s| self.slot_voxels(s))
    }
    /// Voxels of a slot (`slot < slot_capacity()`; a free slot reads as zeros).
    #[inline]
    pub fn slot_voxels(&self, slot: u32) -> &[u32] {
        &self.voxels[slot as usize * BRICK_VOXELS..(slot as usize + 1) * BRICK_VOXELS]
    }
    /// Mutable voxels of a slot (`slot < slot_capacity()`), for writers outside fusion
    /// (map files, tests); call [`Self::mark_changed`] for the brick afterwards.
    #[inline]
    pub fn slot_voxels_mut(&mut self, slot: u32) -> &mut [u32] {
        &mut self.voxels[slot as usize * BRICK_VOXELS..(slot as usize + 1) * BRICK_VOXELS]
    }
    /// The whole voxel array, slot-indexed (fusion splits it into disjoint bricks).
    pub(crate) fn voxels_mut(&mut self) -> &mut [u32] {
        &mut self.voxels
    }
    /// Sector of a brick.
    #[inline]
    pub fn sector_of(&self, key: BrickKey) -> SectorKey {
        self.index.sector_of(key)
    }
    /// Allocate a brick if absent; returns its slot and whether it was new.
    pub fn allocate(&mut self, key: BrickKey) -> (u32, bool) {
        let r = self.index.allocate(key);
        self.fit_storage();
        r
    }
    /// Run `f` on the index to allocate bricks (a frame's band), then size the voxel
    /// storage to match. `f` must not remove bricks (their slots would keep voxels).
    pub(crate) fn allocate_with<R>(&mut self, f: impl FnOnce(&mut BrickIndex) -> R) -> R {
        let live = self.index.brick_count();
        let r = f(&mut self.index);
        debug_assert!(self.index.brick_count() >= live, "allocate_with removed bricks");
        self.fit_storage();
        r
    }
    /// New slots past the end start zeroed; reused slots were zeroed on release.
    fn fit_storage(&mut self) {
        let n = self.index.slot_capacity() * BRICK_VOXELS;
        if self.voxels.len() < n {
            self.voxels.resize(n, 0);
        }
    }
    /// Reserve voxel storage for `bytes` in all (a residency budget), so growth does not
    /// reallocate.
    pub fn reserve_voxel_bytes(&mut self, bytes: usize) {
        let words = bytes / 4;
        if words > self.voxels.capacity() {
            self.voxels.reserve_exact(words - self.voxels.len());
        }
    }
    /// Bytes of voxel storage in use (slots ever allocated, live or free): its length,
    /// not its capacity, since reserved but untouched capacity is not resident.
    pub fn touched_voxel_bytes(&self) -> usize {
        self.voxels.len() * 4
    }
    /// One sector's voxels (bricks sorted by key), or `None` when it holds no brick: what
    /// residency tiers and map files store.
    pub fn sector_voxels(&self, key: SectorKey) -> Option<crate::persist::SectorVoxels> {
        let sec = self.index.sector(key).filter(|s| !s.bricks.is_empty())?;
        let mut slots: Vec<(BrickKey, u32)> = sec.bricks.iter().map(|&s| (self.index.keys[s as usize], s)).collect();
        slots.sort_unstable();
        let mut voxels = Vec::with_capacity(slots.len() * BRICK_VOXELS);
        for &(_, s) in &slots {
            voxels.extend_from_slice(self.slot_voxels(s));
        }
        Some(crate::persist::SectorVoxels { key, bricks: slots.into_iter().map(|(k, _)| k).collect(), voxels })
    }
    /// Write a sector's voxels (allocating its bricks; bricks already there are
    /// overwritten) and mark it and its neighbours changed. The shape is checked first, so
    /// a malformed sector leaves the map untouched.
    pub fn write_sector_voxels(&mut self, data: &crate::persist::SectorVoxels) -> crate::persist::Result<()> {
        data.check(self.config().sector_bricks)?;
        for (i, &bk) in data.bricks.iter().enumerate() {
            let (slot, _) = self.allocate(bk);
            self.slot_voxels_mut(slot).copy_from_slice(&data.voxels[i * BRICK_VOXELS..(i + 1) * BRICK_VOXELS]);
            self.mark_changed(bk);
        }
        Ok(())
    }
    /// Remove a brick and free (and zero) its slot; its sector and neighbours are marked
    /// dirty.
    pub fn remove(&mut self, key: BrickKey) -> bool {
        let Some(s) = self.index.remove(key) else { return false };
        self.slot_voxels_mut(s).fill(0);
        true
    }
    /// Mark every sector whose mesh reads `key` dirty (see [`BrickIndex::mark_changed`]).
    pub fn mark_changed(&mut self, key: BrickKey) {
        self.index.mark_changed(key);
    }
    /// Sectors dirty for a consumer, sorted, clearing that consumer's bit.
    pub fn take_dirty(&mut self, consumer: Consumer) -> Vec<SectorKey> {
        self.index.take_dirty(consumer)
    }
    /// Sectors dirty for a consumer, sorted, without clearing anything.
    pub fn dirty(&self, consumer: Consumer) -> Vec<SectorKey> {
        self.index.dirty(consumer)
    }
    /// Clear one consumer's dirty bit of one sector.
    pub fn clear_dirty(&mut self, key: SectorKey, consumer: Consumer) {
        self.index.clear_dirty(key, consumer);
    }
    /// Sector bookkeeping (its brick slots and version).
    pub fn sector(&self, key: SectorKey) -> Option<&Sector> {
        self.index.sector(key)
    }
    /// Keys of a sector's bricks, in allocation order.
    pub fn sector_brick_keys(&self, key: SectorKey) -> impl Iterator<Item = BrickKey> + '_ {
        self.index.sector_brick_keys(key)
    }
    /// All sector keys with at least one brick, sorted.
    pub fn sector_keys(&self) -> Vec<SectorKey> {
        self.index.sector_keys()
    }
    /// All live brick keys, sorted.
    pub fn brick_keys(&self) -> Vec<BrickKey> {
        self.index.brick_keys()
    }
    /// Exact bytes held, by kind.
    pub fn memory(&self) -> MapMemory {
        let voxels_bytes = self.voxels.capacity() * std::mem::size_of::<u32>();
        let live_voxels_bytes = self.brick_count() * BRICK_VOXELS * std::mem::size_of::<u32>();
        MapMemory { voxels_bytes, live_voxels_bytes, ..self.index.memory() }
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
        self.index.sector_set()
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
        m.slot_voxels_mut(sb)[0] = 7;
        assert!(m.remove(b));
        assert_eq!(m.index().slot_key(sb), None, "a freed slot has no key");
        let (sc, _) = m.allocate(BrickKey(IVec3::new(9, 9, 9)));
        assert_eq!(sc, sb, "freed slot is reused");
        assert_eq!(m.slot_voxels(sc)[0], 0, "reused slot is cleared");
        assert_eq!(m.index().slot_key(sc), Some(BrickKey(IVec3::new(9, 9, 9))));
        m.mark_changed(a);
        let mesh = m.take_dirty(Consumer::Mesh);
        assert!(mesh.contains(&SectorKey(IVec3::ZERO)));
        assert!(mesh.contains(&SectorKey(IVec3::new(-1, -1, -1))), "apron neighbour marked");
        assert!(m.take_dirty(Consumer::Mesh).is_empty());
        assert!(!m.take_dirty(Consumer::Persist).is_empty(), "other consumers keep their bit");
    }

    #[test]
    fn index_alone_allocates_like_the_map() {
        let mut m = TsdfMap::new(MapConfig::default()).unwrap();
        let mut ix = BrickIndex::new(MapConfig::default()).unwrap();
        let keys: Vec<BrickKey> = (0..20).map(|i| BrickKey(IVec3::new(i % 5, i / 5, -i))).collect();
        for &k in &keys {
            assert_eq!(m.allocate(k), ix.allocate(k));
        }
        for &k in keys.iter().step_by(3) {
            assert_eq!(m.index().slot(k), ix.remove(k));
            assert!(m.remove(k));
        }
        let more: Vec<BrickKey> = (0..9).map(|i| BrickKey(IVec3::new(-i, 7, 1))).collect();
        m.allocate_with(|mi| {
            for &k in &more {
                assert_eq!(mi.allocate(k), ix.allocate(k));
            }
        });
        assert_eq!(m.slot_capacity(), ix.slot_capacity());
        assert_eq!(m.touched_voxel_bytes(), ix.slot_capacity() * BRICK_VOXELS * 4);
        assert_eq!(m.index().live_slots().collect::<Vec<_>>(), ix.live_slots().collect::<Vec<_>>());
        assert_eq!(ix.live_slots().count(), ix.brick_count());
        for sk in ix.sector_keys() {
            let mut a: Vec<BrickKey> = m.sector_brick_keys(sk).collect();
            let mut b: Vec<BrickKey> = ix.sector_brick_keys(sk).collect();
            a.sort_unstable();
            b.sort_unstable();
            assert_eq!(a, b);
            assert_eq!(m.sector(sk).map(|s| s.version), ix.sector(sk).map(|s| s.version));
        }
        assert_eq!(ix.memory().voxels_bytes, 0);
        assert_eq!(m.memory().overhead_bytes, m.index().memory().overhead_bytes);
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

//! The GPU's 27-neighbour table (per slot, the slots of the bricks around it), kept
//! current as bricks are allocated and freed instead of being rebuilt for every brick of
//! every dirty sector on every mesh: a CPU mirror of the rows and the rows to upload.
//!
//! Allocations are found at [`NeighbourTable::sync`] without hooks into the brick index:
//! a new brick either sits in a slot past the capacity seen at the last sync, or reuses a
//! slot that [`NeighbourTable::freed`] recorded (the GPU path frees bricks only through
//! `GpuReconstruction::remove_bricks`).

use super::{NEIGHBOURS, NO_SLOT};
use glam::IVec3;
use occlude_core::{BrickIndex, BrickKey};

/// Offset of neighbour `i` (`(dx+1) + 3(dy+1) + 9(dz+1)`); neighbour `26 - i` is opposite.
fn offset(i: usize) -> IVec3 {
    IVec3::new((i % 3) as i32 - 1, ((i / 3) % 3) as i32 - 1, (i / 9) as i32 - 1)
}

const SELF: usize = NEIGHBOURS / 2;

#[derive(Debug, Default)]
pub(super) struct NeighbourTable {
    rows: Vec<[u32; NEIGHBOURS]>,
    /// Slots below this were looked at by the last sync.
    known: usize,
    /// Slots freed and not yet seen reused.
    free: Vec<u32>,
    /// Rows changed since the last upload.
    dirty: Vec<u32>,
}

impl NeighbourTable {
    /// A brick was removed from `index` (already gone there): the rows of its neighbours
    /// stop pointing at its slot.
    pub(super) fn freed(&mut self, index: &BrickIndex, slot: u32, key: BrickKey) {
        for i in (0..NEIGHBOURS).filter(|&i| i != SELF) {
            if let Some(n) = index.slot(BrickKey(key.0 + offset(i))) {
                self.set(n, NEIGHBOURS - 1 - i, NO_SLOT);
            }
        }
        self.free.push(slot);
    }

    /// Take in every brick allocated since the last sync.
    pub(super) fn sync(&mut self, index: &BrickIndex) {
        let cap = index.slot_capacity();
        if self.rows.len() < cap {
            self.rows.resize(cap, [NO_SLOT; NEIGHBOURS]);
        }
        let mut free = std::mem::take(&mut self.free);
        free.sort_unstable();
        free.dedup();
        free.retain(|&s| match index.slot_key(s) {
            Some(key) => {
                self.allocated(index, s, key);
                false
            }
            None => true,
        });
        self.free = free;
        for s in self.known as u32..cap as u32 {
            if let Some(key) = index.slot_key(s) {
                self.allocated(index, s, key);
            }
        }
        self.known = cap;
    }

    fn allocated(&mut self, index: &BrickIndex, slot: u32, key: BrickKey) {
        let mut row = [NO_SLOT; NEIGHBOURS];
        for (i, r) in row.iter_mut().enumerate() {
            if let Some(n) = index.slot(BrickKey(key.0 + offset(i))) {
                *r = n;
                if i != SELF {
                    self.set(n, NEIGHBOURS - 1 - i, slot);
                }
            }
        }
        self.rows[slot as usize] = row;
        self.dirty.push(slot);
    }

    fn set(&mut self, slot: u32, i: usize, value: u32) {
        // A neighbour allocated since the last sync may lie past the rows (sync fills it).
        if self.rows.len() <= slot as usize {
            self.rows.resize(slot as usize + 1, [NO_SLOT; NEIGHBOURS]);
        }
        let r = &mut self.rows[slot as usize][i];
        if *r != value {
            *r = value;
            self.dirty.push(slot);
        }
    }

    /// Runs of consecutive changed rows, as (first slot, their rows' words), then none
    /// are dirty.
    pub(super) fn drain_runs(&mut self, mut f: impl FnMut(u32, &[u32])) {
        let d = &mut self.dirty;
        d.sort_unstable();
        d.dedup();
        let mut i = 0;
        while i < d.len() {
            let mut j = i + 1;
            while j < d.len() && d[j] == d[j - 1] + 1 {
                j += 1;
            }
            let rows = &self.rows[d[i] as usize..=d[j - 1] as usize];
            f(d[i], bytemuck::cast_slice(rows));
            i = j;
        }
        d.clear();
    }

    /// The row of a slot (tests).
    #[cfg(test)]
    fn row(&self, slot: u32) -> [u32; NEIGHBOURS] {
        self.rows[slot as usize]
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use occlude_core::MapConfig;

    /// After any sequence of allocations and frees, every live slot's row equals the row
    /// recomputed from the index, and only changed rows are uploaded.
    #[test]
    fn rows_follow_allocations_and_frees() {
        let mut index = BrickIndex::new(MapConfig::default()).expect("valid config");
        let mut t = NeighbourTable::default();
        let mut state = 0x9e37_79b9_u32;
        let mut rnd = |m: u32| {
            state ^= state << 13;
            state ^= state >> 17;
            state ^= state << 5;
            state % m
        };
        for round in 0..40 {
            for _ in 0..30 {
                let k = BrickKey(IVec3::new(rnd(6) as i32 - 3, rnd(6) as i32 - 3, rnd(4) as i32));
                if rnd(3) == 0 {
                    if let Some(s) = index.remove(k) {
                        t.freed(&index, s, k);
                    }
                } else {
                    index.allocate(k);
                }
            }
            t.sync(&index);
            let mut uploaded = vec![false; index.slot_capacity()];
            t.drain_runs(|first, words| {
                for r in 0..words.len() / NEIGHBOURS {
                    uploaded[first as usize + r] = true;
                }
            });
            for (slot, key) in index.live_slots() {
                let mut want = [NO_SLOT; NEIGHBOURS];
                for (i, w) in want.iter_mut().enumerate() {
                    *w = index.slot(BrickKey(key.0 + offset(i))).unwrap_or(NO_SLOT);
                }
                assert_eq!(t.row(slot), want, "round {round}, slot {slot}");
            }
            assert!(round > 0 || uploaded.iter().any(|&u| u), "first round uploads rows");
        }
        // A sync with nothing allocated or freed uploads nothing.
        t.sync(&index);
        let mut runs = 0;
        t.drain_runs(|_, _| runs += 1);
        assert_eq!(runs, 0);
    }
}

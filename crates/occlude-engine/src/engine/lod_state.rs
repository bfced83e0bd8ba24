//! Level-of-detail state: the level each resident sector asks for from its distance to
//! the nearest camera (with hysteresis) and the balanced level it is meshed at, plus the
//! mesh job a sector gets under those levels.

use crate::backend::MeshJob;
use crate::lod::{balance, nbr_index, LodConfig, ABSENT};
use glam::IVec3;
use occlude_core::keys::SectorKey;
use rustc_hash::FxHashMap;

#[derive(Debug, Default)]
pub(crate) struct LodState {
    /// Level each resident sector asks for from its distance (with hysteresis).
    desired: FxHashMap<SectorKey, u8>,
    /// Level each resident sector is meshed at (balanced: neighbours differ by ≤ 1).
    level: FxHashMap<SectorKey, u8>,
}

impl LodState {
    /// Level a sector is (or will be) meshed at; 0 when it has none.
    pub(crate) fn level(&self, key: SectorKey) -> u8 {
        self.level.get(&key).copied().unwrap_or(0)
    }

    /// The mesh job of `key`: its level and those of its neighbours that have bricks.
    pub(crate) fn job(&self, key: SectorKey, has_bricks: impl Fn(SectorKey) -> bool) -> MeshJob {
        let lod = self.level(key);
        let mut neighbours = [ABSENT; 27];
        for d in offsets() {
            let k = SectorKey(key.0 + d);
            if d == IVec3::ZERO {
                neighbours[nbr_index(d)] = lod;
            } else if has_bricks(k) {
                neighbours[nbr_index(d)] = self.level(k);
            }
        }
        MeshJob { key, lod, neighbours }
    }

    /// Pick every resident sector's level from `distance_m` (`None`: no camera, keep
    /// the level), balance levels, and return the sectors whose mesh depends on a level
    /// that changed: the sector itself and its coarser neighbours, whose transition
    /// cells face it. Sectors that appeared or left count as level changes.
    pub(crate) fn update(
        &mut self,
        cfg: &LodConfig,
        resident: &[SectorKey],
        distance_m: impl Fn(SectorKey) -> Option<f32>,
    ) -> Vec<SectorKey> {
        let mut desired: FxHashMap<SectorKey, u8> = FxHashMap::default();
        for &k in resident {
            let prev = self.desired.get(&k).copied();
            let l = match distance_m(k) {
                Some(d) => cfg.next_level(prev, d),
                None => prev.unwrap_or(0),
            };
            desired.insert(k, l);
        }
        let level = balance(&desired);
        let mut changed: Vec<(SectorKey, u8, u8)> = Vec::new();
        for (&k, &l) in &level {
            let old = self.level.get(&k).copied().unwrap_or(ABSENT);
            if old != l {
                changed.push((k, old, l));
            }
        }
        for (&k, &old) in &self.level {
            if !level.contains_key(&k) {
                changed.push((k, old, ABSENT));
            }
        }
        self.desired = desired;
        self.level = level;
        let mut remesh = Vec::new();
        for (k, old, new) in changed {
            if old != ABSENT && new != ABSENT {
                remesh.push(k);
            }
            let finer = old.min(new);
            for d in offsets() {
                let n = SectorKey(k.0 + d);
                if n != k && self.level.get(&n).is_some_and(|&ln| ln > finer) {
                    remesh.push(n);
                }
            }
        }
        remesh
    }
}

fn offsets() -> impl Iterator<Item = IVec3> {
    (-1..=1).flat_map(|z| (-1..=1).flat_map(move |y| (-1..=1).map(move |x| IVec3::new(x, y, z))))
}

#[cfg(test)]
mod tests {
    use super::*;

    fn key(x: i32) -> SectorKey {
        SectorKey(IVec3::new(x, 0, 0))
    }

    #[test]
    fn levels_follow_distance_with_hysteresis_and_queue_what_depends_on_them() {
        let cfg = LodConfig { distances_m: [3.0, 6.0], leave_factor: 0.9 };
        let mut s = LodState::default();
        let keys = [key(0), key(1)];
        // New sectors: no re-mesh of their own (they are dirty anyway).
        assert!(s.update(&cfg, &keys, |_| Some(1.0)).is_empty());
        assert_eq!((s.level(key(0)), s.level(key(1))), (0, 0));
        // Sector 1 moves past 3 m: it changes level; sector 0 is finer, not queued.
        let remesh = s.update(&cfg, &keys, |k| Some(if k == key(1) { 3.5 } else { 1.0 }));
        assert_eq!(remesh, vec![key(1)]);
        assert_eq!(s.level(key(1)), 1);
        // Just under the entry distance it stays (hysteresis: leaves below 2.7 m).
        assert!(s.update(&cfg, &keys, |k| Some(if k == key(1) { 2.8 } else { 1.0 })).is_empty());
        // Sector 0 leaves: its coarser neighbour 1 must re-mesh its transition cells.
        assert_eq!(s.update(&cfg, &[key(1)], |_| Some(3.5)), vec![key(1)]);
        // The job of sector 1 sees no neighbour at 0 (it has no bricks).
        let job = s.job(key(1), |k| k == key(1));
        assert_eq!(job.lod, 1);
        assert_eq!(job.neighbours[nbr_index(IVec3::new(-1, 0, 0))], ABSENT);
        assert_eq!(job.neighbours[nbr_index(IVec3::ZERO)], 1);
    }

    #[test]
    fn without_cameras_levels_stay() {
        let cfg = LodConfig::default();
        let mut s = LodState::default();
        s.update(&cfg, &[key(0)], |_| Some(100.0));
        assert_eq!(s.level(key(0)), 2);
        assert!(s.update(&cfg, &[key(0)], |_| None).is_empty());
        assert_eq!(s.level(key(0)), 2);
    }
}

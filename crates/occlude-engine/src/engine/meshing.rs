//! The meshing stage of a tick: dirty sectors in priority order (see
//! [`crate::scheduler`]), meshed in parallel batches while the cost model's prediction
//! fits the time left, post-mesh passes and colliders, then published to the mesh table.

use super::{ms_since, Engine, TickReport, TickStage};
use crate::backend::{MeshJob, MeshedSector};
use crate::colliders::{build_collider, sector_faces};
use crate::error::EngineError;
use crate::passes::PassContext;
use crate::scheduler::Priority;
use crate::view::{Aabb, Frustum};
use glam::Vec3;
use occlude_core::keys::SectorKey;
use occlude_core::Mesh;
use rayon::prelude::*;
use std::collections::BTreeSet;
use std::time::Instant;

/// Dirty sectors looked at past one that does not fit, before a batch closes.
const SCAN_AFTER_MISS: usize = 32;

impl Engine {
    /// The mesh job of a sector under the current levels.
    fn job(&self, key: SectorKey) -> MeshJob {
        self.lod.job(key, |k| self.backend.sector_bricks(k) > 0)
    }

    /// Priority of a dirty sector.
    fn priority(&self, key: SectorKey, since: u64, anchors: &[Vec3], frusta: &[Frustum]) -> Priority {
        let b = self.sector_box(key);
        let dist = Self::nearest_anchor_m(anchors, &b);
        let visible = frusta.iter().any(|f| f.intersects(&b));
        let class = if visible && dist <= self.config.near_range_m {
            0
        } else if visible {
            1
        } else if dist <= self.config.active_range_m {
            2
        } else {
            3
        };
        Priority { class, since_tick: since, distance_m: dist, key }
    }

    /// Dirty sectors in scheduling order (highest priority first).
    pub fn mesh_queue(&self) -> Vec<SectorKey> {
        self.ordered_pending().into_iter().map(|p| p.key).collect()
    }

    fn ordered_pending(&self) -> Vec<Priority> {
        let anchors = self.anchors();
        let frusta: Vec<_> = self.cameras.values().map(|c| c.frustum()).collect();
        let mut v: Vec<Priority> =
            self.meshes.pending().map(|(k, since)| self.priority(k, since, &anchors, &frusta)).collect();
        v.sort_unstable();
        v
    }

    /// Mesh a batch of jobs; on failure they go back to the queue and the error is
    /// reported (a device fault moves the engine to the CPU for the next tick).
    fn mesh_jobs(&mut self, jobs: &[MeshJob], r: &mut TickReport) -> Option<Vec<MeshedSector>> {
        for j in jobs {
            self.meshes.take_pending(j.key);
        }
        match self.backend.mesh_sectors(jobs).map_err(EngineError::from) {
            Ok(m) => Some(m),
            Err(e) => {
                for j in jobs {
                    self.meshes.requeue(j.key, self.tick);
                }
                let fail_over = self.should_fail_over(&e);
                let reason = e.to_string();
                r.errors.push(self.stage_error(TickStage::Meshing, e));
                if fail_over {
                    self.fail_over(&reason, r);
                }
                None
            }
        }
    }

    /// Dirty sectors without bricks (emptied ones, or neighbours a border change
    /// touched) cost nothing: settle them outside the budget.
    fn settle_empty(&mut self, r: &mut TickReport) {
        let mut keys: Vec<SectorKey> =
            self.meshes.pending().map(|(k, _)| k).filter(|&k| self.backend.sector_bricks(k) == 0).collect();
        if keys.is_empty() {
            return;
        }
        keys.sort_unstable();
        let jobs: Vec<MeshJob> = keys.into_iter().map(|k| self.job(k)).collect();
        // (A failure here does not fail over: the budgeted batches that follow will.)
        for j in &jobs {
            self.meshes.take_pending(j.key);
        }
        match self.backend.mesh_sectors(&jobs) {
            Ok(meshed) => {
                for m in meshed {
                    if self.meshes.has_mesh(m.key) {
                        self.meshes.publish(m.key, m.lod, m.map_version, m.mesh, None);
                    }
                }
            }
            Err(e) => {
                r.errors.push(self.stage_error(TickStage::Meshing, e));
                for j in &jobs {
                    self.meshes.requeue(j.key, self.tick);
                }
            }
        }
    }

    pub(super) fn mesh_under_budget(&mut self, t0: &Instant, usable: f64, r: &mut TickReport) {
        if self.meshes.pending_len() == 0 {
            return;
        }
        self.settle_empty(r);
        let threads = rayon::current_num_threads().max(1);
        let order = self.ordered_pending();
        // Time is charged as the larger of what was measured and what was predicted, so
        // an optimistic model cannot overrun the budget and a pessimistic one stays
        // deterministic (counts depend on predictions, not on the clock).
        let start_ms = ms_since(t0);
        let mut predicted_ms = 0.0;
        let mut cursor = 0;
        let mut skipped = BTreeSet::new();
        while cursor < order.len() {
            let left = usable - ms_since(t0).max(start_ms + predicted_ms);
            if left <= 0.0 {
                break;
            }
            // Greedy batch: in priority order, take what fits the time left.
            let mut batch: Vec<SectorKey> = Vec::new();
            let (mut bricks_sum, mut bricks_max) = (0usize, 0usize);
            let mut i = cursor;
            let mut scanned_after_miss = 0;
            while i < order.len() && batch.len() < 2 * threads {
                let k = order[i].key;
                i += 1;
                if !self.meshes.is_pending(k) {
                    continue;
                }
                let nb = self.backend.sector_bricks(k);
                if self.cost.predict_batch(bricks_sum + nb, bricks_max.max(nb), threads) <= left {
                    batch.push(k);
                    bricks_sum += nb;
                    bricks_max = bricks_max.max(nb);
                    skipped.remove(&k);
                } else {
                    skipped.insert(k);
                    scanned_after_miss += 1;
                    if scanned_after_miss > SCAN_AFTER_MISS {
                        break;
                    }
                }
            }
            if batch.is_empty() {
                // A sector that alone is predicted to cost more than the whole budget
                // never fits any tick: it would starve, and the engine never go idle.
                // Mesh the first such one alone, when nothing else was meshed this tick.
                let oversized = if predicted_ms == 0.0 && usable > 0.0 {
                    self.first_oversized(&order[cursor..], usable, threads)
                } else {
                    None
                };
                let Some((k, nb)) = oversized else { break };
                skipped.remove(&k);
                batch.push(k);
                (bricks_sum, bricks_max) = (nb, nb);
            }
            // Advance the cursor past the leading sectors that are now taken.
            while cursor < order.len() && !self.meshes.is_pending(order[cursor].key) {
                cursor += 1;
            }
            let pred = self.cost.predict_batch(bricks_sum, bricks_max, threads);
            let tb = Instant::now();
            let jobs: Vec<MeshJob> = batch.iter().map(|&k| self.job(k)).collect();
            let Some(meshed) = self.mesh_jobs(&jobs, r) else { break };
            let sector_ms: f64 = meshed.iter().map(|m| m.mesh_ms).sum();
            let meshed = self.post_mesh(meshed);
            let ms = ms_since(&tb);
            r.predicted_mesh_ms += pred;
            predicted_ms += pred;
            r.sectors_meshed += meshed.len();
            r.bricks_meshed += bricks_sum;
            for (m, collider) in meshed {
                r.triangles_meshed += m.mesh.triangle_count();
                let lvl = (m.lod as usize).min(2);
                // The batch's wall time split in proportion to the measured per-sector
                // times (or bricks, where the backend measures none).
                r.lod[lvl].mesh_ms += if sector_ms > 0.0 {
                    ms * m.mesh_ms / sector_ms
                } else if bricks_sum > 0 {
                    ms * self.backend.sector_bricks(m.key) as f64 / bricks_sum as f64
                } else {
                    0.0
                };
                r.lod[lvl].meshed += 1;
                r.lod[lvl].triangles_meshed += m.mesh.triangle_count();
                self.meshes.publish(m.key, m.lod, m.map_version, m.mesh, collider);
            }
            // Learn from everything the batch cost, publishing included.
            self.cost.observe(ms_since(&tb), bricks_sum, bricks_max, threads);
            self.totals.sectors_meshed += jobs.len() as u64;
            if cursor >= order.len() {
                break;
            }
            if i >= order.len()
                && batch.len() < 2 * threads
                && !self.any_fits(&order[cursor..], t0, start_ms, predicted_ms, usable, threads)
            {
                // Everything that could fit was taken; the rest did not fit.
                break;
            }
        }
        r.sectors_skipped = skipped.iter().filter(|&&k| self.meshes.is_pending(k)).count();
    }

    /// The first still-dirty sector of `rest` (and its bricks) whose predicted cost alone
    /// exceeds `usable`.
    fn first_oversized(&self, rest: &[Priority], usable: f64, threads: usize) -> Option<(SectorKey, usize)> {
        rest.iter().filter(|p| self.meshes.is_pending(p.key)).find_map(|p| {
            let nb = self.backend.sector_bricks(p.key);
            (self.cost.predict_batch(nb, nb, threads) > usable).then_some((p.key, nb))
        })
    }

    /// Whether some still-dirty sector of `rest` fits the time left on its own.
    fn any_fits(
        &self,
        rest: &[Priority],
        t0: &Instant,
        start_ms: f64,
        predicted_ms: f64,
        usable: f64,
        threads: usize,
    ) -> bool {
        let left = usable - ms_since(t0).max(start_ms + predicted_ms);
        rest.iter().any(|p| {
            self.meshes.is_pending(p.key) && {
                let nb = self.backend.sector_bricks(p.key);
                self.cost.predict_batch(nb, nb, threads) <= left
            }
        })
    }

    /// The post-mesh passes, then the collider of each result when colliders are on;
    /// in parallel across sectors (their time counts as meshing).
    fn post_mesh(&self, meshed: Vec<MeshedSector>) -> Vec<(MeshedSector, Option<Mesh>)> {
        let map = self.config.map;
        let passes = &self.passes;
        let colliders = self.config.colliders;
        if passes.is_empty() && colliders.is_none() {
            return meshed.into_iter().map(|m| (m, None)).collect();
        }
        meshed
            .into_par_iter()
            .map(|mut m| {
                let ctx = PassContext {
                    key: m.key,
                    lod: m.lod,
                    bounds: Aabb::of_sector(m.key, &map),
                    voxel_size_m: map.voxel_size_m,
                };
                for p in passes {
                    m.mesh = p.apply(&ctx, std::mem::take(&mut m.mesh));
                }
                // A coarse level's voxels are larger: its error bound scales with them.
                let voxel_m = map.voxel_size_m * (1u32 << m.lod.min(2)) as f32;
                let collider = colliders.map(|c| build_collider(&m.mesh, voxel_m, sector_faces(m.key, &map), &c));
                (m, collider)
            })
            .collect()
    }
}

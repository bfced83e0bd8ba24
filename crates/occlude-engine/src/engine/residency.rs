//! Residency: moving sectors between the backend and the cold tiers under the RAM and
//! GPU budgets and the cameras' active range, bit-exact (every restore is checked
//! against the CRC taken at eviction).

use super::queue::Input;
use super::{ms_since, Engine, EngineMemory, TickError, TickReport, TickStage};
use crate::codec;
use crate::error::{EngineError, Result};
use crate::view::{Aabb, CameraView};
use occlude_core::keys::SectorKey;
use std::sync::Arc;
use std::time::Instant;

impl Engine {
    fn residency_error(&self, stage: TickStage, key: SectorKey, e: impl Into<EngineError>) -> TickError {
        let e = e.into();
        TickError::Residency { stage, key, device_fault: e.is_device_fault(), error: Arc::new(e) }
    }

    /// Restore every cold sector a queued input may touch (before fusion sees it); false
    /// when some could not be restored.
    pub(super) fn restore_for_input(&mut self, input: &Input, r: &mut TickReport) -> bool {
        if self.tiers.is_empty() {
            return true;
        }
        let region: Box<dyn Fn(&Aabb) -> bool> = match input {
            Input::Depth(f) => {
                let fr = CameraView {
                    camera_id: f.camera_id,
                    intrinsics: f.intrinsics,
                    pose: f.world_from_camera,
                    far_m: self.far_m(),
                }
                .frustum();
                Box::new(move |b| fr.intersects(b))
            }
            Input::Points { cloud, .. } => {
                let margin = self.config.fusion.truncation_m(&self.config.map) + 2.0 * self.config.map.voxel_size_m;
                let mut b = Aabb { min: cloud.origin, max: cloud.origin };
                for p in &cloud.points {
                    b.min = b.min.min(*p);
                    b.max = b.max.max(*p);
                }
                let b = b.expanded(margin);
                Box::new(move |s| b.intersects(s))
            }
        };
        let mut need: Vec<SectorKey> = self.tiers.keys().filter(|&k| region(&self.sector_box(k))).collect();
        need.sort_unstable();
        let mut all = true;
        for k in need {
            let res = match self.restore(k) {
                Err(e) if self.should_fail_over(&e) => {
                    let reason = e.to_string();
                    r.errors.push(self.residency_error(TickStage::Restore, k, e));
                    self.fail_over(&reason, r);
                    self.restore(k)
                }
                res => res,
            };
            match res {
                Ok(()) => r.restored += 1,
                Err(e) => {
                    r.errors.push(self.residency_error(TickStage::Restore, k, e));
                    all &= !self.tiers.contains(k);
                }
            }
        }
        all
    }

    /// Bring a cold sector back into the backend, bit-exact (CRC-verified).
    pub(super) fn restore(&mut self, key: SectorKey) -> Result<()> {
        let Some((cold, blob)) = self.tiers.take(key)? else { return Ok(()) };
        let data = match codec::decode(&blob) {
            Ok(d) if codec::raw_crc(&d) == cold.crc => d,
            Ok(_) | Err(_) => {
                return Err(EngineError::Format {
                    what: format!("sector {:?}", key.0.to_array()),
                    reason: "restored data fails its checksum; the sector is lost".into(),
                })
            }
        };
        if let Err(e) = self.backend.write_sector(&data) {
            // The backend refused it (e.g. device out of memory): keep the sector cold,
            // nothing is lost.
            self.tiers.put_back(key, cold);
            return Err(e.into());
        }
        if self.config.gpu_mirror_every_ticks > 0 && self.backend.device_resident() {
            // The blob is the sector's exact content now: it is its mirror copy too.
            self.mirror.insert(key, self.backend.sector_version(key), blob);
        }
        self.tiers.restored(key, &cold)?;
        self.meshes.restored(key, cold.revision, self.tick);
        self.totals.restored += 1;
        self.totals.restored_verified += 1;
        Ok(())
    }

    /// Move a resident sector to the RAM tier (and its mesh out of the engine).
    pub(super) fn evict(&mut self, key: SectorKey) -> bool {
        if self.pacer.pins(key) {
            // The frame in progress still writes it.
            return false;
        }
        let data = match self.backend.read_sector(key) {
            Ok(Some(d)) => d,
            Ok(None) => return false,
            Err(e) => {
                let err = self.residency_error(TickStage::Evict, key, e);
                self.deferred_errors.push(err);
                return false;
            }
        };
        let blob = codec::encode(&data);
        let crc = codec::stored_crc(&blob).unwrap_or_default();
        self.backend.remove_sector(key);
        self.mirror.remove(key);
        let st = self.meshes.withdraw(key, true);
        // The `Removed` event used a revision: the next mesh continues after it.
        let revision = st.revision + st.mesh.is_some() as u64;
        self.tiers.put_ram(key, blob, crc, revision, self.tick, data.voxel_bytes());
        self.totals.evicted += 1;
        true
    }

    /// Spill RAM-tier sectors to disk (oldest first) until the tier holds `limit` bytes.
    pub(super) fn spill_to(&mut self, limit: usize, r: &mut TickReport) {
        let (spilled, err) = self.tiers.spill_to(limit);
        r.spilled += spilled;
        self.totals.spilled += spilled as u64;
        if let Some(e) = err {
            r.errors.push(self.stage_error(TickStage::Spill, e));
        }
    }

    /// Memory by kind.
    pub fn memory(&self) -> EngineMemory {
        let b = self.backend.memory();
        let (disk, disk_bytes) = self.tiers.disk_usage();
        EngineMemory {
            backend_host_bytes: b.host_bytes,
            live_voxel_bytes: b.live_voxel_bytes,
            device_bytes: b.device_bytes,
            device_voxel_bytes: b.device_voxel_bytes,
            mesh_bytes: self.meshes.mesh_bytes(),
            cold_ram_bytes: self.tiers.ram_bytes(),
            disk_bytes,
            store_pending_bytes: self.tiers.store_pending_bytes(),
            queue_bytes: self.queue.bytes(),
            mirror_bytes: self.mirror.bytes(),
            accounted_ram_bytes: self.accounted_ram(),
            resident_sectors: self.backend.sector_keys().len(),
            ram_tier_sectors: self.tiers.len() - disk,
            disk_tier_sectors: disk,
        }
    }

    /// RAM the budget is enforced on (cheap: no sorting).
    fn accounted_ram(&self) -> usize {
        let b = self.backend.memory();
        // Host voxels only: a GPU backend's are device memory, under the GPU budget.
        b.live_voxel_bytes
            + b.overhead_bytes
            + self.meshes.mesh_bytes()
            + self.tiers.ram_bytes()
            + self.mirror.bytes()
            + self.tiers.store_pending_bytes()
            + self.queue.bytes()
    }

    /// Resident sectors no camera sees, farthest from every camera first.
    fn eviction_candidates(&self) -> Vec<(f32, SectorKey)> {
        let anchors = self.anchors();
        let frusta: Vec<_> = self.cameras.values().map(|c| c.frustum()).collect();
        let mut cand: Vec<(f32, SectorKey)> = self
            .backend
            .sector_keys()
            .into_iter()
            .filter_map(|k| {
                let b = self.sector_box(k);
                (!frusta.iter().any(|f| f.intersects(&b))).then(|| (Self::nearest_anchor_m(&anchors, &b), k))
            })
            .collect();
        cand.sort_unstable_by(|a, b| b.0.total_cmp(&a.0).then(a.1.cmp(&b.1)));
        cand
    }

    /// Evict sectors, farthest from every camera first, while accounted RAM exceeds the
    /// budget. Sectors in some camera's view are never evicted for the budget.
    pub(super) fn enforce_ram_budget(&mut self, r: &mut TickReport) {
        let budget = self.config.ram_budget_bytes;
        if self.backend.memory().device_live_bytes > self.config.gpu_budget_bytes {
            self.enforce_gpu_budget(r);
        }
        if self.accounted_ram() <= budget {
            return;
        }
        // First push the RAM tier to disk.
        let over = self.accounted_ram() - budget;
        self.spill_to(self.tiers.ram_bytes().saturating_sub(over), r);
        if self.accounted_ram() <= budget {
            return;
        }
        // Then evict resident sectors, down to 90 % of the budget so this does not run
        // every tick.
        let target = budget / 10 * 9;
        for (_, k) in self.eviction_candidates() {
            if self.accounted_ram() <= target {
                break;
            }
            if self.evict(k) {
                r.evicted += 1;
                r.evicted_for_budget += 1;
            }
            // The evicted sector's blob goes straight on to disk if the budget needs it.
            let now = self.accounted_ram();
            if now > target {
                self.spill_to(self.tiers.ram_bytes().saturating_sub(now - target), r);
            }
        }
        r.over_ram_budget |= self.accounted_ram() > budget;
    }

    /// Evict sectors (farthest first, never one in view) while the backend's live device
    /// bytes exceed the GPU budget, down to 90 % of it.
    fn enforce_gpu_budget(&mut self, r: &mut TickReport) {
        let target = self.config.gpu_budget_bytes / 10 * 9;
        for (_, k) in self.eviction_candidates() {
            if self.backend.memory().device_live_bytes <= target {
                break;
            }
            if self.evict(k) {
                r.evicted += 1;
                r.evicted_for_budget += 1;
            }
        }
        r.over_gpu_budget |= self.backend.memory().device_live_bytes > self.config.gpu_budget_bytes;
    }

    /// Evict sectors beyond the active range (plus hysteresis) of every camera and
    /// restore cold sectors inside it, nearest first, within the time left.
    pub(super) fn range_residency(&mut self, t0: &Instant, usable: f64, r: &mut TickReport) {
        let anchors = self.anchors();
        if anchors.is_empty() {
            return;
        }
        let out_m = self.config.active_range_m + self.config.range_hysteresis_m;
        let max_moves = self.config.max_residency_moves_per_tick;
        let time_left = |t0: &Instant| usable - ms_since(t0);
        let mut far: Vec<(f32, SectorKey)> = self
            .backend
            .sector_keys()
            .into_iter()
            .map(|k| (Self::nearest_anchor_m(&anchors, &self.sector_box(k)), k))
            .filter(|(d, _)| *d > out_m)
            .collect();
        far.sort_unstable_by(|a, b| b.0.total_cmp(&a.0).then(a.1.cmp(&b.1)));
        let mut moves = 0;
        // At least one move per tick even when meshing used the budget, so residency
        // never starves; more while time is left.
        for (_, k) in far {
            if moves >= max_moves || (moves > 0 && time_left(t0) <= 0.5) {
                break;
            }
            if self.evict(k) {
                r.evicted += 1;
                moves += 1;
            }
        }
        self.spill_to(self.config.ram_cache_bytes, r);
        // Proactive restore: cold sectors the cameras approach, nearest first, while
        // there is time and the budget allows.
        if self.tiers.is_empty() {
            return;
        }
        let mut near: Vec<(f32, SectorKey)> = self
            .tiers
            .keys()
            .map(|k| (Self::nearest_anchor_m(&anchors, &self.sector_box(k)), k))
            .filter(|(d, _)| *d <= self.config.active_range_m)
            .collect();
        near.sort_unstable_by(|a, b| a.0.total_cmp(&b.0).then(a.1.cmp(&b.1)));
        let mut restores = 0;
        for (_, k) in near {
            if moves >= max_moves || (restores > 0 && time_left(t0) <= 1.0) {
                break;
            }
            let raw = self.tiers.get(k).map_or(0, |c| c.raw_bytes);
            if self.accounted_ram() + raw > self.config.ram_budget_bytes / 10 * 9 {
                break;
            }
            match self.restore(k) {
                Ok(()) => {
                    r.restored += 1;
                    moves += 1;
                    restores += 1;
                }
                Err(e) => r.errors.push(self.residency_error(TickStage::Restore, k, e)),
            }
        }
    }

    /// Evict a sector now (tools and tests); false when it is not resident.
    pub fn evict_sector(&mut self, key: SectorKey) -> bool {
        self.finish_fusion();
        self.evict(key)
    }

    /// Restore a cold sector now (tools and tests).
    pub fn restore_sector(&mut self, key: SectorKey) -> Result<bool> {
        if !self.tiers.contains(key) {
            return Ok(false);
        }
        self.restore(key)?;
        Ok(true)
    }

    /// Restore every cold sector regardless of range and budget (tools and tests).
    pub fn restore_all_for_tests(&mut self) {
        for k in self.tiers.sorted_keys() {
            let _ = self.restore(k);
        }
    }

    /// Move every RAM-tier sector to disk and wait for the store (tools and tests).
    pub fn spill_all(&mut self) -> Result<usize> {
        self.finish_fusion();
        let (spilled, err) = self.tiers.spill_to(0);
        self.totals.spilled += spilled as u64;
        self.tiers.flush()?;
        match err {
            Some(e) => Err(e),
            None => Ok(spilled),
        }
    }

    /// A sector read from a map file goes into the cold tiers (RAM up to its cache
    /// size, then disk); it is checked to be well-formed and new.
    pub(crate) fn insert_cold(&mut self, key: SectorKey, revision: u64, blob: Vec<u8>) -> Result<()> {
        let fail = |reason: String| EngineError::Format { what: format!("sector {:?}", key.0.to_array()), reason };
        let crc = codec::stored_crc(&blob).ok_or_else(|| fail("bad blob header".into()))?;
        let data = codec::decode(&blob)?;
        let n = self.config.map.sector_bricks;
        if self.tiers.contains(key) || self.backend.sector_bricks(key) != 0 {
            return Err(fail("the sector appears twice".into()));
        }
        if let Some(b) = data.bricks.iter().find(|b| b.sector(n) != key) {
            return Err(fail(format!("brick {:?} lies outside the sector", b.0.to_array())));
        }
        if data.bricks.windows(2).any(|w| w[0] >= w[1]) {
            return Err(fail("brick keys are not sorted and unique".into()));
        }
        self.tiers.put_ram(key, blob, crc, revision, self.tick, data.voxel_bytes());
        if self.tiers.ram_bytes() > self.config.ram_cache_bytes {
            let (spilled, err) = self.tiers.spill_to(self.config.ram_cache_bytes);
            self.totals.spilled += spilled as u64;
            if let Some(e) = err {
                return Err(e);
            }
        }
        Ok(())
    }
}

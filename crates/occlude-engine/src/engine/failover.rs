//! Surviving a device fault: the host-mirror point (compressed copies of a GPU
//! backend's changed sectors, every `gpu_mirror_every_ticks` ticks) and the move to a
//! fresh CPU backend, which takes every sector the device can still hand back and the
//! mirror copy of those it cannot.

use super::{Engine, TickError, TickReport, TickStage};
use crate::backend::{CpuBackend, FusionBackend};
use crate::codec;
use crate::error::EngineError;
use occlude_core::keys::SectorKey;
use rayon::prelude::*;
use rustc_hash::FxHashSet;
use std::sync::Arc;

impl Engine {
    /// Replace a faulted backend by a fresh CPU backend inside the running engine. Every
    /// sector the old backend can still read moves over bit-exact (and is re-meshed);
    /// one it cannot read (its only copy was on a lost device) is dropped with a
    /// `Removed` event and counted in `sectors_lost`. Cold sectors (RAM tier, disk) are
    /// untouched. Returns the number of sectors lost; a no-op on a backend whose voxels
    /// live in host memory (the CPU backend).
    pub fn fail_over(&mut self, reason: &str, r: &mut TickReport) -> usize {
        if !self.backend.device_resident() {
            return 0;
        }
        let mut cpu = match CpuBackend::new(self.config.map, self.config.fusion) {
            Ok(b) => b,
            Err(e) => {
                r.errors.push(self.stage_error(TickStage::FailOver, e));
                return 0;
            }
        };
        cpu.reserve_voxel_bytes(self.config.ram_budget_bytes);
        let mut lost = Vec::new();
        let (mut recovered, mut stale) = (0usize, false);
        for key in self.backend.sector_keys() {
            let moved = match self.backend.read_sector(key) {
                Ok(Some(d)) => cpu.write_sector(&d).map_err(EngineError::from),
                Ok(None) => Ok(()),
                Err(e) => Err(EngineError::from(e)),
            };
            let moved = match (moved, self.mirror.get(key)) {
                (Err(_), Some(m)) => {
                    // The device cannot hand it back: take its state at the mirror point.
                    let res = codec::decode(&m.blob).map_err(EngineError::from).and_then(|d| Ok(cpu.write_sector(&d)?));
                    if res.is_ok() {
                        recovered += 1;
                        stale |= m.version != self.backend.sector_version(key);
                    }
                    res
                }
                (other, _) => other,
            };
            match moved {
                Ok(()) => self.meshes.mark_dirty(key, self.tick),
                Err(_) => lost.push(key),
            }
        }
        let frames_lost = if stale || !lost.is_empty() { self.frames_since_mirror_point() as usize } else { 0 };
        self.mirror.clear();
        for &key in &lost {
            self.meshes.withdraw(key, false);
        }
        let from = self.backend.name();
        self.backend = Box::new(cpu);
        self.pacer.fusing = None;
        let moved = TickError::FailedOver {
            from,
            reason: reason.to_string(),
            sectors_lost: lost.len(),
            sectors_recovered: recovered,
            frames_lost,
        };
        let msg = moved.to_string();
        eprintln!("occlude-engine: {msg}");
        r.errors.push(moved);
        self.fallback_reason = Some(msg);
        r.failed_over = true;
        r.sectors_lost += lost.len();
        r.sectors_recovered += recovered;
        r.frames_lost += frames_lost;
        self.totals.fail_overs += 1;
        self.totals.sectors_lost += lost.len() as u64;
        self.totals.sectors_recovered += recovered as u64;
        self.totals.frames_lost += frames_lost as u64;
        lost.len()
    }

    fn frames_since_mirror_point(&self) -> u64 {
        self.totals.frames_fused - self.mirror.frames_at_point.min(self.totals.frames_fused)
    }

    /// Frames fused since the last host-mirror point: what a device loss now could cost
    /// at most. `None` when no mirror is kept (mirror off, or a backend whose voxels
    /// live in host memory).
    pub fn frames_since_mirror(&self) -> Option<u64> {
        (self.config.gpu_mirror_every_ticks > 0 && self.backend.device_resident())
            .then(|| self.frames_since_mirror_point())
    }

    /// Mirror point (end of every `gpu_mirror_every_ticks`-th tick, postponed while a
    /// frame is half-fused so the mirror never holds part of one).
    pub(super) fn mirror_point(&mut self, r: &mut TickReport) {
        let n = self.config.gpu_mirror_every_ticks as u64;
        if n == 0 || !self.backend.device_resident() {
            return;
        }
        if self.tick - self.mirror.point_tick.min(self.tick) < n || self.pacer.fusing.is_some() {
            return;
        }
        // Drop the copies of sectors that left the backend, then copy the changed ones.
        let keys = self.backend.sector_keys();
        let live: FxHashSet<SectorKey> = keys.iter().copied().collect();
        self.mirror.retain(&live);
        let changed: Vec<(SectorKey, u64)> = keys
            .into_iter()
            .map(|k| (k, self.backend.sector_version(k)))
            .filter(|&(k, v)| self.mirror.is_stale(k, v))
            .collect();
        let ks: Vec<SectorKey> = changed.iter().map(|c| c.0).collect();
        let data = match self.backend.read_sectors(&ks) {
            Ok(d) => d,
            Err(e) => {
                let e = EngineError::from(e);
                // The mirror point does not advance: the previous one still bounds the loss.
                let fail_over = self.should_fail_over(&e);
                let reason = e.to_string();
                r.errors.push(self.stage_error(TickStage::Mirror, e));
                if fail_over {
                    self.fail_over(&reason, r);
                }
                return;
            }
        };
        let blobs: Vec<Option<Vec<u8>>> = data.par_iter().map(|d| d.as_ref().map(codec::encode)).collect();
        for ((k, version), blob) in changed.into_iter().zip(blobs) {
            match blob {
                Some(b) => self.mirror.insert(k, version, Arc::new(b)),
                None => self.mirror.remove(k),
            }
        }
        r.mirrored += ks.len();
        self.mirror.point_tick = self.tick;
        self.mirror.frames_at_point = self.totals.frames_fused;
    }
}

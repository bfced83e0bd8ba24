//! What the engine reports: per-tick figures ([`TickReport`]) with their typed, non-fatal
//! errors ([`TickError`]), lifetime totals, memory by kind, and draw items.

use crate::error::EngineError;
use occlude_core::keys::SectorKey;
use occlude_core::Mesh;
use std::sync::Arc;

/// Memory by kind, bytes.
#[derive(Copy, Clone, Debug, Default, PartialEq, Eq, serde::Serialize)]
pub struct EngineMemory {
    /// Backend host RAM (voxel pool as touched, plus bookkeeping).
    pub backend_host_bytes: usize,
    /// Of which: voxels of live bricks in host memory (none on the GPU backend).
    pub live_voxel_bytes: usize,
    /// Backend device memory (GPU).
    pub device_bytes: usize,
    /// Of which: voxels of live bricks (not counted against the RAM budget).
    pub device_voxel_bytes: usize,
    /// Sector meshes held by the engine.
    pub mesh_bytes: usize,
    /// Compressed sectors in the RAM tier.
    pub cold_ram_bytes: usize,
    /// Compressed sectors in the disk store (file bytes, not RAM).
    pub disk_bytes: usize,
    /// Compressed sectors written to the store but not yet committed.
    pub store_pending_bytes: usize,
    /// Queued input frames.
    pub queue_bytes: usize,
    /// Host mirror of GPU-resident sectors (compressed; see
    /// `EngineConfig::gpu_mirror_every_ticks`).
    pub mirror_bytes: usize,
    /// What the RAM budget is enforced on: live host voxels + map bookkeeping + meshes +
    /// RAM tier + host mirror + pending store writes + queue. (Free pool slots are reused before the
    /// pool grows, so the pool's touched size tracks the peak of this figure.)
    pub accounted_ram_bytes: usize,
    /// Sectors resident in the backend.
    pub resident_sectors: usize,
    /// Sectors in the compressed RAM tier.
    pub ram_tier_sectors: usize,
    /// Sectors on disk.
    pub disk_tier_sectors: usize,
}

/// Per-LoD figures.
#[derive(Copy, Clone, Debug, Default, PartialEq, serde::Serialize)]
pub struct LodStats {
    /// Sectors currently meshed at this level.
    pub sectors: usize,
    /// Triangles currently held at this level.
    pub triangles: usize,
    /// Meshing wall time spent on this level in the tick, ms (each batch's wall time
    /// split in proportion to the measured per-sector times).
    pub mesh_ms: f64,
    /// Sectors meshed at this level in the tick.
    pub meshed: usize,
    /// Triangles produced at this level in the tick.
    pub triangles_meshed: usize,
}

/// What one tick did.
#[derive(Clone, Debug, Default, serde::Serialize)]
pub struct TickReport {
    /// Tick number (1-based).
    pub tick: u64,
    /// Budget given, ms.
    pub budget_ms: f64,
    /// Whole tick, ms.
    pub total_ms: f64,
    /// Fusion (including restores the frames needed), ms.
    pub fuse_ms: f64,
    /// Meshing, ms.
    pub mesh_ms: f64,
    /// Eviction, spilling and restore, ms.
    pub residency_ms: f64,
    /// Host mirror point (readback and compression of changed GPU sectors), ms.
    pub mirror_ms: f64,
    /// Frames fused.
    pub frames_fused: usize,
    /// Frames dropped by back-pressure since the previous tick.
    pub frames_dropped: usize,
    /// Frames left queued for the next tick (fusing them was predicted not to fit).
    pub frames_queued: usize,
    /// Frames that fused nothing (no valid depth) or failed in the backend.
    pub frames_failed: usize,
    /// Bricks integrated in slices of a time-sliced frame this tick.
    pub bricks_fused: usize,
    /// A frame is partly fused and continues next tick.
    pub frame_in_progress: bool,
    /// The backend faulted in this tick and the engine moved to the CPU backend.
    pub failed_over: bool,
    /// Sectors lost in that move (they lived only on a lost device and were created
    /// after the last mirror point, or the mirror is off).
    pub sectors_lost: usize,
    /// Sectors the device could not hand back that were restored from the host mirror
    /// (their state at the last mirror point).
    pub sectors_recovered: usize,
    /// Upper bound on the frames whose effect the move lost: the frames fused since the
    /// last mirror point (since the start with the mirror off) when some sector came
    /// back from the mirror changed since, or was lost; 0 when nothing was.
    pub frames_lost: usize,
    /// Sectors copied to the host mirror at this tick's mirror point.
    pub mirrored: usize,
    /// Sectors re-meshed.
    pub sectors_meshed: usize,
    /// Bricks in those sectors.
    pub bricks_meshed: usize,
    /// Triangles produced.
    pub triangles_meshed: usize,
    /// Dirty sectors left for later ticks (deferred).
    pub sectors_deferred: usize,
    /// Dirty sectors passed over because their predicted cost did not fit the time
    /// left while a lower-priority, cheaper one did (a subset of the deferred).
    pub sectors_skipped: usize,
    /// Predicted meshing time of what was meshed, ms.
    pub predicted_mesh_ms: f64,
    /// Cost model after this tick: ms per brick on one thread.
    pub mesh_ms_per_brick: f64,
    /// Sectors evicted from the backend (range or budget).
    pub evicted: usize,
    /// Of which because of the RAM budget.
    pub evicted_for_budget: usize,
    /// Sectors restored into the backend.
    pub restored: usize,
    /// Sectors moved from the RAM tier to disk.
    pub spilled: usize,
    /// True when the RAM budget could not be met without evicting sectors in view
    /// (they are kept; the frame never fails).
    pub over_ram_budget: bool,
    /// Same for the GPU budget (live device bytes; GPU backends only).
    pub over_gpu_budget: bool,
    /// Mesh events produced.
    pub events: usize,
    /// Memory after the tick.
    pub memory: EngineMemory,
    /// Per-LoD figures (levels 0, 1, 2).
    pub lod: [LodStats; 3],
    /// Non-fatal problems (a frame the backend rejected, a store error...), in the order
    /// they happened. Serialised as their messages.
    pub errors: Vec<TickError>,
}

/// Totals over the engine's life.
#[derive(Copy, Clone, Debug, Default, PartialEq, Eq, serde::Serialize)]
pub struct EngineTotals {
    /// Frames fused.
    pub frames_fused: u64,
    /// Frames dropped by back-pressure.
    pub frames_dropped: u64,
    /// Frames rejected at submit (invalid input).
    pub frames_rejected: u64,
    /// Sectors evicted.
    pub evicted: u64,
    /// Sectors restored.
    pub restored: u64,
    /// Restores whose CRC proved them bit-identical to what was evicted (all of them,
    /// or the restore fails with an error).
    pub restored_verified: u64,
    /// Sectors spilled to disk.
    pub spilled: u64,
    /// Sectors meshed.
    pub sectors_meshed: u64,
    /// Moves to the CPU backend after a device fault.
    pub fail_overs: u64,
    /// Sectors lost in those moves.
    pub sectors_lost: u64,
    /// Sectors restored from the host mirror in those moves.
    pub sectors_recovered: u64,
    /// Bound on the frames lost in those moves (see `TickReport::frames_lost`).
    pub frames_lost: u64,
}

/// A sector mesh to draw.
#[derive(Clone, Debug)]
pub struct DrawItem {
    /// The sector.
    pub key: SectorKey,
    /// Level of detail.
    pub lod: u8,
    /// Mesh revision.
    pub version: u64,
    /// Distance from the camera to the sector box, metres.
    pub distance_m: f32,
    /// The mesh.
    pub mesh: Arc<Mesh>,
}

/// The stage of a tick a [`TickError`] comes from.
#[derive(Copy, Clone, Debug, PartialEq, Eq, Hash, serde::Serialize)]
pub enum TickStage {
    /// Fusing a queued frame.
    Fusion,
    /// Bringing a cold sector back into the backend.
    Restore,
    /// Moving a resident sector out of the backend.
    Evict,
    /// Moving RAM-tier sectors to the disk store.
    Spill,
    /// Meshing dirty sectors.
    Meshing,
    /// The host mirror of device-resident sectors.
    Mirror,
    /// Moving to the CPU backend after a device fault.
    FailOver,
}

/// A problem that did not stop a tick. The engine error is shared (`Arc`) so reports
/// stay cheap to clone; [`TickError::is_device_fault`] says whether it came from an
/// unusable device.
#[derive(Clone, Debug)]
pub enum TickError {
    /// The backend rejected or failed on a frame (it counts in `frames_failed`).
    Frame {
        /// Camera (or point sensor) that sent it.
        camera_id: u32,
        /// Why.
        error: Arc<EngineError>,
        /// The backend's verdict: the device is unusable.
        device_fault: bool,
    },
    /// A frame was skipped because sectors it touches could not be restored (fusing it
    /// would fork those sectors).
    FrameSkipped {
        /// Camera (or point sensor) that sent it.
        camera_id: u32,
    },
    /// Moving one sector between the backend and the cold tiers failed (restore or
    /// eviction); the sector stays where it was unless the error says it is lost.
    Residency {
        /// `Restore` or `Evict`.
        stage: TickStage,
        /// The sector.
        key: SectorKey,
        /// Why.
        error: Arc<EngineError>,
        /// The backend's verdict: the device is unusable.
        device_fault: bool,
    },
    /// Another stage failed as a whole (`Spill`, `Meshing`, `Mirror`, `FailOver`).
    Stage {
        /// Which.
        stage: TickStage,
        /// Why.
        error: Arc<EngineError>,
        /// The backend's verdict: the device is unusable.
        device_fault: bool,
    },
    /// The backend faulted and the engine moved to the CPU backend.
    FailedOver {
        /// Name of the backend that faulted.
        from: &'static str,
        /// The fault.
        reason: String,
        /// Sectors lost in the move.
        sectors_lost: usize,
        /// Sectors restored from the host mirror.
        sectors_recovered: usize,
        /// Upper bound on the frames whose effect was lost.
        frames_lost: usize,
    },
}

impl TickError {
    /// The stage the error comes from.
    pub fn stage(&self) -> TickStage {
        match self {
            TickError::Frame { .. } | TickError::FrameSkipped { .. } => TickStage::Fusion,
            TickError::Residency { stage, .. } | TickError::Stage { stage, .. } => *stage,
            TickError::FailedOver { .. } => TickStage::FailOver,
        }
    }

    /// The underlying engine error, where there is one.
    pub fn error(&self) -> Option<&EngineError> {
        match self {
            TickError::Frame { error, .. } | TickError::Residency { error, .. } | TickError::Stage { error, .. } => {
                Some(error)
            }
            TickError::FrameSkipped { .. } | TickError::FailedOver { .. } => None,
        }
    }

    /// Whether the backend judged the error a device fault (lost device, out of device
    /// memory, pool full): what makes the engine move to the CPU backend.
    pub fn is_device_fault(&self) -> bool {
        match self {
            TickError::Frame { device_fault, .. }
            | TickError::Residency { device_fault, .. }
            | TickError::Stage { device_fault, .. } => *device_fault,
            TickError::FrameSkipped { .. } | TickError::FailedOver { .. } => false,
        }
    }
}

impl std::fmt::Display for TickError {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        match self {
            TickError::Frame { camera_id, error, .. } => write!(f, "frame from camera {camera_id}: {error}"),
            TickError::FrameSkipped { camera_id } => {
                write!(f, "frame from camera {camera_id} skipped: sectors it touches could not be restored")
            }
            TickError::Residency { stage, key, error, .. } => {
                let op = if *stage == TickStage::Evict { "evicting" } else { "restoring" };
                write!(f, "{op} sector {:?}: {error}", key.0.to_array())
            }
            TickError::Stage { stage, error, .. } => {
                let what = match stage {
                    TickStage::Spill => "spilling to disk",
                    TickStage::Meshing => "meshing",
                    TickStage::Mirror => "host mirror",
                    TickStage::FailOver => "fail-over to the CPU backend impossible",
                    TickStage::Fusion => "fusion",
                    TickStage::Restore => "restoring",
                    TickStage::Evict => "evicting",
                };
                write!(f, "{what}: {error}")
            }
            TickError::FailedOver { from, reason, sectors_lost, sectors_recovered, frames_lost } => write!(
                f,
                "{from} backend faulted ({reason}); continuing on the CPU backend, {sectors_lost} sector(s) lost, \
                 {sectors_recovered} restored from the host mirror, at most {frames_lost} frame(s) lost"
            ),
        }
    }
}

/// Reports serialise (JSON, Python dicts) each error as its message.
impl serde::Serialize for TickError {
    fn serialize<S: serde::Serializer>(&self, s: S) -> Result<S::Ok, S::Error> {
        s.collect_str(self)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn tick_errors_keep_stage_and_fault_and_serialise_as_messages() {
        let lost = TickError::Frame {
            camera_id: 3,
            error: Arc::new(EngineError::Backend { backend: "gpu", message: "device lost".into() }),
            device_fault: true,
        };
        let skipped = TickError::FrameSkipped { camera_id: 4 };
        let spill = TickError::Stage {
            stage: TickStage::Spill,
            error: Arc::new(EngineError::Store("disk full".into())),
            device_fault: false,
        };
        assert_eq!((lost.stage(), lost.is_device_fault()), (TickStage::Fusion, true));
        assert!(matches!(lost.error(), Some(EngineError::Backend { .. })));
        assert_eq!((skipped.is_device_fault(), skipped.error().is_none()), (false, true));
        assert_eq!(spill.stage(), TickStage::Spill);
        let r = TickReport { errors: vec![lost, skipped, spill], ..Default::default() };
        let v = serde_json::to_value(&r).expect("json");
        assert_eq!(
            v["errors"],
            serde_json::json!([
                "frame from camera 3: backend gpu: device lost",
                "frame from camera 4 skipped: sectors it touches could not be restored",
                "spilling to disk: sector store: disk full",
            ])
        );
    }
}

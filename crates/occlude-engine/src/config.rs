//! Engine configuration: map and fusion configs plus scheduling, back-pressure,
//! activation range and memory budgets. Units are in the names; defaults are documented.

use crate::error::{EngineError, Result};
use occlude_core::{FusionConfig, MapConfig};
use std::path::PathBuf;

/// What happens when sensors submit frames faster than `tick` fuses them.
#[derive(Copy, Clone, Debug, PartialEq, Eq, serde::Serialize, serde::Deserialize)]
pub enum BackPressure {
    /// Keep at most `per_camera` queued frames per camera; a newer frame replaces the
    /// oldest queued frame of the same camera (counted as dropped). The default, with
    /// `per_camera = 2`.
    CoalescePerCamera {
        /// Frames kept per camera (≥ 1).
        per_camera: usize,
    },
    /// One queue of at most `capacity` frames; when full, the oldest frame of any camera
    /// is dropped (counted).
    DropOldest {
        /// Queue length (≥ 1).
        capacity: usize,
    },
}

/// Engine configuration.
#[derive(Clone, Debug, PartialEq, serde::Serialize, serde::Deserialize)]
pub struct EngineConfig {
    /// Map geometry (voxel size, sector size).
    pub map: MapConfig,
    /// Fusion parameters.
    pub fusion: FusionConfig,
    /// Queue policy. Default `CoalescePerCamera { per_camera: 2 }`.
    pub back_pressure: BackPressure,
    /// Sectors within this distance of some camera (centre to sector box) stay active;
    /// metres. Default 8.0. Must exceed `fusion.max_depth_m`.
    pub active_range_m: f32,
    /// A sector is evicted only beyond `active_range_m + range_hysteresis_m` from every
    /// camera, so sectors on the boundary do not bounce; metres. Default 1.0.
    pub range_hysteresis_m: f32,
    /// Sectors nearer than this to a camera that sees them are meshed first; metres.
    /// Default 3.0.
    pub near_range_m: f32,
    /// Hard budget for engine-held RAM (map voxels incl. free pool slots, map
    /// bookkeeping, meshes, compressed cache); bytes. Default 1 GiB.
    pub ram_budget_bytes: usize,
    /// Budget for device memory (GPU backends), enforced on live device bytes (voxels of
    /// live bricks plus sector mesh buffers in use); bytes. Default 1 GiB. The CPU
    /// backend holds none.
    pub gpu_budget_bytes: usize,
    /// Level of detail by distance (see [`crate::lod`]). Default `None`: every sector is
    /// meshed at full resolution.
    #[serde(default)]
    pub lod: Option<crate::lod::LodConfig>,
    /// Collision meshes (see [`crate::colliders`]): when set, every published sector
    /// mesh comes with a simplified collider in its event. Default `None`.
    #[serde(default)]
    pub colliders: Option<crate::colliders::ColliderConfig>,
    /// Compressed (RAM tier) sectors above this many bytes spill to the disk store,
    /// oldest first; bytes. Default 64 MiB. Counted inside `ram_budget_bytes`.
    pub ram_cache_bytes: usize,
    /// Disk store file (redb). `None`: a private temporary file, deleted on drop.
    pub store_path: Option<PathBuf>,
    /// At most this many out-of-range sectors are evicted (and proactively restored)
    /// per tick; budget evictions are not limited. Default 16.
    pub max_residency_moves_per_tick: usize,
    /// Smoothing factor of the meshing cost model (EWMA), in (0, 1]. Default 0.25.
    pub cost_ewma_alpha: f64,
    /// Initial meshing cost guess, ms per brick on one thread. Default 0.02.
    pub initial_mesh_ms_per_brick: f64,
    /// Learn the meshing cost from measured timings. Default true; false keeps
    /// `initial_mesh_ms_per_brick` fixed (deterministic tests).
    pub cost_model_learning: bool,
    /// Fraction of the tick budget kept free as a safety margin for what the cost models
    /// cannot predict (timing noise, a costlier-than-usual sector). Default 0.1: on the
    /// building walk at 8 ms it took the p99 tick from 9.2 to 8.8 ms for 4 % fewer
    /// sectors meshed (0.05 before).
    pub budget_margin: f64,
    /// Time-slice depth fusion: a frame may be integrated over several ticks, a slice of
    /// bricks at a time, so one frame never overruns the budget (backends that cannot
    /// slice fuse whole frames). Frames still apply whole and in order, and the map
    /// equals an unsliced run. Default true. With false, every tick fuses at least one
    /// whole frame.
    #[serde(default = "default_true")]
    pub slice_fusion: bool,
    /// With slicing, the share of the usable budget fusion may take while sectors wait
    /// to be meshed, so meshing is never starved by a sensor that outpaces the engine;
    /// in (0, 1]. Default 0.7.
    #[serde(default = "default_fusion_share")]
    pub fusion_share: f64,
    /// On a device fault (adapter lost, out of device memory, pool full) move the map to
    /// a fresh CPU backend inside the running engine and carry on: every sector the
    /// device can still hand back moves bit-exact, the rest is reported lost, and the
    /// frame that hit the fault is fused again on the CPU. Default true; false leaves
    /// the engine on the faulted backend, reporting each failure.
    #[serde(default = "default_true")]
    pub fail_over_to_cpu: bool,
    /// Host mirror of a GPU backend's sectors, for device loss: every this many ticks
    /// (at the end of a tick with no frame half-fused) the sectors whose version changed
    /// since the last mirror point are read back in one batch and kept compressed (the
    /// RAM-tier codec) in host RAM; on a device loss fail-over restores each sector the
    /// device cannot hand back from there. What is lost is then bounded by the frames
    /// fused since the last mirror point (`TickReport::frames_lost`), at most this many
    /// ticks' worth. Cost: one readback of the changed sectors per mirror point plus
    /// their compression, and RAM for a compressed copy of every GPU-resident sector
    /// (`EngineMemory::mirror_bytes`, counted in `ram_budget_bytes`). Default 8; 0 = off
    /// (sectors only on a lost device are lost). Ignored on the CPU backend.
    #[serde(default = "default_mirror_every_ticks")]
    pub gpu_mirror_every_ticks: u32,
}

fn default_mirror_every_ticks() -> u32 {
    8
}

fn default_true() -> bool {
    true
}
fn default_fusion_share() -> f64 {
    0.7
}

impl Default for EngineConfig {
    fn default() -> Self {
        EngineConfig {
            map: MapConfig::default(),
            fusion: FusionConfig::default(),
            back_pressure: BackPressure::CoalescePerCamera { per_camera: 2 },
            active_range_m: 8.0,
            range_hysteresis_m: 1.0,
            near_range_m: 3.0,
            ram_budget_bytes: 1 << 30,
            gpu_budget_bytes: 1 << 30,
            lod: None,
            colliders: None,
            ram_cache_bytes: 64 << 20,
            store_path: None,
            max_residency_moves_per_tick: 16,
            cost_ewma_alpha: 0.25,
            initial_mesh_ms_per_brick: 0.02,
            cost_model_learning: true,
            budget_margin: 0.1,
            slice_fusion: true,
            fusion_share: 0.7,
            fail_over_to_cpu: true,
            gpu_mirror_every_ticks: default_mirror_every_ticks(),
        }
    }
}

impl EngineConfig {
    /// Check ranges (also validates the map and fusion configs).
    pub fn validate(&self) -> Result<()> {
        self.map.validate()?;
        self.fusion.validate()?;
        let bad = |m: String| Err(EngineError::InvalidConfig(m));
        match self.back_pressure {
            BackPressure::CoalescePerCamera { per_camera: 0 } => return bad("per_camera must be >= 1".into()),
            BackPressure::DropOldest { capacity: 0 } => return bad("queue capacity must be >= 1".into()),
            _ => {}
        }
        if !(self.active_range_m.is_finite() && self.active_range_m > self.fusion.max_depth_m) {
            return bad(format!(
                "active_range_m ({}) must be finite and exceed fusion.max_depth_m ({})",
                self.active_range_m, self.fusion.max_depth_m
            ));
        }
        if !(self.range_hysteresis_m.is_finite() && self.range_hysteresis_m >= 0.0) {
            return bad(format!("range_hysteresis_m must be >= 0, got {}", self.range_hysteresis_m));
        }
        if !(self.near_range_m.is_finite() && self.near_range_m >= 0.0) {
            return bad(format!("near_range_m must be >= 0, got {}", self.near_range_m));
        }
        if !(self.cost_ewma_alpha > 0.0 && self.cost_ewma_alpha <= 1.0) {
            return bad(format!("cost_ewma_alpha must be in (0, 1], got {}", self.cost_ewma_alpha));
        }
        if !(self.initial_mesh_ms_per_brick.is_finite() && self.initial_mesh_ms_per_brick > 0.0) {
            return bad(format!("initial_mesh_ms_per_brick must be > 0, got {}", self.initial_mesh_ms_per_brick));
        }
        if !(0.0..0.9).contains(&self.budget_margin) {
            return bad(format!("budget_margin must be in [0, 0.9), got {}", self.budget_margin));
        }
        if !(self.fusion_share > 0.0 && self.fusion_share <= 1.0) {
            return bad(format!("fusion_share must be in (0, 1], got {}", self.fusion_share));
        }
        if let Some(l) = &self.lod {
            l.validate().map_err(EngineError::InvalidConfig)?;
        }
        if let Some(c) = &self.colliders {
            c.validate().map_err(EngineError::InvalidConfig)?;
        }
        if self.ram_cache_bytes > self.ram_budget_bytes {
            return bad(format!(
                "ram_cache_bytes ({}) must not exceed ram_budget_bytes ({})",
                self.ram_cache_bytes, self.ram_budget_bytes
            ));
        }
        Ok(())
    }
}

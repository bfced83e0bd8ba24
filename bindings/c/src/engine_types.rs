//! The engine's C structs: its configuration (in), tick report, memory and totals
//! (out, sized), mesh events and draw items (arrays the library owns), and the enums
//! their `uint32_t` fields hold.

use crate::ffi::{OccludeMeshView, OccludeSectorKey, OccludeVec3, SizedStruct};
use crate::reconstruction::OccludeMeshEventKind;
use crate::status::{invalid, Fail};
use occlude_core::{DynamicConfig, FusionConfig, MapConfig, Weighting};
use occlude_engine::{BackPressure, DeviceConfig, EngineConfig, EngineMemory, EngineTotals, LodConfig, TickReport};
use std::ffi::{c_char, CStr};
use std::path::PathBuf;

/// Which fusion backend an engine runs on (`OccludeEngineConfig::backend`,
/// `occlude_engine_backend`).
#[repr(C)]
#[derive(Copy, Clone, Debug, PartialEq, Eq)]
pub enum OccludeBackend {
    /// CPU (multi-threaded).
    Cpu = 0,
    /// GPU (wgpu: Vulkan, Metal, DX12). Asking for it falls back to the CPU backend
    /// (with the reason, `occlude_engine_fallback_reason`) when no adapter can be used.
    Gpu = 1,
}

/// What happens when frames arrive faster than ticks fuse them
/// (`OccludeEngineConfig::back_pressure`; the queue length is `queue_limit`).
#[repr(C)]
#[derive(Copy, Clone, Debug, PartialEq, Eq)]
pub enum OccludeBackPressure {
    /// At most `queue_limit` frames per camera; a newer one replaces the oldest.
    CoalescePerCamera = 0,
    /// One queue of `queue_limit` frames; when full the oldest of any camera goes.
    DropOldest = 1,
}

/// A simulated device fault for `occlude_engine_inject_fault` (tests of fail-over).
#[repr(C)]
#[derive(Copy, Clone, Debug, PartialEq, Eq)]
pub enum OccludeFault {
    /// The adapter is lost: every device operation fails, readback included.
    DeviceLost = 0,
    /// Out of device memory: fusion and uploads fail, readback still works.
    OutOfMemory = 1,
}

/// Engine configuration. Set `struct_size = sizeof(OccludeEngineConfig)`, fill it with
/// `occlude_engine_config_default` and change what you need. Booleans are `uint32_t`
/// (0 = false); enum-valued fields hold the values of the enum named in their comment.
#[repr(C)]
#[derive(Copy, Clone, Debug, PartialEq)]
pub struct OccludeEngineConfig {
    /// `sizeof(OccludeEngineConfig)`.
    pub struct_size: u32,
    /// Voxel edge, metres. Default 0.02.
    pub voxel_size_m: f32,
    /// Sector edge in bricks of 8³ voxels. Default 8.
    pub sector_bricks: i32,
    /// Truncation band half-width in voxels. Default 4.
    pub truncation_voxels: f32,
    /// Weight cap. Default 64.
    pub max_weight: f32,
    /// Voxels with less weight give no triangles. Default 1.
    pub min_weight_for_mesh: f32,
    /// Depth beyond this is invalid, metres. Default 5.
    pub max_depth_m: f32,
    /// Depth below this is invalid, metres. Default 0.1.
    pub min_depth_m: f32,
    /// Weight observations by 1/z² (relative to 1 m). Default 0.
    pub depth_weighting: u32,
    /// Allocation casts every n-th pixel in x and y. Default 4.
    pub allocation_stride_px: u32,
    /// Free-space carving weight per observation; 0 disables. Default 0.
    pub carve_weight: f32,
    /// Moving-object handling (carving, decay, change windows). Default 0.
    pub dynamic: u32,
    /// An `OccludeBackPressure`. Default `COALESCE_PER_CAMERA`.
    pub back_pressure: u32,
    /// Queue length of the back-pressure policy (≥ 1). Default 2.
    pub queue_limit: u32,
    /// Sectors within this distance of a camera stay active, metres. Default 8; must
    /// exceed `max_depth_m`.
    pub active_range_m: f32,
    /// Evict only beyond `active_range_m` + this, metres. Default 1.
    pub range_hysteresis_m: f32,
    /// Sectors nearer than this to a camera that sees them are meshed first, metres. Default 3.
    pub near_range_m: f32,
    /// Out-of-range sectors evicted (and restored) per tick at most. Default 16.
    pub max_residency_moves_per_tick: u32,
    /// Hard budget for engine-held RAM, bytes. Default 1 GiB.
    pub ram_budget_bytes: u64,
    /// Budget for device memory (GPU backend), bytes. Default 1 GiB.
    pub gpu_budget_bytes: u64,
    /// Compressed sectors above this spill to the disk store, bytes (≤ RAM budget). Default 64 MiB.
    pub ram_cache_bytes: u64,
    /// Disk store file (NUL-terminated UTF-8, copied at creation); NULL: a private
    /// temporary file deleted with the engine. Default NULL.
    pub store_path: *const c_char,
    /// Smoothing of the meshing cost model, (0, 1]. Default 0.25.
    pub cost_ewma_alpha: f64,
    /// Initial meshing cost guess, ms per brick. Default 0.02.
    pub initial_mesh_ms_per_brick: f64,
    /// Share of the tick budget kept free, [0, 0.9). Default 0.1.
    pub budget_margin: f64,
    /// With slicing, the budget share fusion may take while sectors wait, (0, 1]. Default 0.7.
    pub fusion_share: f64,
    /// Learn the meshing cost from timings. Default 1.
    pub cost_model_learning: u32,
    /// Fuse a frame over several ticks so one frame never overruns the budget. Default 1.
    pub slice_fusion: u32,
    /// On a device fault, move the map to a CPU backend and carry on. Default 1.
    pub fail_over_to_cpu: u32,
    /// Level of detail by distance. Default 0.
    pub lod: u32,
    /// LoD switch distances, metres (level 1 beyond `lod_near_m`, 2 beyond `lod_far_m`). Defaults 3, 6.
    pub lod_near_m: f32,
    /// See `lod_near_m`.
    pub lod_far_m: f32,
    /// LoD hysteresis factor. Default 0.9.
    pub lod_leave_factor: f32,
    /// An `OccludeBackend`. Default `CPU`.
    pub backend: u32,
    /// GPU adapter name or driver substring (NUL-terminated, copied); NULL: the best one.
    pub adapter: *const c_char,
    /// Refuse software GPU adapters (lavapipe). Default 0.
    pub forbid_cpu_adapter: u32,
}

// SAFETY: integers, floats and raw pointers only; `struct_size` first.
unsafe impl SizedStruct for OccludeEngineConfig {
    const NAME: &'static str = "OccludeEngineConfig";
    const MIN_SIZE: usize = std::mem::size_of::<OccludeEngineConfig>();
    fn set_size(&mut self, size: u32) {
        self.struct_size = size;
    }
}

impl OccludeEngineConfig {
    /// `EngineConfig::default()` with the CPU backend.
    pub(crate) fn defaults() -> Self {
        let mut c = Self::of(&EngineConfig::default());
        c.backend = OccludeBackend::Cpu as u32;
        c
    }

    /// The C view of a Rust config (pointers null, CPU backend).
    pub(crate) fn of(c: &EngineConfig) -> Self {
        let (m, f) = (&c.map, &c.fusion);
        let (bp, limit) = match c.back_pressure {
            BackPressure::CoalescePerCamera { per_camera } => (OccludeBackPressure::CoalescePerCamera, per_camera),
            BackPressure::DropOldest { capacity } => (OccludeBackPressure::DropOldest, capacity),
        };
        let lod = c.lod.unwrap_or_default();
        OccludeEngineConfig {
            struct_size: std::mem::size_of::<Self>() as u32,
            voxel_size_m: m.voxel_size_m,
            sector_bricks: m.sector_bricks,
            truncation_voxels: f.truncation_voxels,
            max_weight: f.max_weight,
            min_weight_for_mesh: f.min_weight_for_mesh,
            max_depth_m: f.max_depth_m,
            min_depth_m: f.min_depth_m,
            depth_weighting: u32::from(f.weighting == Weighting::InverseDepthSquared),
            allocation_stride_px: f.allocation_stride_px,
            carve_weight: f.carve_weight,
            dynamic: u32::from(f.dynamic.enabled()),
            back_pressure: bp as u32,
            queue_limit: u32::try_from(limit).unwrap_or(u32::MAX),
            active_range_m: c.active_range_m,
            range_hysteresis_m: c.range_hysteresis_m,
            near_range_m: c.near_range_m,
            max_residency_moves_per_tick: u32::try_from(c.max_residency_moves_per_tick).unwrap_or(u32::MAX),
            ram_budget_bytes: c.ram_budget_bytes as u64,
            gpu_budget_bytes: c.gpu_budget_bytes as u64,
            ram_cache_bytes: c.ram_cache_bytes as u64,
            store_path: std::ptr::null(),
            cost_ewma_alpha: c.cost_ewma_alpha,
            initial_mesh_ms_per_brick: c.initial_mesh_ms_per_brick,
            budget_margin: c.budget_margin,
            fusion_share: c.fusion_share,
            cost_model_learning: u32::from(c.cost_model_learning),
            slice_fusion: u32::from(c.slice_fusion),
            fail_over_to_cpu: u32::from(c.fail_over_to_cpu),
            lod: u32::from(c.lod.is_some()),
            lod_near_m: lod.distances_m[0],
            lod_far_m: lod.distances_m[1],
            lod_leave_factor: lod.leave_factor,
            backend: OccludeBackend::Cpu as u32,
            adapter: std::ptr::null(),
            forbid_cpu_adapter: 0,
        }
    }

    /// Replace the map and fusion fields (from a map file header).
    pub(crate) fn set_map(&mut self, map: &MapConfig, fusion: &FusionConfig) {
        let from = Self::of(&EngineConfig { map: *map, fusion: *fusion, ..EngineConfig::default() });
        self.voxel_size_m = from.voxel_size_m;
        self.sector_bricks = from.sector_bricks;
        self.truncation_voxels = from.truncation_voxels;
        self.max_weight = from.max_weight;
        self.min_weight_for_mesh = from.min_weight_for_mesh;
        self.max_depth_m = from.max_depth_m;
        self.min_depth_m = from.min_depth_m;
        self.depth_weighting = from.depth_weighting;
        self.allocation_stride_px = from.allocation_stride_px;
        self.carve_weight = from.carve_weight;
        self.dynamic = from.dynamic;
    }

    /// The Rust config and, for the GPU backend, the device to open. Ranges are checked
    /// by `EngineConfig::validate` when the engine is built.
    ///
    /// # Safety
    /// `store_path` and `adapter` null or valid NUL-terminated strings.
    pub(crate) unsafe fn to_rust(self) -> Result<(EngineConfig, Option<DeviceConfig>), Fail> {
        let flag = |v: u32, what: &str| match v {
            0 => Ok(false),
            1 => Ok(true),
            _ => Err(invalid(format!("{what} must be 0 or 1, got {v}"))),
        };
        // SAFETY: caller's contract.
        let text = |p: *const c_char, what: &str| -> Result<Option<String>, Fail> {
            if p.is_null() {
                return Ok(None);
            }
            // SAFETY: caller's contract.
            let s = unsafe { CStr::from_ptr(p) };
            s.to_str().map(|s| Some(s.to_string())).map_err(|_| invalid(format!("{what} is not valid UTF-8")))
        };
        let limit = self.queue_limit as usize;
        let back_pressure = match self.back_pressure {
            x if x == OccludeBackPressure::CoalescePerCamera as u32 => {
                BackPressure::CoalescePerCamera { per_camera: limit }
            }
            x if x == OccludeBackPressure::DropOldest as u32 => BackPressure::DropOldest { capacity: limit },
            x => return Err(invalid(format!("back_pressure must be an OccludeBackPressure value, got {x}"))),
        };
        let map = MapConfig { voxel_size_m: self.voxel_size_m, sector_bricks: self.sector_bricks };
        let fusion = FusionConfig {
            truncation_voxels: self.truncation_voxels,
            max_weight: self.max_weight,
            min_weight_for_mesh: self.min_weight_for_mesh,
            max_depth_m: self.max_depth_m,
            min_depth_m: self.min_depth_m,
            weighting: if flag(self.depth_weighting, "depth_weighting")? {
                Weighting::InverseDepthSquared
            } else {
                Weighting::Constant
            },
            allocation_stride_px: self.allocation_stride_px,
            carve_weight: self.carve_weight,
            // Not in the C struct yet: C callers get the default (the projective band).
            normal_band_min_cos: FusionConfig::default().normal_band_min_cos,
            dynamic: if flag(self.dynamic, "dynamic")? { DynamicConfig::on() } else { DynamicConfig::default() },
        };
        let bytes = |v: u64, what: &str| usize::try_from(v).map_err(|_| invalid(format!("{what} {v} is too large")));
        let config = EngineConfig {
            map,
            fusion,
            back_pressure,
            active_range_m: self.active_range_m,
            range_hysteresis_m: self.range_hysteresis_m,
            near_range_m: self.near_range_m,
            ram_budget_bytes: bytes(self.ram_budget_bytes, "ram_budget_bytes")?,
            gpu_budget_bytes: bytes(self.gpu_budget_bytes, "gpu_budget_bytes")?,
            lod: flag(self.lod, "lod")?.then_some(LodConfig {
                distances_m: [self.lod_near_m, self.lod_far_m],
                leave_factor: self.lod_leave_factor,
            }),
            ram_cache_bytes: bytes(self.ram_cache_bytes, "ram_cache_bytes")?,
            store_path: text(self.store_path, "store_path")?.map(PathBuf::from),
            max_residency_moves_per_tick: self.max_residency_moves_per_tick as usize,
            cost_ewma_alpha: self.cost_ewma_alpha,
            initial_mesh_ms_per_brick: self.initial_mesh_ms_per_brick,
            cost_model_learning: flag(self.cost_model_learning, "cost_model_learning")?,
            budget_margin: self.budget_margin,
            slice_fusion: flag(self.slice_fusion, "slice_fusion")?,
            fusion_share: self.fusion_share,
            fail_over_to_cpu: flag(self.fail_over_to_cpu, "fail_over_to_cpu")?,
            // Not in the C struct (yet): C callers get the Rust defaults (no colliders).
            gpu_mirror_every_ticks: EngineConfig::default().gpu_mirror_every_ticks,
            colliders: None,
        };
        let device = match self.backend {
            x if x == OccludeBackend::Cpu as u32 => None,
            x if x == OccludeBackend::Gpu as u32 => Some(DeviceConfig {
                adapter: text(self.adapter, "adapter")?,
                forbid_cpu_adapter: flag(self.forbid_cpu_adapter, "forbid_cpu_adapter")?,
                ..DeviceConfig::default()
            }),
            x => return Err(invalid(format!("backend must be an OccludeBackend value, got {x}"))),
        };
        Ok((config, device))
    }
}

/// Per level of detail (0 = full resolution, 1, 2) figures of a tick.
#[repr(C)]
#[derive(Copy, Clone, Debug, Default, PartialEq)]
pub struct OccludeLodStats {
    /// Sectors currently meshed at this level.
    pub sectors: u64,
    /// Triangles currently held at this level.
    pub triangles: u64,
    /// Meshing time spent on this level in the tick, ms.
    pub mesh_ms: f64,
    /// Sectors meshed at this level in the tick.
    pub meshed: u64,
    /// Triangles produced at this level in the tick.
    pub triangles_meshed: u64,
}

/// What one `occlude_engine_tick` did (the Rust `TickReport`; memory is read with
/// `occlude_engine_memory`, the error texts with `occlude_engine_tick_errors`).
/// Booleans are `uint32_t`.
#[repr(C)]
#[derive(Copy, Clone, Debug, Default, PartialEq)]
pub struct OccludeTickReport {
    /// `sizeof(OccludeTickReport)`; on return, the bytes filled.
    pub struct_size: u32,
    /// A frame is partly fused (time-sliced) and continues next tick.
    pub frame_in_progress: u32,
    /// Tick number (1-based).
    pub tick: u64,
    /// Budget given, ms (infinite: all work).
    pub budget_ms: f64,
    /// Whole tick, ms.
    pub total_ms: f64,
    /// Fusion, ms.
    pub fuse_ms: f64,
    /// Meshing, ms.
    pub mesh_ms: f64,
    /// Eviction, spilling and restore, ms.
    pub residency_ms: f64,
    /// Predicted meshing time of what was meshed, ms.
    pub predicted_mesh_ms: f64,
    /// Cost model after this tick, ms per brick on one thread.
    pub mesh_ms_per_brick: f64,
    /// Frames fused.
    pub frames_fused: u64,
    /// Frames dropped by back-pressure since the previous tick.
    pub frames_dropped: u64,
    /// Frames left queued for the next tick.
    pub frames_queued: u64,
    /// Frames that fused nothing or failed in the backend.
    pub frames_failed: u64,
    /// Bricks integrated in slices of a time-sliced frame.
    pub bricks_fused: u64,
    /// Sectors lost in a fail-over (they lived only on a lost device).
    pub sectors_lost: u64,
    /// Sectors re-meshed.
    pub sectors_meshed: u64,
    /// Bricks in those sectors.
    pub bricks_meshed: u64,
    /// Triangles produced.
    pub triangles_meshed: u64,
    /// Dirty sectors left for later ticks.
    pub sectors_deferred: u64,
    /// Of those, passed over for a cheaper lower-priority one.
    pub sectors_skipped: u64,
    /// Sectors evicted from the backend (range or budget).
    pub evicted: u64,
    /// Of which because of the RAM budget.
    pub evicted_for_budget: u64,
    /// Sectors restored into the backend.
    pub restored: u64,
    /// Sectors moved from the RAM tier to disk.
    pub spilled: u64,
    /// Mesh events produced (read them with `occlude_engine_drain_events`).
    pub events: u64,
    /// Non-fatal problems in this tick (texts: `occlude_engine_tick_errors`).
    pub error_count: u64,
    /// The backend faulted and the engine moved to the CPU backend in this tick.
    pub failed_over: u32,
    /// The RAM budget could not be met without evicting sectors in view.
    pub over_ram_budget: u32,
    /// Same for the GPU budget.
    pub over_gpu_budget: u32,
    /// Reserved, 0.
    pub reserved: u32,
    /// Per level of detail.
    pub lod: [OccludeLodStats; 3],
}

// SAFETY: integers and floats only; `struct_size` first.
unsafe impl SizedStruct for OccludeTickReport {
    const NAME: &'static str = "OccludeTickReport";
    const MIN_SIZE: usize = std::mem::size_of::<OccludeTickReport>();
    fn set_size(&mut self, size: u32) {
        self.struct_size = size;
    }
}

impl From<&TickReport> for OccludeTickReport {
    fn from(r: &TickReport) -> Self {
        let n = |v: usize| v as u64;
        let b = u32::from;
        OccludeTickReport {
            struct_size: std::mem::size_of::<Self>() as u32,
            frame_in_progress: b(r.frame_in_progress),
            tick: r.tick,
            budget_ms: r.budget_ms,
            total_ms: r.total_ms,
            fuse_ms: r.fuse_ms,
            mesh_ms: r.mesh_ms,
            residency_ms: r.residency_ms,
            predicted_mesh_ms: r.predicted_mesh_ms,
            mesh_ms_per_brick: r.mesh_ms_per_brick,
            frames_fused: n(r.frames_fused),
            frames_dropped: n(r.frames_dropped),
            frames_queued: n(r.frames_queued),
            frames_failed: n(r.frames_failed),
            bricks_fused: n(r.bricks_fused),
            sectors_lost: n(r.sectors_lost),
            sectors_meshed: n(r.sectors_meshed),
            bricks_meshed: n(r.bricks_meshed),
            triangles_meshed: n(r.triangles_meshed),
            sectors_deferred: n(r.sectors_deferred),
            sectors_skipped: n(r.sectors_skipped),
            evicted: n(r.evicted),
            evicted_for_budget: n(r.evicted_for_budget),
            restored: n(r.restored),
            spilled: n(r.spilled),
            events: n(r.events),
            error_count: n(r.errors.len()),
            failed_over: b(r.failed_over),
            over_ram_budget: b(r.over_ram_budget),
            over_gpu_budget: b(r.over_gpu_budget),
            reserved: 0,
            lod: r.lod.map(|l| OccludeLodStats {
                sectors: n(l.sectors),
                triangles: n(l.triangles),
                mesh_ms: l.mesh_ms,
                meshed: n(l.meshed),
                triangles_meshed: n(l.triangles_meshed),
            }),
        }
    }
}

/// Memory by kind, bytes, and sectors per tier (the Rust `EngineMemory`).
#[repr(C)]
#[derive(Copy, Clone, Debug, Default, PartialEq, Eq)]
pub struct OccludeEngineMemory {
    /// `sizeof(OccludeEngineMemory)`; on return, the bytes filled.
    pub struct_size: u32,
    /// Reserved, 0.
    pub reserved: u32,
    /// Backend host RAM (voxel pool as touched, plus bookkeeping).
    pub backend_host_bytes: u64,
    /// Of which voxels of live bricks.
    pub live_voxel_bytes: u64,
    /// Backend device memory (GPU).
    pub device_bytes: u64,
    /// Sector meshes held by the engine.
    pub mesh_bytes: u64,
    /// Compressed sectors in the RAM tier.
    pub cold_ram_bytes: u64,
    /// Compressed sectors in the disk store (file bytes).
    pub disk_bytes: u64,
    /// Written to the store, not yet committed.
    pub store_pending_bytes: u64,
    /// Queued input frames.
    pub queue_bytes: u64,
    /// What the RAM budget is enforced on.
    pub accounted_ram_bytes: u64,
    /// Sectors resident in the backend.
    pub resident_sectors: u64,
    /// Sectors in the compressed RAM tier.
    pub ram_tier_sectors: u64,
    /// Sectors on disk.
    pub disk_tier_sectors: u64,
}

// SAFETY: integers only; `struct_size` first.
unsafe impl SizedStruct for OccludeEngineMemory {
    const NAME: &'static str = "OccludeEngineMemory";
    const MIN_SIZE: usize = std::mem::size_of::<OccludeEngineMemory>();
    fn set_size(&mut self, size: u32) {
        self.struct_size = size;
    }
}

impl From<EngineMemory> for OccludeEngineMemory {
    fn from(m: EngineMemory) -> Self {
        let n = |v: usize| v as u64;
        OccludeEngineMemory {
            struct_size: std::mem::size_of::<Self>() as u32,
            reserved: 0,
            backend_host_bytes: n(m.backend_host_bytes),
            live_voxel_bytes: n(m.live_voxel_bytes),
            device_bytes: n(m.device_bytes),
            mesh_bytes: n(m.mesh_bytes),
            cold_ram_bytes: n(m.cold_ram_bytes),
            disk_bytes: n(m.disk_bytes),
            store_pending_bytes: n(m.store_pending_bytes),
            queue_bytes: n(m.queue_bytes),
            accounted_ram_bytes: n(m.accounted_ram_bytes),
            resident_sectors: n(m.resident_sectors),
            ram_tier_sectors: n(m.ram_tier_sectors),
            disk_tier_sectors: n(m.disk_tier_sectors),
        }
    }
}

/// Totals over the engine's life (the Rust `EngineTotals`).
#[repr(C)]
#[derive(Copy, Clone, Debug, Default, PartialEq, Eq)]
pub struct OccludeEngineTotals {
    /// `sizeof(OccludeEngineTotals)`; on return, the bytes filled.
    pub struct_size: u32,
    /// Reserved, 0.
    pub reserved: u32,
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
    /// Restores proven bit-identical by their CRC.
    pub restored_verified: u64,
    /// Sectors spilled to disk.
    pub spilled: u64,
    /// Sectors meshed.
    pub sectors_meshed: u64,
    /// Moves to the CPU backend after a device fault.
    pub fail_overs: u64,
    /// Sectors lost in those moves.
    pub sectors_lost: u64,
}

// SAFETY: integers only; `struct_size` first.
unsafe impl SizedStruct for OccludeEngineTotals {
    const NAME: &'static str = "OccludeEngineTotals";
    const MIN_SIZE: usize = std::mem::size_of::<OccludeEngineTotals>();
    fn set_size(&mut self, size: u32) {
        self.struct_size = size;
    }
}

impl From<EngineTotals> for OccludeEngineTotals {
    fn from(t: EngineTotals) -> Self {
        OccludeEngineTotals {
            struct_size: std::mem::size_of::<Self>() as u32,
            reserved: 0,
            frames_fused: t.frames_fused,
            frames_dropped: t.frames_dropped,
            frames_rejected: t.frames_rejected,
            evicted: t.evicted,
            restored: t.restored,
            restored_verified: t.restored_verified,
            spilled: t.spilled,
            sectors_meshed: t.sectors_meshed,
            fail_overs: t.fail_overs,
            sectors_lost: t.sectors_lost,
        }
    }
}

/// One sector mesh change from `occlude_engine_drain_events` (layout frozen for this
/// major version: new fields would come in a new struct and call).
#[repr(C)]
#[derive(Copy, Clone, Debug, PartialEq)]
pub struct OccludeEngineEvent {
    /// `ADDED` (first mesh, or again after removal / eviction), `UPDATED` (replaced) or
    /// `REMOVED` (gone: emptied, or evicted when `evicted` is 1; `mesh` is empty).
    pub kind: OccludeMeshEventKind,
    /// The sector.
    pub key: OccludeSectorKey,
    /// Level of detail (0 = full resolution).
    pub lod: u32,
    /// For `REMOVED`: 1 when the sector left for the RAM / disk tier (it comes back).
    pub evicted: u32,
    /// Mesh revision of this sector, strictly increasing over the engine's life.
    pub version: u64,
    /// Map version of the sector the mesh was built from.
    pub map_version: u64,
    /// Triangles in the mesh (0 for `REMOVED`).
    pub triangle_count: u64,
    /// Sector box, minimum corner, metres.
    pub bounds_min: OccludeVec3,
    /// Sector box, maximum corner, metres.
    pub bounds_max: OccludeVec3,
    /// The sector's new mesh, read in place (empty for `REMOVED`).
    pub mesh: OccludeMeshView,
}

/// One visible sector mesh from `occlude_engine_draw_list` (layout frozen).
#[repr(C)]
#[derive(Copy, Clone, Debug, PartialEq)]
pub struct OccludeDrawItem {
    /// The sector.
    pub key: OccludeSectorKey,
    /// Level of detail.
    pub lod: u32,
    /// Mesh revision.
    pub version: u64,
    /// Distance from the camera to the sector box, metres.
    pub distance_m: f32,
    /// Reserved, 0.
    pub reserved: u32,
    /// The mesh, read in place.
    pub mesh: OccludeMeshView,
}

/// What `occlude_engine_save` wrote.
#[repr(C)]
#[derive(Copy, Clone, Debug, Default, PartialEq, Eq)]
pub struct OccludeSaveReport {
    /// Sectors written.
    pub sectors: u64,
    /// File size, bytes.
    pub bytes: u64,
}

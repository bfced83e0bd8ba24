//! The engine: a bounded input queue, `tick(budget)` that fuses, enforces memory
//! budgets, re-meshes dirty sectors by priority under the frame budget and moves sectors
//! between the backend (GPU or RAM), a compressed RAM tier and the disk store.

use crate::backend::{CpuBackend, FusionBackend, MeshJob, SectorVoxels};
use crate::codec;
use crate::config::{BackPressure, EngineConfig};
use crate::error::{EngineError, Result};
use crate::events::{MeshEvent, MeshEventKind};
use crate::lod::{nbr_index, ABSENT};
use crate::passes::{PassContext, PostMeshPass};
use crate::scheduler::{CostModel, Priority};
use crate::store::SectorStore;
use crate::view::{Aabb, CameraView};
use glam::Vec3;
use occlude_core::keys::SectorKey;
use occlude_core::stats::{percentiles, Percentiles};
use occlude_core::{DepthFrame, Mesh, PointCloud};
use rayon::prelude::*;
use rustc_hash::{FxHashMap, FxHashSet};
use std::collections::{BTreeMap, VecDeque};
use std::sync::Arc;
use std::time::Instant;

/// One queued input.
#[derive(Clone, Debug)]
enum Input {
    Depth(DepthFrame),
    Points { cloud: PointCloud, camera_id: u32 },
}

impl Input {
    fn camera_id(&self) -> u32 {
        match self {
            Input::Depth(f) => f.camera_id,
            Input::Points { camera_id, .. } => *camera_id,
        }
    }
    fn bytes(&self) -> usize {
        match self {
            Input::Depth(f) => f.depth.len() * 4,
            Input::Points { cloud, .. } => cloud.points.len() * 12,
        }
    }
}

/// A sector ready for a map file: key, mesh revision, encoded blob.
pub(crate) type EncodedSector = (SectorKey, u64, Arc<Vec<u8>>);

/// Mesh state of a resident sector.
#[derive(Clone, Debug, Default)]
struct SectorState {
    mesh: Option<Arc<Mesh>>,
    revision: u64,
    lod: u8,
    map_version: u64,
    mesh_bytes: usize,
}

/// Where an evicted sector lives.
#[derive(Clone, Debug)]
enum ColdTier {
    /// Encoded and compressed, in RAM.
    Ram(Arc<Vec<u8>>),
    /// In the disk store (`bytes` encoded).
    Disk { bytes: usize },
}

#[derive(Clone, Debug)]
struct ColdSector {
    tier: ColdTier,
    crc: u32,
    revision: u64,
    since_tick: u64,
    raw_bytes: usize,
}

/// Memory by kind, bytes.
#[derive(Copy, Clone, Debug, Default, PartialEq, Eq, serde::Serialize)]
pub struct EngineMemory {
    /// Backend host RAM (voxel pool as touched, plus bookkeeping).
    pub backend_host_bytes: usize,
    /// Of which: voxels of live bricks.
    pub live_voxel_bytes: usize,
    /// Backend device memory (GPU).
    pub device_bytes: usize,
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
    /// What the RAM budget is enforced on: live voxels + map bookkeeping + meshes +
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
    /// Non-fatal problems (a frame the backend rejected, a store error...).
    pub errors: Vec<String>,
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

/// Starting guess of the sliced-fusion cost, ms per brick (learned from then on).
const INITIAL_FUSE_MS_PER_BRICK: f64 = 0.004;
/// Smallest slice: every tick makes progress on a pending frame.
const MIN_FUSE_SLICE_BRICKS: usize = 32;

/// Asymmetric EWMA tracking the upper envelope of a cost: it rises with twice the
/// smoothing factor and falls with half of it (an underestimate overruns the budget, an
/// overestimate only leaves work for the next tick).
fn envelope(current: f64, observed: f64, alpha: f64) -> f64 {
    let a = if observed > current { (2.0 * alpha).min(1.0) } else { 0.5 * alpha };
    current + a * (observed - current)
}

/// A sector's copy in the host mirror: the backend's version when copied, and the
/// compressed voxels (the RAM tier's codec).
#[derive(Clone, Debug)]
struct MirrorEntry {
    version: u64,
    blob: Arc<Vec<u8>>,
}

/// A depth frame fused over several ticks.
#[derive(Debug)]
struct Fusing {
    camera_id: u32,
    /// Sectors its remaining bricks write: never evicted until it completes.
    pinned: FxHashSet<SectorKey>,
    /// Time spent on it so far, ms.
    spent_ms: f64,
}

/// The real-time reconstruction engine.
#[derive(Debug)]
pub struct Engine {
    config: EngineConfig,
    backend: Box<dyn FusionBackend>,
    passes: Vec<Box<dyn PostMeshPass>>,
    queue: VecDeque<Input>,
    queue_bytes: usize,
    dropped_since_tick: usize,
    cameras: BTreeMap<u32, CameraView>,
    sensors: BTreeMap<u32, Vec3>,
    sectors: FxHashMap<SectorKey, SectorState>,
    pending: FxHashMap<SectorKey, u64>,
    cold: FxHashMap<SectorKey, ColdSector>,
    cold_ram_bytes: usize,
    store: Option<SectorStore>,
    cost: CostModel,
    events: Vec<MeshEvent>,
    tick: u64,
    totals: EngineTotals,
    mesh_bytes: usize,
    tick_ms: Vec<f64>,
    fuse_ms_per_frame: f64,
    /// Learned cost of integrating one brick of a sliced frame, ms (wall, all threads).
    fuse_ms_per_brick: f64,
    /// Learned cost of starting a sliced frame (validation, band walk, allocation), ms.
    fuse_begin_ms: f64,
    /// The frame being fused in slices, if any.
    fusing: Option<Fusing>,
    last_fused: BTreeMap<u32, u64>,
    /// Level each resident sector asks for from its distance (with hysteresis).
    lod_desired: FxHashMap<SectorKey, u8>,
    /// Level each resident sector is meshed at (balanced: neighbours differ by ≤ 1).
    lod_level: FxHashMap<SectorKey, u8>,
    /// Backend fallback reason, when a GPU engine was asked for and the CPU one runs.
    fallback_reason: Option<String>,
    /// Errors from places without a report at hand (eviction readback), for the next report.
    deferred_errors: Vec<String>,
    /// Host mirror of device-resident sectors (GPU backends with the mirror on).
    mirror: FxHashMap<SectorKey, MirrorEntry>,
    /// Bytes of the mirror's blobs.
    mirror_bytes: usize,
    /// `totals.frames_fused` at the last mirror point.
    frames_at_mirror: u64,
    /// Tick of the last mirror point.
    mirror_tick: u64,
}

impl Engine {
    /// An engine over a backend. The backend's map config must equal `config.map`.
    pub fn new(config: EngineConfig, mut backend: Box<dyn FusionBackend>) -> Result<Self> {
        config.validate()?;
        if backend.map_config() != config.map {
            return Err(EngineError::InvalidConfig(format!(
                "backend map config {:?} differs from engine config {:?}",
                backend.map_config(),
                config.map
            )));
        }
        backend.reserve_voxel_bytes(config.ram_budget_bytes);
        Ok(Engine {
            cost: if config.cost_model_learning {
                CostModel::new(config.initial_mesh_ms_per_brick, config.cost_ewma_alpha)
            } else {
                CostModel::fixed(config.initial_mesh_ms_per_brick)
            },
            config,
            backend,
            passes: Vec::new(),
            queue: VecDeque::new(),
            queue_bytes: 0,
            dropped_since_tick: 0,
            cameras: BTreeMap::new(),
            sensors: BTreeMap::new(),
            sectors: FxHashMap::default(),
            pending: FxHashMap::default(),
            cold: FxHashMap::default(),
            cold_ram_bytes: 0,
            store: None,
            events: Vec::new(),
            tick: 0,
            totals: EngineTotals::default(),
            mesh_bytes: 0,
            tick_ms: Vec::new(),
            fuse_ms_per_frame: 0.0,
            fuse_ms_per_brick: INITIAL_FUSE_MS_PER_BRICK,
            fuse_begin_ms: 0.0,
            fusing: None,
            last_fused: BTreeMap::new(),
            lod_desired: FxHashMap::default(),
            lod_level: FxHashMap::default(),
            fallback_reason: None,
            deferred_errors: Vec::new(),
            mirror: FxHashMap::default(),
            mirror_bytes: 0,
            frames_at_mirror: 0,
            mirror_tick: 0,
        })
    }

    /// An engine over the GPU backend (wgpu), or over the CPU backend when no adapter
    /// can be used or the config needs a feature the GPU kernels lack; the reason for a
    /// fallback is printed once, returned, and kept ([`Self::fallback_reason`]). Config
    /// errors are returned, never hidden behind a fallback.
    pub fn gpu(config: EngineConfig, device: &occlude_gpu::DeviceConfig) -> Result<(Self, Option<String>)> {
        let (backend, reason) = crate::open_backend(&config, device)?;
        if let Some(r) = &reason {
            eprintln!("occlude-engine: falling back to the CPU backend: {r}");
        }
        let mut eng = Self::new(config, backend)?;
        eng.fallback_reason = reason.clone();
        Ok((eng, reason))
    }

    /// Why a GPU engine runs on the CPU backend (`None`: it does not, or none was asked).
    pub fn fallback_reason(&self) -> Option<&str> {
        self.fallback_reason.as_deref()
    }

    /// Level of detail a sector is (or will be) meshed at.
    pub fn sector_lod(&self, key: SectorKey) -> u8 {
        self.lod_level.get(&key).copied().unwrap_or(0)
    }

    /// The mesh job of a sector under the current levels.
    fn job(&self, key: SectorKey) -> MeshJob {
        let lod = self.sector_lod(key);
        let mut neighbours = [ABSENT; 27];
        for dz in -1..=1 {
            for dy in -1..=1 {
                for dx in -1..=1 {
                    let d = glam::IVec3::new(dx, dy, dz);
                    let k = SectorKey(key.0 + d);
                    if d == glam::IVec3::ZERO {
                        neighbours[nbr_index(d)] = lod;
                    } else if self.backend.sector_bricks(k) > 0 {
                        neighbours[nbr_index(d)] = self.sector_lod(k);
                    }
                }
            }
        }
        MeshJob { key, lod, neighbours }
    }

    /// Pick every resident sector's level from its distance to the nearest camera
    /// (hysteresis), balance levels, and queue the sectors whose mesh depends on a
    /// level that changed (the sector itself and coarser neighbours, whose transition
    /// cells face it). Sectors that appeared or left count as level changes.
    fn update_lods(&mut self) {
        let Some(cfg) = self.config.lod else { return };
        let anchors = self.anchors();
        let keys = self.backend.sector_keys();
        let mut desired: FxHashMap<SectorKey, u8> = FxHashMap::default();
        for &k in &keys {
            let prev = self.lod_desired.get(&k).copied();
            let l = if anchors.is_empty() {
                prev.unwrap_or(0)
            } else {
                cfg.next_level(prev, Self::nearest_anchor_m(&anchors, &self.sector_box(k)))
            };
            desired.insert(k, l);
        }
        let level = crate::lod::balance(&desired);
        let mut changed: Vec<(SectorKey, u8, u8)> = Vec::new();
        for (&k, &l) in &level {
            let old = self.lod_level.get(&k).copied().unwrap_or(ABSENT);
            if old != l {
                changed.push((k, old, l));
            }
        }
        for (&k, &old) in &self.lod_level {
            if !level.contains_key(&k) {
                changed.push((k, old, ABSENT));
            }
        }
        self.lod_desired = desired;
        self.lod_level = level;
        let tick = self.tick;
        for (k, old, new) in changed {
            if old != ABSENT && new != ABSENT {
                self.pending.entry(k).or_insert(tick);
            }
            let finer = old.min(new);
            for dz in -1..=1 {
                for dy in -1..=1 {
                    for dx in -1..=1 {
                        let n = SectorKey(k.0 + glam::IVec3::new(dx, dy, dz));
                        if n != k && self.lod_level.get(&n).is_some_and(|&ln| ln > finer) {
                            self.pending.entry(n).or_insert(tick);
                        }
                    }
                }
            }
        }
    }

    /// An engine over the CPU backend.
    pub fn cpu(config: EngineConfig) -> Result<Self> {
        let backend = CpuBackend::new(config.map, config.fusion)?;
        Self::new(config, Box::new(backend))
    }

    /// The config.
    pub fn config(&self) -> &EngineConfig {
        &self.config
    }
    /// The backend.
    pub fn backend(&self) -> &dyn FusionBackend {
        &*self.backend
    }
    /// Add a post-mesh pass (runs after those added before).
    pub fn add_pass(&mut self, pass: Box<dyn PostMeshPass>) {
        self.passes.push(pass);
    }
    /// Ticks run so far.
    pub fn ticks(&self) -> u64 {
        self.tick
    }
    /// Lifetime totals.
    pub fn totals(&self) -> EngineTotals {
        self.totals
    }
    /// Percentiles of all tick durations so far, ms.
    pub fn tick_percentiles(&self) -> Percentiles {
        percentiles(&self.tick_ms)
    }
    /// The cameras the engine tracks (latest pose per id).
    pub fn cameras(&self) -> impl Iterator<Item = &CameraView> {
        self.cameras.values()
    }
    /// Frames waiting for the next tick.
    pub fn queued(&self) -> usize {
        self.queue.len()
    }

    fn far_m(&self) -> f32 {
        let vs = self.config.map.voxel_size_m;
        self.config.fusion.max_depth_m + self.config.fusion.truncation_m(&self.config.map) + 2.0 * vs
    }

    /// Queue a depth frame. Invalid frames are rejected here, before touching anything.
    /// The camera's pose is updated at once (it drives activation and priorities).
    pub fn submit(&mut self, frame: DepthFrame) -> Result<()> {
        let (map, fusion) = (&self.config.map, &self.config.fusion);
        if let Err(e) = frame.validate().and_then(|_| occlude_core::fusion::check_frame_extent(map, fusion, &frame)) {
            self.totals.frames_rejected += 1;
            return Err(e.into());
        }
        let view = CameraView {
            camera_id: frame.camera_id,
            intrinsics: frame.intrinsics,
            pose: frame.world_from_camera,
            far_m: self.far_m(),
        };
        self.cameras.insert(frame.camera_id, view);
        self.enqueue(Input::Depth(frame));
        Ok(())
    }

    /// Queue a point cloud from sensor `camera_id` (its origin drives activation).
    pub fn submit_points(&mut self, cloud: PointCloud, camera_id: u32) -> Result<()> {
        let (map, fusion) = (&self.config.map, &self.config.fusion);
        if let Err(e) = cloud.validate().and_then(|_| occlude_core::fusion::check_cloud_extent(map, fusion, &cloud)) {
            self.totals.frames_rejected += 1;
            return Err(e.into());
        }
        self.sensors.insert(camera_id, cloud.origin);
        self.enqueue(Input::Points { cloud, camera_id });
        Ok(())
    }

    /// Register or move a view that does not submit frames (e.g. a render-only eye):
    /// it takes part in activation, priorities and culling.
    pub fn set_camera(&mut self, mut view: CameraView) {
        if !(view.far_m.is_finite() && view.far_m > 0.0) {
            view.far_m = self.far_m();
        }
        self.cameras.insert(view.camera_id, view);
    }

    /// Forget a camera.
    pub fn remove_camera(&mut self, camera_id: u32) {
        self.cameras.remove(&camera_id);
        self.sensors.remove(&camera_id);
    }

    fn enqueue(&mut self, input: Input) {
        match self.config.back_pressure {
            BackPressure::CoalescePerCamera { per_camera } => {
                let id = input.camera_id();
                let count = self.queue.iter().filter(|q| q.camera_id() == id).count();
                if count >= per_camera {
                    if let Some(pos) = self.queue.iter().position(|q| q.camera_id() == id) {
                        if let Some(old) = self.queue.remove(pos) {
                            self.queue_bytes -= old.bytes();
                        }
                        self.dropped_since_tick += 1;
                        self.totals.frames_dropped += 1;
                    }
                }
            }
            BackPressure::DropOldest { capacity } => {
                while self.queue.len() >= capacity {
                    if let Some(old) = self.queue.pop_front() {
                        self.queue_bytes -= old.bytes();
                    }
                    self.dropped_since_tick += 1;
                    self.totals.frames_dropped += 1;
                }
            }
        }
        self.queue_bytes += input.bytes();
        self.queue.push_back(input);
    }

    /// Take the mesh events produced so far (oldest first).
    pub fn drain_events(&mut self) -> Vec<MeshEvent> {
        std::mem::take(&mut self.events)
    }

    /// Positions that drive activation: every camera and point sensor.
    fn anchors(&self) -> Vec<Vec3> {
        self.cameras.values().map(|c| c.position()).chain(self.sensors.values().copied()).collect()
    }

    fn sector_box(&self, key: SectorKey) -> Aabb {
        Aabb::of_sector(key, &self.config.map)
    }

    fn nearest_anchor_m(anchors: &[Vec3], b: &Aabb) -> f32 {
        anchors.iter().map(|&p| b.distance(p)).fold(f32::INFINITY, f32::min)
    }

    fn fuse_input(&mut self, input: &Input, slicing: bool) -> Result<Option<occlude_core::IntegrateStats>> {
        match input {
            Input::Depth(f) if slicing => self.backend.begin_depth(f).map_err(EngineError::from),
            Input::Depth(f) => self.backend.integrate_depth(f).map(Some).map_err(EngineError::from),
            Input::Points { cloud, .. } => self.backend.integrate_points(cloud).map(Some).map_err(EngineError::from),
        }
    }

    /// Replace a faulted backend by a fresh CPU backend inside the running engine. Every
    /// sector the old backend can still read moves over bit-exact (and is re-meshed);
    /// one it cannot read (its only copy was on a lost device) is dropped with a
    /// `Removed` event and counted in `sectors_lost`. Cold sectors (RAM tier, disk) are
    /// untouched. Returns the number of sectors lost; a no-op on the CPU backend.
    pub fn fail_over(&mut self, reason: &str, r: &mut TickReport) -> usize {
        if self.backend.name() == "cpu" {
            return 0;
        }
        let mut cpu = match CpuBackend::new(self.config.map, self.config.fusion) {
            Ok(b) => b,
            Err(e) => {
                r.errors.push(format!("fail-over to the CPU backend impossible: {e}"));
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
            let moved = match moved {
                Err(_) if self.mirror.contains_key(&key) => {
                    // The device cannot hand it back: take its state at the mirror point.
                    let m = &self.mirror[&key];
                    let res = codec::decode(&m.blob)
                        .map_err(EngineError::from)
                        .and_then(|d| cpu.write_sector(&d).map_err(EngineError::from));
                    if res.is_ok() {
                        recovered += 1;
                        stale |= m.version != self.backend.sector_version(key);
                    }
                    res
                }
                other => other,
            };
            match moved {
                Ok(()) => {
                    self.pending.entry(key).or_insert(self.tick);
                }
                Err(_) => lost.push(key),
            }
        }
        let frames_lost = if stale || !lost.is_empty() {
            (self.totals.frames_fused - self.frames_at_mirror.min(self.totals.frames_fused)) as usize
        } else {
            0
        };
        self.mirror.clear();
        self.mirror_bytes = 0;
        for &key in &lost {
            self.withdraw_sector(key, false);
        }
        let from = self.backend.name();
        self.backend = Box::new(cpu);
        self.fusing = None;
        let msg = format!(
            "{from} backend faulted ({reason}); continuing on the CPU backend, {} sector(s) lost, {recovered} restored \
             from the host mirror, at most {frames_lost} frame(s) lost",
            lost.len()
        );
        eprintln!("occlude-engine: {msg}");
        r.errors.push(msg.clone());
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

    /// Frames fused since the last host-mirror point: what a device loss now could cost
    /// at most. `None` when no mirror is kept (mirror off, or a backend whose voxels
    /// live in host memory).
    pub fn frames_since_mirror(&self) -> Option<u64> {
        (self.config.gpu_mirror_every_ticks > 0 && self.backend.device_resident())
            .then(|| self.totals.frames_fused - self.frames_at_mirror.min(self.totals.frames_fused))
    }

    /// Mirror point (end of every `gpu_mirror_every_ticks`-th tick, postponed while a
    /// frame is half-fused so the mirror never holds part of one).
    fn mirror_point(&mut self, r: &mut TickReport) {
        let n = self.config.gpu_mirror_every_ticks as u64;
        if n == 0 || !self.backend.device_resident() {
            return;
        }
        if self.tick - self.mirror_tick.min(self.tick) < n || self.fusing.is_some() {
            return;
        }
        // Drop the copies of sectors that left the backend, then copy the changed ones.
        let keys = self.backend.sector_keys();
        let live: FxHashSet<SectorKey> = keys.iter().copied().collect();
        let mut freed = 0;
        self.mirror.retain(|k, m| {
            let keep = live.contains(k);
            if !keep {
                freed += m.blob.len();
            }
            keep
        });
        self.mirror_bytes -= freed;
        let changed: Vec<(SectorKey, u64)> = keys
            .into_iter()
            .map(|k| (k, self.backend.sector_version(k)))
            .filter(|(k, v)| self.mirror.get(k).is_none_or(|m| m.version != *v))
            .collect();
        let ks: Vec<SectorKey> = changed.iter().map(|c| c.0).collect();
        let data = match self.backend.read_sectors(&ks) {
            Ok(d) => d,
            Err(e) => {
                // The mirror point does not advance: the previous one still bounds the loss.
                r.errors.push(format!("host mirror: {e}"));
                if self.config.fail_over_to_cpu && e.is_device_fault() {
                    self.fail_over(&e.to_string(), r);
                }
                return;
            }
        };
        let blobs: Vec<Option<Vec<u8>>> = data.par_iter().map(|d| d.as_ref().map(codec::encode)).collect();
        for ((k, version), blob) in changed.into_iter().zip(blobs) {
            let old = match blob {
                Some(b) => {
                    self.mirror_bytes += b.len();
                    self.mirror.insert(k, MirrorEntry { version, blob: Arc::new(b) })
                }
                None => self.mirror.remove(&k),
            };
            self.mirror_bytes -= old.map_or(0, |m| m.blob.len());
        }
        r.mirrored += ks.len();
        self.mirror_tick = self.tick;
        self.frames_at_mirror = self.totals.frames_fused;
    }

    /// Forget a sector's mirror copy (it left the backend).
    fn unmirror(&mut self, key: SectorKey) {
        if let Some(m) = self.mirror.remove(&key) {
            self.mirror_bytes -= m.blob.len();
        }
    }

    /// Testing hook: make the backend simulate a device fault (see
    /// [`crate::InjectedFault`]); false where the backend has no such hook.
    #[doc(hidden)]
    pub fn inject_fault(&mut self, fault: crate::InjectedFault) -> bool {
        self.backend.inject_fault(fault)
    }

    /// Finish a frame being fused in slices, outside any budget (before saving, tools).
    /// Returns whether one was pending. Its dirty sectors are meshed by the next tick.
    pub fn finish_fusion(&mut self) -> bool {
        let Some(fz) = self.fusing.take() else { return false };
        match self.backend.fuse_pending(usize::MAX) {
            Ok(_) => {
                self.totals.frames_fused += 1;
            }
            Err(e) => self.deferred_errors.push(format!("frame from camera {}: {e}", fz.camera_id)),
        }
        let tick_now = self.tick;
        for k in self.backend.dirty_sectors() {
            self.pending.entry(k).or_insert(tick_now);
        }
        true
    }

    /// Whether a frame is partly fused (time-sliced) and continues next tick.
    pub fn frame_in_progress(&self) -> bool {
        self.fusing.is_some()
    }

    /// One frame of engine work under `budget_ms` (use `f64::INFINITY` to do all work).
    ///
    /// Order: restore what queued frames will touch, fuse queued frames (time-sliced by
    /// default, see [`EngineConfig::slice_fusion`]), enforce the RAM budget, re-mesh dirty sectors by priority while the
    /// predicted cost fits the time left, then use leftover time to evict out-of-range
    /// sectors and bring back cold sectors the cameras approach.
    pub fn tick(&mut self, budget_ms: f64) -> TickReport {
        let t0 = Instant::now();
        self.tick += 1;
        let mut r = TickReport {
            tick: self.tick,
            budget_ms,
            frames_dropped: std::mem::take(&mut self.dropped_since_tick),
            ..Default::default()
        };
        let events_before = self.events.len();
        let usable = if budget_ms.is_finite() { budget_ms * (1.0 - self.config.budget_margin) } else { f64::INFINITY };
        let elapsed = |t0: &Instant| t0.elapsed().as_secs_f64() * 1e3;

        // 1. Fusion. Without slicing: at least one whole frame per tick, more while the
        // predicted frame cost fits. With slicing: a frame in progress continues, new
        // frames start while time is left, and each slice is sized by the learned cost
        // per brick to end inside the budget (at least a small slice per tick, so
        // fusion always progresses). Cameras take turns: the one fused least recently
        // goes first.
        let tf = Instant::now();
        let mut residency_in_fusion = 0.0;
        let slicing = self.config.slice_fusion;
        let fuse_usable = if slicing && !self.pending.is_empty() { usable * self.config.fusion_share } else { usable };
        loop {
            if self.fusing.is_none() {
                if self.queue.is_empty() {
                    break;
                }
                let progressed = r.frames_fused + r.frames_failed + r.bricks_fused > 0;
                let next_cost = if slicing {
                    self.fuse_begin_ms + MIN_FUSE_SLICE_BRICKS as f64 * self.fuse_ms_per_brick
                } else {
                    self.fuse_ms_per_frame
                };
                if progressed && elapsed(&t0) + next_cost > fuse_usable {
                    break;
                }
                let pick = (0..self.queue.len())
                    .min_by_key(|&i| (self.last_fused.get(&self.queue[i].camera_id()).copied().unwrap_or(0), i))
                    .unwrap_or(0);
                let Some(input) = self.queue.remove(pick) else { break };
                self.queue_bytes -= input.bytes();
                self.last_fused.insert(input.camera_id(), self.tick);
                let t_frame = Instant::now();
                let tr = Instant::now();
                let restored_all = self.restore_for_input(&input, &mut r);
                residency_in_fusion += elapsed(&tr);
                if !restored_all {
                    // Fusing now would allocate fresh bricks beside a sector's cold copy and
                    // fork it: skip the frame instead (the map stays consistent).
                    r.frames_failed += 1;
                    r.errors.push(format!(
                        "frame from camera {} skipped: sectors it touches could not be restored",
                        input.camera_id()
                    ));
                    continue;
                }
                let mut res = self.fuse_input(&input, slicing);
                if let Err(e) = &res {
                    if self.config.fail_over_to_cpu && e.is_device_fault() {
                        // Move to the CPU and fuse the same frame there: nothing is dropped.
                        r.errors.push(format!("frame from camera {}: {e}", input.camera_id()));
                        self.fail_over(&e.to_string(), &mut r);
                        res = self.fuse_input(&input, slicing);
                    }
                }
                let frame_ms = elapsed(&t_frame);
                match res {
                    Ok(Some(_)) => {
                        self.fuse_ms_per_frame += self.config.cost_ewma_alpha * (frame_ms - self.fuse_ms_per_frame);
                        r.frames_fused += 1;
                        self.totals.frames_fused += 1;
                        continue;
                    }
                    Ok(None) => {
                        self.fuse_begin_ms = envelope(self.fuse_begin_ms, frame_ms, self.config.cost_ewma_alpha);
                        let pinned = self.backend.pending_sectors().into_iter().collect();
                        self.fusing = Some(Fusing { camera_id: input.camera_id(), pinned, spent_ms: frame_ms });
                    }
                    Err(EngineError::Core(occlude_core::Error::NoValidDepth { .. })) => {
                        r.frames_failed += 1;
                        continue;
                    }
                    Err(e) => {
                        r.frames_failed += 1;
                        r.errors.push(format!("frame from camera {}: {e}", input.camera_id()));
                        continue;
                    }
                }
            }
            // A frame is in progress: integrate the slice that fits (sized for 90 % of
            // the time left: per-brick cost varies with how much of a brick is in view).
            let left = fuse_usable - elapsed(&t0);
            let want = if left.is_infinite() {
                usize::MAX
            } else {
                ((0.9 * left / self.fuse_ms_per_brick).floor().max(0.0) as usize).max(MIN_FUSE_SLICE_BRICKS)
            };
            if r.bricks_fused > 0 && left < MIN_FUSE_SLICE_BRICKS as f64 * self.fuse_ms_per_brick {
                break;
            }
            let before = self.backend.pending_bricks();
            let ts = Instant::now();
            let res = self.backend.fuse_pending(want);
            let slice_ms = elapsed(&ts);
            let done_bricks = before - self.backend.pending_bricks().min(before);
            r.bricks_fused += done_bricks;
            if done_bricks >= MIN_FUSE_SLICE_BRICKS {
                let obs = slice_ms / done_bricks as f64;
                self.fuse_ms_per_brick = envelope(self.fuse_ms_per_brick, obs, self.config.cost_ewma_alpha);
            }
            let Some(fz) = self.fusing.as_mut() else { break };
            fz.spent_ms += slice_ms;
            match res {
                Ok(Some(_)) => {
                    let spent = fz.spent_ms;
                    self.fusing = None;
                    self.fuse_ms_per_frame += self.config.cost_ewma_alpha * (spent - self.fuse_ms_per_frame);
                    r.frames_fused += 1;
                    self.totals.frames_fused += 1;
                }
                Ok(None) => {
                    // Out of time: the rest of the frame waits for the next tick.
                    if self.backend.pending_bricks() > 0 {
                        break;
                    }
                    self.fusing = None;
                }
                Err(e) => {
                    r.frames_failed += 1;
                    r.errors.push(format!("frame from camera {}: {e}", fz.camera_id));
                    self.fusing = None;
                }
            }
        }
        r.frame_in_progress = self.fusing.is_some();
        r.fuse_ms = elapsed(&tf) - residency_in_fusion;
        r.frames_queued = self.queue.len();
        r.residency_ms += residency_in_fusion;
        let tick_now = self.tick;
        for k in self.backend.dirty_sectors() {
            self.pending.entry(k).or_insert(tick_now);
        }
        self.update_lods();

        // 2. Hard RAM budget.
        let tb = Instant::now();
        self.enforce_ram_budget(&mut r);
        r.residency_ms += elapsed(&tb);

        // 3. Meshing under the budget.
        let tm = Instant::now();
        self.mesh_under_budget(&t0, usable, &mut r);
        r.mesh_ms = elapsed(&tm);

        // 4. Leftover time: range-based residency.
        let tres = Instant::now();
        self.range_residency(&t0, usable, &mut r);
        // Meshes and restores added memory: the budget holds at the end of every tick.
        self.enforce_ram_budget(&mut r);
        r.residency_ms += elapsed(&tres);

        // 5. Host mirror of a GPU backend's sectors (bounds what a device loss loses).
        let tmi = Instant::now();
        self.mirror_point(&mut r);
        r.mirror_ms = elapsed(&tmi);

        r.sectors_deferred = self.pending.len();
        r.mesh_ms_per_brick = self.cost.ms_per_brick();
        r.memory = self.memory();
        r.lod = self.lod_stats(r.lod);
        r.events = self.events.len() - events_before;
        r.errors.append(&mut self.deferred_errors);
        r.total_ms = elapsed(&t0);
        self.tick_ms.push(r.total_ms);
        r
    }

    fn lod_stats(&self, mut l: [LodStats; 3]) -> [LodStats; 3] {
        for s in &mut l {
            s.sectors = 0;
            s.triangles = 0;
        }
        // (mesh_ms, meshed, triangles_meshed were filled while meshing.)
        for st in self.sectors.values() {
            if let Some(m) = &st.mesh {
                let i = (st.lod as usize).min(2);
                l[i].sectors += 1;
                l[i].triangles += m.triangle_count();
            }
        }
        l
    }

    /// Restore every cold sector a queued input may touch (before fusion sees it); false
    /// when some could not be restored.
    fn restore_for_input(&mut self, input: &Input, r: &mut TickReport) -> bool {
        if self.cold.is_empty() {
            return true;
        }
        let need: Vec<SectorKey> = match input {
            Input::Depth(f) => {
                let fr = CameraView {
                    camera_id: f.camera_id,
                    intrinsics: f.intrinsics,
                    pose: f.world_from_camera,
                    far_m: self.far_m(),
                }
                .frustum();
                self.cold.keys().copied().filter(|&k| fr.intersects(&self.sector_box(k))).collect()
            }
            Input::Points { cloud, .. } => {
                let margin = self.config.fusion.truncation_m(&self.config.map) + 2.0 * self.config.map.voxel_size_m;
                let mut b = Aabb { min: cloud.origin, max: cloud.origin };
                for p in &cloud.points {
                    b.min = b.min.min(*p);
                    b.max = b.max.max(*p);
                }
                let b = b.expanded(margin);
                self.cold.keys().copied().filter(|&k| b.intersects(&self.sector_box(k))).collect()
            }
        };
        let mut need = need;
        need.sort_unstable();
        let mut all = true;
        for k in need {
            let mut res = self.restore(k);
            if let Err(e) = &res {
                if self.config.fail_over_to_cpu && e.is_device_fault() {
                    r.errors.push(e.to_string());
                    self.fail_over(&e.to_string(), r);
                    res = self.restore(k);
                }
            }
            if let Err(e) = res {
                r.errors.push(e.to_string());
                all &= !self.cold.contains_key(&k);
            } else {
                r.restored += 1;
            }
        }
        all
    }

    /// Bring a cold sector back into the backend, bit-exact (CRC-verified).
    fn restore(&mut self, key: SectorKey) -> Result<()> {
        let Some(cold) = self.cold.remove(&key) else { return Ok(()) };
        let blob: Arc<Vec<u8>> = match &cold.tier {
            ColdTier::Ram(b) => {
                self.cold_ram_bytes -= b.len();
                b.clone()
            }
            ColdTier::Disk { .. } => {
                let store = self.store.as_ref().ok_or_else(|| EngineError::Store("no store open".into()))?;
                match store.get(key) {
                    Ok(Some(b)) => Arc::new(b),
                    Ok(None) => {
                        return Err(EngineError::Store(format!("sector {:?} missing from the store", key.0.to_array())))
                    }
                    Err(e) => {
                        self.cold.insert(key, cold);
                        return Err(e);
                    }
                }
            }
        };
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
            if let ColdTier::Ram(b) = &cold.tier {
                self.cold_ram_bytes += b.len();
            }
            self.cold.insert(key, cold);
            return Err(e.into());
        }
        if self.config.gpu_mirror_every_ticks > 0 && self.backend.device_resident() {
            // The blob is the sector's exact content now: it is its mirror copy too.
            self.unmirror(key);
            self.mirror_bytes += blob.len();
            self.mirror.insert(key, MirrorEntry { version: self.backend.sector_version(key), blob: blob.clone() });
        }
        if matches!(cold.tier, ColdTier::Disk { .. }) {
            if let Some(s) = &self.store {
                s.remove(key)?;
            }
        }
        self.sectors.insert(key, SectorState { revision: cold.revision, ..Default::default() });
        self.pending.entry(key).or_insert(self.tick);
        self.totals.restored += 1;
        self.totals.restored_verified += 1;
        Ok(())
    }

    /// Forget a sector's engine state (pending meshing, its mesh) and, when it had a mesh,
    /// tell consumers with a `Removed` event. Returns the state it had.
    fn withdraw_sector(&mut self, key: SectorKey, evicted: bool) -> SectorState {
        self.pending.remove(&key);
        let st = self.sectors.remove(&key).unwrap_or_default();
        self.mesh_bytes -= st.mesh_bytes;
        if st.mesh.is_some() {
            self.events.push(MeshEvent {
                kind: MeshEventKind::Removed,
                key,
                version: st.revision + 1,
                map_version: st.map_version,
                lod: st.lod,
                bounds: self.sector_box(key),
                triangles: 0,
                mesh: None,
                evicted,
            });
        }
        st
    }

    /// Move a resident sector to the RAM tier (and its mesh out of the engine).
    fn evict(&mut self, key: SectorKey) -> bool {
        if self.fusing.as_ref().is_some_and(|f| f.pinned.contains(&key)) {
            // The frame in progress still writes it.
            return false;
        }
        let data = match self.backend.read_sector(key) {
            Ok(Some(d)) => d,
            Ok(None) => return false,
            Err(e) => {
                self.deferred_errors.push(format!("evicting sector {:?}: {e}", key.0.to_array()));
                return false;
            }
        };
        let blob = codec::encode(&data);
        let crc = codec::stored_crc(&blob).unwrap_or_default();
        self.backend.remove_sector(key);
        self.unmirror(key);
        let st = self.withdraw_sector(key, true);
        let revision = st.revision + st.mesh.is_some() as u64;
        self.cold_ram_bytes += blob.len();
        self.cold.insert(
            key,
            ColdSector {
                tier: ColdTier::Ram(Arc::new(blob)),
                crc,
                revision,
                since_tick: self.tick,
                raw_bytes: data.voxel_bytes(),
            },
        );
        self.totals.evicted += 1;
        true
    }

    fn store(&mut self) -> Result<&SectorStore> {
        if self.store.is_none() {
            let s = match &self.config.store_path {
                Some(p) => SectorStore::open(p, false)?,
                None => SectorStore::temporary()?,
            };
            self.store = Some(s);
        }
        self.store.as_ref().ok_or_else(|| EngineError::Store("store unavailable".into()))
    }

    /// Spill RAM-tier sectors to disk, oldest first, until the RAM tier holds at most
    /// `limit` bytes.
    fn spill_to(&mut self, limit: usize, r: &mut TickReport) {
        if self.cold_ram_bytes <= limit {
            return;
        }
        let mut ram: Vec<(u64, SectorKey)> = self
            .cold
            .iter()
            .filter(|(_, c)| matches!(c.tier, ColdTier::Ram(_)))
            .map(|(k, c)| (c.since_tick, *k))
            .collect();
        ram.sort_unstable();
        for (_, k) in ram {
            if self.cold_ram_bytes <= limit {
                break;
            }
            let blob = match self.cold.get(&k).map(|c| &c.tier) {
                Some(ColdTier::Ram(b)) => b.clone(),
                _ => continue,
            };
            let res = self.store().and_then(|s| s.put(k, blob.as_ref().clone()));
            match res {
                Ok(()) => {
                    self.cold_ram_bytes -= blob.len();
                    if let Some(c) = self.cold.get_mut(&k) {
                        c.tier = ColdTier::Disk { bytes: blob.len() };
                    }
                    r.spilled += 1;
                    self.totals.spilled += 1;
                }
                Err(e) => {
                    r.errors.push(e.to_string());
                    break;
                }
            }
        }
    }

    /// Memory by kind.
    pub fn memory(&self) -> EngineMemory {
        let b = self.backend.memory();
        let pending = self.store.as_ref().map_or(0, |s| s.pending_bytes());
        let disk = self.cold.values().filter(|c| matches!(c.tier, ColdTier::Disk { .. })).count();
        let disk_bytes: usize =
            self.cold.values().map(|c| if let ColdTier::Disk { bytes } = c.tier { bytes } else { 0 }).sum();
        EngineMemory {
            backend_host_bytes: b.host_bytes,
            live_voxel_bytes: b.live_voxel_bytes,
            device_bytes: b.device_bytes,
            mesh_bytes: self.mesh_bytes,
            cold_ram_bytes: self.cold_ram_bytes,
            disk_bytes,
            store_pending_bytes: pending,
            queue_bytes: self.queue_bytes,
            mirror_bytes: self.mirror_bytes,
            accounted_ram_bytes: self.accounted_ram(),
            resident_sectors: self.backend.sector_keys().len(),
            ram_tier_sectors: self.cold.len() - disk,
            disk_tier_sectors: disk,
        }
    }

    /// RAM the budget is enforced on (cheap: no sorting).
    fn accounted_ram(&self) -> usize {
        let b = self.backend.memory();
        let pending = self.store.as_ref().map_or(0, |s| s.pending_bytes());
        b.live_voxel_bytes
            + b.overhead_bytes
            + self.mesh_bytes
            + self.cold_ram_bytes
            + self.mirror_bytes
            + pending
            + self.queue_bytes
    }

    /// Evict sectors, farthest from every camera first, while accounted RAM exceeds the
    /// budget. Sectors in some camera's view are never evicted for the budget.
    fn enforce_ram_budget(&mut self, r: &mut TickReport) {
        let budget = self.config.ram_budget_bytes;
        if self.backend.memory().device_live_bytes > self.config.gpu_budget_bytes {
            self.enforce_gpu_budget(r);
        }
        if self.accounted_ram() <= budget {
            return;
        }
        // First push the RAM tier to disk.
        let over = self.accounted_ram() - budget;
        self.spill_to(self.cold_ram_bytes.saturating_sub(over), r);
        if self.accounted_ram() <= budget {
            return;
        }
        // Then evict resident sectors, down to 90 % of the budget so this does not run
        // every tick.
        let target = budget / 10 * 9;
        let anchors = self.anchors();
        let frusta: Vec<_> = self.cameras.values().map(|c| c.frustum()).collect();
        let mut cand: Vec<(f32, SectorKey)> = self
            .backend
            .sector_keys()
            .into_iter()
            .filter_map(|k| {
                let b = self.sector_box(k);
                if frusta.iter().any(|f| f.intersects(&b)) {
                    None
                } else {
                    Some((Self::nearest_anchor_m(&anchors, &b), k))
                }
            })
            .collect();
        cand.sort_unstable_by(|a, b| b.0.total_cmp(&a.0).then(a.1.cmp(&b.1)));
        for (_, k) in cand {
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
                let excess = now - target;
                self.spill_to(self.cold_ram_bytes.saturating_sub(excess), r);
            }
        }
        r.over_ram_budget |= self.accounted_ram() > budget;
    }

    /// Evict sectors (farthest first, never one in view) while the backend's live device
    /// bytes exceed the GPU budget, down to 90 % of it.
    fn enforce_gpu_budget(&mut self, r: &mut TickReport) {
        let target = self.config.gpu_budget_bytes / 10 * 9;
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
        for (_, k) in cand {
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

    /// Priority of a dirty sector.
    fn priority(&self, key: SectorKey, since: u64, anchors: &[Vec3], frusta: &[crate::view::Frustum]) -> Priority {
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
            self.pending.iter().map(|(&k, &since)| self.priority(k, since, &anchors, &frusta)).collect();
        v.sort_unstable();
        v
    }

    fn mesh_under_budget(&mut self, t0: &Instant, usable: f64, r: &mut TickReport) {
        if self.pending.is_empty() {
            return;
        }
        // Dirty sectors without bricks (emptied ones, or neighbours a border change
        // touched) cost nothing: settle them first, outside the budget.
        let empty: Vec<MeshJob> = {
            let mut v: Vec<SectorKey> =
                self.pending.keys().copied().filter(|&k| self.backend.sector_bricks(k) == 0).collect();
            v.sort_unstable();
            v.into_iter().map(|k| self.job(k)).collect()
        };
        if !empty.is_empty() {
            for j in &empty {
                self.pending.remove(&j.key);
            }
            match self.backend.mesh_sectors(&empty) {
                Ok(meshed) => {
                    for m in meshed {
                        if self.sectors.get(&m.key).is_some_and(|s| s.mesh.is_some()) {
                            self.publish(m.key, m.lod, m.map_version, m.mesh);
                        }
                    }
                }
                Err(e) => {
                    r.errors.push(format!("meshing: {e}"));
                    for j in &empty {
                        self.pending.insert(j.key, self.tick);
                    }
                }
            }
        }
        let threads = rayon::current_num_threads().max(1);
        let order = self.ordered_pending();
        // Time is charged as the larger of what was measured and what was predicted, so
        // an optimistic model cannot overrun the budget and a pessimistic one stays
        // deterministic (counts depend on predictions, not on the clock).
        let start_ms = t0.elapsed().as_secs_f64() * 1e3;
        let mut predicted_ms = 0.0;
        let mut cursor = 0;
        let mut skipped = std::collections::BTreeSet::new();
        while cursor < order.len() {
            let spent = (t0.elapsed().as_secs_f64() * 1e3).max(start_ms + predicted_ms);
            let left = usable - spent;
            if left <= 0.0 {
                break;
            }
            // Greedy batch: in priority order, take what fits the time left.
            let mut batch: Vec<(SectorKey, u8, usize)> = Vec::new();
            let mut bricks_sum = 0usize;
            let mut bricks_max = 0usize;
            let mut i = cursor;
            let mut scanned_after_miss = 0;
            while i < order.len() && batch.len() < 2 * threads {
                let k = order[i].key;
                i += 1;
                if !self.pending.contains_key(&k) {
                    continue;
                }
                let nb = self.backend.sector_bricks(k);
                let pred = self.cost.predict_batch(bricks_sum + nb, bricks_max.max(nb), threads);
                if pred <= left {
                    batch.push((k, 0, nb));
                    bricks_sum += nb;
                    bricks_max = bricks_max.max(nb);
                    skipped.remove(&k);
                } else {
                    skipped.insert(k);
                    scanned_after_miss += 1;
                    if scanned_after_miss > 32 {
                        break;
                    }
                }
            }
            if batch.is_empty() {
                break;
            }
            // Advance the cursor past the leading sectors that are now taken.
            while cursor < order.len() && !self.pending.contains_key(&order[cursor].key) {
                cursor += 1;
            }
            let pred = self.cost.predict_batch(bricks_sum, bricks_max, threads);
            let tb = Instant::now();
            let keys: Vec<MeshJob> = batch.iter().map(|&(k, _, _)| self.job(k)).collect();
            for j in &keys {
                self.pending.remove(&j.key);
            }
            let meshed = match self.backend.mesh_sectors(&keys) {
                Ok(m) => m,
                Err(e) => {
                    r.errors.push(format!("meshing: {e}"));
                    for j in &keys {
                        self.pending.insert(j.key, self.tick);
                    }
                    if self.config.fail_over_to_cpu && e.is_device_fault() {
                        // The next tick meshes on the CPU.
                        self.fail_over(&e.to_string(), r);
                    }
                    break;
                }
            };
            let sector_ms: f64 = meshed.iter().map(|m| m.mesh_ms).sum();
            let meshed = self.run_passes(meshed);
            let ms = tb.elapsed().as_secs_f64() * 1e3;
            r.predicted_mesh_ms += pred;
            predicted_ms += pred;
            r.sectors_meshed += meshed.len();
            r.bricks_meshed += bricks_sum;
            for m in meshed {
                r.triangles_meshed += m.mesh.triangle_count();
                let lvl = (m.lod as usize).min(2);
                r.lod[lvl].mesh_ms += if sector_ms > 0.0 {
                    ms * m.mesh_ms / sector_ms
                } else if bricks_sum > 0 {
                    ms * self.backend.sector_bricks(m.key) as f64 / bricks_sum as f64
                } else {
                    0.0
                };
                r.lod[lvl].meshed += 1;
                r.lod[lvl].triangles_meshed += m.mesh.triangle_count();
                self.publish(m.key, m.lod, m.map_version, m.mesh);
            }
            // Learn from everything the batch cost, publishing included.
            self.cost.observe(tb.elapsed().as_secs_f64() * 1e3, bricks_sum, bricks_max, threads);
            self.totals.sectors_meshed += keys.len() as u64;
            // Re-mark sectors fusion dirtied again meanwhile (none: fusion is done).
            if cursor >= order.len() {
                break;
            }
            if i >= order.len() && cursor < order.len() && batch.len() < 2 * threads {
                // Everything that could fit was taken; the rest did not fit.
                let left = usable - (t0.elapsed().as_secs_f64() * 1e3).max(start_ms + predicted_ms);
                let any_fits = order[cursor..].iter().any(|p| {
                    self.pending.contains_key(&p.key)
                        && self.cost.predict_batch(
                            self.backend.sector_bricks(p.key),
                            self.backend.sector_bricks(p.key),
                            threads,
                        ) <= left
                });
                if !any_fits {
                    break;
                }
            }
        }
        r.sectors_skipped = skipped.iter().filter(|k| self.pending.contains_key(k)).count();
    }

    fn run_passes(&self, meshed: Vec<crate::backend::MeshedSector>) -> Vec<crate::backend::MeshedSector> {
        if self.passes.is_empty() {
            return meshed;
        }
        let map = self.config.map;
        let passes = &self.passes;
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
                m
            })
            .collect()
    }

    /// Store a new sector mesh and emit its event.
    fn publish(&mut self, key: SectorKey, lod: u8, map_version: u64, mesh: Mesh) {
        let bounds = self.sector_box(key);
        let st = self.sectors.entry(key).or_default();
        let had = st.mesh.is_some();
        self.mesh_bytes -= st.mesh_bytes;
        if mesh.indices.is_empty() {
            st.mesh_bytes = 0;
            st.map_version = map_version;
            if had {
                st.revision += 1;
                st.mesh = None;
                self.events.push(MeshEvent {
                    kind: MeshEventKind::Removed,
                    key,
                    version: st.revision,
                    map_version,
                    lod,
                    bounds,
                    triangles: 0,
                    mesh: None,
                    evicted: false,
                });
            }
            return;
        }
        st.revision += 1;
        st.lod = lod;
        st.map_version = map_version;
        st.mesh_bytes = mesh.bytes();
        self.mesh_bytes += st.mesh_bytes;
        let triangles = mesh.triangle_count();
        let mesh = Arc::new(mesh);
        st.mesh = Some(mesh.clone());
        self.events.push(MeshEvent {
            kind: if had { MeshEventKind::Updated } else { MeshEventKind::Added },
            key,
            version: st.revision,
            map_version,
            lod,
            bounds,
            triangles,
            mesh: Some(mesh),
            evicted: false,
        });
    }

    /// Evict sectors beyond the active range (plus hysteresis) of every camera and
    /// restore cold sectors inside it, nearest first, within the time left.
    fn range_residency(&mut self, t0: &Instant, usable: f64, r: &mut TickReport) {
        let anchors = self.anchors();
        if anchors.is_empty() {
            return;
        }
        let out_m = self.config.active_range_m + self.config.range_hysteresis_m;
        let max_moves = self.config.max_residency_moves_per_tick;
        let time_left = |t0: &Instant| usable - t0.elapsed().as_secs_f64() * 1e3;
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
        if self.cold.is_empty() {
            return;
        }
        let mut near: Vec<(f32, SectorKey)> = self
            .cold
            .keys()
            .map(|&k| (Self::nearest_anchor_m(&anchors, &self.sector_box(k)), k))
            .filter(|(d, _)| *d <= self.config.active_range_m)
            .collect();
        near.sort_unstable_by(|a, b| a.0.total_cmp(&b.0).then(a.1.cmp(&b.1)));
        let mut restores = 0;
        for (_, k) in near {
            if moves >= max_moves || (restores > 0 && time_left(t0) <= 1.0) {
                break;
            }
            let raw = self.cold.get(&k).map_or(0, |c| c.raw_bytes);
            if self.accounted_ram() + raw > self.config.ram_budget_bytes / 10 * 9 {
                break;
            }
            match self.restore(k) {
                Ok(()) => {
                    r.restored += 1;
                    moves += 1;
                    restores += 1;
                }
                Err(e) => r.errors.push(e.to_string()),
            }
        }
    }

    /// Visible sector meshes for a view, frustum-culled, nearest first.
    pub fn draw_list(&self, view: &CameraView) -> Vec<DrawItem> {
        let f = view.frustum();
        let mut v: Vec<DrawItem> = self
            .sectors
            .iter()
            .filter_map(|(&key, st)| {
                let mesh = st.mesh.as_ref()?;
                let b = self.sector_box(key);
                f.intersects(&b).then(|| DrawItem {
                    key,
                    lod: st.lod,
                    version: st.revision,
                    distance_m: b.distance(view.position()),
                    mesh: mesh.clone(),
                })
            })
            .collect();
        v.sort_by(|a, b| a.distance_m.total_cmp(&b.distance_m).then(a.key.cmp(&b.key)));
        v
    }

    /// Current mesh of a sector.
    pub fn sector_mesh(&self, key: SectorKey) -> Option<Arc<Mesh>> {
        self.sectors.get(&key).and_then(|s| s.mesh.clone())
    }

    /// Keys of sectors that currently have a mesh, sorted.
    pub fn meshed_sectors(&self) -> Vec<SectorKey> {
        let mut v: Vec<SectorKey> = self.sectors.iter().filter(|(_, s)| s.mesh.is_some()).map(|(k, _)| *k).collect();
        v.sort_unstable();
        v
    }

    /// All current sector meshes merged (sector order; border vertices duplicated).
    pub fn merged_mesh(&self) -> Mesh {
        let mut out = Mesh::default();
        for k in self.meshed_sectors() {
            if let Some(m) = self.sectors.get(&k).and_then(|s| s.mesh.as_ref()) {
                out.append(m);
            }
        }
        out
    }

    /// Sectors currently evicted (RAM tier or disk), sorted.
    pub fn cold_sectors(&self) -> Vec<SectorKey> {
        let mut v: Vec<SectorKey> = self.cold.keys().copied().collect();
        v.sort_unstable();
        v
    }

    /// Sectors resident in the backend, sorted.
    pub fn resident_sectors(&self) -> Vec<SectorKey> {
        self.backend.sector_keys()
    }

    /// Voxels of any sector, wherever it lives (decoded and CRC-checked when cold).
    pub fn sector_voxels(&self, key: SectorKey) -> Result<Option<SectorVoxels>> {
        if let Some(d) = self.backend.read_sector(key)? {
            return Ok(Some(d));
        }
        let Some(c) = self.cold.get(&key) else { return Ok(None) };
        Ok(Some(codec::decode(&self.cold_blob(key, c)?)?))
    }

    fn cold_blob(&self, key: SectorKey, c: &ColdSector) -> Result<Arc<Vec<u8>>> {
        match &c.tier {
            ColdTier::Ram(b) => Ok(b.clone()),
            ColdTier::Disk { .. } => {
                let s = self.store.as_ref().ok_or_else(|| EngineError::Store("no store open".into()))?;
                s.get(key)?
                    .map(Arc::new)
                    .ok_or_else(|| EngineError::Store(format!("sector {:?} missing from the store", key.0.to_array())))
            }
        }
    }

    /// Every sector (resident and cold), sorted.
    pub fn all_sectors(&self) -> Vec<SectorKey> {
        let mut v = self.backend.sector_keys();
        v.extend(self.cold.keys().copied());
        v.sort_unstable();
        v.dedup();
        v
    }

    /// Order-independent digest of the whole map's content (brick keys and voxel
    /// words) across all tiers: equal digests mean bit-identical maps.
    pub fn content_digest(&self) -> Result<u64> {
        let mut h: u64 = 0xcbf2_9ce4_8422_2325;
        let mut mix = |x: u64| {
            h ^= x;
            h = h.wrapping_mul(0x0100_0000_01b3);
        };
        for k in self.all_sectors() {
            let Some(d) = self.sector_voxels(k)? else { continue };
            for (i, b) in d.bricks.iter().enumerate() {
                mix(b.packed());
                for &w in &d.voxels[i * 512..(i + 1) * 512] {
                    mix(w as u64);
                }
            }
        }
        Ok(h)
    }

    /// Evict a sector now (tools and tests); false when it is not resident.
    pub fn evict_sector(&mut self, key: SectorKey) -> bool {
        self.finish_fusion();
        self.evict(key)
    }

    /// Restore a cold sector now (tools and tests).
    pub fn restore_sector(&mut self, key: SectorKey) -> Result<bool> {
        if !self.cold.contains_key(&key) {
            return Ok(false);
        }
        self.restore(key)?;
        Ok(true)
    }

    /// Restore every cold sector regardless of range and budget (tools and tests).
    pub fn restore_all_for_tests(&mut self) {
        for k in self.cold_sectors() {
            let _ = self.restore(k);
        }
    }

    /// Move every RAM-tier sector to disk and wait for the store (tools and tests).
    pub fn spill_all(&mut self) -> Result<usize> {
        self.finish_fusion();
        let mut r = TickReport::default();
        self.spill_to(0, &mut r);
        if let Some(s) = &self.store {
            s.flush()?;
        }
        match r.errors.into_iter().next() {
            Some(e) => Err(EngineError::Store(e)),
            None => Ok(r.spilled),
        }
    }

    // --- persistence hooks (see `persist`) ---

    pub(crate) fn encoded_sectors(&self) -> Result<Vec<EncodedSector>> {
        let mut out = Vec::new();
        for k in self.all_sectors() {
            if let Some(d) = self.backend.read_sector(k)? {
                let rev = self.sectors.get(&k).map_or(0, |s| s.revision);
                out.push((k, rev, Arc::new(codec::encode(&d))));
            } else if let Some(c) = self.cold.get(&k) {
                out.push((k, c.revision, self.cold_blob(k, c)?));
            }
        }
        Ok(out)
    }

    pub(crate) fn insert_cold(&mut self, key: SectorKey, revision: u64, blob: Vec<u8>) -> Result<()> {
        let crc = codec::stored_crc(&blob).ok_or_else(|| EngineError::Format {
            what: format!("sector {:?}", key.0.to_array()),
            reason: "bad blob header".into(),
        })?;
        let data = codec::decode(&blob)?;
        let n = self.config.map.sector_bricks;
        let fail = |reason: String| EngineError::Format { what: format!("sector {:?}", key.0.to_array()), reason };
        if self.cold.contains_key(&key) || self.backend.sector_bricks(key) != 0 {
            return Err(fail("the sector appears twice".into()));
        }
        if let Some(b) = data.bricks.iter().find(|b| b.sector(n) != key) {
            return Err(fail(format!("brick {:?} lies outside the sector", b.0.to_array())));
        }
        if data.bricks.windows(2).any(|w| w[0] >= w[1]) {
            return Err(fail("brick keys are not sorted and unique".into()));
        }
        let raw_bytes = data.voxel_bytes();
        self.cold_ram_bytes += blob.len();
        self.cold.insert(
            key,
            ColdSector { tier: ColdTier::Ram(Arc::new(blob)), crc, revision, since_tick: self.tick, raw_bytes },
        );
        if self.cold_ram_bytes > self.config.ram_cache_bytes {
            let mut r = TickReport::default();
            self.spill_to(self.config.ram_cache_bytes, &mut r);
            if let Some(e) = r.errors.into_iter().next() {
                return Err(EngineError::Store(e));
            }
        }
        Ok(())
    }

    pub(crate) fn frames_fused(&self) -> u64 {
        self.totals.frames_fused
    }
    pub(crate) fn set_frames_fused(&mut self, n: u64) {
        self.totals.frames_fused = n;
    }
}

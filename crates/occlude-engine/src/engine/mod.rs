//! The engine: parts it owns, and `tick(budget)` that runs them in order.
//!
//! - [`queue`]: the bounded input queue and the fusion pacer (learned costs, slicing);
//!   the fusion stage that drives them is in [`fuse`].
//! - [`mesh_table`]: sector meshes, revisions, dirty sectors and mesh events; the
//!   meshing stage (priority order under the budget, post-mesh passes) is in [`meshing`].
//! - [`tiers`]: the cold tiers (compressed RAM tier, disk store) and the GPU host
//!   mirror; moving sectors between them and the backend is in [`residency`], moving to
//!   the CPU backend after a device fault in [`failover`].
//! - [`lod_state`]: the level each sector is meshed at.
//! - [`telemetry`]: tick durations in a bounded ring; [`report`]: what a tick returns.

mod failover;
mod fuse;
mod lod_state;
mod mesh_table;
mod meshing;
mod queue;
mod report;
mod residency;
mod telemetry;
mod tiers;

pub use report::{DrawItem, EngineMemory, EngineTotals, LodStats, TickError, TickReport, TickStage};
pub use telemetry::TICK_HISTORY;

use crate::backend::{CpuBackend, FusionBackend, SectorVoxels};
use crate::codec;
use crate::config::EngineConfig;
use crate::error::{EngineError, Result};
use crate::events::MeshEvent;
use crate::passes::PostMeshPass;
use crate::scheduler::CostModel;
use crate::view::{Aabb, CameraView};
use glam::Vec3;
use lod_state::LodState;
use mesh_table::MeshTable;
use occlude_core::keys::SectorKey;
use occlude_core::stats::Percentiles;
use occlude_core::{DepthFrame, Mesh, PointCloud};
use queue::{FusionPacer, Input, InputQueue};
use std::collections::BTreeMap;
use std::sync::Arc;
use std::time::Instant;
use telemetry::Telemetry;
use tiers::{ColdTiers, HostMirror};

/// A sector ready for a map file: key, mesh revision, encoded blob.
pub(crate) type EncodedSector = (SectorKey, u64, Arc<Vec<u8>>);

/// Milliseconds since `t`.
fn ms_since(t: &Instant) -> f64 {
    t.elapsed().as_secs_f64() * 1e3
}

/// The real-time reconstruction engine.
#[derive(Debug)]
pub struct Engine {
    config: EngineConfig,
    backend: Box<dyn FusionBackend>,
    passes: Vec<Box<dyn PostMeshPass>>,
    /// Latest pose of every camera (frames and render-only views).
    cameras: BTreeMap<u32, CameraView>,
    /// Origin of every point sensor.
    sensors: BTreeMap<u32, Vec3>,
    queue: InputQueue,
    pacer: FusionPacer,
    meshes: MeshTable,
    cost: CostModel,
    lod: LodState,
    tiers: ColdTiers,
    mirror: HostMirror,
    telemetry: Telemetry,
    tick: u64,
    totals: EngineTotals,
    /// Backend fallback reason, when a GPU engine was asked for and the CPU one runs.
    fallback_reason: Option<String>,
    /// Errors from places without a report at hand, for the next report.
    deferred_errors: Vec<TickError>,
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
            pacer: FusionPacer::new(config.cost_ewma_alpha),
            meshes: MeshTable::new(config.map),
            tiers: ColdTiers::new(config.store_path.clone()),
            config,
            backend,
            passes: Vec::new(),
            cameras: BTreeMap::new(),
            sensors: BTreeMap::new(),
            queue: InputQueue::default(),
            lod: LodState::default(),
            mirror: HostMirror::default(),
            telemetry: Telemetry::default(),
            tick: 0,
            totals: EngineTotals::default(),
            fallback_reason: None,
            deferred_errors: Vec::new(),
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

    /// An engine over the CPU backend.
    pub fn cpu(config: EngineConfig) -> Result<Self> {
        let backend = CpuBackend::new(config.map, config.fusion)?;
        Self::new(config, Box::new(backend))
    }

    /// Why a GPU engine runs on the CPU backend (`None`: it does not, or none was asked).
    pub fn fallback_reason(&self) -> Option<&str> {
        self.fallback_reason.as_deref()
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
    /// Percentiles of the durations of the last [`TICK_HISTORY`] ticks, ms (`count`:
    /// how many ticks they cover).
    pub fn tick_percentiles(&self) -> Percentiles {
        self.telemetry.tick_percentiles()
    }
    /// The cameras the engine tracks (latest pose per id).
    pub fn cameras(&self) -> impl Iterator<Item = &CameraView> {
        self.cameras.values()
    }
    /// Frames waiting for the next tick.
    pub fn queued(&self) -> usize {
        self.queue.len()
    }
    /// Level of detail a sector is (or will be) meshed at.
    pub fn sector_lod(&self, key: SectorKey) -> u8 {
        self.lod.level(key)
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

    fn enqueue(&mut self, input: Input) {
        let dropped = self.queue.push(input, self.config.back_pressure);
        self.totals.frames_dropped += dropped as u64;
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

    /// Take the mesh events produced so far (oldest first).
    pub fn drain_events(&mut self) -> Vec<MeshEvent> {
        self.meshes.drain_events()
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

    /// Whether an error should move the engine to the CPU backend.
    fn should_fail_over(&self, e: &EngineError) -> bool {
        self.config.fail_over_to_cpu && e.is_device_fault()
    }

    fn stage_error(&self, stage: TickStage, e: impl Into<EngineError>) -> TickError {
        let e = e.into();
        TickError::Stage { stage, device_fault: e.is_device_fault(), error: Arc::new(e) }
    }

    /// Testing hook: make the backend simulate a device fault (see
    /// [`crate::InjectedFault`]); false where the backend has no such hook.
    #[doc(hidden)]
    pub fn inject_fault(&mut self, fault: crate::InjectedFault) -> bool {
        self.backend.inject_fault(fault)
    }

    /// One frame of engine work under `budget_ms` (use `f64::INFINITY` to do all work).
    ///
    /// Order: restore what queued frames will touch, fuse queued frames (time-sliced by
    /// default, see [`EngineConfig::slice_fusion`]), enforce the RAM budget, re-mesh dirty
    /// sectors by priority while the predicted cost fits the time left, then use leftover
    /// time to evict out-of-range sectors and bring back cold sectors the cameras
    /// approach, and finally take the host-mirror point of a GPU backend.
    pub fn tick(&mut self, budget_ms: f64) -> TickReport {
        let t0 = Instant::now();
        self.tick += 1;
        let mut r =
            TickReport { tick: self.tick, budget_ms, frames_dropped: self.queue.take_dropped(), ..Default::default() };
        let events_before = self.meshes.events_len();
        let usable = if budget_ms.is_finite() { budget_ms * (1.0 - self.config.budget_margin) } else { f64::INFINITY };

        // 1. Fusion (restoring the cold sectors each frame touches first).
        let tf = Instant::now();
        let residency_in_fusion = self.fuse_queued(&t0, usable, &mut r);
        r.fuse_ms = ms_since(&tf) - residency_in_fusion;
        r.residency_ms += residency_in_fusion;
        r.frame_in_progress = self.pacer.fusing.is_some();
        r.frames_queued = self.queue.len();
        self.mark_backend_dirty();
        self.update_lods();

        // 2. Hard RAM budget.
        let tb = Instant::now();
        self.enforce_ram_budget(&mut r);
        r.residency_ms += ms_since(&tb);

        // 3. Meshing under the budget.
        let tm = Instant::now();
        self.mesh_under_budget(&t0, usable, &mut r);
        r.mesh_ms = ms_since(&tm);

        // 4. Leftover time: range-based residency. Meshes and restores added memory:
        // the budget holds at the end of every tick.
        let tres = Instant::now();
        self.range_residency(&t0, usable, &mut r);
        self.enforce_ram_budget(&mut r);
        r.residency_ms += ms_since(&tres);

        // 5. Host mirror of a GPU backend's sectors (bounds what a device loss loses).
        let tmi = Instant::now();
        self.mirror_point(&mut r);
        r.mirror_ms = ms_since(&tmi);

        r.sectors_deferred = self.meshes.pending_len();
        r.mesh_ms_per_brick = self.cost.ms_per_brick();
        r.memory = self.memory();
        r.lod = self.meshes.lod_stats(r.lod);
        r.events = self.meshes.events_len() - events_before;
        r.errors.append(&mut self.deferred_errors);
        r.total_ms = ms_since(&t0);
        self.telemetry.record_tick(r.total_ms);
        r
    }

    /// Sectors the backend changed become dirty in the mesh table.
    fn mark_backend_dirty(&mut self) {
        for k in self.backend.dirty_sectors() {
            self.meshes.mark_dirty(k, self.tick);
        }
    }

    /// Re-pick levels of detail and queue the sectors whose mesh depends on a change.
    fn update_lods(&mut self) {
        let Some(cfg) = self.config.lod else { return };
        let anchors = self.anchors();
        let keys = self.backend.sector_keys();
        let map = self.config.map;
        let remesh = self.lod.update(&cfg, &keys, |k| {
            (!anchors.is_empty()).then(|| Self::nearest_anchor_m(&anchors, &Aabb::of_sector(k, &map)))
        });
        for k in remesh {
            self.meshes.mark_dirty(k, self.tick);
        }
    }

    /// Visible sector meshes for a view, frustum-culled, nearest first.
    pub fn draw_list(&self, view: &CameraView) -> Vec<DrawItem> {
        self.meshes.draw_list(view)
    }

    /// Current mesh of a sector.
    pub fn sector_mesh(&self, key: SectorKey) -> Option<Arc<Mesh>> {
        self.meshes.mesh(key)
    }

    /// Keys of sectors that currently have a mesh, sorted.
    pub fn meshed_sectors(&self) -> Vec<SectorKey> {
        self.meshes.meshed_keys()
    }

    /// All current sector meshes merged (sector order; border vertices duplicated).
    pub fn merged_mesh(&self) -> Mesh {
        self.meshes.merged()
    }

    /// Sectors currently evicted (RAM tier or disk), sorted.
    pub fn cold_sectors(&self) -> Vec<SectorKey> {
        self.tiers.sorted_keys()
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
        match self.tiers.blob(key)? {
            Some(b) => Ok(Some(codec::decode(&b)?)),
            None => Ok(None),
        }
    }

    /// Every sector (resident and cold), sorted.
    pub fn all_sectors(&self) -> Vec<SectorKey> {
        let mut v = self.backend.sector_keys();
        v.extend(self.tiers.keys());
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

    // --- persistence hooks (see `persist`) ---

    pub(crate) fn encoded_sectors(&self) -> Result<Vec<EncodedSector>> {
        let mut out = Vec::new();
        for k in self.all_sectors() {
            if let Some(d) = self.backend.read_sector(k)? {
                out.push((k, self.meshes.revision(k), Arc::new(codec::encode(&d))));
            } else if let (Some(c), Some(blob)) = (self.tiers.get(k), self.tiers.blob(k)?) {
                out.push((k, c.revision, blob));
            }
        }
        Ok(out)
    }

    pub(crate) fn frames_fused(&self) -> u64 {
        self.totals.frames_fused
    }
    pub(crate) fn set_frames_fused(&mut self, n: u64) {
        self.totals.frames_fused = n;
    }
}

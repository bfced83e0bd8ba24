//! The backend seam: everything a front end (the engine, the synchronous
//! [`crate::Reconstruction`] that the CLI, Python and C use) needs from a map
//! implementation, kept small so a GPU backend is a matter of implementing one trait.
//! Front ends own scheduling, residency, LoD choice, mesh caches and events; a backend
//! owns voxels and kernels. [`CpuBackend`] is the implementation here;
//! `occlude_gpu::GpuBackend` the wgpu one, and `occlude_gpu::open_backend` the one
//! GPU-or-CPU rule.
//!
//! Contract for implementors:
//! - Sector and brick keys, voxel words (see [`crate::voxel`]) and mesh output must
//!   match the CPU backend within the parity tolerances of the GPU crate.
//! - `integrate_*` marks every sector whose mesh reads a changed brick as mesh-dirty and
//!   bumps its version (as `TsdfMap::mark_changed` does); `dirty_sectors` lists them.
//! - `mesh_sectors` meshes exactly the given sectors and clears their mesh-dirty bits.
//! - `read_sector` / `write_sector` move a sector's voxels bit-exactly; `write_sector`
//!   is only called for sectors that hold no bricks, and marks what it wrote changed.
//! - `remove_sector` frees a sector's bricks and forgets its dirty state.
//! - `host_map` is the live map where the voxels are in host memory; a device-resident
//!   backend returns `None` and front ends read sectors back instead.
//! - A device that can no longer be used (lost, out of memory, pool full) is reported as
//!   [`Error::Device`], which tells a front end to move to the CPU backend.

use crate::config::{FusionConfig, MapConfig};
use crate::error::{Error, Result};
use crate::fusion::{IntegrateStats, Integrator};
use crate::keys::{BrickKey, SectorKey};
pub use crate::lod::{MeshJob, MeshedSector};
use crate::map::{Consumer, TsdfMap};
use crate::mesh::Mesh;
pub use crate::persist::SectorVoxels;
use crate::stats::StageTimes;
use crate::types::{DepthView, PointCloud};
use rayon::prelude::*;

/// Memory held by a backend, bytes.
#[derive(Copy, Clone, Debug, Default, PartialEq, Eq, serde::Serialize)]
pub struct BackendMemory {
    /// Host RAM: voxel storage touched (live and free pool slots) plus bookkeeping.
    pub host_bytes: usize,
    /// Of `host_bytes`, the voxels of live bricks held in host memory (none on a
    /// device-resident backend: see `device_voxel_bytes`).
    pub live_voxel_bytes: usize,
    /// Of `host_bytes`, bookkeeping (hash maps, sector index, slot lists).
    pub overhead_bytes: usize,
    /// Device (GPU) memory: every buffer the backend holds.
    pub device_bytes: usize,
    /// Of `device_bytes`, what live data occupies (voxels of live bricks plus sector mesh
    /// buffers in use); the GPU budget is enforced on this figure, since pools keep their
    /// capacity.
    pub device_live_bytes: usize,
    /// Of `device_live_bytes`, the voxels of live bricks (device memory, so never counted
    /// against a RAM budget).
    pub device_voxel_bytes: usize,
}

/// A device fault a backend can be told to simulate (tests of the fail-over path).
#[derive(Copy, Clone, Debug, PartialEq, Eq)]
pub enum InjectedFault {
    /// Adapter loss: every device operation fails from now on, readback included, so
    /// what lived only on the device is gone.
    DeviceLost,
    /// The device is out of memory: fusion and uploads fail, readback still works.
    OutOfMemory,
}

/// A map plus its fusion and meshing kernels. See the module docs for the contract.
pub trait Backend: Send + Sync + std::fmt::Debug {
    /// Short name for reports ("cpu", "gpu").
    fn name(&self) -> &'static str;
    /// Map geometry.
    fn map_config(&self) -> MapConfig;
    /// Fusion parameters.
    fn fusion_config(&self) -> FusionConfig;
    /// Fuse a depth frame (validated here; the map is untouched on error).
    fn integrate_depth(&mut self, frame: DepthView<'_>) -> Result<IntegrateStats>;
    /// Fuse a validated point cloud.
    fn integrate_points(&mut self, cloud: &PointCloud) -> Result<IntegrateStats>;
    /// Start fusing a depth frame in slices (time-sliced ticks). Returns the stats when
    /// the frame is already complete; otherwise [`Self::fuse_pending`] integrates the
    /// rest. A pending frame is finished before the next one starts. The default fuses
    /// the whole frame at once (a backend that cannot slice).
    fn begin_depth(&mut self, frame: DepthView<'_>) -> Result<Option<IntegrateStats>> {
        self.integrate_depth(frame).map(Some)
    }
    /// Integrate up to `max_bricks` (at least one) bricks of the pending frame; the
    /// frame's stats when this completed it, `None` while bricks remain or none is
    /// pending.
    fn fuse_pending(&mut self, max_bricks: usize) -> Result<Option<IntegrateStats>> {
        let _ = max_bricks;
        Ok(None)
    }
    /// Bricks the pending frame has still to integrate.
    fn pending_bricks(&self) -> usize {
        0
    }
    /// Sectors the pending frame still writes: they must not be evicted or removed
    /// until it completes.
    fn pending_sectors(&self) -> Vec<SectorKey> {
        Vec::new()
    }
    /// Sectors whose mesh is out of date, sorted.
    fn dirty_sectors(&self) -> Vec<SectorKey>;
    /// Sectors holding at least one brick, sorted.
    fn sector_keys(&self) -> Vec<SectorKey>;
    /// Bricks in a sector (0 when absent).
    fn sector_bricks(&self, key: SectorKey) -> usize;
    /// Version of a sector (bumped whenever a brick its mesh reads changes).
    fn sector_version(&self, key: SectorKey) -> u64;
    /// Mesh the given sectors at their LoDs (unique keys) and clear their mesh-dirty
    /// bits. Output order follows the input.
    fn mesh_sectors(&mut self, jobs: &[MeshJob]) -> Result<Vec<MeshedSector>>;
    /// Copy out a sector's voxels (`None` when it holds no bricks).
    fn read_sector(&self, key: SectorKey) -> Result<Option<SectorVoxels>>;
    /// Copy out several sectors' voxels (one device round trip on a GPU backend);
    /// output order follows the input. The default reads them one by one.
    fn read_sectors(&self, keys: &[SectorKey]) -> Result<Vec<Option<SectorVoxels>>> {
        keys.iter().map(|&k| self.read_sector(k)).collect()
    }
    /// Whether the voxels live only in device memory that a device loss takes away
    /// (then the engine keeps a host mirror, see `EngineConfig::gpu_mirror_every_ticks`).
    /// Default false (host memory).
    fn device_resident(&self) -> bool {
        false
    }
    /// The live map where the voxels are in host memory (the CPU); `None` on a
    /// device-resident backend, whose voxels are read back with [`Self::read_sectors`].
    fn host_map(&self) -> Option<&TsdfMap> {
        None
    }
    /// The backend's own stage timings beyond what front ends measure (device kernel
    /// times), if it keeps any.
    fn stage_times(&self) -> Option<&StageTimes> {
        None
    }
    /// The device it runs on, for reports (`None` on the CPU).
    fn adapter(&self) -> Option<String> {
        None
    }
    /// Allocate and fill a sector's bricks (the sector must hold none).
    fn write_sector(&mut self, data: &SectorVoxels) -> Result<()>;
    /// Free a sector's bricks; returns whether it held any.
    fn remove_sector(&mut self, key: SectorKey) -> bool;
    /// Memory held.
    fn memory(&self) -> BackendMemory;
    /// Testing hook: make this backend fail as a faulted device would (see
    /// [`InjectedFault`]). Returns false where the backend has no such hook (the CPU).
    fn inject_fault(&mut self, fault: InjectedFault) -> bool {
        let _ = fault;
        false
    }
    /// Hint: the engine keeps live voxel storage below `bytes`; a backend may reserve
    /// address space once so its pool never reallocates (and never holds two copies).
    fn reserve_voxel_bytes(&mut self, bytes: usize) {
        let _ = bytes;
    }
}

/// A replaceable CPU meshing stage: turns the map around one sector into a mesh.
pub trait CpuSectorMesher: Send + Sync + std::fmt::Debug {
    /// Mesh sector `key` at level of detail `lod`, ignoring voxels under `min_weight`.
    fn mesh_sector(&self, map: &TsdfMap, key: SectorKey, lod: u8, min_weight: f32) -> Mesh;
    /// Mesh a job (a sector, its level and its neighbours' levels, for crack-free LoD
    /// borders). The default ignores the neighbours and calls [`Self::mesh_sector`].
    fn mesh_job(&self, map: &TsdfMap, job: &MeshJob, min_weight: f32) -> Mesh {
        self.mesh_sector(map, job.key, job.lod, min_weight)
    }
}

/// The built-in CPU mesher: seamless marching cubes from [`crate::mesh`] at full
/// resolution, and the crack-free LoD mesher of [`crate::lod`] at coarser levels.
#[derive(Copy, Clone, Debug, Default)]
pub struct MarchingCubes;

impl CpuSectorMesher for MarchingCubes {
    fn mesh_sector(&self, map: &TsdfMap, key: SectorKey, lod: u8, min_weight: f32) -> Mesh {
        let mut n = [lod; 27];
        n[13] = lod;
        self.mesh_job(map, &MeshJob { key, lod, neighbours: n }, min_weight)
    }
    fn mesh_job(&self, map: &TsdfMap, job: &MeshJob, min_weight: f32) -> Mesh {
        if job.lod == 0 {
            crate::mesh::mesh_sector(map, job.key, min_weight)
        } else {
            crate::lod::mesh_sector_lod(map, job, min_weight)
        }
    }
}

/// The CPU backend: the core's `TsdfMap` and `Integrator`, meshing through a
/// [`CpuSectorMesher`] in parallel over sectors (rayon).
#[derive(Debug)]
pub struct CpuBackend {
    map: TsdfMap,
    integrator: Integrator,
    mesher: Box<dyn CpuSectorMesher>,
    min_weight: f32,
}

impl CpuBackend {
    /// Empty map with the built-in marching cubes.
    pub fn new(map: MapConfig, fusion: FusionConfig) -> Result<Self> {
        Ok(CpuBackend {
            map: TsdfMap::new(map)?,
            integrator: Integrator::new(fusion)?,
            mesher: Box::new(MarchingCubes),
            min_weight: fusion.min_weight_for_mesh,
        })
    }
    /// Replace the meshing stage.
    pub fn with_mesher(mut self, mesher: Box<dyn CpuSectorMesher>) -> Self {
        self.mesher = mesher;
        self
    }
    /// The map (read-only), for tools and tests.
    pub fn map(&self) -> &TsdfMap {
        &self.map
    }
}

impl Backend for CpuBackend {
    fn name(&self) -> &'static str {
        "cpu"
    }
    fn map_config(&self) -> MapConfig {
        *self.map.config()
    }
    fn fusion_config(&self) -> FusionConfig {
        *self.integrator.config()
    }
    fn integrate_depth(&mut self, frame: DepthView<'_>) -> Result<IntegrateStats> {
        self.integrator.integrate_depth(&mut self.map, frame)
    }
    fn integrate_points(&mut self, cloud: &PointCloud) -> Result<IntegrateStats> {
        self.integrator.integrate_points(&mut self.map, cloud)
    }
    fn begin_depth(&mut self, frame: DepthView<'_>) -> Result<Option<IntegrateStats>> {
        self.integrator.begin_depth(&mut self.map, frame)?;
        // An empty band (every sample beyond range, nothing to carve) is done already.
        Ok(if self.integrator.pending_bricks() == 0 { self.integrator.fuse_pending(&mut self.map, 1) } else { None })
    }
    fn fuse_pending(&mut self, max_bricks: usize) -> Result<Option<IntegrateStats>> {
        Ok(self.integrator.fuse_pending(&mut self.map, max_bricks))
    }
    fn pending_bricks(&self) -> usize {
        self.integrator.pending_bricks()
    }
    fn pending_sectors(&self) -> Vec<SectorKey> {
        let sb = self.map.config().sector_bricks;
        let mut v: Vec<SectorKey> = self.integrator.pending_keys().map(|k| k.sector(sb)).collect();
        v.sort_unstable();
        v.dedup();
        v
    }
    fn dirty_sectors(&self) -> Vec<SectorKey> {
        self.map.dirty(Consumer::Mesh)
    }
    fn sector_keys(&self) -> Vec<SectorKey> {
        self.map.sector_keys()
    }
    fn sector_bricks(&self, key: SectorKey) -> usize {
        self.map.sector(key).map_or(0, |s| s.bricks.len())
    }
    fn sector_version(&self, key: SectorKey) -> u64 {
        self.map.sector(key).map_or(0, |s| s.version)
    }
    fn mesh_sectors(&mut self, jobs: &[MeshJob]) -> Result<Vec<MeshedSector>> {
        // The engine is the only consumer of this map: clear every bit so that empty
        // sector bookkeeping is dropped.
        for j in jobs {
            for c in [Consumer::Mesh, Consumer::Stream, Consumer::Persist] {
                self.map.clear_dirty(j.key, c);
            }
        }
        let map = &self.map;
        let mesher = &*self.mesher;
        let min_w = self.min_weight;
        Ok(jobs
            .par_iter()
            .map(|j| {
                let t = std::time::Instant::now();
                let mesh = mesher.mesh_job(map, j, min_w);
                MeshedSector {
                    key: j.key,
                    lod: j.lod,
                    map_version: map.sector(j.key).map_or(0, |s| s.version),
                    mesh,
                    mesh_ms: t.elapsed().as_secs_f64() * 1e3,
                }
            })
            .collect())
    }
    fn read_sector(&self, key: SectorKey) -> Result<Option<SectorVoxels>> {
        Ok(self.map.sector_voxels(key))
    }
    fn host_map(&self) -> Option<&TsdfMap> {
        Some(&self.map)
    }
    fn write_sector(&mut self, data: &SectorVoxels) -> Result<()> {
        check_sector_data(data, self.map.config().sector_bricks, "cpu", self.sector_bricks(data.key))?;
        self.map.write_sector_voxels(data).map_err(persist_err)
    }
    fn remove_sector(&mut self, key: SectorKey) -> bool {
        let keys: Vec<BrickKey> = self.map.sector_brick_keys(key).collect();
        if keys.is_empty() {
            return false;
        }
        for k in keys {
            self.map.remove(k);
        }
        for c in [Consumer::Mesh, Consumer::Stream, Consumer::Persist] {
            self.map.clear_dirty(key, c);
        }
        true
    }
    fn memory(&self) -> BackendMemory {
        let m = self.map.memory();
        let touched = self.map.touched_voxel_bytes();
        BackendMemory {
            host_bytes: touched + m.overhead_bytes,
            live_voxel_bytes: m.live_voxels_bytes,
            overhead_bytes: m.overhead_bytes,
            device_bytes: 0,
            device_live_bytes: 0,
            device_voxel_bytes: 0,
        }
    }
    fn reserve_voxel_bytes(&mut self, bytes: usize) {
        self.map.reserve_voxel_bytes(bytes);
    }
}

/// Validate a sector to be written (for implementors of [`Backend::write_sector`]): word
/// count, bricks inside the sector, not resident (`resident`: bricks it holds now).
pub fn check_sector_data(
    data: &SectorVoxels,
    sector_bricks: i32,
    backend: &'static str,
    resident: usize,
) -> Result<()> {
    data.check(sector_bricks).map_err(persist_err)?;
    if resident != 0 {
        return Err(Error::Backend {
            backend,
            message: format!("write_sector: sector {:?} is already resident", data.key.0.to_array()),
        });
    }
    Ok(())
}

/// A sector that fails its checks is bad input to the backend.
fn persist_err(e: crate::persist::PersistError) -> Error {
    use crate::persist::PersistError as P;
    match e {
        P::Core(c) => c,
        P::Format { what, reason } => Error::InvalidSector(format!("{what}: {reason}")),
        P::Io { path, source } => Error::Io { path: path.display().to_string(), message: source.to_string() },
    }
}

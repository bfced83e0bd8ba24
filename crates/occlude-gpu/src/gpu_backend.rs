//! The GPU implementation of [`occlude_core::Backend`] over [`GpuReconstruction`], and
//! [`open_backend`], the one GPU-or-CPU rule every front end calls (the engine, the CLI,
//! Python and C, directly or through `occlude_core::Reconstruction::with_backend`).
//!
//! - Fusion and full-resolution meshing run in the WGSL kernels; the map's brick keys,
//!   slots and dirty bits stay on the CPU (the reconstruction's authoritative map).
//! - Meshes are read back per batch (one copy and map) and welded per sector, so the
//!   engine publishes the same indexed meshes as on the CPU backend.
//! - Coarser levels of detail are meshed on the CPU by [`occlude_core::lod`] from a readback of
//!   just the bricks the sector's mesh reads (the sector and a one-brick ring).
//! - Residency: `read_sector` reads a sector's bricks back from the GPU pool,
//!   `write_sector` uploads them into fresh slots, `remove_sector` frees the slots and
//!   the sector's GPU mesh buffers. Both directions are bit-exact.

use crate::device::DeviceConfig;
use crate::{GpuError, GpuReconstruction};
use glam::IVec3;
use occlude_core::backend::{check_sector_data, Backend, BackendMemory, InjectedFault, SectorVoxels};
use occlude_core::keys::{BrickKey, SectorKey, BRICK_VOXELS};
use occlude_core::stats::StageTimes;
use occlude_core::{
    Consumer, CpuBackend, DepthView, Error, FusionConfig, IntegrateStats, MapConfig, Mesh, MeshJob, MeshedSector,
    PointCloud, Result,
};
use rayon::prelude::*;
use std::time::Instant;

fn gpu_err(e: GpuError) -> Error {
    match e {
        GpuError::Core(c) => c,
        // Readback failures come from a lost device; a full pool cannot take more.
        e @ (GpuError::Readback(_) | GpuError::Capacity { .. } | GpuError::Device(_)) => {
            Error::Device { backend: "gpu", message: e.to_string() }
        }
        e => Error::Backend { backend: "gpu", message: e.to_string() },
    }
}

/// The GPU backend.
#[derive(Debug)]
pub struct GpuBackend {
    recon: GpuReconstruction,
    min_weight: f32,
    /// A simulated device fault (tests), checked before each device operation.
    fault: Option<InjectedFault>,
}

impl GpuBackend {
    /// Wrap an open GPU reconstruction.
    pub fn new(recon: GpuReconstruction) -> Self {
        let min_weight = recon.fusion_config().min_weight_for_mesh;
        GpuBackend { recon, min_weight, fault: None }
    }

    /// Fail as the injected fault says: `writes` for operations that allocate or upload
    /// (which out-of-memory stops), any device operation for a lost device.
    fn check_fault(&self, writes: bool) -> Result<()> {
        match self.fault {
            Some(InjectedFault::DeviceLost) => {
                Err(Error::Device { backend: "gpu", message: "device lost (injected)".into() })
            }
            Some(InjectedFault::OutOfMemory) if writes => {
                Err(Error::Device { backend: "gpu", message: "out of device memory (injected)".into() })
            }
            _ => Ok(()),
        }
    }
    /// The reconstruction (adapter info, drawable sector buffers, counters).
    pub fn recon(&self) -> &GpuReconstruction {
        &self.recon
    }

    fn sector_brick_keys(&self, key: SectorKey) -> Vec<BrickKey> {
        let map = &self.recon.map;
        let mut v: Vec<BrickKey> = map.sector_brick_keys(key).collect();
        v.sort_unstable();
        v
    }

    /// Allocated bricks a sector's mesh reads: its own plus a one-brick ring.
    fn apron_bricks(&self, key: SectorKey) -> Vec<BrickKey> {
        let n = self.recon.map.config().sector_bricks;
        let o = key.origin_brick(n).0;
        let mut v = Vec::new();
        for z in -1..=n {
            for y in -1..=n {
                for x in -1..=n {
                    let k = BrickKey(o + IVec3::new(x, y, z));
                    if self.recon.map.slot(k).is_some() {
                        v.push(k);
                    }
                }
            }
        }
        v
    }
}

impl Backend for GpuBackend {
    fn name(&self) -> &'static str {
        "gpu"
    }
    fn map_config(&self) -> MapConfig {
        *self.recon.map.config()
    }
    fn fusion_config(&self) -> FusionConfig {
        *self.recon.fusion_config()
    }
    fn stage_times(&self) -> Option<&StageTimes> {
        Some(&self.recon.times)
    }
    fn adapter(&self) -> Option<String> {
        let i = self.recon.adapter_info();
        Some(format!("{} ({:?}, {:?})", i.name, i.device_type, i.backend))
    }
    fn integrate_depth(&mut self, frame: DepthView<'_>) -> Result<IntegrateStats> {
        self.check_fault(true)?;
        self.recon.integrate(frame).map_err(gpu_err)
    }
    fn integrate_points(&mut self, cloud: &PointCloud) -> Result<IntegrateStats> {
        self.check_fault(true)?;
        self.recon.integrate_points(cloud).map_err(gpu_err)
    }
    fn dirty_sectors(&self) -> Vec<SectorKey> {
        self.recon.map.dirty(Consumer::Mesh)
    }
    fn sector_keys(&self) -> Vec<SectorKey> {
        self.recon.map.sector_keys()
    }
    fn sector_bricks(&self, key: SectorKey) -> usize {
        self.recon.map.sector(key).map_or(0, |s| s.bricks.len())
    }
    fn sector_version(&self, key: SectorKey) -> u64 {
        self.recon.map.sector(key).map_or(0, |s| s.version)
    }
    fn mesh_sectors(&mut self, jobs: &[MeshJob]) -> Result<Vec<MeshedSector>> {
        self.check_fault(true)?;
        let versions: Vec<u64> = jobs.iter().map(|j| self.sector_version(j.key)).collect();
        let full: Vec<SectorKey> = jobs.iter().filter(|j| j.lod == 0).map(|j| j.key).collect();
        let coarse: Vec<&MeshJob> = jobs.iter().filter(|j| j.lod > 0).collect();
        let mut out: rustc_hash::FxHashMap<SectorKey, (Mesh, f64)> = rustc_hash::FxHashMap::default();
        if !full.is_empty() {
            let t = Instant::now();
            self.recon.update_mesh_sectors(&full).map_err(gpu_err)?;
            let meshes = self.recon.sector_meshes_of(&full).map_err(gpu_err)?;
            let mut meshes: Vec<(SectorKey, Mesh)> = meshes.into_par_iter().map(|(k, m)| (k, m.welded())).collect();
            let ms = t.elapsed().as_secs_f64() * 1e3;
            // Batch time split by bricks.
            let total: usize = full.iter().map(|&k| self.sector_bricks(k)).sum::<usize>().max(1);
            for k in &full {
                let share = ms * self.sector_bricks(*k) as f64 / total as f64;
                out.insert(*k, (Mesh::default(), share));
            }
            for (k, m) in meshes.drain(..) {
                if let Some(e) = out.get_mut(&k) {
                    e.0 = m;
                }
            }
        }
        if !coarse.is_empty() {
            let t = Instant::now();
            let mut need: Vec<BrickKey> = coarse.iter().flat_map(|j| self.apron_bricks(j.key)).collect();
            need.sort_unstable();
            need.dedup();
            let host = self.recon.host_map_of(&need).map_err(gpu_err)?;
            let sync_ms = t.elapsed().as_secs_f64() * 1e3 / coarse.len() as f64;
            for j in &coarse {
                // The GPU's full-resolution buffers of this sector are stale now.
                self.recon.release_sector_mesh(j.key);
                self.recon.map.clear_dirty(j.key, Consumer::Mesh);
            }
            let map = &host;
            let min_w = self.min_weight;
            let meshed: Vec<(SectorKey, Mesh, f64)> = coarse
                .par_iter()
                .map(|j| {
                    let t = Instant::now();
                    let m = occlude_core::lod::mesh_sector_lod(map, j, min_w);
                    (j.key, m, t.elapsed().as_secs_f64() * 1e3 + sync_ms)
                })
                .collect();
            for (k, m, ms) in meshed {
                out.insert(k, (m, ms));
            }
        }
        for j in jobs {
            for c in [Consumer::Mesh, Consumer::Stream, Consumer::Persist] {
                self.recon.map.clear_dirty(j.key, c);
            }
        }
        Ok(jobs
            .iter()
            .zip(versions)
            .map(|(j, v)| {
                let (mesh, ms) = out.remove(&j.key).unwrap_or_default();
                MeshedSector { key: j.key, lod: j.lod, map_version: v, mesh, mesh_ms: ms }
            })
            .collect())
    }
    fn read_sector(&self, key: SectorKey) -> Result<Option<SectorVoxels>> {
        let bricks = self.sector_brick_keys(key);
        if bricks.is_empty() {
            return Ok(None);
        }
        self.check_fault(false)?;
        let voxels = self.recon.read_bricks(&bricks).map_err(gpu_err)?;
        debug_assert_eq!(voxels.len(), bricks.len() * BRICK_VOXELS);
        Ok(Some(SectorVoxels { key, bricks, voxels }))
    }
    fn read_sectors(&self, keys: &[SectorKey]) -> Result<Vec<Option<SectorVoxels>>> {
        // One batched copy and map for all of them (the host mirror reads many at once).
        let per: Vec<Vec<BrickKey>> = keys.iter().map(|&k| self.sector_brick_keys(k)).collect();
        let all: Vec<BrickKey> = per.iter().flatten().copied().collect();
        if all.is_empty() {
            return Ok(vec![None; keys.len()]);
        }
        self.check_fault(false)?;
        let voxels = self.recon.read_bricks(&all).map_err(gpu_err)?;
        let mut at = 0;
        Ok(keys
            .iter()
            .zip(per)
            .map(|(&key, bricks)| {
                if bricks.is_empty() {
                    return None;
                }
                let n = bricks.len() * BRICK_VOXELS;
                let v = voxels[at..at + n].to_vec();
                at += n;
                Some(SectorVoxels { key, bricks, voxels: v })
            })
            .collect())
    }
    fn device_resident(&self) -> bool {
        true
    }
    fn write_sector(&mut self, data: &SectorVoxels) -> Result<()> {
        check_sector_data(data, self.recon.map.config().sector_bricks, "gpu", self.sector_bricks(data.key))?;
        self.check_fault(true)?;
        self.recon.write_bricks(&data.bricks, &data.voxels).map_err(gpu_err)
    }
    fn remove_sector(&mut self, key: SectorKey) -> bool {
        let bricks = self.sector_brick_keys(key);
        let removed = self.recon.remove_bricks(&bricks) > 0;
        self.recon.release_sector_mesh(key);
        for c in [Consumer::Mesh, Consumer::Stream, Consumer::Persist] {
            self.recon.map.clear_dirty(key, c);
        }
        removed
    }
    fn inject_fault(&mut self, fault: InjectedFault) -> bool {
        self.fault = Some(fault);
        true
    }
    fn memory(&self) -> BackendMemory {
        let g = self.recon.memory();
        let live = self.recon.map.brick_count() * BRICK_VOXELS * 4;
        // The host holds only the brick index; the voxels are device memory.
        BackendMemory {
            host_bytes: g.cpu.overhead_bytes,
            live_voxel_bytes: 0,
            overhead_bytes: g.cpu.overhead_bytes,
            device_bytes: g.gpu_total_bytes() as usize,
            device_live_bytes: live + g.gpu_mesh_bytes as usize,
            device_voxel_bytes: live,
        }
    }
}

/// Which backend a front end asks [`open_backend`] for.
#[derive(Copy, Clone, Debug, Default, PartialEq, Eq)]
pub enum BackendPreference {
    /// The CPU backend (the oracle).
    #[default]
    Cpu,
    /// The GPU when an adapter can be used, else the CPU with the reason.
    Auto,
    /// The GPU, or an error with the reason it cannot be used.
    Gpu,
}

impl BackendPreference {
    /// "cpu", "auto" or "gpu".
    pub fn name(self) -> &'static str {
        match self {
            BackendPreference::Cpu => "cpu",
            BackendPreference::Auto => "auto",
            BackendPreference::Gpu => "gpu",
        }
    }
}

impl std::str::FromStr for BackendPreference {
    type Err = Error;
    fn from_str(s: &str) -> Result<Self> {
        match s {
            "cpu" => Ok(BackendPreference::Cpu),
            "auto" => Ok(BackendPreference::Auto),
            "gpu" => Ok(BackendPreference::Gpu),
            _ => Err(Error::InvalidConfig(format!("backend must be \"auto\", \"cpu\" or \"gpu\", got {s:?}"))),
        }
    }
}

/// The backend `preference` asks for, for `map` and `fusion` (GPU on `device`): the one
/// GPU-or-CPU rule, which the engine (`Engine::gpu`), the CLI and the Python and C front
/// ends all call. `Auto` opens the GPU backend, or the CPU backend with the reason when no
/// usable adapter exists (no adapter, device creation failed, a config the kernels lack);
/// `Gpu` returns that reason as an error instead. The second value is the reason for a
/// fallback (`None`: none happened). Config errors are returned, never hidden behind a
/// fallback.
pub fn open_backend(
    map: MapConfig,
    fusion: FusionConfig,
    preference: BackendPreference,
    device: &DeviceConfig,
) -> Result<(Box<dyn Backend>, Option<String>)> {
    map.validate()?;
    fusion.validate()?;
    if preference == BackendPreference::Cpu {
        return Ok((Box::new(CpuBackend::new(map, fusion)?), None));
    }
    match GpuReconstruction::new(map, fusion, device) {
        Ok(g) => Ok((Box::new(GpuBackend::new(g)), None)),
        Err(e @ (GpuError::NoAdapter(_) | GpuError::Device(_) | GpuError::Unsupported(_))) => {
            if preference == BackendPreference::Gpu {
                return Err(Error::Backend { backend: "gpu", message: e.to_string() });
            }
            Ok((Box::new(CpuBackend::new(map, fusion)?), Some(e.to_string())))
        }
        Err(e) => Err(gpu_err(e)),
    }
}

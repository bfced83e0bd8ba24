//! One entry point over both backends, with the CPU fallback when no adapter exists.

use crate::device::DeviceConfig;
use crate::recon::GpuReconstruction;
use crate::GpuError;
use occlude_core::stats::StageTimes;
use occlude_core::{
    BrickIndex, FusionConfig, IntegrateStats, MapConfig, MemoryReport, Mesh, MeshUpdate, PointCloud, Reconstruction,
};

/// A reconstruction on the CPU or the GPU.
#[derive(Debug)]
pub enum Backend {
    /// The CPU path (rayon), also the oracle.
    Cpu(Box<Reconstruction>),
    /// The wgpu path.
    Gpu(Box<GpuReconstruction>),
}

impl Backend {
    /// The GPU backend when `prefer_gpu` and an adapter is usable, else the CPU backend.
    /// A fallback prints one line with the reason and returns it as the second value.
    /// Config errors are returned, never hidden behind a fallback.
    pub fn open(
        map: MapConfig,
        fusion: FusionConfig,
        device: &DeviceConfig,
        prefer_gpu: bool,
    ) -> Result<(Backend, Option<String>), GpuError> {
        map.validate()?;
        fusion.validate()?;
        if prefer_gpu {
            match GpuReconstruction::new(map, fusion, device) {
                Ok(g) => return Ok((Backend::Gpu(Box::new(g)), None)),
                Err(e @ (GpuError::NoAdapter(_) | GpuError::Device(_) | GpuError::Unsupported(_))) => {
                    let reason = e.to_string();
                    eprintln!("occlude-gpu: falling back to the CPU backend: {reason}");
                    return Ok((Backend::Cpu(Box::new(Reconstruction::new(map, fusion)?)), Some(reason)));
                }
                Err(e) => return Err(e),
            }
        }
        Ok((Backend::Cpu(Box::new(Reconstruction::new(map, fusion)?)), None))
    }
    /// "cpu" or "gpu".
    pub fn name(&self) -> &'static str {
        match self {
            Backend::Cpu(_) => "cpu",
            Backend::Gpu(_) => "gpu",
        }
    }
    /// Fuse a depth frame.
    pub fn integrate<'f>(&mut self, frame: impl Into<occlude_core::DepthView<'f>>) -> Result<IntegrateStats, GpuError> {
        let frame = frame.into();
        match self {
            Backend::Cpu(r) => Ok(r.integrate(frame)?),
            Backend::Gpu(r) => r.integrate(frame),
        }
    }
    /// Fuse a point cloud.
    pub fn integrate_points(&mut self, cloud: &PointCloud) -> Result<IntegrateStats, GpuError> {
        match self {
            Backend::Cpu(r) => Ok(r.integrate_points(cloud)?),
            Backend::Gpu(r) => r.integrate_points(cloud),
        }
    }
    /// Re-mesh dirty sectors.
    pub fn update_mesh(&mut self) -> Result<MeshUpdate, GpuError> {
        match self {
            Backend::Cpu(r) => Ok(r.update_mesh()),
            Backend::Gpu(r) => r.update_mesh(),
        }
    }
    /// The welded mesh (read back from the GPU on the GPU backend).
    pub fn mesh(&mut self) -> Result<Mesh, GpuError> {
        match self {
            Backend::Cpu(r) => Ok(r.mesh()),
            Backend::Gpu(r) => r.mesh(),
        }
    }
    /// Every sector mesh concatenated in sector order, not welded (border vertices
    /// duplicated; read back from the GPU on the GPU backend).
    pub fn merged_unwelded(&mut self) -> Result<Mesh, GpuError> {
        match self {
            Backend::Cpu(r) => Ok(r.mesher.merged()),
            Backend::Gpu(g) => {
                let mut m = Mesh::default();
                for (_, s) in g.sector_meshes()? {
                    m.append(&s);
                }
                Ok(m)
            }
        }
    }
    /// The brick index (keys, slots, sectors); the voxels are in the map (CPU) or on the
    /// GPU (`GpuReconstruction::read_map` reads them back).
    pub fn map(&self) -> &BrickIndex {
        match self {
            Backend::Cpu(r) => r.map.index(),
            Backend::Gpu(r) => r.index(),
        }
    }
    /// Per-stage timings.
    pub fn times(&self) -> &StageTimes {
        match self {
            Backend::Cpu(r) => &r.times,
            Backend::Gpu(r) => &r.times,
        }
    }
    /// Frames (or clouds) integrated.
    pub fn frames(&self) -> usize {
        match self {
            Backend::Cpu(r) => r.frames,
            Backend::Gpu(r) => r.frames,
        }
    }
    /// Invalid samples skipped so far.
    pub fn invalid_samples(&self) -> usize {
        match self {
            Backend::Cpu(r) => r.invalid_samples,
            Backend::Gpu(r) => r.invalid_samples,
        }
    }
    /// The fusion config.
    pub fn fusion_config(&self) -> &FusionConfig {
        match self {
            Backend::Cpu(r) => r.integrator.config(),
            Backend::Gpu(r) => r.fusion_config(),
        }
    }
    /// Host memory by kind, and the GPU's total bytes on the GPU backend. On the GPU
    /// backend the voxel and mesh figures are the GPU buffers (that is where they live).
    pub fn memory(&self) -> (MemoryReport, Option<u64>) {
        match self {
            Backend::Cpu(r) => (r.memory(), None),
            Backend::Gpu(r) => {
                let m = r.memory();
                let live = r.map.brick_count() * occlude_core::keys::BRICK_VOXELS * 4;
                let report = MemoryReport {
                    voxels_bytes: m.gpu_voxels_bytes as usize,
                    live_voxels_bytes: live,
                    mesh_bytes: m.gpu_mesh_bytes as usize,
                    overhead_bytes: m.cpu.overhead_bytes + m.gpu_tables_bytes as usize,
                };
                (report, Some(m.gpu_total_bytes()))
            }
        }
    }
    /// The adapter, on the GPU backend.
    pub fn adapter(&self) -> Option<String> {
        match self {
            Backend::Cpu(_) => None,
            Backend::Gpu(r) => {
                let i = r.adapter_info();
                Some(format!("{} ({:?}, {:?})", i.name, i.device_type, i.backend))
            }
        }
    }
}

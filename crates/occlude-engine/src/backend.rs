//! The backend seam lives in the core (`occlude_core::backend`): the trait, its CPU
//! implementation and the types they exchange. The engine keeps its historical names.

pub use occlude_core::backend::{
    check_sector_data, Backend as FusionBackend, BackendMemory, CpuBackend, CpuSectorMesher, InjectedFault,
    MarchingCubes, MeshJob, MeshedSector, SectorVoxels,
};

/// The GPU backend for `config` on `device`, or the CPU backend with the reason when no
/// usable adapter exists: the engine config is validated, then the one GPU-or-CPU rule,
/// [`occlude_gpu::open_backend`], decides.
pub fn open_backend(
    config: &crate::EngineConfig,
    device: &occlude_gpu::DeviceConfig,
) -> crate::Result<(Box<dyn FusionBackend>, Option<String>)> {
    config.validate()?;
    Ok(occlude_gpu::open_backend(config.map, config.fusion, occlude_gpu::BackendPreference::Auto, device)?)
}

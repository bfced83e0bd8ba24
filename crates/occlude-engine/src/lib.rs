//! Occlude engine: the real-time facade over a reconstruction backend.
//!
//! - [`Engine`]: `submit` frames from any number of cameras into a bounded queue
//!   ([`BackPressure`]), `tick(budget_ms)` to fuse, re-mesh by priority under the
//!   budget, and move sectors between tiers; `drain_events` for [`MeshEvent`]s.
//! - [`FusionBackend`] (`occlude_core::Backend`): the small trait a backend implements
//!   ([`CpuBackend`] in the core, [`GpuBackend`] in `occlude-gpu`).
//! - Residency: sectors beyond the active range of every camera, or beyond the RAM
//!   budget, are encoded ([`codec`]), kept compressed in RAM and spilled to a redb
//!   file ([`store`]); they come back bit-exact (CRC-verified) before fusion touches them.
//! - [`Engine::save`] / [`Engine::load`]: versioned, checksummed, atomic map files.
//! - [`PostMeshPass`]: user stages after meshing ([`passes::QuantizeSimplify`] ships).
//!
//! - Backends: [`Engine::cpu`], or [`Engine::gpu`] ([`GpuBackend`], wgpu) which falls
//!   back to the CPU backend with the reason when no adapter can be used.
//! - Level of detail (`occlude_core::lod`, re-exported as [`lod`]; opt-in through `EngineConfig::lod`): three levels (cells
//!   of 1, 2 and 4 voxels) meshed from a downsampled TSDF pyramid, crack-free across
//!   level borders, chosen by camera distance with hysteresis.

pub mod backend;
pub mod colliders;
/// The sector codec lives in the core (map files are written below the engine).
pub use occlude_core::persist::codec;
pub mod config;
pub mod engine;
pub mod error;
pub mod events;
/// Level of detail lives in the core (a pure map → mesh algorithm, like level 0).
pub use occlude_core::lod;
pub mod passes;
pub mod persist;
pub mod scheduler;
pub mod store;
pub mod view;

pub use backend::open_backend;
pub use backend::{
    BackendMemory, CpuBackend, CpuSectorMesher, FusionBackend, InjectedFault, MarchingCubes, MeshJob, MeshedSector,
    SectorVoxels,
};
pub use colliders::ColliderConfig;
pub use config::{BackPressure, EngineConfig};
pub use engine::{
    DrawItem, Engine, EngineMemory, EngineTotals, LodStats, TickError, TickReport, TickStage, TICK_HISTORY,
};
pub use error::{EngineError, Result};
pub use events::{MeshEvent, MeshEventKind};
pub use lod::{LodConfig, Pyramid};
pub use occlude_gpu::DeviceConfig;
pub use occlude_gpu::GpuBackend;
pub use passes::{PassContext, PostMeshPass, QuantizeSimplify};
pub use persist::{MapFileHeader, SaveReport, FORMAT_VERSION};
pub use scheduler::{CostModel, Priority};
pub use view::{Aabb, CameraView, Frustum};

/// Peak resident set size of this process (VmHWM from /proc/self/status), bytes;
/// `None` where unavailable.
pub fn peak_rss_bytes() -> Option<u64> {
    let s = std::fs::read_to_string("/proc/self/status").ok()?;
    let line = s.lines().find(|l| l.starts_with("VmHWM:"))?;
    let kb: u64 = line.split_whitespace().nth(1)?.parse().ok()?;
    Some(kb * 1024)
}

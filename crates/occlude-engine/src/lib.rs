//! Occlude engine: the real-time facade over a reconstruction backend.
//!
//! - [`Engine`]: `submit` frames from any number of cameras into a bounded queue
//!   ([`BackPressure`]), `tick(budget_ms)` to fuse, re-mesh by priority under the
//!   budget, and move sectors between tiers; `drain_events` for [`MeshEvent`]s.
//! - [`FusionBackend`]: the small trait a backend implements ([`CpuBackend`] here; a
//!   GPU backend implements the same trait).
//! - Residency: sectors beyond the active range of every camera, or beyond the RAM
//!   budget, are encoded ([`codec`]), kept compressed in RAM and spilled to a redb
//!   file ([`store`]); they come back bit-exact (CRC-verified) before fusion touches them.
//! - [`Engine::save`] / [`Engine::load`]: versioned, checksummed, atomic map files.
//! - [`PostMeshPass`]: user stages after meshing ([`passes::QuantizeSimplify`] ships).
//!
//! Level of detail: the engine meshes every sector at full resolution (LoD 0); the
//! event and report fields for LoD are in place, the downsampled pyramid is not yet.

pub mod backend;
pub mod codec;
pub mod config;
pub mod engine;
pub mod error;
pub mod events;
pub mod passes;
pub mod persist;
pub mod scheduler;
pub mod store;
pub mod view;

pub use backend::{
    BackendMemory, CpuBackend, CpuSectorMesher, FusionBackend, MarchingCubes, MeshedSector, SectorVoxels,
};
pub use config::{BackPressure, EngineConfig};
pub use engine::{DrawItem, Engine, EngineMemory, EngineTotals, LodStats, TickReport};
pub use error::{EngineError, Result};
pub use events::{MeshEvent, MeshEventKind};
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

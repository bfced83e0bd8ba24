//! Occlude GPU backend on wgpu: TSDF fusion (depth frames and point clouds) and
//! marching-cubes meshing as WGSL compute kernels, with the voxels and the meshes kept on
//! the GPU. A CPU [`occlude_core::BrickIndex`] (no voxels) stays authoritative for brick keys and slots
//! (allocation runs on the CPU with the core's band logic); the GPU holds the voxel words
//! in one storage buffer at the same slot indices. Sector meshes are written by the GPU
//! into pooled buffers and can be drawn from them directly; a readback API serves export.
//!
//! Every kernel mirrors the CPU oracle's arithmetic, so parity tests can be tight (see
//! `tests/parity.rs`). On machines without a GPU, lavapipe (Mesa's Vulkan CPU driver)
//! runs the same shaders; without any adapter [`open_backend`] falls back to the CPU.

mod buffers;
mod counters;
pub mod device;
mod gpu_backend;
pub mod layout;
mod pool;
mod recon;
pub mod shaders;

pub use counters::GpuCounters;
pub use device::{open_device, Capabilities, DeviceConfig, GpuContext, Tier, ADAPTER_ENV};
pub use gpu_backend::{open_backend, BackendPreference, GpuBackend};
pub use layout::GpuVertex;
pub use pool::MeshBufferConfig;
pub use recon::{GpuMemoryReport, GpuReconstruction, GpuStats};

/// Errors of the GPU backend.
#[derive(Debug, thiserror::Error)]
pub enum GpuError {
    /// No adapter could be used; the message says what was found and why it was rejected.
    #[error("no GPU adapter: {0}")]
    NoAdapter(String),
    /// The adapter refused to open a device.
    #[error("GPU device request failed: {0}")]
    Device(String),
    /// Input or configuration rejected by the core (the map is unchanged).
    #[error(transparent)]
    Core(#[from] occlude_core::Error),
    /// The brick pool outgrew what one storage binding can hold on this device.
    #[error("GPU brick pool full: {needed} slots needed, the device binding limit allows {limit}")]
    Capacity {
        /// Slots required.
        needed: u64,
        /// Slots the device allows.
        limit: u64,
    },
    /// Mapping or waiting for a buffer failed.
    #[error("GPU readback failed: {0}")]
    Readback(String),
    /// A configuration the GPU kernels do not implement yet (the CPU backend does).
    #[error("not supported on the GPU backend yet: {0}")]
    Unsupported(String),
}

//! Occlude AR occlusion renderer.
//!
//! Per view (each eye of a stereo rig, or any list of pinhole cameras) the renderer
//! 1. draws the visible sector meshes of the live reconstruction into a depth-only
//!    *occluder pre-pass* (one draw per sector, straight from the vertex/index buffers),
//! 2. draws the holograms (primitives and glTF models) with their own depth,
//! 3. depth-tests every hologram pixel against the occluder depth — or, in *hybrid*
//!    mode, against the live depth frame wherever it disagrees with the mesh (fast
//!    movers, hands) — and composites for an optical see-through display (hidden or
//!    empty pixels black, i.e. transparent) or a video see-through display (holograms
//!    over the camera colour image).
//!
//! Two backends produce the same [`ViewOutput`]: [`GpuRenderer`] (wgpu, runs headless on
//! lavapipe) and [`CpuRenderer`] (an edge-function z-buffer rasteriser at the same pixel
//! centres, rayon over row bands), which is the fallback without an adapter and the oracle
//! in tests. [`metrics`] measures occlusion correctness against ground-truth depth.
//!
//! Conventions: OpenCV pinhole cameras (x right, y down, z forward, pixel centres at
//! integer coordinates), `world_from_camera` poses, z-depth in metres.

pub mod camera;
pub mod cpu;
pub mod demo;
pub mod gpu;
pub mod hologram;
pub mod image;
pub mod metrics;
pub mod raster;
pub mod view;

pub use camera::{Camera, Projection};
pub use cpu::CpuRenderer;
pub use demo::{room_holograms, write_composites};
pub use gpu::{ExternalOccluder, GpuRenderer};
pub use hologram::Hologram;
pub use metrics::{EdgeStats, OcclusionMetrics};
pub use view::{
    composite_pixel, DebugView, Occluder, RenderSettings, SeeThrough, ViewInput, ViewOutput, MASK_HIDDEN, MASK_NONE,
    MASK_VISIBLE,
};

/// Errors of the renderer.
#[derive(Debug, thiserror::Error)]
pub enum RenderError {
    /// Input that cannot be rendered (wrong buffer size, bad intrinsics, ...).
    #[error("invalid render input: {0}")]
    Input(String),
    /// No adapter or device could be opened.
    #[error("GPU unavailable: {0}")]
    Gpu(#[from] occlude_gpu::GpuError),
    /// A wgpu operation failed (validation, mapping, ...).
    #[error("wgpu: {0}")]
    Wgpu(String),
    /// A glTF binary could not be read.
    #[error("glTF {path}: {why}")]
    Gltf {
        /// The file.
        path: String,
        /// What was wrong.
        why: String,
    },
    /// File I/O.
    #[error("{path}: {source}")]
    Io {
        /// The file.
        path: String,
        /// The cause.
        source: std::io::Error,
    },
    /// PNG encoding.
    #[error("png: {0}")]
    Png(String),
    /// Core validation error (intrinsics, poses).
    #[error(transparent)]
    Core(#[from] occlude_core::Error),
}

/// Result with [`RenderError`].
pub type Result<T> = std::result::Result<T, RenderError>;

/// A renderer with either backend behind one entry point.
#[derive(Debug)]
pub enum Renderer {
    /// CPU rasteriser.
    Cpu(CpuRenderer),
    /// wgpu.
    Gpu(Box<GpuRenderer>),
}

impl Renderer {
    /// Open the GPU renderer when `want_gpu`, falling back to the CPU renderer (and saying
    /// so on stderr) when no adapter can be opened. Returns the renderer and, on fallback,
    /// why.
    pub fn open(want_gpu: bool) -> (Renderer, Option<String>) {
        if !want_gpu {
            return (Renderer::Cpu(CpuRenderer::new()), None);
        }
        match GpuRenderer::open(&occlude_gpu::DeviceConfig::default()) {
            Ok(g) => (Renderer::Gpu(Box::new(g)), None),
            Err(e) => {
                eprintln!("occlude-render: GPU unavailable ({e}); using the CPU renderer");
                (Renderer::Cpu(CpuRenderer::new()), Some(e.to_string()))
            }
        }
    }
    /// Backend name ("cpu" or "gpu: adapter").
    pub fn name(&self) -> String {
        match self {
            Renderer::Cpu(_) => "cpu".into(),
            Renderer::Gpu(g) => format!("gpu: {}", g.adapter_name()),
        }
    }
    /// Replace the occluder meshes.
    pub fn set_occluders(&mut self, occluders: &[Occluder]) {
        match self {
            Renderer::Cpu(c) => c.set_occluders(occluders),
            Renderer::Gpu(g) => g.set_occluders(occluders),
        }
    }
    /// Replace the holograms.
    pub fn set_holograms(&mut self, holograms: &[Hologram]) {
        match self {
            Renderer::Cpu(c) => c.set_holograms(holograms),
            Renderer::Gpu(g) => g.set_holograms(holograms),
        }
    }
    /// Render views.
    pub fn render(&mut self, views: &[ViewInput<'_>], settings: &RenderSettings) -> Result<Vec<ViewOutput>> {
        match self {
            Renderer::Cpu(c) => c.render(views, settings),
            Renderer::Gpu(g) => g.render(views, settings),
        }
    }
}

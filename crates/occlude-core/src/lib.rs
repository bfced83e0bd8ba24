//! Occlude core: the data model of the reconstruction engine (types, config, the sparse
//! brick map), CPU TSDF fusion and seamless marching-cubes meshing, mesh export and
//! timing statistics. The CPU path here is also the oracle the GPU backend is tested
//! against.
//!
//! ```
//! use occlude_core::{DepthData, DepthFrame, FusionConfig, Intrinsics, MapConfig, Pose, Reconstruction};
//! use glam::Vec3;
//!
//! // A camera 1 m in front of a flat wall, looking at it (OpenCV frame: z forward).
//! let k = Intrinsics { width: 64, height: 48, fx: 50.0, fy: 50.0, cx: 31.5, cy: 23.5 };
//! let pose = Pose::look_at(Vec3::new(0.0, 0.0, -1.0), Vec3::ZERO, Vec3::Y);
//! let frame = DepthFrame {
//!     intrinsics: k,
//!     depth: DepthData::F32(vec![1.0; k.pixels()]), // z-depth in metres
//!     world_from_camera: pose,
//!     timestamp_s: 0.0,
//!     camera_id: 0,
//! };
//! let mut recon = Reconstruction::new(MapConfig::with_voxel_size(0.02), FusionConfig::default())?;
//! recon.integrate(&frame)?;
//! recon.update_mesh()?;
//! let mesh = recon.mesh();
//! assert!(mesh.triangle_count() > 0);
//! // Every vertex lies on the wall plane z = 0.
//! assert!(mesh.positions.iter().all(|p| p.z.abs() < 0.002));
//! occlude_core::export::save(&mesh, &std::env::temp_dir().join("wall.ply"))?;
//! # Ok::<(), occlude_core::Error>(())
//! ```

pub mod atomic;
pub mod backend;
pub mod colour;
pub mod config;
pub mod error;
pub mod export;
pub mod fusion;
pub mod keys;
pub mod lod;
pub mod map;
pub mod mc_tables;
pub mod mesh;
pub mod persist;
pub mod pipeline;
pub mod pose_check;
pub mod query;
pub mod stats;
pub mod types;
pub mod voxel;

pub use backend::{Backend, BackendMemory, CpuBackend, CpuSectorMesher, InjectedFault, MarchingCubes};
pub use colour::{ColourCamera, ColourImage, ColourLayer, ColourView};
pub use config::{DynamicConfig, FusionConfig, MapConfig, Weighting};
pub use error::{Error, Result};
pub use fusion::{IntegrateStats, Integrator};
pub use keys::{BrickKey, SectorKey, VoxelIndex};
pub use lod::{LodConfig, MeshJob, MeshedSector};
pub use map::{BrickIndex, Consumer, MapMemory, TsdfMap};
pub use mesh::{mesh_all, Mesh, MeshUpdate};
pub use pipeline::{MemoryReport, Reconstruction, SaveReport, SectorMeshes};
pub use pose_check::{PoseConventionCheck, PoseVerdict};
pub use query::{DistanceSample, MapQuery, QueryError, RayHit};
pub use types::{DepthData, DepthFrame, DepthSamples, DepthView, Intrinsics, PixelCentre, PointCloud, Pose};

//! Occlude core: the data model of the reconstruction engine (types, config, the sparse
//! brick map), CPU TSDF fusion and seamless marching-cubes meshing, mesh export and
//! timing statistics. The CPU path here is also the oracle the GPU backend is tested
//! against.

pub mod config;
pub mod error;
pub mod export;
pub mod fusion;
pub mod keys;
pub mod map;
pub mod mc_tables;
pub mod mesh;
pub mod pipeline;
pub mod stats;
pub mod types;
pub mod voxel;

pub use config::{FusionConfig, MapConfig, Weighting};
pub use error::{Error, Result};
pub use fusion::{IntegrateStats, Integrator};
pub use keys::{BrickKey, SectorKey, VoxelIndex};
pub use map::{Consumer, MapMemory, TsdfMap};
pub use mesh::{Mesh, MeshUpdate, Mesher};
pub use pipeline::{MemoryReport, Reconstruction};
pub use types::{DepthData, DepthFrame, Intrinsics, PointCloud, Pose};

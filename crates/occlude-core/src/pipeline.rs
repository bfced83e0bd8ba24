//! The CPU reconstruction pipeline in one value: map + integrator + mesher, with
//! per-stage timings. The engine crate builds scheduling and residency on top of it.

use crate::config::{FusionConfig, MapConfig};
use crate::error::Result;
use crate::fusion::{IntegrateStats, Integrator};
use crate::map::{MapMemory, TsdfMap};
use crate::mesh::{Mesh, MeshUpdate, Mesher};
use crate::stats::StageTimes;
use crate::types::PointCloud;

/// Bytes held by a reconstruction, by kind.
#[derive(Copy, Clone, Debug, Default, PartialEq, Eq, serde::Serialize)]
pub struct MemoryReport {
    /// Voxel storage (pool capacity).
    pub voxels_bytes: usize,
    /// Voxel storage of live bricks.
    pub live_voxels_bytes: usize,
    /// Sector mesh buffers.
    pub mesh_bytes: usize,
    /// Hash map, sector index and lists.
    pub overhead_bytes: usize,
}

/// Map, fusion and meshing together.
#[derive(Debug)]
pub struct Reconstruction {
    /// The TSDF map.
    pub map: TsdfMap,
    /// Fusion state.
    pub integrator: Integrator,
    /// Per-sector meshes.
    pub mesher: Mesher,
    /// Stage timings: `fusion` (= `fusion.allocate` + `fusion.integrate`), `meshing`
    /// (incremental update of dirty sectors).
    pub times: StageTimes,
    /// Frames (or clouds) integrated.
    pub frames: usize,
    /// Invalid pixels skipped so far.
    pub invalid_samples: usize,
}

impl Reconstruction {
    /// Empty reconstruction; validates both configs.
    pub fn new(map: MapConfig, fusion: FusionConfig) -> Result<Self> {
        Ok(Reconstruction {
            map: TsdfMap::new(map)?,
            mesher: Mesher::new(fusion.min_weight_for_mesh),
            integrator: Integrator::new(fusion)?,
            times: StageTimes::default(),
            frames: 0,
            invalid_samples: 0,
        })
    }
    /// Fuse a depth frame (the map is untouched on error).
    pub fn integrate<'f>(&mut self, frame: impl Into<crate::types::DepthView<'f>>) -> Result<IntegrateStats> {
        let s = self.integrator.integrate_depth(&mut self.map, frame)?;
        self.record(&s);
        Ok(s)
    }
    /// Fuse a point cloud (the map is untouched on error).
    pub fn integrate_points(&mut self, cloud: &PointCloud) -> Result<IntegrateStats> {
        let s = self.integrator.integrate_points(&mut self.map, cloud)?;
        self.record(&s);
        Ok(s)
    }
    fn record(&mut self, s: &IntegrateStats) {
        self.times.record("fusion", s.allocate_ms + s.integrate_ms);
        self.times.record("fusion.allocate", s.allocate_ms);
        self.times.record("fusion.integrate", s.integrate_ms);
        self.frames += 1;
        self.invalid_samples += s.invalid;
    }
    /// Re-mesh dirty sectors.
    pub fn update_mesh(&mut self) -> MeshUpdate {
        let up = self.mesher.update(&mut self.map);
        self.times.record("meshing", up.ms);
        up
    }
    /// The whole mesh, welded across sector borders.
    pub fn mesh(&self) -> Mesh {
        self.mesher.merged().welded()
    }
    /// Memory by kind.
    pub fn memory(&self) -> MemoryReport {
        let MapMemory { voxels_bytes, live_voxels_bytes, overhead_bytes } = self.map.memory();
        MemoryReport { voxels_bytes, live_voxels_bytes, mesh_bytes: self.mesher.bytes(), overhead_bytes }
    }
}

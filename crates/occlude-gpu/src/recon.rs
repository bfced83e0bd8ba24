//! `GpuReconstruction`: a CPU brick index for keys and slots, the GPU for voxels and meshes.
//! Split by concern: GPU resources and their upkeep (`resources`), fusion (`fusion`),
//! meshing (`meshing`), sector and voxel IO for export and residency (`residency`), GPU
//! timestamps and stage timings (`timing`).

mod fusion;
mod meshing;
mod neighbours;
mod residency;
mod resources;
mod timing;

use crate::buffers::Growable;
use crate::device::{open_device, DeviceConfig, GpuContext};
use crate::pool::{MeshBufferConfig, MeshEntry, MeshPool, TRIANGLE_BYTES};
use crate::{GpuCounters, GpuError};
use neighbours::NeighbourTable;
use occlude_core::keys::BRICK_VOXELS;
use occlude_core::stats::StageTimes;
use occlude_core::{BrickIndex, BrickKey, FusionConfig, Integrator, MapConfig, MemoryReport, SectorKey};
use resources::{BindGroups, Buffers, Pipelines, Scratch};
use rustc_hash::FxHashMap;
use timing::Timestamps;

const NO_SLOT: u32 = u32::MAX;
const INITIAL_SLOTS: u64 = 1024;
const SLOT_BYTES: u64 = (BRICK_VOXELS * 4) as u64;
const NEIGHBOURS: usize = 27;
/// Words per brick of the meshing kernels' brick data (see mesh.wgsl).
const BRICK_WORDS: u64 = 68;

/// Bytes held, by kind, CPU and GPU. GPU figures are exact: sums of the sizes of the
/// buffers this reconstruction holds.
#[derive(Copy, Clone, Debug, Default, PartialEq, Eq)]
pub struct GpuMemoryReport {
    /// CPU side: the brick index's bookkeeping (no voxels: they live on the GPU only).
    pub cpu: MemoryReport,
    /// GPU voxel pool (capacity × 2 KiB).
    pub gpu_voxels_bytes: u64,
    /// GPU slot-key and neighbour tables plus marching-cubes tables.
    pub gpu_tables_bytes: u64,
    /// GPU mesh arena ranges held by sectors.
    pub gpu_mesh_bytes: u64,
    /// The rest of the GPU mesh arena: free ranges and space not yet carved.
    pub gpu_mesh_pooled_bytes: u64,
    /// Upload, scratch, uniform, readback and query buffers.
    pub gpu_staging_bytes: u64,
}

impl GpuMemoryReport {
    /// All GPU bytes.
    pub fn gpu_total_bytes(&self) -> u64 {
        self.gpu_voxels_bytes
            + self.gpu_tables_bytes
            + self.gpu_mesh_bytes
            + self.gpu_mesh_pooled_bytes
            + self.gpu_staging_bytes
    }
}

/// Counters of what the GPU path did (growth, overflow, pooling).
#[derive(Copy, Clone, Debug, Default, PartialEq, Eq)]
pub struct GpuStats {
    /// Sectors whose emit overflowed their buffer and were re-emitted into a larger one.
    pub overflows: u64,
    /// Sectors moved to a larger class because their previous mesh filled > 80 %.
    pub grows: u64,
    /// Mesh arena ranges carved (new).
    pub mesh_buffers_created: u64,
    /// Mesh arena ranges reused from a free list.
    pub mesh_buffers_reused: u64,
    /// Times the voxel pool grew (×2, copied on the GPU).
    pub pool_grows: u64,
    /// Batched count readbacks (one per mesh update with dirty sectors).
    pub count_readbacks: u64,
}

#[derive(Debug)]
struct SectorMesh {
    entry: MeshEntry,
    tris: u32,
    version: u64,
}

/// TSDF fusion and meshing on the GPU, mirroring [`occlude_core::Reconstruction`].
#[derive(Debug)]
pub struct GpuReconstruction {
    /// The authoritative brick index: keys, slots, sector versions and dirty bits. No host
    /// voxels; [`Self::read_map`] and [`Self::host_map_of`] read them back.
    pub(crate) map: BrickIndex,
    integrator: Integrator,
    fusion: FusionConfig,
    /// Stage timings: `fusion` (= `fusion.allocate` + `fusion.integrate`, wall time incl.
    /// upload and GPU completion), `meshing` (wall), `meshing.readback`, and with the
    /// timestamp tier `fusion.gpu` and `meshing.gpu` (GPU timestamp queries).
    pub times: StageTimes,
    /// Frames (or clouds) integrated.
    pub frames: usize,
    /// Invalid samples skipped so far.
    pub invalid_samples: usize,
    /// Mesh buffer growth policy.
    pub mesh_buffers: MeshBufferConfig,
    ctx: GpuContext,
    pipes: Pipelines,
    bufs: Buffers,
    groups: Option<BindGroups>,
    ts: Option<Timestamps>,
    /// Key each GPU slot currently holds data for (to find fresh and reused slots).
    gpu_keys: Vec<Option<BrickKey>>,
    /// The GPU neighbour table's mirror, kept as bricks come and go.
    nbrs: NeighbourTable,
    sectors: FxHashMap<SectorKey, SectorMesh>,
    pool: MeshPool,
    stats: GpuStats,
    scratch: Scratch,
    /// Change windows (moving objects), per slot: last frame (of `frame_index`) of the
    /// window a triggered brick opened over its 3×3×3 brick neighbourhood; the CPU
    /// integrator's `change_until`, kept here because the GPU path only runs its
    /// allocation.
    change_until: Vec<u32>,
    /// Dynamic frames integrated (wrapping), as the CPU integrator counts them.
    frame_index: u32,
    /// Counters at the last [`Self::take_counters`].
    counters_taken: GpuCounters,
}

impl GpuReconstruction {
    /// Open a device per `device` and build an empty reconstruction; validates both configs.
    pub fn new(map: MapConfig, fusion: FusionConfig, device: &DeviceConfig) -> Result<Self, GpuError> {
        let ctx = open_device(device)?;
        Self::with_context(ctx, map, fusion)
    }

    /// Build on an already opened device.
    pub fn with_context(ctx: GpuContext, map: MapConfig, fusion: FusionConfig) -> Result<Self, GpuError> {
        let map = BrickIndex::new(map)?;
        let integrator = Integrator::new(fusion)?;
        let pipes = Pipelines::new(&ctx.device);
        let bufs = Buffers::new(&ctx);
        let ts = Timestamps::new(&ctx);
        Ok(GpuReconstruction {
            map,
            integrator,
            fusion,
            times: StageTimes::default(),
            frames: 0,
            invalid_samples: 0,
            mesh_buffers: MeshBufferConfig::default(),
            pipes,
            bufs,
            groups: None,
            ts,
            gpu_keys: vec![None; INITIAL_SLOTS as usize],
            nbrs: NeighbourTable::default(),
            sectors: FxHashMap::default(),
            pool: MeshPool::default(),
            stats: GpuStats::default(),
            scratch: Scratch::default(),
            change_until: Vec::new(),
            frame_index: 0,
            counters_taken: GpuCounters::default(),
            ctx,
        })
    }

    /// The brick index (keys, slots, sectors, versions, dirty bits).
    pub fn index(&self) -> &BrickIndex {
        &self.map
    }
    /// The chosen adapter.
    pub fn adapter_info(&self) -> &wgpu::AdapterInfo {
        &self.ctx.info
    }
    /// Device, queue and capabilities (for renderers drawing the sector buffers).
    pub fn context(&self) -> &GpuContext {
        &self.ctx
    }
    /// The fusion config.
    pub fn fusion_config(&self) -> &FusionConfig {
        &self.fusion
    }
    /// Device work issued so far (submissions, waits, buffers, bytes, dispatches), cumulative.
    pub fn counters(&self) -> GpuCounters {
        self.ctx.counters()
    }
    /// Device work issued since the previous call (or since creation), for per-call figures.
    pub fn take_counters(&mut self) -> GpuCounters {
        let now = self.ctx.counters();
        let delta = now.since(&self.counters_taken);
        self.counters_taken = now;
        delta
    }
    /// Growth, overflow and pooling counters.
    pub fn stats(&self) -> GpuStats {
        GpuStats { mesh_buffers_created: self.pool.created, mesh_buffers_reused: self.pool.reused, ..self.stats }
    }

    /// Bytes by kind, CPU and GPU (exact buffer sizes).
    pub fn memory(&self) -> GpuMemoryReport {
        let m = self.map.memory();
        let b = &self.bufs;
        let staging = [
            &b.fuse_params,
            &b.dyn_params,
            &b.point_params,
            &b.mesh_params,
            &b.depth.buf,
            &b.visit.buf,
            &b.brick_out.buf,
            &b.brick_out_read.buf,
            &b.fresh.buf,
            &b.points.buf,
            &b.rays.buf,
            &b.groups.buf,
            &b.bricks.buf,
            &b.ranges.buf,
            &b.brick_data.buf,
            &b.sectors.buf,
            &b.sector_counts.buf,
            &b.counts_read.buf,
            &b.mesh_read.buf,
        ]
        .iter()
        .map(|x| x.size())
        .sum::<u64>()
            + b.voxels_read.as_ref().map_or(0, Growable::size)
            + self.ts.as_ref().map_or(0, |t| t.resolve.size() + t.read.size());
        let mesh_bytes: u64 = self.sectors.values().map(|s| s.entry.bytes()).sum();
        GpuMemoryReport {
            cpu: MemoryReport {
                voxels_bytes: m.voxels_bytes,
                live_voxels_bytes: m.live_voxels_bytes,
                mesh_bytes: 0,
                overhead_bytes: m.overhead_bytes,
            },
            gpu_voxels_bytes: b.voxels.size(),
            gpu_tables_bytes: b.slot_keys.size() + b.neighbours.size() + b.tables.size(),
            gpu_mesh_bytes: mesh_bytes,
            gpu_mesh_pooled_bytes: self.pool.bytes().saturating_sub(mesh_bytes),
            gpu_staging_bytes: staging,
        }
    }

    /// Slot capacity of the GPU pool.
    pub fn gpu_slot_capacity(&self) -> u64 {
        self.bufs.cap_slots
    }

    /// Bytes a sector's arena range of `class` occupies (vertices + indices).
    pub fn entry_bytes(&self, class: u32) -> u64 {
        self.mesh_buffers.capacity(class) * TRIANGLE_BYTES
    }
}

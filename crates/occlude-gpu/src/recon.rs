//! `GpuReconstruction`: the CPU map for keys and slots, the GPU for voxels and meshes.

use crate::buffers::{align256, grid, make, read_mapped, wait, Growable};
use crate::device::{open_device, DeviceConfig, GpuContext};
use crate::layout::{
    DynParams, FuseParams, GpuVertex, MeshBrick, MeshParams, PointGroup, PointParams, SectorParams, DYN_FLAG_DETECT,
    FLAG_CARVE, FLAG_INV_DEPTH_SQ, OUT_CHANGED, OUT_TRIGGERED, VISIT_WINDOW_BIT,
};
use crate::pool::{MeshBufferConfig, MeshEntry, MeshPool};
use crate::{shaders, GpuError};
use glam::{IVec3, Vec3};
use occlude_core::keys::BRICK_VOXELS;
use occlude_core::mc_tables::{tri_table, EDGE_CORNERS};
use occlude_core::stats::StageTimes;
use occlude_core::{
    BrickKey, Consumer, FusionConfig, IntegrateStats, Integrator, MapConfig, MemoryReport, Mesh, MeshUpdate,
    PointCloud, SectorKey, TsdfMap, Weighting,
};
use rustc_hash::FxHashMap;
use std::time::Instant;

const NO_SLOT: u32 = u32::MAX;
const INITIAL_SLOTS: u64 = 1024;
const SLOT_BYTES: u64 = (BRICK_VOXELS * 4) as u64;
const NEIGHBOURS: usize = 27;
/// Timestamp query indices: fusion begin/end, mesh count+scan begin/end, emit begin/end.
const QUERIES: u32 = 6;
const TS_STRIDE: u64 = wgpu::QUERY_RESOLVE_BUFFER_ALIGNMENT;
const TS_BYTES: u64 = TS_STRIDE * (QUERIES as u64 / 2);

/// Bytes held, by kind, CPU and GPU. GPU figures are exact: sums of the sizes of the
/// buffers this reconstruction holds.
#[derive(Copy, Clone, Debug, Default, PartialEq, Eq)]
pub struct GpuMemoryReport {
    /// CPU side (the authoritative map's bookkeeping; its voxel array is unused by the
    /// GPU path except after [`GpuReconstruction::sync_voxels_to_map`]).
    pub cpu: MemoryReport,
    /// GPU voxel pool (capacity × 2 KiB).
    pub gpu_voxels_bytes: u64,
    /// GPU slot-key and neighbour tables plus marching-cubes tables.
    pub gpu_tables_bytes: u64,
    /// GPU mesh buffers held by sectors.
    pub gpu_mesh_bytes: u64,
    /// GPU mesh buffers free in the pools.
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
    /// Mesh buffer entries created.
    pub mesh_buffers_created: u64,
    /// Mesh buffer entries reused from a pool (cleared by the clear kernel).
    pub mesh_buffers_reused: u64,
    /// Times the voxel pool grew (×2, copied on the GPU).
    pub pool_grows: u64,
    /// Batched count readbacks (one per mesh update with dirty sectors).
    pub count_readbacks: u64,
}

#[derive(Debug)]
struct Pipelines {
    fuse: wgpu::ComputePipeline,
    fuse_dynamic: wgpu::ComputePipeline,
    points: wgpu::ComputePipeline,
    count: wgpu::ComputePipeline,
    scan: wgpu::ComputePipeline,
    emit: wgpu::ComputePipeline,
    clear_words: wgpu::ComputePipeline,
    clear_slots: wgpu::ComputePipeline,
}

fn pipeline(device: &wgpu::Device, name: &str, src: &str, entry: &str) -> wgpu::ComputePipeline {
    let module = device.create_shader_module(wgpu::ShaderModuleDescriptor {
        label: Some(name),
        source: wgpu::ShaderSource::Wgsl(src.into()),
    });
    device.create_compute_pipeline(&wgpu::ComputePipelineDescriptor {
        label: Some(entry),
        layout: None,
        module: &module,
        entry_point: Some(entry),
        compilation_options: Default::default(),
        cache: None,
    })
}

impl Pipelines {
    fn new(device: &wgpu::Device) -> Self {
        let m: FxHashMap<&str, String> = shaders::modules().into_iter().collect();
        Pipelines {
            fuse: pipeline(device, "fusion_depth", &m["fusion_depth"], "integrate_depth"),
            fuse_dynamic: pipeline(device, "fusion_dynamic", &m["fusion_dynamic"], "integrate_depth_dynamic"),
            points: pipeline(device, "fusion_points", &m["fusion_points"], "integrate_points"),
            count: pipeline(device, "mesh", &m["mesh"], "count"),
            scan: pipeline(device, "mesh", &m["mesh"], "scan"),
            emit: pipeline(device, "mesh", &m["mesh"], "emit"),
            clear_words: pipeline(device, "clear_words", &m["clear_words"], "clear_words"),
            clear_slots: pipeline(device, "clear_slots", &m["clear_slots"], "clear_slots"),
        }
    }
}

/// Bind groups, rebuilt only when a buffer they reference was recreated (growth).
#[derive(Debug)]
struct BindGroups {
    generation: u64,
    fuse: wgpu::BindGroup,
    fuse_dynamic: wgpu::BindGroup,
    points: wgpu::BindGroup,
    count: wgpu::BindGroup,
    scan: wgpu::BindGroup,
    emit: wgpu::BindGroup,
    clear_slots: wgpu::BindGroup,
}

#[derive(Debug)]
struct SectorMesh {
    entry: MeshEntry,
    tris: u32,
    version: u64,
}

#[derive(Debug)]
struct Timestamps {
    set: wgpu::QuerySet,
    resolve: wgpu::Buffer,
    read: wgpu::Buffer,
    period_ns: f32,
}

/// Buffers of the reconstruction. Upload buffers are written through `Queue::write_buffer`
/// (wgpu stages those writes in its own reused staging memory) into these persistent
/// destinations, which only ever grow ×2: no buffer is created per frame in steady state.
#[derive(Debug)]
struct Buffers {
    generation: u64,
    cap_slots: u64,
    voxels: wgpu::Buffer,
    slot_keys: wgpu::Buffer,
    neighbours: wgpu::Buffer,
    tables: wgpu::Buffer,
    fuse_params: wgpu::Buffer,
    dyn_params: wgpu::Buffer,
    point_params: wgpu::Buffer,
    mesh_params: wgpu::Buffer,
    depth: Growable,
    visit: Growable,
    /// Per visited brick: the dynamic kernel's outcome (`OUT_*` bits), and its readback.
    brick_out: Growable,
    brick_out_read: Growable,
    fresh: Growable,
    points: Growable,
    rays: Growable,
    groups: Growable,
    bricks: Growable,
    ranges: Growable,
    brick_scan: Growable,
    sector_counts: Growable,
    counts_read: Growable,
    mesh_read: Growable,
    voxels_read: Option<Growable>,
}

/// Reusable CPU scratch.
#[derive(Debug, Default)]
struct Scratch {
    slots: Vec<u32>,
    fresh: Vec<u32>,
    pairs: Vec<(BrickKey, u32)>,
    rays: Vec<u32>,
    groups: Vec<PointGroup>,
    points: Vec<[f32; 4]>,
    keys: Vec<BrickKey>,
    bricks: Vec<MeshBrick>,
    ranges: Vec<[u32; 2]>,
    nbr_dirty: Vec<u32>,
    bytes: Vec<u8>,
}

/// TSDF fusion and meshing on the GPU, mirroring [`occlude_core::Reconstruction`].
#[derive(Debug)]
pub struct GpuReconstruction {
    /// The authoritative map for brick keys, slots and sector dirty bits. Its voxel array
    /// is not kept current (the voxels live on the GPU); see [`Self::sync_voxels_to_map`].
    pub map: TsdfMap,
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
    /// Mirror of the GPU neighbour table.
    nbr_mirror: Vec<[u32; NEIGHBOURS]>,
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
}

fn storage(device: &wgpu::Device, label: &'static str, size: u64, extra: wgpu::BufferUsages) -> Growable {
    Growable::new(device, label, size, wgpu::BufferUsages::STORAGE | wgpu::BufferUsages::COPY_DST | extra)
}

fn readback(device: &wgpu::Device, label: &'static str, size: u64) -> Growable {
    Growable::new(device, label, size, wgpu::BufferUsages::MAP_READ | wgpu::BufferUsages::COPY_DST)
}

fn uniform(device: &wgpu::Device, label: &str, size: u64) -> wgpu::Buffer {
    make(device, label, size, wgpu::BufferUsages::UNIFORM | wgpu::BufferUsages::COPY_DST)
}

fn pool_usage() -> wgpu::BufferUsages {
    wgpu::BufferUsages::STORAGE | wgpu::BufferUsages::COPY_DST | wgpu::BufferUsages::COPY_SRC
}

fn entries<'a>(list: &[(u32, &'a wgpu::Buffer)]) -> Vec<wgpu::BindGroupEntry<'a>> {
    list.iter().map(|(b, buf)| wgpu::BindGroupEntry { binding: *b, resource: buf.as_entire_binding() }).collect()
}

impl GpuReconstruction {
    /// Open a device per `device` and build an empty reconstruction; validates both configs.
    pub fn new(map: MapConfig, fusion: FusionConfig, device: &DeviceConfig) -> Result<Self, GpuError> {
        let ctx = open_device(device)?;
        Self::with_context(ctx, map, fusion)
    }

    /// Build on an already opened device.
    pub fn with_context(ctx: GpuContext, map: MapConfig, fusion: FusionConfig) -> Result<Self, GpuError> {
        let map = TsdfMap::new(map)?;
        let integrator = Integrator::new(fusion)?;
        let d = &ctx.device;
        let pipes = Pipelines::new(d);
        // Marching-cubes tables: 256 × 16 edge indices, then the 12 edges' corners.
        let mut tables: Vec<i32> = Vec::with_capacity(256 * 16 + 24);
        for row in tri_table().iter() {
            tables.extend(row.iter().map(|&e| e as i32));
        }
        for (a, b) in EDGE_CORNERS {
            tables.extend([a as i32, b as i32]);
        }
        let tables_buf = make(
            d,
            "occlude mc tables",
            (tables.len() * 4) as u64,
            wgpu::BufferUsages::STORAGE | wgpu::BufferUsages::COPY_DST,
        );
        ctx.queue.write_buffer(&tables_buf, 0, bytemuck::cast_slice(&tables));
        let none = wgpu::BufferUsages::empty();
        let bufs = Buffers {
            generation: 0,
            cap_slots: INITIAL_SLOTS,
            voxels: make(d, "occlude voxels", INITIAL_SLOTS * SLOT_BYTES, pool_usage()),
            slot_keys: make(d, "occlude slot keys", INITIAL_SLOTS * 16, pool_usage()),
            neighbours: make(d, "occlude neighbours", INITIAL_SLOTS * NEIGHBOURS as u64 * 4, pool_usage()),
            tables: tables_buf,
            fuse_params: uniform(d, "occlude fuse params", size_of::<FuseParams>() as u64),
            dyn_params: uniform(d, "occlude dynamic fuse params", size_of::<DynParams>() as u64),
            point_params: uniform(d, "occlude point params", size_of::<PointParams>() as u64),
            mesh_params: uniform(d, "occlude mesh params", size_of::<MeshParams>() as u64),
            depth: storage(d, "occlude depth", 160 * 120 * 4, none),
            visit: storage(d, "occlude visit", 4096 * 4, none),
            brick_out: storage(d, "occlude brick outcome", 4096 * 4, wgpu::BufferUsages::COPY_SRC),
            brick_out_read: readback(d, "occlude brick outcome readback", 4096 * 4),
            fresh: storage(d, "occlude fresh slots", 4096 * 4, none),
            points: storage(d, "occlude points", 4096 * 16, none),
            rays: storage(d, "occlude ray points", 4096 * 4, none),
            groups: storage(d, "occlude point groups", 1024 * 16, none),
            bricks: storage(d, "occlude mesh bricks", 1024 * 16, none),
            ranges: storage(d, "occlude sector ranges", 256 * 8, none),
            brick_scan: storage(d, "occlude brick scan", 1024 * 8, none),
            sector_counts: storage(d, "occlude sector counts", 256 * 4, wgpu::BufferUsages::COPY_SRC),
            counts_read: readback(d, "occlude counts readback", 256 * 4 + QUERIES as u64 * 8),
            mesh_read: readback(d, "occlude mesh readback", 256),
            voxels_read: None,
        };
        let ts = ctx.caps.timestamps().then(|| Timestamps {
            set: d.create_query_set(&wgpu::QuerySetDescriptor {
                label: Some("occlude timestamps"),
                ty: wgpu::QueryType::Timestamp,
                count: QUERIES,
            }),
            resolve: make(
                d,
                "occlude timestamp resolve",
                TS_BYTES,
                wgpu::BufferUsages::QUERY_RESOLVE | wgpu::BufferUsages::COPY_SRC,
            ),
            read: make(
                d,
                "occlude timestamp readback",
                TS_BYTES,
                wgpu::BufferUsages::MAP_READ | wgpu::BufferUsages::COPY_DST,
            ),
            period_ns: ctx.queue.get_timestamp_period(),
        });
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
            nbr_mirror: vec![[0; NEIGHBOURS]; INITIAL_SLOTS as usize],
            sectors: FxHashMap::default(),
            pool: MeshPool::default(),
            stats: GpuStats::default(),
            scratch: Scratch::default(),
            change_until: Vec::new(),
            frame_index: 0,
            ctx,
        })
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
    /// Growth, overflow and pooling counters.
    pub fn stats(&self) -> GpuStats {
        GpuStats { mesh_buffers_created: self.pool.created, mesh_buffers_reused: self.pool.reused, ..self.stats }
    }

    // ---------------------------------------------------------------- storage upkeep

    /// Grow the slot-indexed buffers (×2, contents copied on the GPU in their own
    /// submission, so later queue writes land in the new buffers).
    fn ensure_slots(&mut self, needed: usize) -> Result<(), GpuError> {
        let needed = needed as u64;
        if needed <= self.bufs.cap_slots {
            return Ok(());
        }
        let limit = self.ctx.caps.max_storage_binding_bytes.min(self.ctx.caps.max_buffer_bytes) / SLOT_BYTES;
        if needed > limit {
            return Err(GpuError::Capacity { needed, limit });
        }
        let cap = needed.max(self.bufs.cap_slots * 2).min(limit);
        let d = &self.ctx.device;
        let mut enc = d.create_command_encoder(&Default::default());
        let mut grow = |old: &mut wgpu::Buffer, label: &str, per_slot: u64| {
            let new = make(d, label, cap * per_slot, pool_usage());
            enc.copy_buffer_to_buffer(old, 0, &new, 0, old.size());
            *old = new;
        };
        grow(&mut self.bufs.voxels, "occlude voxels", SLOT_BYTES);
        grow(&mut self.bufs.slot_keys, "occlude slot keys", 16);
        grow(&mut self.bufs.neighbours, "occlude neighbours", NEIGHBOURS as u64 * 4);
        self.ctx.queue.submit([enc.finish()]);
        self.bufs.cap_slots = cap;
        self.bufs.generation += 1;
        self.gpu_keys.resize(cap as usize, None);
        self.nbr_mirror.resize(cap as usize, [0; NEIGHBOURS]);
        self.stats.pool_grows += 1;
        Ok(())
    }

    fn note(&mut self, recreated: bool) {
        if recreated {
            self.bufs.generation += 1;
        }
    }

    fn bind_groups(&mut self) -> &BindGroups {
        let stale = self.groups.as_ref().is_none_or(|g| g.generation != self.bufs.generation);
        if stale {
            let d = &self.ctx.device;
            let b = &self.bufs;
            let p = &self.pipes;
            let bg = |pipe: &wgpu::ComputePipeline, list: &[(u32, &wgpu::Buffer)]| {
                d.create_bind_group(&wgpu::BindGroupDescriptor {
                    label: None,
                    layout: &pipe.get_bind_group_layout(0),
                    entries: &entries(list),
                })
            };
            let mesh0 = [
                (0, &b.mesh_params),
                (1, &b.voxels),
                (2, &b.neighbours),
                (3, &b.bricks.buf),
                (4, &b.brick_scan.buf),
                (7, &b.tables),
            ];
            self.groups = Some(BindGroups {
                generation: b.generation,
                fuse: bg(
                    &p.fuse,
                    &[(0, &b.fuse_params), (1, &b.depth.buf), (2, &b.voxels), (3, &b.visit.buf), (4, &b.slot_keys)],
                ),
                fuse_dynamic: bg(
                    &p.fuse_dynamic,
                    &[
                        (0, &b.fuse_params),
                        (1, &b.depth.buf),
                        (2, &b.voxels),
                        (3, &b.visit.buf),
                        (4, &b.slot_keys),
                        (5, &b.brick_out.buf),
                        (6, &b.dyn_params),
                    ],
                ),
                points: bg(
                    &p.points,
                    &[
                        (0, &b.point_params),
                        (1, &b.voxels),
                        (2, &b.slot_keys),
                        (3, &b.groups.buf),
                        (4, &b.rays.buf),
                        (5, &b.points.buf),
                    ],
                ),
                count: bg(&p.count, &mesh0),
                scan: bg(
                    &p.scan,
                    &[(0, &b.mesh_params), (4, &b.brick_scan.buf), (5, &b.ranges.buf), (6, &b.sector_counts.buf)],
                ),
                emit: bg(&p.emit, &mesh0),
                clear_slots: bg(&p.clear_slots, &[(0, &b.voxels), (1, &b.fresh.buf)]),
            });
        }
        self.groups.as_ref().expect("bind groups were just built")
    }

    /// Find slots whose GPU content belongs to another (or no) brick, upload their keys
    /// (contiguous runs in one write each) and list them for the clear kernel.
    fn refresh_slots(&mut self, visited: &[(u32, BrickKey)]) {
        let s = &mut self.scratch;
        s.fresh.clear();
        for &(slot, key) in visited {
            if self.gpu_keys[slot as usize] != Some(key) {
                self.gpu_keys[slot as usize] = Some(key);
                s.fresh.push(slot);
            }
        }
        s.fresh.sort_unstable();
        let mut i = 0;
        while i < s.fresh.len() {
            let mut j = i + 1;
            while j < s.fresh.len() && s.fresh[j] == s.fresh[j - 1] + 1 {
                j += 1;
            }
            s.bytes.clear();
            for &slot in &s.fresh[i..j] {
                let k = self.gpu_keys[slot as usize].map_or(IVec3::ZERO, |k| k.0);
                s.bytes.extend_from_slice(bytemuck::cast_slice(&[k.x, k.y, k.z, 0]));
            }
            self.ctx.queue.write_buffer(&self.bufs.slot_keys, s.fresh[i] as u64 * 16, &s.bytes);
            i = j;
        }
        // Fresh list for clear_slots: count, then slots.
        let n = s.fresh.len();
        let r = self.bufs.fresh.ensure(&self.ctx.device, (n as u64 + 1) * 4);
        if n > 0 {
            let s = &mut self.scratch;
            s.fresh.insert(0, n as u32);
            self.ctx.queue.write_buffer(&self.bufs.fresh.buf, 0, bytemuck::cast_slice(&s.fresh));
            s.fresh.remove(0);
        }
        self.note(r);
    }

    fn record_clear_slots(&self, enc: &mut wgpu::CommandEncoder, groups: &BindGroups) {
        let n = self.scratch.fresh.len() as u32;
        if n == 0 {
            return;
        }
        let mut pass = enc.begin_compute_pass(&wgpu::ComputePassDescriptor {
            label: Some("occlude clear slots"),
            timestamp_writes: None,
        });
        pass.set_pipeline(&self.pipes.clear_slots);
        pass.set_bind_group(0, &groups.clear_slots, &[]);
        let (x, y) = grid(n);
        pass.dispatch_workgroups(x, y, 1);
    }

    fn ts_writes(&self, begin: u32) -> Option<wgpu::ComputePassTimestampWrites<'_>> {
        self.ts.as_ref().map(|t| wgpu::ComputePassTimestampWrites {
            query_set: &t.set,
            beginning_of_pass_write_index: Some(begin),
            end_of_pass_write_index: Some(begin + 1),
        })
    }

    /// Resolve timestamp pairs; each pair lands at its own 256-byte aligned offset
    /// (QUERY_RESOLVE_BUFFER_ALIGNMENT).
    fn resolve_ts(&self, enc: &mut wgpu::CommandEncoder, range: std::ops::Range<u32>) {
        if let Some(t) = &self.ts {
            for b in range.step_by(2) {
                let off = (b / 2) as u64 * TS_STRIDE;
                enc.resolve_query_set(&t.set, b..b + 2, &t.resolve, off);
                enc.copy_buffer_to_buffer(&t.resolve, off, &t.read, off, 16);
            }
        }
    }

    /// GPU milliseconds of timestamp pairs starting at `pairs` (after the submission).
    fn read_ts(&mut self, pairs: &[u32]) -> Result<Vec<f64>, GpuError> {
        let Some(t) = &self.ts else { return Ok(Vec::new()) };
        read_mapped(&self.ctx.device, &t.read, TS_BYTES, &mut self.scratch.bytes)?;
        let ticks: &[u64] = bytemuck::cast_slice(&self.scratch.bytes);
        Ok(pairs
            .iter()
            .map(|&b| {
                let i = (b / 2) as usize * (TS_STRIDE as usize / 8);
                ticks[i + 1].saturating_sub(ticks[i]) as f64 * t.period_ns as f64 * 1e-6
            })
            .collect())
    }

    // ---------------------------------------------------------------- fusion

    /// Fuse a depth frame: the core allocates the band on the CPU, the GPU integrates.
    /// With [`FusionConfig::dynamic`] enabled the moving-object kernel runs instead of the
    /// static one (free-space carving, decay, change detection, as the CPU's
    /// `integrate_brick_dynamic`); its per-brick outcome is read back so the CPU opens
    /// the change windows and marks exactly the changed bricks, as the CPU path does.
    /// Input is validated first; on error nothing changes.
    pub fn integrate<'f>(&mut self, frame: impl Into<occlude_core::DepthView<'f>>) -> Result<IntegrateStats, GpuError> {
        let frame = frame.into();
        let t0 = Instant::now();
        let mut stats = self.integrator.allocate_depth(&mut self.map, frame)?;
        let t1 = Instant::now();
        self.ensure_slots(self.map.pool.capacity())?;
        let cfg = self.fusion;
        let dynamic = cfg.dynamic.enabled();
        let mut visited = std::mem::take(&mut self.scratch.keys);
        visited.clear();
        visited.extend_from_slice(self.integrator.visited_keys());
        let pairs: Vec<(u32, BrickKey)> =
            visited.iter().map(|&k| (self.map.slot(k).expect("visited bricks are allocated"), k)).collect();
        self.refresh_slots(&pairs);
        self.scratch.slots.clear();
        self.scratch.slots.extend(pairs.iter().map(|p| p.0));
        let frame_index = if dynamic {
            // As the CPU integrator: count the frame, then flag the bricks inside a window.
            self.frame_index = self.frame_index.wrapping_add(1);
            let f = self.frame_index;
            self.change_until.resize(self.map.pool.capacity(), 0);
            for s in &mut self.scratch.slots {
                let until = self.change_until[*s as usize];
                if until >= f && until != 0 {
                    *s |= VISIT_WINDOW_BIT;
                }
            }
            f
        } else {
            0
        };
        let n = self.scratch.slots.len();

        let d = &self.ctx.device;
        let depth = self.integrator.masked_depth_m();
        let r1 = self.bufs.depth.ensure(d, depth.len() as u64 * 4);
        let r2 = self.bufs.visit.ensure(d, n as u64 * 4);
        let r3 = dynamic && self.bufs.brick_out.ensure(d, n as u64 * 4);
        if dynamic {
            self.bufs.brick_out_read.ensure(d, n as u64 * 4);
        }
        self.bufs.generation += (r1 | r2 | r3) as u64;
        let q = &self.ctx.queue;
        q.write_buffer(&self.bufs.depth.buf, 0, bytemuck::cast_slice(depth));
        q.write_buffer(&self.bufs.visit.buf, 0, bytemuck::cast_slice(&self.scratch.slots));
        let cam = frame.world_from_camera.inverse();
        let k = frame.intrinsics;
        let r = cam.rotation;
        let mut flags = 0;
        if cfg.carve_weight > 0.0 {
            flags |= FLAG_CARVE;
        }
        if cfg.weighting == Weighting::InverseDepthSquared {
            flags |= FLAG_INV_DEPTH_SQ;
        }
        let vs = self.map.voxel_size_m();
        let trunc = cfg.truncation_m(self.map.config());
        let params = FuseParams {
            rot_x: r.x_axis.extend(0.0).to_array(),
            rot_y: r.y_axis.extend(0.0).to_array(),
            rot_z: r.z_axis.extend(0.0).to_array(),
            trans: cam.translation.extend(0.0).to_array(),
            fx: k.fx,
            fy: k.fy,
            cx: k.cx,
            cy: k.cy,
            width: k.width,
            height: k.height,
            brick_count: n as u32,
            flags,
            voxel_size_m: vs,
            trunc_m: trunc,
            min_depth_m: cfg.min_depth_m,
            max_weight: cfg.max_weight,
            carve_weight: cfg.carve_weight,
            pad: [0.0; 3],
        };
        q.write_buffer(&self.bufs.fuse_params, 0, bytemuck::bytes_of(&params));
        if dynamic {
            let dy = cfg.dynamic;
            let dp = DynParams {
                max_depth_m: cfg.max_depth_m,
                confident_m: trunc + dy.confident_margin_voxels * vs,
                decay_weight: dy.decay_weight,
                reset_weight: dy.reset_weight,
                change_min_voxels: dy.change_min_voxels,
                flags: if dy.change_min_voxels > 0 { DYN_FLAG_DETECT } else { 0 },
                pad: [0; 2],
            };
            q.write_buffer(&self.bufs.dyn_params, 0, bytemuck::bytes_of(&dp));
        }
        self.bind_groups();
        let groups = self.groups.as_ref().expect("bind groups built");
        let mut enc = self.ctx.device.create_command_encoder(&Default::default());
        self.record_clear_slots(&mut enc, groups);
        if n > 0 {
            {
                let mut pass = enc.begin_compute_pass(&wgpu::ComputePassDescriptor {
                    label: Some(if dynamic { "occlude fuse depth (dynamic)" } else { "occlude fuse depth" }),
                    timestamp_writes: self.ts_writes(0),
                });
                if dynamic {
                    pass.set_pipeline(&self.pipes.fuse_dynamic);
                    pass.set_bind_group(0, &groups.fuse_dynamic, &[]);
                } else {
                    pass.set_pipeline(&self.pipes.fuse);
                    pass.set_bind_group(0, &groups.fuse, &[]);
                }
                let (x, y) = grid(n as u32);
                pass.dispatch_workgroups(x, y, 1);
            }
            if dynamic {
                enc.copy_buffer_to_buffer(&self.bufs.brick_out.buf, 0, &self.bufs.brick_out_read.buf, 0, n as u64 * 4);
            }
        }
        self.resolve_ts(&mut enc, 0..2);
        self.ctx.queue.submit([enc.finish()]);
        let gpu = if self.ts.is_some() && n > 0 {
            self.read_ts(&[0])?
        } else {
            wait(&self.ctx.device).map(|_| Vec::new())?
        };
        if dynamic && n > 0 {
            read_mapped(&self.ctx.device, &self.bufs.brick_out_read.buf, n as u64 * 4, &mut self.scratch.bytes)?;
            let out = || self.scratch.bytes.chunks_exact(4).map(|c| u32::from_ne_bytes([c[0], c[1], c[2], c[3]]));
            let window = cfg.dynamic.change_window_frames;
            let mut changed = 0;
            for (o, &(_, key)) in out().zip(&pairs) {
                if o & OUT_CHANGED != 0 {
                    changed += 1;
                    self.map.mark_changed(key);
                }
            }
            // A change window around each triggered brick (as the CPU integrator).
            for (o, &(_, key)) in out().zip(&pairs) {
                if o & OUT_TRIGGERED != 0 {
                    for dz in -1..=1 {
                        for dy in -1..=1 {
                            for dx in -1..=1 {
                                if let Some(s) = self.map.slot(BrickKey(key.0 + IVec3::new(dx, dy, dz))) {
                                    self.change_until[s as usize] = frame_index.wrapping_add(window);
                                }
                            }
                        }
                    }
                }
            }
            stats.bricks_changed = changed;
        } else {
            // Without a per-brick readback the static path cannot tell which visited
            // bricks changed, so all visited bricks mark their sectors (a superset of the
            // CPU's).
            for &key in &visited {
                self.map.mark_changed(key);
            }
            stats.bricks_changed = visited.len();
        }
        self.scratch.keys = visited;
        stats.integrate_ms = t1.elapsed().as_secs_f64() * 1e3;
        let total = t0.elapsed().as_secs_f64() * 1e3;
        stats.allocate_ms = total - stats.integrate_ms;
        self.record(&stats, gpu.first().copied());
        Ok(stats)
    }

    /// Fuse a point cloud along rays from its origin. Allocation and grouping of
    /// (brick, ray) pairs run on the CPU exactly as in the core; the GPU applies each
    /// brick's rays in one invocation (race-free by ownership, see fusion_points.wgsl).
    pub fn integrate_points(&mut self, cloud: &PointCloud) -> Result<IntegrateStats, GpuError> {
        let t0 = Instant::now();
        let cfg = self.fusion;
        let vs = self.map.voxel_size_m();
        let trunc = cfg.truncation_m(self.map.config());
        let o = cloud.origin;
        let s = &mut self.scratch;
        let valid = occlude_core::fusion::cloud_brick_pairs(self.map.config(), &cfg, cloud, &mut s.pairs)?;
        s.pairs.sort_unstable();
        s.groups.clear();
        s.rays.clear();
        s.rays.extend(s.pairs.iter().map(|p| p.1));
        let mut allocated = 0;
        let mut visited: Vec<(u32, BrickKey)> = Vec::new();
        let mut start = 0;
        while start < s.pairs.len() {
            let key = s.pairs[start].0;
            let mut end = start;
            while end < s.pairs.len() && s.pairs[end].0 == key {
                end += 1;
            }
            let (slot, new) = self.map.allocate(key);
            allocated += new as usize;
            s.groups.push(PointGroup { slot, start: start as u32, end: end as u32, pad: 0 });
            visited.push((slot, key));
            start = end;
        }
        s.points.clear();
        s.points.extend(cloud.points.iter().map(|p| [p.x, p.y, p.z, 0.0]));
        let t1 = Instant::now();
        self.ensure_slots(self.map.pool.capacity())?;
        self.refresh_slots(&visited);
        let d = &self.ctx.device;
        let s = &self.scratch;
        let r = self.bufs.points.ensure(d, s.points.len() as u64 * 16)
            | self.bufs.rays.ensure(d, s.rays.len() as u64 * 4)
            | self.bufs.groups.ensure(d, s.groups.len() as u64 * 16);
        self.bufs.generation += r as u64;
        let q = &self.ctx.queue;
        q.write_buffer(&self.bufs.points.buf, 0, bytemuck::cast_slice(&s.points));
        q.write_buffer(&self.bufs.rays.buf, 0, bytemuck::cast_slice(&s.rays));
        q.write_buffer(&self.bufs.groups.buf, 0, bytemuck::cast_slice(&s.groups));
        let params = PointParams {
            origin: o.extend(0.0).to_array(),
            voxel_size_m: vs,
            trunc_m: trunc,
            max_weight: cfg.max_weight,
            group_count: s.groups.len() as u32,
            flags: if cfg.weighting == Weighting::InverseDepthSquared { FLAG_INV_DEPTH_SQ } else { 0 },
            inf_bits: f32::INFINITY.to_bits(),
            pad: [0; 2],
        };
        q.write_buffer(&self.bufs.point_params, 0, bytemuck::bytes_of(&params));
        let n_groups = s.groups.len() as u32;
        self.bind_groups();
        let groups = self.groups.as_ref().expect("bind groups built");
        let mut enc = self.ctx.device.create_command_encoder(&Default::default());
        self.record_clear_slots(&mut enc, groups);
        {
            let mut pass = enc.begin_compute_pass(&wgpu::ComputePassDescriptor {
                label: Some("occlude fuse points"),
                timestamp_writes: self.ts_writes(0),
            });
            pass.set_pipeline(&self.pipes.points);
            pass.set_bind_group(0, &groups.points, &[]);
            let (x, y) = grid(n_groups.div_ceil(64));
            pass.dispatch_workgroups(x, y, 1);
        }
        self.resolve_ts(&mut enc, 0..2);
        self.ctx.queue.submit([enc.finish()]);
        let gpu = if self.ts.is_some() { self.read_ts(&[0])? } else { wait(&self.ctx.device).map(|_| Vec::new())? };
        for &(_, key) in &visited {
            self.map.mark_changed(key);
        }
        let stats = IntegrateStats {
            valid,
            invalid: cloud.points.len() - valid,
            bricks_allocated: allocated,
            bricks_visited: visited.len(),
            bricks_changed: visited.len(),
            allocate_ms: (t1 - t0).as_secs_f64() * 1e3,
            integrate_ms: t1.elapsed().as_secs_f64() * 1e3,
        };
        self.record(&stats, gpu.first().copied());
        Ok(stats)
    }

    fn record(&mut self, s: &IntegrateStats, gpu_ms: Option<f64>) {
        self.times.record("fusion", s.allocate_ms + s.integrate_ms);
        self.times.record("fusion.allocate", s.allocate_ms);
        self.times.record("fusion.integrate", s.integrate_ms);
        if let Some(g) = gpu_ms {
            self.times.record("fusion.gpu", g);
        }
        self.frames += 1;
        self.invalid_samples += s.invalid;
    }

    // ---------------------------------------------------------------- meshing

    /// Recompute a brick's 27-neighbour row; queue it for upload if it changed.
    fn refresh_neighbours(&mut self, slot: u32, key: BrickKey) {
        let mut row = [NO_SLOT; NEIGHBOURS];
        for dz in -1..=1 {
            for dy in -1..=1 {
                for dx in -1..=1 {
                    let i = ((dx + 1) + 3 * ((dy + 1) + 3 * (dz + 1))) as usize;
                    row[i] = self.map.slot(BrickKey(key.0 + IVec3::new(dx, dy, dz))).unwrap_or(NO_SLOT);
                }
            }
        }
        if self.nbr_mirror[slot as usize] != row {
            self.nbr_mirror[slot as usize] = row;
            self.scratch.nbr_dirty.push(slot);
        }
    }

    fn upload_neighbours(&mut self) {
        let s = &mut self.scratch;
        s.nbr_dirty.sort_unstable();
        s.nbr_dirty.dedup();
        let mut i = 0;
        while i < s.nbr_dirty.len() {
            let mut j = i + 1;
            while j < s.nbr_dirty.len() && s.nbr_dirty[j] == s.nbr_dirty[j - 1] + 1 {
                j += 1;
            }
            s.bytes.clear();
            for &slot in &s.nbr_dirty[i..j] {
                s.bytes.extend_from_slice(bytemuck::cast_slice(&self.nbr_mirror[slot as usize]));
            }
            self.ctx.queue.write_buffer(&self.bufs.neighbours, s.nbr_dirty[i] as u64 * NEIGHBOURS as u64 * 4, &s.bytes);
            i = j;
        }
        s.nbr_dirty.clear();
    }

    fn take_entry(&mut self, class: u32) -> (MeshEntry, bool) {
        let emit_layout = self.pipes.emit.get_bind_group_layout(1);
        let clear_layout = self.pipes.clear_words.get_bind_group_layout(0);
        self.pool.take(&self.ctx.device, &self.mesh_buffers, class, &emit_layout, &clear_layout)
    }

    fn record_clear(&self, enc: &mut wgpu::CommandEncoder, e: &MeshEntry) {
        let mut pass = enc.begin_compute_pass(&wgpu::ComputePassDescriptor {
            label: Some("occlude clear mesh"),
            timestamp_writes: None,
        });
        pass.set_pipeline(&self.pipes.clear_words);
        for (bg, bytes) in e.clear_bgs.iter().zip([e.vertices.size(), e.indices.size()]) {
            pass.set_bind_group(0, bg, &[]);
            let (x, y) = grid((bytes / 4).div_ceil(256) as u32);
            pass.dispatch_workgroups(x, y, 1);
        }
    }

    /// Re-mesh the sectors the map marked dirty: count, scan and emit on the GPU, one
    /// batched readback of all sector triangle counts, re-emit of any overflowed sector
    /// into a larger buffer, then publish. Meshes stay on the GPU.
    pub fn update_mesh(&mut self) -> Result<MeshUpdate, GpuError> {
        let t0 = Instant::now();
        let dirty = self.map.take_dirty(Consumer::Mesh);
        self.mesh_list(dirty, t0)
    }

    /// Re-mesh exactly the given sectors (a scheduler's pick), clearing their mesh dirty
    /// bits; other dirty sectors stay dirty. Same kernels and publishing as
    /// [`Self::update_mesh`].
    pub fn update_mesh_sectors(&mut self, keys: &[SectorKey]) -> Result<MeshUpdate, GpuError> {
        let t0 = Instant::now();
        let mut keys = keys.to_vec();
        keys.sort_unstable();
        keys.dedup();
        for &k in &keys {
            self.map.clear_dirty(k, Consumer::Mesh);
        }
        self.mesh_list(keys, t0)
    }

    fn mesh_list(&mut self, dirty: Vec<SectorKey>, t0: Instant) -> Result<MeshUpdate, GpuError> {
        let mut up = MeshUpdate::default();
        if dirty.is_empty() {
            up.ms = t0.elapsed().as_secs_f64() * 1e3;
            self.times.record("meshing", up.ms);
            return Ok(up);
        }
        // Brick lists per sector (sorted keys, deterministic) and neighbour rows.
        let mut bricks = std::mem::take(&mut self.scratch.bricks);
        let mut ranges = std::mem::take(&mut self.scratch.ranges);
        bricks.clear();
        ranges.clear();
        let mut versions = Vec::with_capacity(dirty.len());
        for &sk in &dirty {
            let first = bricks.len() as u32;
            let mut keys: Vec<BrickKey> = Vec::new();
            if let Some(sec) = self.map.sector(sk) {
                keys.extend(sec.bricks.iter().map(|&s| self.map.pool.keys[s as usize]));
                versions.push(sec.version);
            } else {
                versions.push(0);
            }
            keys.sort_unstable();
            for key in keys {
                let slot = self.map.slot(key).expect("sector bricks are allocated");
                self.refresh_neighbours(slot, key);
                bricks.push(MeshBrick { slot, key: key.0.to_array() });
            }
            ranges.push([first, bricks.len() as u32 - first]);
        }
        self.upload_neighbours();
        let d = &self.ctx.device;
        let nb = bricks.len() as u64;
        let ns = dirty.len() as u64;
        let r = self.bufs.bricks.ensure(d, nb * 16)
            | self.bufs.ranges.ensure(d, ns * 8)
            | self.bufs.brick_scan.ensure(d, nb * 8)
            | self.bufs.sector_counts.ensure(d, ns * 4);
        self.bufs.counts_read.ensure(d, ns * 4);
        self.note(r);
        let q = &self.ctx.queue;
        q.write_buffer(&self.bufs.bricks.buf, 0, bytemuck::cast_slice(&bricks));
        q.write_buffer(&self.bufs.ranges.buf, 0, bytemuck::cast_slice(&ranges));
        let mp = MeshParams {
            voxel_size_m: self.map.voxel_size_m(),
            min_weight: self.fusion.min_weight_for_mesh,
            brick_count: nb as u32,
            sector_count: ns as u32,
        };
        q.write_buffer(&self.bufs.mesh_params, 0, bytemuck::bytes_of(&mp));

        // Pick each sector's target buffer: keep the current one unless its last mesh
        // filled more than the growth threshold (then the next class, ×2).
        let mut targets: Vec<Option<MeshEntry>> = Vec::with_capacity(dirty.len());
        let mut to_clear: Vec<usize> = Vec::new();
        let mut released: Vec<MeshEntry> = Vec::new();
        for (i, &sk) in dirty.iter().enumerate() {
            let n = ranges[i][1];
            let old = self.sectors.remove(&sk);
            if n == 0 {
                if let Some(o) = old {
                    released.push(o.entry);
                    up.removed.push(sk);
                }
                targets.push(None);
                continue;
            }
            let entry = match old {
                Some(o) if (o.tris as f64) <= self.mesh_buffers.grow_at_fill as f64 * o.entry.cap_tris as f64 => {
                    o.entry
                }
                Some(o) => {
                    self.stats.grows += 1;
                    let class = (o.entry.class + 1).max(self.mesh_buffers.class_for(o.tris));
                    released.push(o.entry);
                    let (e, reused) = self.take_entry(class);
                    if reused {
                        to_clear.push(i);
                    }
                    e
                }
                None => {
                    let (e, reused) = self.take_entry(0);
                    if reused {
                        to_clear.push(i);
                    }
                    e
                }
            };
            let sp = SectorParams {
                capacity_tris: entry.cap_tris,
                first_brick: ranges[i][0],
                brick_count: n,
                sector_index: i as u32,
            };
            self.ctx.queue.write_buffer(&entry.params, 0, bytemuck::bytes_of(&sp));
            targets.push(Some(entry));
        }

        self.bind_groups();
        let groups = self.groups.as_ref().expect("bind groups built");
        let mut enc = self.ctx.device.create_command_encoder(&Default::default());
        for &i in &to_clear {
            if let Some(e) = &targets[i] {
                self.record_clear(&mut enc, e);
            }
        }
        if nb > 0 {
            let mut pass = enc.begin_compute_pass(&wgpu::ComputePassDescriptor {
                label: Some("occlude mesh count+scan"),
                timestamp_writes: self.ts_writes(2),
            });
            pass.set_pipeline(&self.pipes.count);
            pass.set_bind_group(0, &groups.count, &[]);
            let (x, y) = grid(nb as u32);
            pass.dispatch_workgroups(x, y, 1);
            pass.set_pipeline(&self.pipes.scan);
            pass.set_bind_group(0, &groups.scan, &[]);
            pass.dispatch_workgroups((ns as u32).div_ceil(64), 1, 1);
        } else {
            enc.clear_buffer(&self.bufs.sector_counts.buf, 0, None);
        }
        {
            let mut pass = enc.begin_compute_pass(&wgpu::ComputePassDescriptor {
                label: Some("occlude mesh emit"),
                timestamp_writes: self.ts_writes(4),
            });
            pass.set_pipeline(&self.pipes.emit);
            pass.set_bind_group(0, &groups.emit, &[]);
            for (i, t) in targets.iter().enumerate() {
                if let Some(e) = t {
                    pass.set_bind_group(1, &e.emit_bg, &[]);
                    let (x, y) = grid(ranges[i][1]);
                    pass.dispatch_workgroups(x, y, 1);
                }
            }
        }
        // All sector triangle counts in one copy, one map.
        enc.copy_buffer_to_buffer(&self.bufs.sector_counts.buf, 0, &self.bufs.counts_read.buf, 0, ns * 4);
        if nb > 0 {
            self.resolve_ts(&mut enc, 2..6);
        }
        self.ctx.queue.submit([enc.finish()]);
        let tr = Instant::now();
        read_mapped(&self.ctx.device, &self.bufs.counts_read.buf, ns * 4, &mut self.scratch.bytes)?;
        self.stats.count_readbacks += 1;
        let counts: Vec<u32> = bytemuck::cast_slice(&self.scratch.bytes).to_vec();
        let readback_ms = tr.elapsed().as_secs_f64() * 1e3;
        let gpu = if self.ts.is_some() && nb > 0 { self.read_ts(&[2, 4])? } else { Vec::new() };

        // Overflow: the counter exceeded the buffer; re-emit into a class that fits,
        // before the sector is published (so a truncated mesh is never drawn).
        let mut redo: Vec<usize> = Vec::new();
        let mut redo_clear: Vec<usize> = Vec::new();
        for (i, t) in targets.iter_mut().enumerate() {
            let Some(e) = t else { continue };
            let c = counts[i];
            if c > e.cap_tris {
                self.stats.overflows += 1;
                let class = self.mesh_buffers.class_for(c).max(e.class + 1);
                let (ne, reused) = self.take_entry(class);
                let old = std::mem::replace(e, ne);
                released.push(old);
                let sp = SectorParams {
                    capacity_tris: e.cap_tris,
                    first_brick: ranges[i][0],
                    brick_count: ranges[i][1],
                    sector_index: i as u32,
                };
                self.ctx.queue.write_buffer(&e.params, 0, bytemuck::bytes_of(&sp));
                if reused {
                    redo_clear.push(i);
                }
                redo.push(i);
            }
        }
        if !redo.is_empty() {
            let groups = self.groups.as_ref().expect("bind groups built");
            let mut enc = self.ctx.device.create_command_encoder(&Default::default());
            for &i in &redo_clear {
                if let Some(e) = &targets[i] {
                    self.record_clear(&mut enc, e);
                }
            }
            {
                let mut pass = enc.begin_compute_pass(&wgpu::ComputePassDescriptor {
                    label: Some("occlude mesh re-emit"),
                    timestamp_writes: None,
                });
                pass.set_pipeline(&self.pipes.emit);
                pass.set_bind_group(0, &groups.emit, &[]);
                for &i in &redo {
                    if let Some(e) = &targets[i] {
                        pass.set_bind_group(1, &e.emit_bg, &[]);
                        let (x, y) = grid(ranges[i][1]);
                        pass.dispatch_workgroups(x, y, 1);
                    }
                }
            }
            self.ctx.queue.submit([enc.finish()]);
            wait(&self.ctx.device)?;
        }

        // Publish.
        for (i, t) in targets.into_iter().enumerate() {
            let Some(entry) = t else { continue };
            let sk = dirty[i];
            if counts[i] == 0 {
                released.push(entry);
                up.removed.push(sk);
            } else {
                self.sectors.insert(sk, SectorMesh { entry, tris: counts[i], version: versions[i] });
                up.updated.push(sk);
            }
        }
        // Removed: only sectors that had a published mesh before count as removed.
        up.removed.retain(|k| !up.updated.contains(k));
        for e in released {
            self.pool.give(e);
        }
        self.scratch.bricks = bricks;
        self.scratch.ranges = ranges;
        up.ms = t0.elapsed().as_secs_f64() * 1e3;
        self.times.record("meshing", up.ms);
        self.times.record("meshing.readback", readback_ms);
        if gpu.len() == 2 {
            self.times.record("meshing.gpu", gpu[0] + gpu[1]);
            self.times.record("meshing.gpu.count_scan", gpu[0]);
            self.times.record("meshing.gpu.emit", gpu[1]);
        }
        Ok(up)
    }

    /// Drawable buffers of a sector: (vertices as [`GpuVertex`], u32 indices, index count).
    /// Written by the GPU and drawn from the same buffers; never published truncated.
    pub fn sector_buffers(&self, key: SectorKey) -> Option<(&wgpu::Buffer, &wgpu::Buffer, u32)> {
        self.sectors.get(&key).map(|s| (&s.entry.vertices, &s.entry.indices, s.tris * 3))
    }
    /// Sectors with a published mesh, sorted.
    pub fn sector_keys(&self) -> Vec<SectorKey> {
        let mut v: Vec<SectorKey> = self.sectors.keys().copied().collect();
        v.sort_unstable();
        v
    }
    /// Map version a sector's mesh was built from.
    pub fn sector_version(&self, key: SectorKey) -> Option<u64> {
        self.sectors.get(&key).map(|s| s.version)
    }
    /// Triangles over all published sectors.
    pub fn triangle_count(&self) -> usize {
        self.sectors.values().map(|s| s.tris as usize).sum()
    }
    /// Triangle capacity of a sector's buffer (for tests of the growth policy).
    pub fn sector_capacity(&self, key: SectorKey) -> Option<u32> {
        self.sectors.get(&key).map(|s| s.entry.cap_tris)
    }

    /// Read the published sector meshes back (one batched copy and map), unwelded, in
    /// sector order.
    pub fn sector_meshes(&mut self) -> Result<Vec<(SectorKey, Mesh)>, GpuError> {
        let keys = self.sector_keys();
        self.sector_meshes_of(&keys)
    }

    /// Read back the published meshes of the given sectors (one batched copy and map),
    /// unwelded, in the given order; sectors without a published mesh are left out.
    pub fn sector_meshes_of(&mut self, keys: &[SectorKey]) -> Result<Vec<(SectorKey, Mesh)>, GpuError> {
        let keys: Vec<SectorKey> = keys.iter().copied().filter(|k| self.sectors.contains_key(k)).collect();
        let vbytes = |t: u32| t as u64 * 3 * size_of::<GpuVertex>() as u64;
        let total: u64 = keys.iter().map(|k| vbytes(self.sectors[k].tris)).sum();
        if total == 0 {
            return Ok(Vec::new());
        }
        self.bufs.mesh_read.ensure(&self.ctx.device, total);
        let mut enc = self.ctx.device.create_command_encoder(&Default::default());
        let mut off = 0;
        for k in &keys {
            let s = &self.sectors[k];
            let b = vbytes(s.tris);
            enc.copy_buffer_to_buffer(&s.entry.vertices, 0, &self.bufs.mesh_read.buf, off, b);
            off += b;
        }
        self.ctx.queue.submit([enc.finish()]);
        read_mapped(&self.ctx.device, &self.bufs.mesh_read.buf, total, &mut self.scratch.bytes)?;
        let verts: &[GpuVertex] = bytemuck::cast_slice(&self.scratch.bytes);
        let mut out = Vec::with_capacity(keys.len());
        let mut at = 0usize;
        for k in keys {
            let n = self.sectors[&k].tris as usize * 3;
            let mut m = Mesh::default();
            for v in &verts[at..at + n] {
                m.positions.push(Vec3::from(v.position));
                m.normals.push(Vec3::from(v.normal));
            }
            m.indices.extend(0..n as u32);
            at += n;
            out.push((k, m));
        }
        Ok(out)
    }

    /// The whole mesh read back from the GPU, welded (bit-identical vertices merged, as
    /// the CPU path's `welded`), for export and CPU consumers.
    pub fn mesh(&mut self) -> Result<Mesh, GpuError> {
        let mut all = Mesh::default();
        for (_, m) in self.sector_meshes()? {
            all.append(&m);
        }
        Ok(all.welded())
    }

    /// Download the GPU voxel pool (slot-indexed, `capacity × 512` words, the CPU pool's
    /// layout).
    pub fn download_voxels(&mut self) -> Result<Vec<u32>, GpuError> {
        let n = self.map.pool.capacity() as u64 * SLOT_BYTES;
        if n == 0 {
            return Ok(Vec::new());
        }
        let rb = self.bufs.voxels_read.get_or_insert_with(|| readback(&self.ctx.device, "occlude voxel readback", n));
        rb.ensure(&self.ctx.device, n);
        let mut enc = self.ctx.device.create_command_encoder(&Default::default());
        enc.copy_buffer_to_buffer(&self.bufs.voxels, 0, &rb.buf, 0, n);
        self.ctx.queue.submit([enc.finish()]);
        let mut bytes = Vec::new();
        read_mapped(&self.ctx.device, &rb.buf, n, &mut bytes)?;
        Ok(bytemuck::cast_slice(&bytes).to_vec())
    }

    /// Read the voxel words of the given allocated bricks back from the GPU pool:
    /// `keys.len() × 512` words in key order (one batched copy into a temporary buffer).
    /// Unallocated keys are an error.
    pub fn read_bricks(&self, keys: &[BrickKey]) -> Result<Vec<u32>, GpuError> {
        let n = keys.len() as u64 * SLOT_BYTES;
        if n == 0 {
            return Ok(Vec::new());
        }
        let d = &self.ctx.device;
        let rb = make(d, "occlude brick readback", n, wgpu::BufferUsages::MAP_READ | wgpu::BufferUsages::COPY_DST);
        let mut enc = d.create_command_encoder(&Default::default());
        for (i, &k) in keys.iter().enumerate() {
            let slot = self
                .map
                .slot(k)
                .ok_or_else(|| GpuError::Readback(format!("brick {:?} is not allocated", k.0.to_array())))?;
            enc.copy_buffer_to_buffer(
                &self.bufs.voxels,
                slot as u64 * SLOT_BYTES,
                &rb,
                i as u64 * SLOT_BYTES,
                SLOT_BYTES,
            );
        }
        self.ctx.queue.submit([enc.finish()]);
        let mut bytes = Vec::new();
        read_mapped(d, &rb, n, &mut bytes)?;
        Ok(bytemuck::cast_slice(&bytes).to_vec())
    }

    /// Copy the given bricks' GPU voxels into the CPU map's pool (so CPU consumers can
    /// read just those bricks; cheaper than [`Self::sync_voxels_to_map`]).
    pub fn sync_bricks_to_map(&mut self, keys: &[BrickKey]) -> Result<(), GpuError> {
        let keys: Vec<BrickKey> = keys.iter().copied().filter(|&k| self.map.slot(k).is_some()).collect();
        let v = self.read_bricks(&keys)?;
        for (i, k) in keys.iter().enumerate() {
            if let Some(slot) = self.map.slot(*k) {
                self.map.pool.brick_mut(slot).copy_from_slice(&v[i * BRICK_VOXELS..(i + 1) * BRICK_VOXELS]);
            }
        }
        Ok(())
    }

    /// Allocate bricks and upload their voxel words (`keys.len() × 512`, key order) into
    /// the GPU pool, bit-exactly (residency restore). Each brick is marked changed.
    pub fn write_bricks(&mut self, keys: &[BrickKey], voxels: &[u32]) -> Result<(), GpuError> {
        if voxels.len() != keys.len() * BRICK_VOXELS {
            return Err(GpuError::Unsupported(format!(
                "write_bricks: {} voxel words for {} bricks",
                voxels.len(),
                keys.len()
            )));
        }
        let slots: Vec<u32> = keys.iter().map(|&k| self.map.allocate(k).0).collect();
        self.ensure_slots(self.map.pool.capacity())?;
        for (i, (&k, &slot)) in keys.iter().zip(&slots).enumerate() {
            let words = &voxels[i * BRICK_VOXELS..(i + 1) * BRICK_VOXELS];
            // The CPU mirror gets the words too (cheap, and keeps it meaningful).
            self.map.pool.brick_mut(slot).copy_from_slice(words);
            self.gpu_keys[slot as usize] = Some(k);
            let q = &self.ctx.queue;
            q.write_buffer(&self.bufs.slot_keys, slot as u64 * 16, bytemuck::cast_slice(&[k.0.x, k.0.y, k.0.z, 0]));
            q.write_buffer(&self.bufs.voxels, slot as u64 * SLOT_BYTES, bytemuck::cast_slice(words));
            self.map.mark_changed(k);
        }
        Ok(())
    }

    /// Free bricks (residency eviction): their slots return to the pool and will be
    /// cleared on reuse. Returns how many were allocated.
    pub fn remove_bricks(&mut self, keys: &[BrickKey]) -> usize {
        let mut n = 0;
        for &k in keys {
            if let Some(slot) = self.map.slot(k) {
                self.gpu_keys[slot as usize] = None;
                self.map.remove(k);
                n += 1;
            }
        }
        n
    }

    /// Drop a sector's published GPU mesh (its buffers go back to the pool); returns
    /// whether it had one.
    pub fn release_sector_mesh(&mut self, key: SectorKey) -> bool {
        match self.sectors.remove(&key) {
            Some(s) => {
                self.pool.give(s.entry);
                true
            }
            None => false,
        }
    }

    /// Copy the GPU voxels into the CPU map (for persistence, the CPU mesher, tests).
    pub fn sync_voxels_to_map(&mut self) -> Result<(), GpuError> {
        let v = self.download_voxels()?;
        let n = v.len().min(self.map.pool.voxels.len());
        self.map.pool.voxels[..n].copy_from_slice(&v[..n]);
        Ok(())
    }

    /// Drop the free buffers in the mesh pools.
    pub fn trim_pools(&mut self) {
        self.pool.trim();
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
            &b.brick_scan.buf,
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
            gpu_mesh_pooled_bytes: self.pool.bytes(),
            gpu_staging_bytes: staging,
        }
    }

    /// Slot capacity of the GPU pool.
    pub fn gpu_slot_capacity(&self) -> u64 {
        self.bufs.cap_slots
    }

    /// Bytes a sector mesh entry of `class` occupies (vertex + index + params buffers).
    pub fn entry_bytes(&self, class: u32) -> u64 {
        let cap = self.mesh_buffers.capacity(class);
        align256(cap * 3 * size_of::<GpuVertex>() as u64)
            + align256(cap * 12)
            + align256(size_of::<SectorParams>() as u64)
    }
}

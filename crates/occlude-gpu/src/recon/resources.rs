//! GPU resources of a reconstruction: pipelines, persistent buffers, bind groups, CPU
//! scratch, and their upkeep (slot-pool growth, fresh-slot bookkeeping).

use super::timing::QUERIES;
use super::{GpuReconstruction, BRICK_WORDS, INITIAL_SLOTS, NEIGHBOURS, SLOT_BYTES};
use crate::buffers::{grid, make, Growable};
use crate::device::GpuContext;
use crate::layout::{DynParams, FuseParams, MeshBrick, MeshParams, PointGroup, PointParams};
use crate::{shaders, GpuError};
use glam::IVec3;
use occlude_core::mc_tables::{tri_table, EDGE_CORNERS};
use occlude_core::BrickKey;
use rustc_hash::FxHashMap;

#[derive(Debug)]
pub(super) struct Pipelines {
    pub(super) fuse: wgpu::ComputePipeline,
    pub(super) fuse_dynamic: wgpu::ComputePipeline,
    pub(super) points: wgpu::ComputePipeline,
    pub(super) count: wgpu::ComputePipeline,
    pub(super) scan: wgpu::ComputePipeline,
    pub(super) emit: wgpu::ComputePipeline,
    pub(super) clear_slots: wgpu::ComputePipeline,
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
    pub(super) fn new(device: &wgpu::Device) -> Self {
        let m: FxHashMap<&str, String> = shaders::modules().into_iter().collect();
        Pipelines {
            fuse: pipeline(device, "fusion_depth", &m["fusion_depth"], "integrate_depth"),
            fuse_dynamic: pipeline(device, "fusion_dynamic", &m["fusion_dynamic"], "integrate_depth_dynamic"),
            points: pipeline(device, "fusion_points", &m["fusion_points"], "integrate_points"),
            count: pipeline(device, "mesh", &m["mesh"], "count"),
            scan: pipeline(device, "mesh", &m["mesh"], "scan"),
            emit: pipeline(device, "mesh", &m["mesh"], "emit"),
            clear_slots: pipeline(device, "clear_slots", &m["clear_slots"], "clear_slots"),
        }
    }
}

/// Bind groups, rebuilt only when a buffer they reference was recreated (growth).
#[derive(Debug)]
pub(super) struct BindGroups {
    pub(super) generation: u64,
    pub(super) fuse: wgpu::BindGroup,
    pub(super) fuse_dynamic: wgpu::BindGroup,
    pub(super) points: wgpu::BindGroup,
    pub(super) count: wgpu::BindGroup,
    pub(super) scan: wgpu::BindGroup,
    pub(super) emit: wgpu::BindGroup,
    pub(super) clear_slots: wgpu::BindGroup,
}

/// Buffers of the reconstruction: persistent destinations that only ever grow ×2, so no
/// buffer of ours is created per frame in steady state. Uploads go through
/// `Queue::write_buffer`, which in wgpu 30 stages each write in a buffer of its own
/// (counted as `uploads` in [`crate::GpuCounters`]).
#[derive(Debug)]
pub(super) struct Buffers {
    pub(super) generation: u64,
    pub(super) cap_slots: u64,
    pub(super) voxels: wgpu::Buffer,
    pub(super) slot_keys: wgpu::Buffer,
    pub(super) neighbours: wgpu::Buffer,
    pub(super) tables: wgpu::Buffer,
    pub(super) fuse_params: wgpu::Buffer,
    pub(super) dyn_params: wgpu::Buffer,
    pub(super) point_params: wgpu::Buffer,
    pub(super) mesh_params: wgpu::Buffer,
    pub(super) depth: Growable,
    pub(super) visit: Growable,
    /// Per visited brick: the dynamic kernel's outcome (`OUT_*` bits), and its readback.
    pub(super) brick_out: Growable,
    pub(super) brick_out_read: Growable,
    pub(super) fresh: Growable,
    pub(super) points: Growable,
    pub(super) rays: Growable,
    pub(super) groups: Growable,
    pub(super) bricks: Growable,
    pub(super) ranges: Growable,
    /// Per brick `BRICK_WORDS` words: count, offset, sector, and the triangle count of
    /// each of its 64 cube columns (count and scan → emit).
    pub(super) brick_data: Growable,
    /// Per dirty sector its arena range (`SectorParams`), one array for the whole emit.
    pub(super) sectors: Growable,
    pub(super) sector_counts: Growable,
    pub(super) counts_read: Growable,
    pub(super) mesh_read: Growable,
    pub(super) voxels_read: Option<Growable>,
}

/// Reusable CPU scratch.
#[derive(Debug, Default)]
pub(super) struct Scratch {
    pub(super) slots: Vec<u32>,
    pub(super) fresh: Vec<u32>,
    pub(super) pairs: Vec<(BrickKey, u32)>,
    pub(super) grouping: super::fusion::PairGrouping,
    pub(super) rays: Vec<u32>,
    pub(super) groups: Vec<PointGroup>,
    pub(super) points: Vec<[f32; 4]>,
    pub(super) keys: Vec<BrickKey>,
    pub(super) bricks: Vec<MeshBrick>,
    pub(super) ranges: Vec<[u32; 2]>,
    pub(super) bytes: Vec<u8>,
}

fn storage(ctx: &GpuContext, label: &'static str, size: u64, extra: wgpu::BufferUsages) -> Growable {
    Growable::new(ctx, label, size, wgpu::BufferUsages::STORAGE | wgpu::BufferUsages::COPY_DST | extra)
}

pub(super) fn readback(ctx: &GpuContext, label: &'static str, size: u64) -> Growable {
    Growable::new(ctx, label, size, wgpu::BufferUsages::MAP_READ | wgpu::BufferUsages::COPY_DST)
}

fn uniform(ctx: &GpuContext, label: &str, size: u64) -> wgpu::Buffer {
    make(ctx, label, size, wgpu::BufferUsages::UNIFORM | wgpu::BufferUsages::COPY_DST)
}

fn pool_usage() -> wgpu::BufferUsages {
    wgpu::BufferUsages::STORAGE | wgpu::BufferUsages::COPY_DST | wgpu::BufferUsages::COPY_SRC
}

fn entries<'a>(list: &[(u32, &'a wgpu::Buffer)]) -> Vec<wgpu::BindGroupEntry<'a>> {
    list.iter().map(|(b, buf)| wgpu::BindGroupEntry { binding: *b, resource: buf.as_entire_binding() }).collect()
}

impl Buffers {
    /// The persistent buffers at their initial sizes, with the marching-cubes tables uploaded.
    pub(super) fn new(ctx: &GpuContext) -> Self {
        let d = ctx;
        // Marching-cubes tables: 256 × 16 edge indices, the 12 edges' corners, the cases'
        // triangle counts.
        let mut tables: Vec<i32> = Vec::with_capacity(256 * 16 + 24);
        for row in tri_table().iter() {
            tables.extend(row.iter().map(|&e| e as i32));
        }
        for (a, b) in EDGE_CORNERS {
            tables.extend([a as i32, b as i32]);
        }
        // Then the triangle count of each case (mesh.wgsl's CASE_TRIANGLES).
        debug_assert_eq!(tables.len(), 4120);
        for row in tri_table().iter() {
            tables.push(row.iter().filter(|&&e| e >= 0).count() as i32 / 3);
        }
        let tables_buf = make(
            d,
            "occlude mc tables",
            (tables.len() * 4) as u64,
            wgpu::BufferUsages::STORAGE | wgpu::BufferUsages::COPY_DST,
        );
        ctx.write(&tables_buf, 0, bytemuck::cast_slice(&tables));
        let none = wgpu::BufferUsages::empty();
        Buffers {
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
            brick_data: storage(d, "occlude mesh brick data", 1024 * BRICK_WORDS * 4, none),
            sectors: storage(d, "occlude mesh sector params", 256 * 16, none),
            sector_counts: storage(d, "occlude sector counts", 256 * 4, wgpu::BufferUsages::COPY_SRC),
            counts_read: readback(d, "occlude counts readback", 256 * 4 + QUERIES as u64 * 8),
            mesh_read: readback(d, "occlude mesh readback", 256),
            voxels_read: None,
        }
    }
}

impl GpuReconstruction {
    /// Grow the slot-indexed buffers (×2, contents copied on the GPU in their own
    /// submission, so later queue writes land in the new buffers).
    pub(super) fn ensure_slots(&mut self, needed: usize) -> Result<(), GpuError> {
        let needed = needed as u64;
        if needed <= self.bufs.cap_slots {
            return Ok(());
        }
        let limit = self.ctx.caps.max_storage_binding_bytes.min(self.ctx.caps.max_buffer_bytes) / SLOT_BYTES;
        if needed > limit {
            return Err(GpuError::Capacity { needed, limit });
        }
        let cap = needed.max(self.bufs.cap_slots * 2).min(limit);
        let d = &self.ctx;
        let mut enc = d.device.create_command_encoder(&Default::default());
        let mut grow = |old: &mut wgpu::Buffer, label: &str, per_slot: u64| {
            let new = make(d, label, cap * per_slot, pool_usage());
            enc.copy_buffer_to_buffer(old, 0, &new, 0, old.size());
            *old = new;
        };
        grow(&mut self.bufs.voxels, "occlude voxels", SLOT_BYTES);
        grow(&mut self.bufs.slot_keys, "occlude slot keys", 16);
        grow(&mut self.bufs.neighbours, "occlude neighbours", NEIGHBOURS as u64 * 4);
        self.ctx.submit(enc);
        self.bufs.cap_slots = cap;
        self.bufs.generation += 1;
        self.gpu_keys.resize(cap as usize, None);
        self.stats.pool_grows += 1;
        Ok(())
    }

    pub(super) fn note(&mut self, recreated: bool) {
        if recreated {
            self.bufs.generation += 1;
        }
    }

    pub(super) fn bind_groups(&mut self) -> &BindGroups {
        let stale = self.groups.as_ref().is_none_or(|g| g.generation != self.bufs.generation);
        if stale {
            let d = &self.ctx;
            let b = &self.bufs;
            let p = &self.pipes;
            let bg = |pipe: &wgpu::ComputePipeline, list: &[(u32, &wgpu::Buffer)]| {
                d.device.create_bind_group(&wgpu::BindGroupDescriptor {
                    label: None,
                    layout: &pipe.get_bind_group_layout(0),
                    entries: &entries(list),
                })
            };
            let count = [
                (0, &b.mesh_params),
                (1, &b.voxels),
                (2, &b.neighbours),
                (3, &b.bricks.buf),
                (4, &b.brick_data.buf),
                (7, &b.tables),
            ];
            let mut emit = count.to_vec();
            emit.push((8, &b.sectors.buf));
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
                count: bg(&p.count, &count),
                scan: bg(
                    &p.scan,
                    &[(0, &b.mesh_params), (4, &b.brick_data.buf), (5, &b.ranges.buf), (6, &b.sector_counts.buf)],
                ),
                emit: bg(&p.emit, &emit),
                clear_slots: bg(&p.clear_slots, &[(0, &b.voxels), (1, &b.fresh.buf)]),
            });
        }
        self.groups.as_ref().expect("bind groups were just built")
    }

    /// Find slots whose GPU content belongs to another (or no) brick, upload their keys
    /// (contiguous runs in one write each) and list them for the clear kernel.
    pub(super) fn refresh_slots(&mut self, visited: &[(u32, BrickKey)]) {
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
            self.ctx.write(&self.bufs.slot_keys, s.fresh[i] as u64 * 16, &s.bytes);
            i = j;
        }
        // Fresh list for clear_slots: count, then slots.
        let n = s.fresh.len();
        let r = self.bufs.fresh.ensure(&self.ctx, (n as u64 + 1) * 4);
        if n > 0 {
            let s = &mut self.scratch;
            s.fresh.insert(0, n as u32);
            self.ctx.write(&self.bufs.fresh.buf, 0, bytemuck::cast_slice(&s.fresh));
            s.fresh.remove(0);
        }
        self.note(r);
    }

    pub(super) fn record_clear_slots(&self, enc: &mut wgpu::CommandEncoder, groups: &BindGroups) {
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
        self.ctx.dispatch(&mut pass, x, y);
    }
}

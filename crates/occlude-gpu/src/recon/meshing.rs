//! Meshing: marching cubes on the GPU (count, scan, emit) over all dirty sectors at once,
//! into their ranges of the mesh arena, with overflowed sectors re-emitted before
//! publishing.

use super::{GpuReconstruction, SectorMesh, BRICK_WORDS, NEIGHBOURS};
use crate::buffers::{grid, read_mapped};
use crate::layout::{MeshBrick, MeshParams, SectorParams, SECTOR_SKIP};
use crate::pool::MeshEntry;
use crate::GpuError;
use occlude_core::{BrickKey, Consumer, MeshUpdate, SectorKey};
use std::time::Instant;

fn params_of(e: &MeshEntry) -> SectorParams {
    SectorParams { capacity_tris: e.cap_tris, first_tri: e.first_tri, chunk: e.chunk, flags: 0 }
}

const SKIPPED: SectorParams = SectorParams { capacity_tris: 0, first_tri: 0, chunk: 0, flags: SECTOR_SKIP };

impl GpuReconstruction {
    /// Upload the neighbour rows that allocations and frees changed since the last mesh.
    fn upload_neighbours(&mut self) {
        self.nbrs.sync(&self.map);
        let (ctx, buf) = (&self.ctx, &self.bufs.neighbours);
        self.nbrs.drain_runs(|first, words| {
            ctx.write(buf, first as u64 * NEIGHBOURS as u64 * 4, bytemuck::cast_slice(words));
        });
    }

    fn take_entry(&mut self, class: u32) -> Result<MeshEntry, GpuError> {
        let layout = self.pipes.emit.get_bind_group_layout(1);
        self.pool.take(&self.ctx, &self.mesh_buffers, class, &layout)
    }

    /// Upload the per-sector parameters and record the emit over all `nb` bricks: one
    /// dispatch per arena chunk that some non-skipped sector writes into.
    fn record_emit(
        &self,
        enc: &mut wgpu::CommandEncoder,
        label: &str,
        params: &[SectorParams],
        nb: u32,
        ts: Option<u32>,
    ) {
        self.ctx.write(&self.bufs.sectors.buf, 0, bytemuck::cast_slice(params));
        let mut chunks: Vec<u32> = params.iter().filter(|p| p.flags & SECTOR_SKIP == 0).map(|p| p.chunk).collect();
        chunks.sort_unstable();
        chunks.dedup();
        let Some(groups) = self.groups.as_ref() else { return };
        if chunks.is_empty() || nb == 0 {
            return;
        }
        let mut pass = enc.begin_compute_pass(&wgpu::ComputePassDescriptor {
            label: Some(label),
            timestamp_writes: ts.and_then(|b| self.ts_writes(b)),
        });
        pass.set_pipeline(&self.pipes.emit);
        pass.set_bind_group(0, &groups.emit, &[]);
        let (x, y) = grid(nb);
        for c in chunks {
            pass.set_bind_group(1, &self.pool.chunks[c as usize].emit_bg, &[]);
            self.ctx.dispatch(&mut pass, x, y);
        }
    }

    /// Re-mesh the sectors the map marked dirty: count, scan and emit on the GPU, one
    /// batched readback of all sector triangle counts, re-emit of any overflowed sector
    /// into a larger range, then publish. Meshes stay on the GPU.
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

    pub(super) fn mesh_list(&mut self, dirty: Vec<SectorKey>, t0: Instant) -> Result<MeshUpdate, GpuError> {
        let mut up = MeshUpdate::default();
        if dirty.is_empty() {
            up.ms = t0.elapsed().as_secs_f64() * 1e3;
            self.times.record("meshing", up.ms);
            return Ok(up);
        }
        // Brick lists per sector (sorted keys, deterministic).
        let mut bricks = std::mem::take(&mut self.scratch.bricks);
        let mut ranges = std::mem::take(&mut self.scratch.ranges);
        bricks.clear();
        ranges.clear();
        let mut versions = Vec::with_capacity(dirty.len());
        let mut keys: Vec<BrickKey> = Vec::new();
        for &sk in &dirty {
            let first = bricks.len() as u32;
            keys.clear();
            keys.extend(self.map.sector_brick_keys(sk));
            versions.push(self.map.sector(sk).map_or(0, |sec| sec.version));
            keys.sort_unstable();
            for &key in &keys {
                let slot = self.map.slot(key).expect("sector bricks are allocated");
                bricks.push(MeshBrick { slot, key: key.0.to_array() });
            }
            ranges.push([first, bricks.len() as u32 - first]);
        }
        self.upload_neighbours();
        let d = &self.ctx;
        let nb = bricks.len() as u64;
        let ns = dirty.len() as u64;
        let r = self.bufs.bricks.ensure(d, nb * 16)
            | self.bufs.ranges.ensure(d, ns * 8)
            | self.bufs.brick_data.ensure(d, nb * BRICK_WORDS * 4)
            | self.bufs.sectors.ensure(d, ns * size_of::<SectorParams>() as u64)
            | self.bufs.sector_counts.ensure(d, ns * 4);
        // The sector counts, then (8-aligned) the count+scan and emit timestamp pairs:
        // one readback, one wait.
        let with_ts = self.ts.is_some() && nb > 0;
        let ts_at = (ns * 4).div_ceil(8) * 8;
        let read_bytes = if with_ts { ts_at + 32 } else { ns * 4 };
        self.bufs.counts_read.ensure(d, read_bytes);
        self.note(r);
        let q = &self.ctx;
        q.write(&self.bufs.bricks.buf, 0, bytemuck::cast_slice(&bricks));
        q.write(&self.bufs.ranges.buf, 0, bytemuck::cast_slice(&ranges));
        let mp = MeshParams {
            voxel_size_m: self.map.voxel_size_m(),
            min_weight: self.fusion.min_weight_for_mesh,
            brick_count: nb as u32,
            sector_count: ns as u32,
        };
        q.write(&self.bufs.mesh_params, 0, bytemuck::bytes_of(&mp));

        // Pick each sector's target range: keep the current one unless its last mesh
        // filled more than the growth threshold (then the next class, ×2).
        let mut targets: Vec<Option<MeshEntry>> = Vec::with_capacity(dirty.len());
        let mut params: Vec<SectorParams> = Vec::with_capacity(dirty.len());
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
                params.push(SKIPPED);
                continue;
            }
            // The class the brick count alone asks for: a sector that gained bricks moves up
            // before its emit rather than overflowing in it.
            let by_bricks = self.mesh_buffers.first_class(n);
            let entry = match old {
                Some(o)
                    if (o.tris as f64) <= self.mesh_buffers.grow_at_fill as f64 * o.entry.cap_tris as f64
                        && o.entry.class >= by_bricks =>
                {
                    o.entry
                }
                Some(o) => {
                    self.stats.grows += 1;
                    let class = (o.entry.class + 1).max(self.mesh_buffers.class_for(o.tris)).max(by_bricks);
                    released.push(o.entry);
                    self.take_entry(class)?
                }
                None => self.take_entry(by_bricks)?,
            };
            params.push(params_of(&entry));
            targets.push(Some(entry));
        }

        // Bind groups after the targets: taking a range may have grown the arena.
        self.bind_groups();
        let groups = self.groups.as_ref().expect("bind groups built");
        let mut enc = self.ctx.device.create_command_encoder(&Default::default());
        if nb > 0 {
            let mut pass = enc.begin_compute_pass(&wgpu::ComputePassDescriptor {
                label: Some("occlude mesh count+scan"),
                timestamp_writes: self.ts_writes(2),
            });
            pass.set_pipeline(&self.pipes.count);
            pass.set_bind_group(0, &groups.count, &[]);
            let (x, y) = grid(nb as u32);
            self.ctx.dispatch(&mut pass, x, y);
            pass.set_pipeline(&self.pipes.scan);
            pass.set_bind_group(0, &groups.scan, &[]);
            self.ctx.dispatch(&mut pass, (ns as u32).div_ceil(64), 1);
        } else {
            enc.clear_buffer(&self.bufs.sector_counts.buf, 0, None);
        }
        self.record_emit(&mut enc, "occlude mesh emit", &params, nb as u32, Some(4));
        // All sector triangle counts and the timestamps in one copy each, one map.
        enc.copy_buffer_to_buffer(&self.bufs.sector_counts.buf, 0, &self.bufs.counts_read.buf, 0, ns * 4);
        if with_ts {
            self.copy_ts_to(&mut enc, &[2, 4], &self.bufs.counts_read.buf, ts_at);
        }
        self.ctx.submit(enc);
        let tr = Instant::now();
        read_mapped(&self.ctx, &self.bufs.counts_read.buf, read_bytes, &mut self.scratch.bytes)?;
        self.stats.count_readbacks += 1;
        let word = |b: &[u8]| u32::from_ne_bytes([b[0], b[1], b[2], b[3]]);
        let counts: Vec<u32> = self.scratch.bytes[..ns as usize * 4].chunks_exact(4).map(word).collect();
        let readback_ms = tr.elapsed().as_secs_f64() * 1e3;
        let gpu = if with_ts {
            let ticks: Vec<u64> = self.scratch.bytes[ts_at as usize..ts_at as usize + 32]
                .chunks_exact(8)
                .map(|b| u64::from(word(&b[..4])) | (u64::from(word(&b[4..])) << 32))
                .collect();
            self.ts_ms(&ticks)
        } else {
            Vec::new()
        };

        // Overflow: the counter exceeded the range; re-emit just those sectors into a
        // class that fits, in a submission queued before anything can draw them (so a
        // truncated mesh is never drawn).
        let mut redo = false;
        for (i, t) in targets.iter_mut().enumerate() {
            params[i] = SKIPPED;
            let Some(e) = t else { continue };
            let c = counts[i];
            if c > e.cap_tris {
                self.stats.overflows += 1;
                let class = self.mesh_buffers.class_for(c).max(e.class + 1);
                let layout = self.pipes.emit.get_bind_group_layout(1);
                let ne = self.pool.take(&self.ctx, &self.mesh_buffers, class, &layout)?;
                released.push(std::mem::replace(e, ne));
                params[i] = params_of(e);
                redo = true;
            }
        }
        if redo {
            self.bind_groups();
            let mut enc = self.ctx.device.create_command_encoder(&Default::default());
            self.record_emit(&mut enc, "occlude mesh re-emit", &params, nb as u32, None);
            self.ctx.submit(enc);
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
}

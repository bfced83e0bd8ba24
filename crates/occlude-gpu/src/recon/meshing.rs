//! Meshing: marching cubes on the GPU (count, scan, emit) over the dirty sectors, into
//! pooled per-sector buffers, with overflow re-emitted before publishing.

use super::{GpuReconstruction, SectorMesh, NEIGHBOURS, NO_SLOT};
use crate::buffers::{grid, read_mapped, wait};
use crate::layout::{MeshBrick, MeshParams, SectorParams};
use crate::pool::MeshEntry;
use crate::GpuError;
use glam::IVec3;
use occlude_core::{BrickKey, Consumer, MeshUpdate, SectorKey};
use std::time::Instant;

impl GpuReconstruction {
    /// Recompute a brick's 27-neighbour row; queue it for upload if it changed.
    pub(super) fn refresh_neighbours(&mut self, slot: u32, key: BrickKey) {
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

    pub(super) fn upload_neighbours(&mut self) {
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
            self.ctx.write(&self.bufs.neighbours, s.nbr_dirty[i] as u64 * NEIGHBOURS as u64 * 4, &s.bytes);
            i = j;
        }
        s.nbr_dirty.clear();
    }

    pub(super) fn take_entry(&mut self, class: u32) -> (MeshEntry, bool) {
        let emit_layout = self.pipes.emit.get_bind_group_layout(1);
        let clear_layout = self.pipes.clear_words.get_bind_group_layout(0);
        self.pool.take(&self.ctx, &self.mesh_buffers, class, &emit_layout, &clear_layout)
    }

    pub(super) fn record_clear(&self, enc: &mut wgpu::CommandEncoder, e: &MeshEntry) {
        let mut pass = enc.begin_compute_pass(&wgpu::ComputePassDescriptor {
            label: Some("occlude clear mesh"),
            timestamp_writes: None,
        });
        pass.set_pipeline(&self.pipes.clear_words);
        for (bg, bytes) in e.clear_bgs.iter().zip([e.vertices.size(), e.indices.size()]) {
            pass.set_bind_group(0, bg, &[]);
            let (x, y) = grid((bytes / 4).div_ceil(256) as u32);
            self.ctx.dispatch(&mut pass, x, y);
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

    pub(super) fn mesh_list(&mut self, dirty: Vec<SectorKey>, t0: Instant) -> Result<MeshUpdate, GpuError> {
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
            keys.extend(self.map.sector_brick_keys(sk));
            versions.push(self.map.sector(sk).map_or(0, |sec| sec.version));
            keys.sort_unstable();
            for key in keys {
                let slot = self.map.slot(key).expect("sector bricks are allocated");
                self.refresh_neighbours(slot, key);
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
            | self.bufs.brick_scan.ensure(d, nb * 8)
            | self.bufs.column_counts.ensure(d, nb * 256)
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
                    let (e, reused) = self.take_entry(class);
                    if reused {
                        to_clear.push(i);
                    }
                    e
                }
                None => {
                    let (e, reused) = self.take_entry(by_bricks);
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
            self.ctx.write(&entry.params, 0, bytemuck::bytes_of(&sp));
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
            self.ctx.dispatch(&mut pass, x, y);
            pass.set_pipeline(&self.pipes.scan);
            pass.set_bind_group(0, &groups.scan, &[]);
            self.ctx.dispatch(&mut pass, (ns as u32).div_ceil(64), 1);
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
                    self.ctx.dispatch(&mut pass, x, y);
                }
            }
        }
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
                self.ctx.write(&e.params, 0, bytemuck::bytes_of(&sp));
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
                        self.ctx.dispatch(&mut pass, x, y);
                    }
                }
            }
            self.ctx.submit(enc);
            wait(&self.ctx)?;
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

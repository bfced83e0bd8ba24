//! Sector meshes and voxels in and out of the GPU: drawable buffers, readback for export
//! and CPU consumers, brick IO for the residency tiers.

use super::resources::readback;
use super::{GpuReconstruction, SLOT_BYTES};
use crate::buffers::{make, read_mapped};
use crate::layout::GpuVertex;
use crate::GpuError;
use glam::Vec3;
use occlude_core::keys::BRICK_VOXELS;
use occlude_core::{BrickKey, Mesh, SectorKey, TsdfMap};

impl GpuReconstruction {
    /// Drawable buffers of a sector: (vertices as [`GpuVertex`], u32 indices, index count).
    /// These are the mesh arena chunk's buffers, shared with other sectors: the sector's
    /// indices start at [`Self::sector_first_index`] (draw them with base vertex 0).
    /// Written by the GPU and drawn from the same buffers; never published truncated.
    pub fn sector_buffers(&self, key: SectorKey) -> Option<(&wgpu::Buffer, &wgpu::Buffer, u32)> {
        self.sectors.get(&key).map(|s| {
            let c = &self.pool.chunks[s.entry.chunk as usize];
            (&c.vertices, &c.indices, s.tris * 3)
        })
    }
    /// First index of a sector's mesh in its [`Self::sector_buffers`] index buffer.
    pub fn sector_first_index(&self, key: SectorKey) -> Option<u32> {
        self.sectors.get(&key).map(|s| s.entry.first_tri * 3)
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
        self.bufs.mesh_read.ensure(&self.ctx, total);
        let mut enc = self.ctx.device.create_command_encoder(&Default::default());
        let mut off = 0;
        for k in &keys {
            let s = &self.sectors[k];
            let b = vbytes(s.tris);
            let from = &self.pool.chunks[s.entry.chunk as usize].vertices;
            enc.copy_buffer_to_buffer(from, vbytes(s.entry.first_tri), &self.bufs.mesh_read.buf, off, b);
            off += b;
        }
        self.ctx.submit(enc);
        read_mapped(&self.ctx, &self.bufs.mesh_read.buf, total, &mut self.scratch.bytes)?;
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
        let n = self.map.slot_capacity() as u64 * SLOT_BYTES;
        if n == 0 {
            return Ok(Vec::new());
        }
        let rb = self.bufs.voxels_read.get_or_insert_with(|| readback(&self.ctx, "occlude voxel readback", n));
        rb.ensure(&self.ctx, n);
        let mut enc = self.ctx.device.create_command_encoder(&Default::default());
        enc.copy_buffer_to_buffer(&self.bufs.voxels, 0, &rb.buf, 0, n);
        self.ctx.submit(enc);
        let mut bytes = Vec::new();
        read_mapped(&self.ctx, &rb.buf, n, &mut bytes)?;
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
        let d = &self.ctx;
        let rb = make(d, "occlude brick readback", n, wgpu::BufferUsages::MAP_READ | wgpu::BufferUsages::COPY_DST);
        let mut enc = d.device.create_command_encoder(&Default::default());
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
        self.ctx.submit(enc);
        let mut bytes = Vec::new();
        read_mapped(d, &rb, n, &mut bytes)?;
        Ok(bytemuck::cast_slice(&bytes).to_vec())
    }

    /// A host map of just the given bricks (unallocated keys are skipped), read back in one
    /// batched copy: what a CPU consumer of a few bricks needs (the LoD mesher reads a
    /// sector and its one-brick ring). Its slots differ from the GPU's; keys, voxels and
    /// the sectors of these bricks are the same.
    pub fn host_map_of(&self, keys: &[BrickKey]) -> Result<TsdfMap, GpuError> {
        let keys: Vec<BrickKey> = keys.iter().copied().filter(|&k| self.map.slot(k).is_some()).collect();
        let v = self.read_bricks(&keys)?;
        let mut host = TsdfMap::new(*self.map.config())?;
        for (k, words) in keys.iter().zip(v.chunks_exact(BRICK_VOXELS)) {
            let (slot, _) = host.allocate(*k);
            host.slot_voxels_mut(slot).copy_from_slice(words);
        }
        Ok(host)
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
        self.ensure_slots(self.map.slot_capacity())?;
        for (i, (&k, &slot)) in keys.iter().zip(&slots).enumerate() {
            let words = &voxels[i * BRICK_VOXELS..(i + 1) * BRICK_VOXELS];
            self.gpu_keys[slot as usize] = Some(k);
            let q = &self.ctx;
            q.write(&self.bufs.slot_keys, slot as u64 * 16, bytemuck::cast_slice(&[k.0.x, k.0.y, k.0.z, 0]));
            q.write(&self.bufs.voxels, slot as u64 * SLOT_BYTES, bytemuck::cast_slice(words));
            self.map.mark_changed(k);
        }
        Ok(())
    }

    /// Free bricks (residency eviction): their slots return to the pool and will be
    /// cleared on reuse. Returns how many were allocated.
    pub fn remove_bricks(&mut self, keys: &[BrickKey]) -> usize {
        let mut n = 0;
        for &k in keys {
            if let Some(slot) = self.map.remove(k) {
                self.gpu_keys[slot as usize] = None;
                self.nbrs.freed(&self.map, slot, k);
                n += 1;
            }
        }
        n
    }

    /// Drop a sector's published GPU mesh (its range goes back to the pool); returns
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

    /// The whole map read back into a host [`TsdfMap`] (for the CPU mesher, tests, tools):
    /// see [`Self::host_map_of`].
    pub fn read_map(&self) -> Result<TsdfMap, GpuError> {
        self.host_map_of(&self.map.brick_keys())
    }
}

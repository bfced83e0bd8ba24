//! Size-class ranges of one mesh arena for the sector meshes.
//!
//! A sector's mesh lives in a range of triangles of an arena chunk (one vertex and one
//! index buffer), so one emit dispatch per chunk writes every dirty sector (in practice
//! one chunk: it grows ×2, copied on the GPU, up to the device's binding limit; only then
//! is another chunk started). Class `k` holds `initial_triangles << k` triangles (3
//! vertices of 24 bytes and 3 u32 indices each). A sector starts in the class its brick
//! count asks for (`first_triangles_per_brick`) and keeps its range while it fits and its
//! bricks do not ask for more; when its last triangle count passed `grow_at_fill` of the
//! capacity it moves to the next class (×2) at its next re-mesh; when the GPU's counter
//! shows it overflowed, it is re-emitted at once into the smallest class that fits under
//! the fill limit, before it can be drawn. Released ranges go back to their class's free
//! list; nothing past a sector's published count is ever read, so they are not cleared.

use crate::buffers::make;
use crate::device::GpuContext;
use crate::layout::{ChunkParams, GpuVertex};
use crate::GpuError;
/// Mesh buffer growth policy.
#[derive(Copy, Clone, Debug, PartialEq)]
pub struct MeshBufferConfig {
    /// Capacity of the smallest class, triangles. Default 1024.
    pub initial_triangles: u32,
    /// Fill fraction past which a sector moves to the next class at its next re-mesh. Default 0.8.
    pub grow_at_fill: f32,
    /// Expected triangles per brick, to size a sector's buffer from its brick count: a new
    /// sector's first buffer, and a move up a class before the emit when a sector gained
    /// bricks (the room scenes average ~105 per brick at 1 and 2 cm, so with the 80 % fill
    /// limit an emit rarely overflows). 0 sizes by triangle counts alone. Default 96.
    pub first_triangles_per_brick: u32,
}

impl Default for MeshBufferConfig {
    fn default() -> Self {
        MeshBufferConfig { initial_triangles: 1024, grow_at_fill: 0.8, first_triangles_per_brick: 96 }
    }
}

impl MeshBufferConfig {
    /// Triangle capacity of a class.
    pub fn capacity(&self, class: u32) -> u64 {
        (self.initial_triangles.max(1) as u64) << class
    }
    /// Smallest class whose capacity holds `tris` within the fill limit.
    pub fn class_for(&self, tris: u32) -> u32 {
        let mut k = 0;
        while (tris as f64) > self.grow_at_fill as f64 * self.capacity(k) as f64 {
            k += 1;
        }
        k
    }
    /// Class of a new sector's first buffer, from its brick count.
    pub fn first_class(&self, bricks: u32) -> u32 {
        self.class_for(bricks.saturating_mul(self.first_triangles_per_brick))
    }
}

/// Bytes of one triangle in an arena: three vertices and three u32 indices.
pub(crate) const TRIANGLE_BYTES: u64 = 3 * size_of::<GpuVertex>() as u64 + 12;

/// Smallest first chunk, triangles (grown ×2 as needed).
const MIN_CHUNK_TRIS: u64 = 1 << 16;

/// One sector's mesh storage: a range of a chunk.
#[derive(Copy, Clone, Debug, PartialEq, Eq)]
pub(crate) struct MeshEntry {
    pub class: u32,
    pub cap_tris: u32,
    pub chunk: u32,
    /// First triangle of the range in its chunk.
    pub first_tri: u32,
}

impl MeshEntry {
    pub fn bytes(&self) -> u64 {
        self.cap_tris as u64 * TRIANGLE_BYTES
    }
}

/// One arena chunk: vertex and index buffers of `cap_tris` triangles, ranges carved from
/// the bottom up to `top`.
#[derive(Debug)]
pub(crate) struct Chunk {
    pub vertices: wgpu::Buffer,
    pub indices: wgpu::Buffer,
    /// Its index among the chunks, for the emit kernel.
    pub params: wgpu::Buffer,
    /// Emit's group 1 over this chunk.
    pub emit_bg: wgpu::BindGroup,
    pub cap_tris: u64,
    pub top: u64,
}

/// The chunks and the free ranges per class.
#[derive(Debug, Default)]
pub(crate) struct MeshPool {
    pub chunks: Vec<Chunk>,
    pub free: Vec<Vec<MeshEntry>>,
    /// Ranges carved from a chunk (each counts once), for tests of steady-state reuse.
    pub created: u64,
    /// Ranges handed out from a free list.
    pub reused: u64,
    /// Bytes held by ranges in use (published or being emitted).
    pub used_bytes: u64,
}

fn chunk_buffers(ctx: &GpuContext, cap: u64, index: u32, layout: &wgpu::BindGroupLayout) -> Chunk {
    let usage = wgpu::BufferUsages::STORAGE | wgpu::BufferUsages::COPY_SRC | wgpu::BufferUsages::COPY_DST;
    let vertices = make(
        ctx,
        "occlude mesh arena vertices",
        cap * 3 * size_of::<GpuVertex>() as u64,
        usage | wgpu::BufferUsages::VERTEX,
    );
    let indices = make(ctx, "occlude mesh arena indices", cap * 12, usage | wgpu::BufferUsages::INDEX);
    let params = make(
        ctx,
        "occlude mesh arena chunk",
        size_of::<ChunkParams>() as u64,
        wgpu::BufferUsages::UNIFORM | wgpu::BufferUsages::COPY_DST,
    );
    ctx.write(&params, 0, bytemuck::bytes_of(&ChunkParams { chunk: index, pad: [0; 3] }));
    let emit_bg = ctx.device.create_bind_group(&wgpu::BindGroupDescriptor {
        label: Some("occlude mesh arena emit"),
        layout,
        entries: &[
            wgpu::BindGroupEntry { binding: 0, resource: params.as_entire_binding() },
            wgpu::BindGroupEntry { binding: 1, resource: vertices.as_entire_binding() },
            wgpu::BindGroupEntry { binding: 2, resource: indices.as_entire_binding() },
        ],
    });
    Chunk { vertices, indices, params, emit_bg, cap_tris: cap, top: 0 }
}

impl MeshPool {
    /// Take a range of `class`: from the free list or carved from the
    /// last chunk, which grows ×2 (contents copied on the GPU in a submission of its own)
    /// up to the binding limit, past which a new chunk starts.
    pub fn take(
        &mut self,
        ctx: &GpuContext,
        cfg: &MeshBufferConfig,
        class: u32,
        layout: &wgpu::BindGroupLayout,
    ) -> Result<MeshEntry, GpuError> {
        if let Some(e) = self.free.get_mut(class as usize).and_then(|l| l.pop()) {
            self.reused += 1;
            self.used_bytes += e.bytes();
            return Ok(e);
        }
        let cap = cfg.capacity(class);
        let limit =
            ctx.caps.max_storage_binding_bytes.min(ctx.caps.max_buffer_bytes) / (3 * size_of::<GpuVertex>() as u64);
        if cap > limit || cap > u32::MAX as u64 {
            return Err(GpuError::Unsupported(format!(
                "a sector mesh of {cap} triangles exceeds the device's binding limit ({limit} triangles)"
            )));
        }
        let fits = |c: &Chunk| c.top + cap <= c.cap_tris;
        if !self.chunks.last().is_some_and(fits) {
            let grow = self.chunks.last().filter(|c| c.cap_tris < limit);
            match grow {
                Some(last) => {
                    let new_cap = (last.cap_tris * 2).max(last.top + cap).min(limit);
                    if last.top + cap <= new_cap {
                        let at = self.chunks.len() as u32 - 1;
                        let mut next = chunk_buffers(ctx, new_cap, at, layout);
                        let old = self.chunks.pop().expect("a last chunk");
                        let mut enc = ctx.device.create_command_encoder(&Default::default());
                        enc.copy_buffer_to_buffer(&old.vertices, 0, &next.vertices, 0, old.vertices.size());
                        enc.copy_buffer_to_buffer(&old.indices, 0, &next.indices, 0, old.indices.size());
                        ctx.submit(enc);
                        next.top = old.top;
                        self.chunks.push(next);
                    } else {
                        let at = self.chunks.len() as u32;
                        self.chunks.push(chunk_buffers(ctx, limit, at, layout));
                    }
                }
                // The first chunk starts small; once one chunk is at the limit, later ones
                // start there too (no copies of full-size chunks).
                None => {
                    let at = self.chunks.len() as u32;
                    let first = if at == 0 { cap.max(MIN_CHUNK_TRIS) } else { limit };
                    self.chunks.push(chunk_buffers(ctx, first.min(limit), at, layout));
                }
            }
        }
        let at = self.chunks.len() as u32 - 1;
        let c = self.chunks.last_mut().expect("a chunk with room");
        let e = MeshEntry { class, cap_tris: cap as u32, chunk: at, first_tri: c.top as u32 };
        c.top += cap;
        self.created += 1;
        self.used_bytes += e.bytes();
        Ok(e)
    }
    pub fn give(&mut self, e: MeshEntry) {
        let c = e.class as usize;
        if self.free.len() <= c {
            self.free.resize_with(c + 1, Vec::new);
        }
        self.used_bytes -= e.bytes();
        self.free[c].push(e);
    }
    /// Bytes of all chunks.
    pub fn bytes(&self) -> u64 {
        self.chunks.iter().map(|c| c.vertices.size() + c.indices.size() + c.params.size()).sum()
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn growth_policy_classes() {
        let c = MeshBufferConfig { initial_triangles: 100, grow_at_fill: 0.8, first_triangles_per_brick: 0 };
        assert_eq!(c.capacity(0), 100);
        assert_eq!(c.capacity(3), 800);
        assert_eq!(c.class_for(0), 0);
        assert_eq!(c.class_for(80), 0, "80 % fill still fits");
        assert_eq!(c.class_for(81), 1, "past 80 % the next class (×2)");
        assert_eq!(c.class_for(161), 2);
        assert_eq!(c.first_class(50), 0, "no estimate: class 0");
        let c = MeshBufferConfig { first_triangles_per_brick: 10, ..c };
        assert_eq!(c.first_class(8), 0, "80 triangles fit class 0");
        assert_eq!(c.first_class(9), 1);
        assert_eq!(c.first_class(u32::MAX), c.class_for(u32::MAX), "no overflow in the estimate");
    }
}

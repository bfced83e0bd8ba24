//! Size-class pools of per-sector mesh buffers.
//!
//! Class `k` holds `initial_triangles << k` triangles (3 vertices of 24 bytes and 3 u32
//! indices each). A sector starts in the class its brick count asks for
//! (`first_triangles_per_brick`) and keeps its buffer while it fits and its bricks do not
//! ask for more; when its last triangle count
//! passed `grow_at_fill` of the capacity it moves to the next class (×2) at its next
//! re-mesh; when the GPU's counter shows it overflowed, it is re-emitted at once into the
//! smallest class that fits under the fill limit, before it can be drawn. Released
//! buffers go back to their class's free list and are cleared by a compute kernel when
//! reused.

use crate::buffers::make;
use crate::device::GpuContext;
use crate::layout::{GpuVertex, SectorParams};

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

/// One sector's GPU mesh storage.
#[derive(Debug)]
pub(crate) struct MeshEntry {
    pub class: u32,
    pub cap_tris: u32,
    pub vertices: wgpu::Buffer,
    pub indices: wgpu::Buffer,
    pub params: wgpu::Buffer,
    pub emit_bg: wgpu::BindGroup,
    pub clear_bgs: [wgpu::BindGroup; 2],
}

impl MeshEntry {
    pub fn bytes(&self) -> u64 {
        self.vertices.size() + self.indices.size() + self.params.size()
    }
}

/// Free lists per class.
#[derive(Debug, Default)]
pub(crate) struct MeshPool {
    pub free: Vec<Vec<MeshEntry>>,
    /// Buffers created (each entry counts once), for tests of steady-state reuse.
    pub created: u64,
    /// Entries handed out from a free list.
    pub reused: u64,
}

impl MeshPool {
    /// Take an entry of `class`: from the free list (second value true: needs a clear) or new.
    pub fn take(
        &mut self,
        ctx: &GpuContext,
        cfg: &MeshBufferConfig,
        class: u32,
        emit_layout: &wgpu::BindGroupLayout,
        clear_layout: &wgpu::BindGroupLayout,
    ) -> (MeshEntry, bool) {
        if let Some(e) = self.free.get_mut(class as usize).and_then(|l| l.pop()) {
            self.reused += 1;
            return (e, true);
        }
        self.created += 1;
        let cap = cfg.capacity(class);
        let usage = wgpu::BufferUsages::STORAGE | wgpu::BufferUsages::COPY_SRC | wgpu::BufferUsages::COPY_DST;
        let vertices = make(
            ctx,
            "occlude sector vertices",
            cap * 3 * size_of::<GpuVertex>() as u64,
            usage | wgpu::BufferUsages::VERTEX,
        );
        let indices = make(ctx, "occlude sector indices", cap * 3 * 4, usage | wgpu::BufferUsages::INDEX);
        let params = make(
            ctx,
            "occlude sector params",
            size_of::<SectorParams>() as u64,
            wgpu::BufferUsages::UNIFORM | wgpu::BufferUsages::COPY_DST,
        );
        let emit_bg = ctx.device.create_bind_group(&wgpu::BindGroupDescriptor {
            label: Some("occlude sector emit"),
            layout: emit_layout,
            entries: &[
                wgpu::BindGroupEntry { binding: 0, resource: params.as_entire_binding() },
                wgpu::BindGroupEntry { binding: 1, resource: vertices.as_entire_binding() },
                wgpu::BindGroupEntry { binding: 2, resource: indices.as_entire_binding() },
            ],
        });
        let clear = |b: &wgpu::Buffer| {
            ctx.device.create_bind_group(&wgpu::BindGroupDescriptor {
                label: Some("occlude clear mesh buffer"),
                layout: clear_layout,
                entries: &[wgpu::BindGroupEntry { binding: 0, resource: b.as_entire_binding() }],
            })
        };
        let clear_bgs = [clear(&vertices), clear(&indices)];
        let cap_tris = cap.min(u32::MAX as u64) as u32;
        (MeshEntry { class, cap_tris, vertices, indices, params, emit_bg, clear_bgs }, false)
    }
    pub fn give(&mut self, e: MeshEntry) {
        let c = e.class as usize;
        if self.free.len() <= c {
            self.free.resize_with(c + 1, Vec::new);
        }
        self.free[c].push(e);
    }
    pub fn bytes(&self) -> u64 {
        self.free.iter().flatten().map(MeshEntry::bytes).sum()
    }
    /// Drop all pooled (free) buffers.
    pub fn trim(&mut self) {
        self.free.clear();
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

//! `#[repr(C)]` Pod mirrors of the WGSL structs, with size and offset asserts so a
//! change on either side fails to compile.

use bytemuck::{Pod, Zeroable};
use std::mem::{offset_of, size_of};

/// `FuseParams` in fusion_depth.wgsl.
#[repr(C)]
#[derive(Copy, Clone, Debug, Default, Pod, Zeroable)]
pub struct FuseParams {
    pub rot_x: [f32; 4],
    pub rot_y: [f32; 4],
    pub rot_z: [f32; 4],
    pub trans: [f32; 4],
    pub fx: f32,
    pub fy: f32,
    pub cx: f32,
    pub cy: f32,
    pub width: u32,
    pub height: u32,
    pub brick_count: u32,
    pub flags: u32,
    pub voxel_size_m: f32,
    pub trunc_m: f32,
    pub min_depth_m: f32,
    pub max_weight: f32,
    pub carve_weight: f32,
    pub pad: [f32; 3],
}
const _: () = {
    assert!(size_of::<FuseParams>() == 128);
    assert!(offset_of!(FuseParams, trans) == 48);
    assert!(offset_of!(FuseParams, fx) == 64);
    assert!(offset_of!(FuseParams, width) == 80);
    assert!(offset_of!(FuseParams, flags) == 92);
    assert!(offset_of!(FuseParams, voxel_size_m) == 96);
    assert!(offset_of!(FuseParams, carve_weight) == 112);
};

/// Flag bits of [`FuseParams::flags`] and [`PointParams::flags`].
pub const FLAG_CARVE: u32 = 1;
/// Inverse-depth-squared weighting.
pub const FLAG_INV_DEPTH_SQ: u32 = 2;
/// Depth kernels: the band follows the normal; the depth buffer holds the band scale
/// image after the depth image (`FusionConfig::normal_band`).
pub const FLAG_NORMAL_BAND: u32 = 4;

/// `DynParams` in fusion_dynamic.wgsl (the moving-object mechanisms; the camera and the
/// rest of the fusion config come in [`FuseParams`]).
#[repr(C)]
#[derive(Copy, Clone, Debug, Default, Pod, Zeroable)]
pub struct DynParams {
    pub max_depth_m: f32,
    /// Truncation + `confident_margin_voxels` × voxel size, metres.
    pub confident_m: f32,
    pub decay_weight: f32,
    pub reset_weight: f32,
    pub change_min_voxels: u32,
    pub flags: u32,
    pub pad: [u32; 2],
}
const _: () = {
    assert!(size_of::<DynParams>() == 32);
    assert!(offset_of!(DynParams, change_min_voxels) == 16);
    assert!(offset_of!(DynParams, flags) == 20);
};

/// Flag bit of [`DynParams::flags`]: change detection on.
pub const DYN_FLAG_DETECT: u32 = 1;
/// Bit of a visit entry for the dynamic kernel: the brick is inside a change window.
pub const VISIT_WINDOW_BIT: u32 = 1 << 31;
/// Bits of the dynamic kernel's per-brick outcome: judged changed (opens windows).
pub const OUT_TRIGGERED: u32 = 1;
/// Outcome bit: some voxel of the brick changed.
pub const OUT_CHANGED: u32 = 2;

/// `PointParams` in fusion_points.wgsl.
#[repr(C)]
#[derive(Copy, Clone, Debug, Default, Pod, Zeroable)]
pub struct PointParams {
    pub origin: [f32; 4],
    pub voxel_size_m: f32,
    pub trunc_m: f32,
    pub max_weight: f32,
    pub group_count: u32,
    pub flags: u32,
    pub inf_bits: u32,
    pub pad: [u32; 2],
}
const _: () = {
    assert!(size_of::<PointParams>() == 48);
    assert!(offset_of!(PointParams, voxel_size_m) == 16);
    assert!(offset_of!(PointParams, group_count) == 28);
    assert!(offset_of!(PointParams, inf_bits) == 36);
};

/// `Group` in fusion_points.wgsl: one brick and its range of rays.
#[repr(C)]
#[derive(Copy, Clone, Debug, Default, Pod, Zeroable)]
pub struct PointGroup {
    pub slot: u32,
    pub start: u32,
    pub end: u32,
    pub pad: u32,
}
const _: () = assert!(size_of::<PointGroup>() == 16);

/// `MeshParams` in mesh.wgsl.
#[repr(C)]
#[derive(Copy, Clone, Debug, Default, Pod, Zeroable)]
pub struct MeshParams {
    pub voxel_size_m: f32,
    pub min_weight: f32,
    pub brick_count: u32,
    pub sector_count: u32,
}
const _: () = {
    assert!(size_of::<MeshParams>() == 16);
    assert!(offset_of!(MeshParams, brick_count) == 8);
};

/// `MeshBrick` in mesh.wgsl.
#[repr(C)]
#[derive(Copy, Clone, Debug, Default, Pod, Zeroable)]
pub struct MeshBrick {
    pub slot: u32,
    pub key: [i32; 3],
}
const _: () = {
    assert!(size_of::<MeshBrick>() == 16);
    assert!(offset_of!(MeshBrick, key) == 4);
};

/// `SectorParams` in mesh.wgsl: one per dirty sector of a mesh update, in one storage
/// array.
#[repr(C)]
#[derive(Copy, Clone, Debug, Default, Pod, Zeroable)]
pub struct SectorParams {
    /// Triangles its range holds; emit writes nothing past it.
    pub capacity_tris: u32,
    /// First triangle of its range in its arena chunk.
    pub first_tri: u32,
    /// Its arena chunk.
    pub chunk: u32,
    /// [`SECTOR_SKIP`]: emit nothing for it (no target, or not being re-emitted).
    pub flags: u32,
}
const _: () = assert!(size_of::<SectorParams>() == 16);

/// [`SectorParams::flags`] bit: emit skips the sector.
pub const SECTOR_SKIP: u32 = 1;

/// `ChunkParams` in mesh.wgsl: which arena chunk an emit dispatch writes.
#[repr(C)]
#[derive(Copy, Clone, Debug, Default, Pod, Zeroable)]
pub struct ChunkParams {
    pub chunk: u32,
    pub pad: [u32; 3],
}
const _: () = assert!(size_of::<ChunkParams>() == 16);

/// One emitted vertex: position and normal, metres / unit (24 bytes, `Float32x3` × 2).
#[repr(C)]
#[derive(Copy, Clone, Debug, Default, PartialEq, Pod, Zeroable)]
pub struct GpuVertex {
    pub position: [f32; 3],
    pub normal: [f32; 3],
}
const _: () = assert!(size_of::<GpuVertex>() == 24);

impl GpuVertex {
    /// Vertex buffer layout for drawing sector meshes directly.
    pub const ATTRIBUTES: [wgpu::VertexAttribute; 2] = wgpu::vertex_attr_array![0 => Float32x3, 1 => Float32x3];
    /// Layout for a render pipeline.
    pub fn layout() -> wgpu::VertexBufferLayout<'static> {
        wgpu::VertexBufferLayout {
            array_stride: size_of::<GpuVertex>() as u64,
            step_mode: wgpu::VertexStepMode::Vertex,
            attributes: &Self::ATTRIBUTES,
        }
    }
}

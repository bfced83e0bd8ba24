//! The synchronous `Reconstruction` of occlude-core behind an opaque handle: fuse depth
//! or points, re-mesh on demand, read mesh events and copy meshes into caller buffers.

use crate::engine_types::OccludeBackend;
use crate::ffi::{
    depth_samples, put, put_required, read_intrinsics, read_pose, read_sized, slice, write_sized, OccludeIntrinsics,
    OccludeSectorKey, OccludeTiming, SizedStruct,
};
use crate::status::{copy_string_out, guard, invalid, set_last_error, Fail, OccludeStatus};
use glam::Vec3;
use occlude_core::{
    export, DepthSamples, DepthView, FusionConfig, IntegrateStats, LodConfig, MapConfig, Mesh, PointCloud, SectorKey,
    Weighting,
};
use occlude_gpu::{BackendPreference, DeviceConfig};
use std::collections::BTreeSet;
use std::ffi::{c_char, CStr};

/// Map configuration plus fusion parameters; get the defaults from
/// `occlude_config_default` (after setting `struct_size`) and change what you need.
#[repr(C)]
#[derive(Copy, Clone, Debug, PartialEq)]
pub struct OccludeConfig {
    /// `sizeof(OccludeConfig)`: set it before passing the struct to any call.
    pub struct_size: u32,
    /// Voxel edge, metres. Default 0.02.
    pub voxel_size_m: f32,
    /// Sector edge in bricks of 8³ voxels. Default 8.
    pub sector_bricks: i32,
    /// Truncation band half-width in voxels. Default 4.
    pub truncation_voxels: f32,
    /// Weight cap. Default 64.
    pub max_weight: f32,
    /// Voxels with less weight give no triangles. Default 1.
    pub min_weight_for_mesh: f32,
    /// Depth beyond this is invalid, metres. Default 5.
    pub max_depth_m: f32,
    /// Depth below this is invalid, metres. Default 0.1.
    pub min_depth_m: f32,
    /// Non-zero: weight observations by 1/z² (relative to 1 m). Default 0.
    pub depth_weighting: u32,
    /// Allocation casts every n-th pixel in x and y. Default 4.
    pub allocation_stride_px: u32,
    /// Free-space carving weight per observation; 0 disables. Default 0.
    pub carve_weight: f32,
    /// An `OccludeBackend`: where fusion and meshing run. `GPU` falls back to the CPU
    /// when no adapter can be used (`occlude_backend` says what runs,
    /// `occlude_fallback_reason` why). Default `CPU` (also for callers whose
    /// `struct_size` predates the field).
    pub backend: u32,
}

impl OccludeConfig {
    fn defaults() -> Self {
        let m = MapConfig::default();
        let f = FusionConfig::default();
        OccludeConfig {
            struct_size: std::mem::size_of::<OccludeConfig>() as u32,
            voxel_size_m: m.voxel_size_m,
            sector_bricks: m.sector_bricks,
            truncation_voxels: f.truncation_voxels,
            max_weight: f.max_weight,
            min_weight_for_mesh: f.min_weight_for_mesh,
            max_depth_m: f.max_depth_m,
            min_depth_m: f.min_depth_m,
            depth_weighting: u32::from(f.weighting == Weighting::InverseDepthSquared),
            allocation_stride_px: f.allocation_stride_px,
            carve_weight: f.carve_weight,
            backend: OccludeBackend::Cpu as u32,
        }
    }
    fn split(&self) -> (MapConfig, FusionConfig) {
        (
            MapConfig { voxel_size_m: self.voxel_size_m, sector_bricks: self.sector_bricks },
            FusionConfig {
                truncation_voxels: self.truncation_voxels,
                max_weight: self.max_weight,
                min_weight_for_mesh: self.min_weight_for_mesh,
                max_depth_m: self.max_depth_m,
                min_depth_m: self.min_depth_m,
                weighting: if self.depth_weighting != 0 { Weighting::InverseDepthSquared } else { Weighting::Constant },
                allocation_stride_px: self.allocation_stride_px,
                carve_weight: self.carve_weight,
                ..Default::default()
            },
        )
    }
}

// SAFETY: integers and floats only, `struct_size` first.
unsafe impl SizedStruct for OccludeConfig {
    const NAME: &'static str = "OccludeConfig";
    // The first published version ended before `backend`.
    const MIN_SIZE: usize = std::mem::offset_of!(OccludeConfig, backend);
    fn set_size(&mut self, size: u32) {
        self.struct_size = size;
    }
}

/// What one integration did.
#[repr(C)]
#[derive(Copy, Clone, Debug, Default, PartialEq)]
pub struct OccludeIntegrateStats {
    /// Pixels (points) used.
    pub valid: u64,
    /// Pixels (points) skipped: 0, NaN or out of range.
    pub invalid: u64,
    /// Bricks newly allocated.
    pub bricks_allocated: u64,
    /// Bricks visited by the kernel.
    pub bricks_visited: u64,
    /// Bricks whose voxels changed.
    pub bricks_changed: u64,
    /// Allocation time, ms.
    pub allocate_ms: f64,
    /// Integration time, ms.
    pub integrate_ms: f64,
}

impl From<IntegrateStats> for OccludeIntegrateStats {
    fn from(s: IntegrateStats) -> Self {
        OccludeIntegrateStats {
            valid: s.valid as u64,
            invalid: s.invalid as u64,
            bricks_allocated: s.bricks_allocated as u64,
            bricks_visited: s.bricks_visited as u64,
            bricks_changed: s.bricks_changed as u64,
            allocate_ms: s.allocate_ms,
            integrate_ms: s.integrate_ms,
        }
    }
}

/// What happened to a sector's mesh.
#[repr(C)]
#[derive(Copy, Clone, Debug, PartialEq, Eq)]
pub enum OccludeMeshEventKind {
    /// The sector has a mesh for the first time (or again after a removal).
    Added = 0,
    /// The sector's mesh was rebuilt.
    Updated = 1,
    /// The sector's mesh is gone; drop it.
    Removed = 2,
}

/// One sector mesh event from `occlude_update_mesh`.
#[repr(C)]
#[derive(Copy, Clone, Debug, PartialEq, Eq)]
pub struct OccludeMeshEvent {
    /// The sector.
    pub key: OccludeSectorKey,
    /// Added, updated or removed.
    pub kind: OccludeMeshEventKind,
    /// Triangles in the sector's mesh now (0 when removed).
    pub triangle_count: u32,
    /// Vertices in the sector's mesh now (0 when removed).
    pub vertex_count: u32,
    /// Map version of the sector the mesh was built from (0 when removed).
    pub version: u64,
}

/// Bytes held by a reconstruction.
#[repr(C)]
#[derive(Copy, Clone, Debug, Default, PartialEq, Eq)]
pub struct OccludeMemory {
    /// Voxel pool capacity.
    pub voxels_bytes: u64,
    /// Voxels of live bricks.
    pub live_voxels_bytes: u64,
    /// Sector mesh buffers.
    pub mesh_bytes: u64,
    /// Hash map, sector index, lists.
    pub overhead_bytes: u64,
    /// Allocated bricks.
    pub bricks: u64,
    /// Sectors with at least one brick.
    pub sectors: u64,
}

/// Opaque reconstruction handle: create with `occlude_create`, free with `occlude_destroy`.
/// A handle may be used from any thread, but from one thread at a time (not locked).
pub struct OccludeReconstruction {
    pub(crate) recon: occlude_core::Reconstruction,
    /// Why a GPU request runs on the CPU (empty: it does not).
    fallback_reason: String,
    /// Sectors that currently have a mesh, as announced to the caller.
    announced: BTreeSet<SectorKey>,
    /// Events of the last `occlude_update_mesh`.
    events: Vec<OccludeMeshEvent>,
    /// The welded merged mesh, built on demand and dropped when the meshes change.
    merged: Option<Mesh>,
    /// The mesh of the last `occlude_build_lod_mesh`, kept until the next one.
    lod_mesh: Option<Mesh>,
    points_buf: Vec<Vec3>,
    /// Packed copies of strided depth images.
    scratch_u16: Vec<u16>,
    scratch_f32: Vec<f32>,
    poisoned: bool,
}

impl std::fmt::Debug for OccludeReconstruction {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("OccludeReconstruction").field("frames", &self.recon.frames()).finish_non_exhaustive()
    }
}

/// Run an export body on a handle; a panic poisons the handle.
///
/// # Safety
/// `handle` must be null or a live pointer from `occlude_create`, not used concurrently.
pub(crate) unsafe fn with_handle(
    handle: *mut OccludeReconstruction,
    f: impl FnOnce(&mut OccludeReconstruction) -> Result<(), Fail>,
) -> OccludeStatus {
    // SAFETY: the caller guarantees `handle` is null or valid and exclusively ours.
    let Some(h) = (unsafe { handle.as_mut() }) else {
        set_last_error("handle is null".into());
        return OccludeStatus::InvalidArgument;
    };
    if h.poisoned {
        set_last_error("handle is unusable after an internal error (panic); destroy it".into());
        return OccludeStatus::Panic;
    }
    let status = guard(|| f(h));
    if status == OccludeStatus::Panic {
        // SAFETY: as above; the closure's borrow ended with `guard`.
        if let Some(h) = unsafe { handle.as_mut() } {
            h.poisoned = true;
        }
    }
    status
}

/// Fill `*config` with the defaults (the Rust `MapConfig::default()` and
/// `FusionConfig::default()`). Set `config->struct_size = sizeof *config` first: at most
/// that many bytes are written (`OCCLUDE_STATUS_STRUCT_SIZE` when it is too small).
///
/// # Safety
/// `config` must be null or valid for `config->struct_size` bytes.
#[no_mangle]
pub unsafe extern "C" fn occlude_config_default(config: *mut OccludeConfig) -> OccludeStatus {
    // SAFETY: caller's contract.
    guard(|| unsafe { write_sized(config, OccludeConfig::defaults(), "config") })
}

/// Create a reconstruction. `config` may be null for the defaults. On success `*out`
/// holds a new handle; on failure it is set to null.
///
/// # Safety
/// `config` must be null or readable; `out` writable.
#[no_mangle]
pub unsafe extern "C" fn occlude_create(
    config: *const OccludeConfig,
    out: *mut *mut OccludeReconstruction,
) -> OccludeStatus {
    guard(|| {
        if out.is_null() {
            return Err(invalid("out is null"));
        }
        // SAFETY: `out` is non-null and writable.
        unsafe { *out = std::ptr::null_mut() };
        // SAFETY: caller's contract.
        let cfg = if config.is_null() {
            OccludeConfig::defaults()
        } else {
            unsafe { read_sized(config, OccludeConfig::defaults(), "config") }?
        };
        let (map, fusion) = cfg.split();
        let (backend, reason) =
            occlude_gpu::open_backend(map, fusion, preference(cfg.backend)?, &DeviceConfig::default())?;
        let recon = occlude_core::Reconstruction::with_backend(backend)?;
        // SAFETY: as above.
        unsafe { *out = Box::into_raw(OccludeReconstruction::boxed(recon, reason)) };
        Ok(())
    })
}

/// What `occlude_gpu::open_backend` is asked for: `GPU` falls back to the CPU, as for the engine.
fn preference(backend: u32) -> Result<BackendPreference, Fail> {
    match backend {
        x if x == OccludeBackend::Cpu as u32 => Ok(BackendPreference::Cpu),
        x if x == OccludeBackend::Gpu as u32 => Ok(BackendPreference::Auto),
        x => Err(invalid(format!("backend must be an OccludeBackend value, got {x}"))),
    }
}

impl OccludeReconstruction {
    fn boxed(recon: occlude_core::Reconstruction, fallback_reason: Option<String>) -> Box<Self> {
        Box::new(OccludeReconstruction {
            recon,
            fallback_reason: fallback_reason.unwrap_or_default(),
            announced: BTreeSet::new(),
            events: Vec::new(),
            merged: None,
            lod_mesh: None,
            points_buf: Vec::new(),
            scratch_u16: Vec::new(),
            scratch_f32: Vec::new(),
            poisoned: false,
        })
    }
}

/// Save the map (voxels, map and fusion configuration) atomically to a map file: the
/// format `occlude_engine_save` writes and `occlude_engine_load` reads. `path` is
/// NUL-terminated UTF-8. A second save to the same path running at the same time fails
/// with `OCCLUDE_STATUS_IO` instead of racing.
///
/// # Safety
/// `handle` from `occlude_create`/`occlude_load`; `path` null or a valid NUL-terminated string.
#[no_mangle]
pub unsafe extern "C" fn occlude_save(handle: *mut OccludeReconstruction, path: *const c_char) -> OccludeStatus {
    // SAFETY: caller's contract.
    unsafe {
        with_handle(handle, |h| {
            if path.is_null() {
                return Err(invalid("path is null"));
            }
            let path = CStr::from_ptr(path).to_str().map_err(|_| invalid("path is not valid UTF-8"))?;
            h.recon.save(std::path::Path::new(path))?;
            Ok(())
        })
    }
}

/// Load a map file written by `occlude_save` or `occlude_engine_save` into a new handle
/// (map and fusion configuration from the file). The whole file is verified first
/// (`OCCLUDE_STATUS_FORMAT` for a damaged or foreign file, `OCCLUDE_STATUS_IO` when it
/// cannot be read); on failure `*out` is null. Every sector is dirty: the next
/// `occlude_update_mesh` meshes the whole map.
///
/// # Safety
/// `path` null or a valid NUL-terminated string; `out` writable.
#[no_mangle]
pub unsafe extern "C" fn occlude_load(path: *const c_char, out: *mut *mut OccludeReconstruction) -> OccludeStatus {
    guard(|| {
        if out.is_null() {
            return Err(invalid("out is null"));
        }
        // SAFETY: `out` is non-null and writable.
        unsafe { *out = std::ptr::null_mut() };
        if path.is_null() {
            return Err(invalid("path is null"));
        }
        // SAFETY: caller's contract.
        let path = unsafe { CStr::from_ptr(path) }.to_str().map_err(|_| invalid("path is not valid UTF-8"))?;
        let recon = occlude_core::Reconstruction::load(std::path::Path::new(path))?;
        // SAFETY: as above.
        unsafe { *out = Box::into_raw(OccludeReconstruction::boxed(recon, None)) };
        Ok(())
    })
}

/// Destroy a handle (null is accepted and ignored). The handle must not be used afterwards.
///
/// # Safety
/// `handle` must be null or from `occlude_create` and not destroyed before.
#[no_mangle]
pub unsafe extern "C" fn occlude_destroy(handle: *mut OccludeReconstruction) -> OccludeStatus {
    guard(|| {
        if !handle.is_null() {
            // SAFETY: the pointer came from Box::into_raw in occlude_create.
            drop(unsafe { Box::from_raw(handle) });
        }
        Ok(())
    })
}

/// Fuse a `uint16` depth image: `width × height` samples (from `intrinsics`), row-major,
/// row 0 at the top, metres = value × `depth_scale_m` (0.001 for millimetres; 0 =
/// invalid). Rows start `row_stride_bytes` apart (0: packed, `2 * width`; ARFoundation's
/// `XRCpuImage` plane `rowStride`), and `depth_bytes` bytes are readable at `depth`
/// (at least `(height - 1) * stride + 2 * width`). `world_from_camera` is 16 doubles,
/// row-major. `stats_out` may be null. The frame is validated first; on error the map
/// is unchanged. Packed images are read in place (no copy); the buffer may be reused as
/// soon as the call returns.
///
/// # Safety
/// Pointers must be valid for the sizes given (`depth` for `depth_bytes` bytes,
/// `world_from_camera` for 16 doubles); `stats_out` null or writable.
#[no_mangle]
#[allow(clippy::too_many_arguments)]
pub unsafe extern "C" fn occlude_integrate_depth_u16(
    handle: *mut OccludeReconstruction,
    depth: *const u16,
    depth_bytes: usize,
    row_stride_bytes: usize,
    intrinsics: *const OccludeIntrinsics,
    depth_scale_m: f32,
    world_from_camera: *const f64,
    timestamp_s: f64,
    camera_id: u32,
    stats_out: *mut OccludeIntegrateStats,
) -> OccludeStatus {
    // SAFETY: caller's contract, forwarded to each helper.
    unsafe {
        with_handle(handle, |h| {
            let k = read_intrinsics(intrinsics)?;
            let pose = read_pose(world_from_camera)?;
            let data = depth_samples(depth, depth_bytes, row_stride_bytes, &k, &mut h.scratch_u16)?;
            let view = DepthView {
                intrinsics: k,
                depth: DepthSamples::U16 { data, scale_m: depth_scale_m },
                world_from_camera: pose,
                timestamp_s,
                camera_id,
            };
            let s = h.recon.integrate(view)?;
            put(stats_out, s.into());
            Ok(())
        })
    }
}

/// Fuse a `float` depth image in metres (0, NaN and ±inf = invalid); rows start
/// `row_stride_bytes` apart (0: packed, `4 * width`). Otherwise as
/// [`occlude_integrate_depth_u16`].
///
/// # Safety
/// As [`occlude_integrate_depth_u16`].
#[no_mangle]
#[allow(clippy::too_many_arguments)]
pub unsafe extern "C" fn occlude_integrate_depth_f32(
    handle: *mut OccludeReconstruction,
    depth: *const f32,
    depth_bytes: usize,
    row_stride_bytes: usize,
    intrinsics: *const OccludeIntrinsics,
    world_from_camera: *const f64,
    timestamp_s: f64,
    camera_id: u32,
    stats_out: *mut OccludeIntegrateStats,
) -> OccludeStatus {
    // SAFETY: caller's contract, forwarded to each helper.
    unsafe {
        with_handle(handle, |h| {
            let k = read_intrinsics(intrinsics)?;
            let pose = read_pose(world_from_camera)?;
            let data = depth_samples(depth, depth_bytes, row_stride_bytes, &k, &mut h.scratch_f32)?;
            let view = DepthView {
                intrinsics: k,
                depth: DepthSamples::F32(data),
                world_from_camera: pose,
                timestamp_s,
                camera_id,
            };
            let s = h.recon.integrate(view)?;
            put(stats_out, s.into());
            Ok(())
        })
    }
}

/// Fuse `point_count` points (`xyz`: 3 floats each, world frame, metres) along rays from
/// `origin` (3 floats). `stats_out` may be null.
///
/// # Safety
/// `xyz` valid for `3 * point_count` floats, `origin` for 3; `stats_out` null or writable.
#[no_mangle]
pub unsafe extern "C" fn occlude_integrate_points(
    handle: *mut OccludeReconstruction,
    xyz: *const f32,
    point_count: usize,
    origin: *const f32,
    timestamp_s: f64,
    stats_out: *mut OccludeIntegrateStats,
) -> OccludeStatus {
    // SAFETY: caller's contract, forwarded to each helper.
    unsafe {
        with_handle(handle, |h| {
            let n = point_count.checked_mul(3).ok_or_else(|| invalid("point_count overflows"))?;
            let src = slice(xyz, n, "xyz")?;
            let o = slice(origin, 3, "origin")?;
            let mut points = std::mem::take(&mut h.points_buf);
            points.clear();
            points.extend(src.chunks_exact(3).map(|p| Vec3::new(p[0], p[1], p[2])));
            let cloud = PointCloud { points, origin: Vec3::new(o[0], o[1], o[2]), timestamp_s };
            let result = h.recon.integrate_points(&cloud);
            h.points_buf = cloud.points;
            let s = result?;
            put(stats_out, s.into());
            Ok(())
        })
    }
}

/// Re-mesh every sector dirtied since the last call and record the mesh events
/// (sorted by kind order of occurrence: updates/additions by key, then removals by key).
/// `*event_count_out` receives the number of events; read them with
/// `occlude_mesh_events`. Events are kept until the next `occlude_update_mesh`.
///
/// # Safety
/// `event_count_out` null or writable.
#[no_mangle]
pub unsafe extern "C" fn occlude_update_mesh(
    handle: *mut OccludeReconstruction,
    event_count_out: *mut usize,
) -> OccludeStatus {
    // SAFETY: caller's contract.
    unsafe {
        with_handle(handle, |h| {
            let up = h.recon.update_mesh()?;
            h.events.clear();
            for &k in &up.updated {
                let kind =
                    if h.announced.insert(k) { OccludeMeshEventKind::Added } else { OccludeMeshEventKind::Updated };
                let m = h.recon.meshes().sector_mesh(k);
                h.events.push(OccludeMeshEvent {
                    key: OccludeSectorKey::of(k),
                    kind,
                    triangle_count: m.map_or(0, |m| m.triangle_count() as u32),
                    vertex_count: m.map_or(0, |m| m.positions.len() as u32),
                    version: h.recon.meshes().sector_version(k).unwrap_or(0),
                });
            }
            for &k in &up.removed {
                if h.announced.remove(&k) {
                    h.events.push(OccludeMeshEvent {
                        key: OccludeSectorKey::of(k),
                        kind: OccludeMeshEventKind::Removed,
                        triangle_count: 0,
                        vertex_count: 0,
                        version: 0,
                    });
                }
            }
            if !up.updated.is_empty() || !up.removed.is_empty() {
                h.merged = None;
            }
            put(event_count_out, h.events.len());
            Ok(())
        })
    }
}

/// Copy the events of the last `occlude_update_mesh` into `events` (room for
/// `capacity`). `*written_out` receives the number copied. Returns
/// `OCCLUDE_STATUS_BUFFER_SIZE` (copying nothing) when `capacity` is too small.
///
/// # Safety
/// `events` valid for `capacity` writes (may be null when `capacity` is 0);
/// `written_out` null or writable.
#[no_mangle]
pub unsafe extern "C" fn occlude_mesh_events(
    handle: *mut OccludeReconstruction,
    events: *mut OccludeMeshEvent,
    capacity: usize,
    written_out: *mut usize,
) -> OccludeStatus {
    // SAFETY: caller's contract.
    unsafe {
        with_handle(handle, |h| {
            put(written_out, 0);
            let n = h.events.len();
            if capacity < n {
                return Err(Fail(
                    OccludeStatus::BufferSize,
                    format!("events buffer holds {capacity}, need {n} (see occlude_update_mesh's count)"),
                ));
            }
            if n > 0 {
                if events.is_null() {
                    return Err(invalid("events is null"));
                }
                std::ptr::copy_nonoverlapping(h.events.as_ptr(), events, n);
            }
            put(written_out, n);
            Ok(())
        })
    }
}

/// Sizes of a mesh, for sizing caller buffers: vertices (3 floats each for positions and
/// for normals) and indices (3 per triangle).
fn mesh_sizes(m: Option<&Mesh>) -> (usize, usize) {
    m.map_or((0, 0), |m| (m.positions.len(), m.indices.len()))
}

/// Copy a mesh into caller buffers.
///
/// # Safety
/// Pointers valid for their capacities (positions/normals: `3 * vertex_capacity` floats,
/// normals may be null; indices: `index_capacity`); out pointers null or writable.
#[allow(clippy::too_many_arguments)]
unsafe fn copy_mesh(
    m: Option<&Mesh>,
    positions: *mut f32,
    normals: *mut f32,
    vertex_capacity: usize,
    indices: *mut u32,
    index_capacity: usize,
    vertices_written: *mut usize,
    indices_written: *mut usize,
) -> Result<(), Fail> {
    // SAFETY: caller's contract throughout.
    unsafe {
        put(vertices_written, 0);
        put(indices_written, 0);
        let (nv, ni) = mesh_sizes(m);
        if vertex_capacity < nv || index_capacity < ni {
            return Err(Fail(
                OccludeStatus::BufferSize,
                format!(
                    "mesh needs {nv} vertices and {ni} indices, buffers hold {vertex_capacity} and {index_capacity}"
                ),
            ));
        }
        let Some(m) = m else { return Ok(()) };
        if nv > 0 && positions.is_null() {
            return Err(invalid("positions is null"));
        }
        if ni > 0 && indices.is_null() {
            return Err(invalid("indices is null"));
        }
        if nv > 0 {
            std::ptr::copy_nonoverlapping(m.positions.as_ptr().cast::<f32>(), positions, nv * 3);
            if !normals.is_null() {
                std::ptr::copy_nonoverlapping(m.normals.as_ptr().cast::<f32>(), normals, nv * 3);
            }
        }
        if ni > 0 {
            std::ptr::copy_nonoverlapping(m.indices.as_ptr(), indices, ni);
        }
        put(vertices_written, nv);
        put(indices_written, ni);
        Ok(())
    }
}

/// Vertex and index counts of one sector's mesh (both 0 when it has none).
///
/// # Safety
/// Out pointers null or writable.
#[no_mangle]
pub unsafe extern "C" fn occlude_sector_mesh_size(
    handle: *mut OccludeReconstruction,
    key: OccludeSectorKey,
    vertex_count_out: *mut usize,
    index_count_out: *mut usize,
) -> OccludeStatus {
    // SAFETY: caller's contract.
    unsafe {
        with_handle(handle, |h| {
            let (nv, ni) = mesh_sizes(h.recon.meshes().sector_mesh(key.core()));
            put(vertex_count_out, nv);
            put(index_count_out, ni);
            Ok(())
        })
    }
}

/// Copy one sector's mesh: `positions` and `normals` (may be null) get 3 floats per
/// vertex, `indices` 3 per triangle (counter-clockwise seen from free space, indices
/// local to the sector). Capacities are in vertices and indices. Returns
/// `OCCLUDE_STATUS_BUFFER_SIZE` (copying nothing) when a buffer is too small.
///
/// # Safety
/// As described; out pointers null or writable.
#[no_mangle]
#[allow(clippy::too_many_arguments)]
pub unsafe extern "C" fn occlude_copy_sector_mesh(
    handle: *mut OccludeReconstruction,
    key: OccludeSectorKey,
    positions: *mut f32,
    normals: *mut f32,
    vertex_capacity: usize,
    indices: *mut u32,
    index_capacity: usize,
    vertices_written: *mut usize,
    indices_written: *mut usize,
) -> OccludeStatus {
    // SAFETY: caller's contract.
    unsafe {
        with_handle(handle, |h| {
            copy_mesh(
                h.recon.meshes().sector_mesh(key.core()),
                positions,
                normals,
                vertex_capacity,
                indices,
                index_capacity,
                vertices_written,
                indices_written,
            )
        })
    }
}

fn merged(h: &mut OccludeReconstruction) -> &Mesh {
    h.merged.get_or_insert_with(|| h.recon.mesh())
}

/// Vertex and index counts of the merged mesh (all sectors, welded across borders).
/// The merged mesh is built here and cached until the next mesh change.
///
/// # Safety
/// Out pointers null or writable.
#[no_mangle]
pub unsafe extern "C" fn occlude_merged_mesh_size(
    handle: *mut OccludeReconstruction,
    vertex_count_out: *mut usize,
    index_count_out: *mut usize,
) -> OccludeStatus {
    // SAFETY: caller's contract.
    unsafe {
        with_handle(handle, |h| {
            let (nv, ni) = mesh_sizes(Some(merged(h)));
            put(vertex_count_out, nv);
            put(index_count_out, ni);
            Ok(())
        })
    }
}

/// Copy the merged mesh; buffers as in `occlude_copy_sector_mesh`.
///
/// # Safety
/// As `occlude_copy_sector_mesh`.
#[no_mangle]
#[allow(clippy::too_many_arguments)]
pub unsafe extern "C" fn occlude_copy_merged_mesh(
    handle: *mut OccludeReconstruction,
    positions: *mut f32,
    normals: *mut f32,
    vertex_capacity: usize,
    indices: *mut u32,
    index_capacity: usize,
    vertices_written: *mut usize,
    indices_written: *mut usize,
) -> OccludeStatus {
    // SAFETY: caller's contract.
    unsafe {
        with_handle(handle, |h| {
            copy_mesh(
                Some(merged(h)),
                positions,
                normals,
                vertex_capacity,
                indices,
                index_capacity,
                vertices_written,
                indices_written,
            )
        })
    }
}

/// Build the merged mesh with level of detail seen from `viewpoint` (3 floats, world
/// frame, metres): sectors from `distance1_m` away are meshed with cells of 2 voxels,
/// from `distance2_m` with cells of 4, crack-free at level borders (welded, built from
/// the map, not from the sector meshes of `occlude_update_mesh`). Distances must be
/// finite, >= 0 and increasing (`OCCLUDE_STATUS_INVALID_CONFIG` otherwise, as for a
/// non-finite viewpoint). `*vertex_count_out` / `*index_count_out` receive its sizes;
/// copy it with `occlude_copy_lod_mesh`. It is kept until the next call.
///
/// # Safety
/// `viewpoint` valid for 3 floats; out pointers null or writable.
#[no_mangle]
pub unsafe extern "C" fn occlude_build_lod_mesh(
    handle: *mut OccludeReconstruction,
    viewpoint: *const f32,
    distance1_m: f32,
    distance2_m: f32,
    vertex_count_out: *mut usize,
    index_count_out: *mut usize,
) -> OccludeStatus {
    // SAFETY: caller's contract.
    unsafe {
        with_handle(handle, |h| {
            put(vertex_count_out, 0);
            put(index_count_out, 0);
            let v = slice(viewpoint, 3, "viewpoint")?;
            let cfg = LodConfig { distances_m: [distance1_m, distance2_m], ..LodConfig::default() };
            let mesh = h.recon.mesh_lod(&cfg, Vec3::new(v[0], v[1], v[2]))?;
            let (nv, ni) = mesh_sizes(Some(&mesh));
            h.lod_mesh = Some(mesh);
            put(vertex_count_out, nv);
            put(index_count_out, ni);
            Ok(())
        })
    }
}

/// Copy the mesh of the last `occlude_build_lod_mesh` (nothing, both counts 0, before
/// the first); buffers as in `occlude_copy_sector_mesh`.
///
/// # Safety
/// As `occlude_copy_sector_mesh`.
#[no_mangle]
#[allow(clippy::too_many_arguments)]
pub unsafe extern "C" fn occlude_copy_lod_mesh(
    handle: *mut OccludeReconstruction,
    positions: *mut f32,
    normals: *mut f32,
    vertex_capacity: usize,
    indices: *mut u32,
    index_capacity: usize,
    vertices_written: *mut usize,
    indices_written: *mut usize,
) -> OccludeStatus {
    // SAFETY: caller's contract.
    unsafe {
        with_handle(handle, |h| {
            copy_mesh(
                h.lod_mesh.as_ref(),
                positions,
                normals,
                vertex_capacity,
                indices,
                index_capacity,
                vertices_written,
                indices_written,
            )
        })
    }
}

/// Write the merged mesh to a file; format from the extension (`.ply`, `.obj`, `.glb`).
/// `path` is NUL-terminated UTF-8.
///
/// # Safety
/// `path` null or a valid NUL-terminated string.
#[no_mangle]
pub unsafe extern "C" fn occlude_save_mesh(handle: *mut OccludeReconstruction, path: *const c_char) -> OccludeStatus {
    // SAFETY: caller's contract.
    unsafe {
        with_handle(handle, |h| {
            if path.is_null() {
                return Err(invalid("path is null"));
            }
            let path = CStr::from_ptr(path).to_str().map_err(|_| invalid("path is not valid UTF-8"))?;
            export::save(merged(h), std::path::Path::new(path))?;
            Ok(())
        })
    }
}

/// Memory held, by kind, and brick/sector counts.
///
/// # Safety
/// `out` writable.
#[no_mangle]
pub unsafe extern "C" fn occlude_memory(handle: *mut OccludeReconstruction, out: *mut OccludeMemory) -> OccludeStatus {
    // SAFETY: caller's contract.
    unsafe {
        with_handle(handle, |h| {
            let m = h.recon.memory();
            let v = OccludeMemory {
                voxels_bytes: m.voxels_bytes as u64,
                live_voxels_bytes: m.live_voxels_bytes as u64,
                mesh_bytes: m.mesh_bytes as u64,
                overhead_bytes: m.overhead_bytes as u64,
                bricks: h.recon.brick_count() as u64,
                sectors: h.recon.sector_keys().len() as u64,
            };
            put_required(out, v, "out")
        })
    }
}

/// Timing percentiles of a stage: `"fusion"`, `"fusion.allocate"`, `"fusion.integrate"`
/// or `"meshing"`. A stage with no samples yet gives all zeros.
///
/// # Safety
/// `stage` a valid NUL-terminated string; `out` writable.
#[no_mangle]
pub unsafe extern "C" fn occlude_timing(
    handle: *mut OccludeReconstruction,
    stage: *const c_char,
    out: *mut OccludeTiming,
) -> OccludeStatus {
    // SAFETY: caller's contract.
    unsafe {
        with_handle(handle, |h| {
            if stage.is_null() {
                return Err(invalid("stage is null"));
            }
            let stage = CStr::from_ptr(stage).to_str().map_err(|_| invalid("stage is not valid UTF-8"))?;
            // The reconstruction's stages, else the backend's own (GPU kernel times).
            let mut samples = h.recon.times().samples(stage);
            if samples.is_empty() {
                samples = h.recon.backend().stage_times().map_or(&[], |t| t.samples(stage));
            }
            let t = OccludeTiming::from(occlude_core::stats::percentiles(samples));
            put_required(out, t, "out")
        })
    }
}

/// The backend a reconstruction runs on (`CPU` after a GPU fallback).
///
/// # Safety
/// `handle` from `occlude_create`/`occlude_load`; `out` writable.
#[no_mangle]
pub unsafe extern "C" fn occlude_backend(
    handle: *mut OccludeReconstruction,
    out: *mut OccludeBackend,
) -> OccludeStatus {
    // SAFETY: caller's contract.
    unsafe {
        with_handle(handle, |h| {
            let b = if h.recon.backend().device_resident() { OccludeBackend::Gpu } else { OccludeBackend::Cpu };
            put_required(out, b, "out")
        })
    }
}

/// Why a reconstruction asked to run on the GPU runs on the CPU (no usable adapter); an
/// empty string when it does not. Copied as `occlude_last_error` copies.
///
/// # Safety
/// `handle` from `occlude_create`/`occlude_load`; `buffer` null or valid for `capacity`
/// bytes; `length_out` null or writable.
#[no_mangle]
pub unsafe extern "C" fn occlude_fallback_reason(
    handle: *mut OccludeReconstruction,
    buffer: *mut c_char,
    capacity: usize,
    length_out: *mut usize,
) -> OccludeStatus {
    // SAFETY: caller's contract.
    unsafe { with_handle(handle, |h| copy_string_out(&h.fallback_reason, buffer, capacity, length_out)) }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn panic_poisons_handle() {
        let mut h = std::ptr::null_mut();
        // SAFETY: valid out pointer; handle used only here.
        unsafe {
            assert_eq!(occlude_create(std::ptr::null(), &mut h), OccludeStatus::Ok);
            assert_eq!(with_handle(h, |_| panic!("inside")), OccludeStatus::Panic);
            let mut mem = OccludeMemory::default();
            assert_eq!(occlude_memory(h, &mut mem), OccludeStatus::Panic);
            assert_eq!(occlude_destroy(h), OccludeStatus::Ok);
        }
    }
}

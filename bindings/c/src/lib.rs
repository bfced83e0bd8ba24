//! C ABI for Occlude: an opaque reconstruction handle, depth/point integration, mesh
//! events and caller-owned mesh buffers. The header `include/occlude.h` is generated from
//! this file by cbindgen (`build.rs`) and checked against the committed copy by a test.
//!
//! Rules every export follows:
//! - it returns an `OccludeStatus`; `OCCLUDE_STATUS_OK` is 0;
//! - on failure the message is kept per thread and read with `occlude_last_error`;
//! - no panic crosses the boundary: each body runs under `catch_unwind`, a panic becomes
//!   `OCCLUDE_STATUS_PANIC`, and the handle it happened on refuses further use
//!   (everything but `occlude_destroy` returns `OCCLUDE_STATUS_PANIC`);
//! - null pointers and inconsistent sizes are rejected with
//!   `OCCLUDE_STATUS_INVALID_ARGUMENT`; invalid input never touches the map.
//!
//! Frames: poses are `world_from_camera`, row-major 4×4, metres; the camera frame is
//! OpenCV's (x right, y down, z forward); depth is z-depth. See `README.md` for Unity.

use glam::{IVec3, Vec3};
use occlude_core::{
    export, DepthSamples, DepthView, Error, FusionConfig, IntegrateStats, Intrinsics, MapConfig, Mesh, PointCloud,
    Pose, SectorKey, Weighting,
};
use std::cell::RefCell;
use std::collections::BTreeSet;
use std::ffi::{c_char, CStr};
use std::panic::{catch_unwind, AssertUnwindSafe};

/// Result of every call. Stable numbers: new codes are only ever appended.
#[repr(C)]
#[derive(Copy, Clone, Debug, PartialEq, Eq)]
pub enum OccludeStatus {
    /// Success.
    Ok = 0,
    /// A null pointer, a zero/inconsistent size, or an unknown enum value.
    InvalidArgument = 1,
    /// The pose is not a finite rigid transform (NaN, non-orthonormal, reflection, bad bottom row).
    InvalidPose = 2,
    /// Intrinsics are unusable (focal length ≤ 0 or non-finite, zero image size).
    InvalidIntrinsics = 3,
    /// A buffer is too small (copy-out) or does not match its declared shape (input).
    BufferSize = 4,
    /// The depth frame has no usable depth at all; nothing was integrated.
    NoValidDepth = 5,
    /// A configuration value is out of its documented range.
    InvalidConfig = 6,
    /// A point cloud contains non-finite values.
    InvalidPointCloud = 7,
    /// Reading or writing a file failed.
    Io = 8,
    /// A Rust panic was caught (a bug); the handle is unusable and should be destroyed.
    Panic = 9,
}

/// Map configuration plus fusion parameters; get the defaults from
/// `occlude_config_default` and change what you need.
#[repr(C)]
#[derive(Copy, Clone, Debug, PartialEq)]
pub struct OccludeConfig {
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
}

impl OccludeConfig {
    fn defaults() -> Self {
        let m = MapConfig::default();
        let f = FusionConfig::default();
        OccludeConfig {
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

/// Pinhole intrinsics in pixels (OpenCV: pixel centres at integer coordinates).
#[repr(C)]
#[derive(Copy, Clone, Debug, PartialEq)]
pub struct OccludeIntrinsics {
    /// Image width, pixels.
    pub width: u32,
    /// Image height, pixels.
    pub height: u32,
    /// Focal length x, pixels.
    pub fx: f32,
    /// Focal length y, pixels.
    pub fy: f32,
    /// Principal point x, pixels.
    pub cx: f32,
    /// Principal point y, pixels.
    pub cy: f32,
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

/// A sector's integer coordinates (a sector spans `sector_bricks · 8` voxels per axis).
#[repr(C)]
#[derive(Copy, Clone, Debug, Default, PartialEq, Eq, PartialOrd, Ord)]
pub struct OccludeSectorKey {
    /// x.
    pub x: i32,
    /// y.
    pub y: i32,
    /// z.
    pub z: i32,
}

impl OccludeSectorKey {
    fn core(self) -> SectorKey {
        SectorKey(IVec3::new(self.x, self.y, self.z))
    }
    fn of(k: SectorKey) -> Self {
        OccludeSectorKey { x: k.0.x, y: k.0.y, z: k.0.z }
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

/// Percentiles of one stage's timings, ms.
#[repr(C)]
#[derive(Copy, Clone, Debug, Default, PartialEq)]
pub struct OccludeTiming {
    /// Median.
    pub p50_ms: f64,
    /// 95th percentile.
    pub p95_ms: f64,
    /// 99th percentile.
    pub p99_ms: f64,
    /// Maximum.
    pub max_ms: f64,
    /// Samples.
    pub count: u64,
}

/// Opaque reconstruction handle: create with `occlude_create`, free with `occlude_destroy`.
/// A handle may be used from any thread, but from one thread at a time.
pub struct OccludeReconstruction {
    recon: occlude_core::Reconstruction,
    /// Sectors that currently have a mesh, as announced to the caller.
    announced: BTreeSet<SectorKey>,
    /// Events of the last `occlude_update_mesh`.
    events: Vec<OccludeMeshEvent>,
    /// The welded merged mesh, built on demand and dropped when the meshes change.
    merged: Option<Mesh>,
    points_buf: Vec<Vec3>,
    poisoned: bool,
}

impl std::fmt::Debug for OccludeReconstruction {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("OccludeReconstruction").field("frames", &self.recon.frames).finish_non_exhaustive()
    }
}

thread_local! {
    static LAST_ERROR: RefCell<String> = const { RefCell::new(String::new()) };
}

fn set_last_error(msg: String) {
    LAST_ERROR.with(|e| *e.borrow_mut() = msg);
}

/// An error inside an export: its status and message.
struct Fail(OccludeStatus, String);

impl From<Error> for Fail {
    fn from(e: Error) -> Self {
        let status = match e {
            Error::InvalidPose(_) => OccludeStatus::InvalidPose,
            Error::InvalidIntrinsics(_) => OccludeStatus::InvalidIntrinsics,
            Error::BufferSize { .. } => OccludeStatus::BufferSize,
            Error::NoValidDepth { .. } => OccludeStatus::NoValidDepth,
            Error::InvalidConfig(_) => OccludeStatus::InvalidConfig,
            Error::InvalidPointCloud(_) => OccludeStatus::InvalidPointCloud,
            Error::Io { .. } => OccludeStatus::Io,
        };
        Fail(status, e.to_string())
    }
}

fn invalid(msg: impl Into<String>) -> Fail {
    Fail(OccludeStatus::InvalidArgument, msg.into())
}

fn panic_message(p: &(dyn std::any::Any + Send)) -> String {
    if let Some(s) = p.downcast_ref::<&str>() {
        (*s).to_string()
    } else if let Some(s) = p.downcast_ref::<String>() {
        s.clone()
    } else {
        "unknown panic payload".to_string()
    }
}

/// Run an export body: catch panics, record the message, return the status.
fn guard(f: impl FnOnce() -> Result<(), Fail>) -> OccludeStatus {
    match catch_unwind(AssertUnwindSafe(f)) {
        Ok(Ok(())) => OccludeStatus::Ok,
        Ok(Err(Fail(status, msg))) => {
            set_last_error(msg);
            status
        }
        Err(p) => {
            set_last_error(format!("internal error (panic): {}", panic_message(&*p)));
            OccludeStatus::Panic
        }
    }
}

/// Run an export body on a handle; a panic poisons the handle.
///
/// # Safety
/// `handle` must be null or a live pointer from `occlude_create`, not used concurrently.
unsafe fn with_handle(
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

/// Borrow `len` elements at `ptr`, rejecting null (an empty slice needs no pointer).
///
/// # Safety
/// `ptr` must be null or valid for reads of `len` elements.
unsafe fn slice<'a, T>(ptr: *const T, len: usize, what: &str) -> Result<&'a [T], Fail> {
    if len == 0 {
        return Ok(&[]);
    }
    if ptr.is_null() {
        return Err(invalid(format!("{what} is null")));
    }
    // SAFETY: non-null and valid for `len` reads per the caller's contract.
    Ok(unsafe { std::slice::from_raw_parts(ptr, len) })
}

/// Write through an optional out pointer.
///
/// # Safety
/// `ptr` must be null or valid for one write.
unsafe fn put<T>(ptr: *mut T, value: T) {
    // SAFETY: caller's contract.
    if let Some(p) = unsafe { ptr.as_mut() } {
        *p = value;
    }
}

/// Write through a required out pointer.
///
/// # Safety
/// `ptr` must be null or valid for one write.
unsafe fn put_required<T>(ptr: *mut T, value: T, what: &str) -> Result<(), Fail> {
    // SAFETY: caller's contract.
    match unsafe { ptr.as_mut() } {
        Some(p) => {
            *p = value;
            Ok(())
        }
        None => Err(invalid(format!("{what} is null"))),
    }
}

/// Copy the last error message of this thread into `buffer` (NUL-terminated, truncated
/// to `capacity - 1` bytes). `*length_out` (if not null) receives the full message
/// length in bytes without the NUL, so a caller can size the buffer. Returns
/// `OCCLUDE_STATUS_BUFFER_SIZE` when the message was truncated. The message stays until
/// the next failing call on this thread.
///
/// # Safety
/// `buffer` must be null or valid for `capacity` bytes; `length_out` null or writable.
#[no_mangle]
pub unsafe extern "C" fn occlude_last_error(
    buffer: *mut c_char,
    capacity: usize,
    length_out: *mut usize,
) -> OccludeStatus {
    guard(|| {
        let msg = LAST_ERROR.with(|e| e.borrow().clone());
        // SAFETY: caller's contract.
        unsafe { put(length_out, msg.len()) };
        if buffer.is_null() || capacity == 0 {
            return if msg.is_empty() { Ok(()) } else { Err(Fail(OccludeStatus::BufferSize, msg)) };
        }
        let n = msg.len().min(capacity - 1);
        // SAFETY: `buffer` is valid for `capacity` bytes and n + 1 <= capacity.
        unsafe {
            std::ptr::copy_nonoverlapping(msg.as_ptr(), buffer.cast::<u8>(), n);
            *buffer.add(n) = 0;
        }
        if n < msg.len() {
            Err(Fail(OccludeStatus::BufferSize, msg))
        } else {
            Ok(())
        }
    })
}

/// Library version (the crate version).
///
/// # Safety
/// Each pointer must be null or writable.
#[no_mangle]
pub unsafe extern "C" fn occlude_version(major: *mut u32, minor: *mut u32, patch: *mut u32) -> OccludeStatus {
    guard(|| {
        let parse = |s: &str| s.parse::<u32>().unwrap_or(0);
        // SAFETY: caller's contract.
        unsafe {
            put(major, parse(env!("CARGO_PKG_VERSION_MAJOR")));
            put(minor, parse(env!("CARGO_PKG_VERSION_MINOR")));
            put(patch, parse(env!("CARGO_PKG_VERSION_PATCH")));
        }
        Ok(())
    })
}

/// Fill `*config` with the defaults (the Rust `MapConfig::default()` and `FusionConfig::default()`).
///
/// # Safety
/// `config` must be null or writable.
#[no_mangle]
pub unsafe extern "C" fn occlude_config_default(config: *mut OccludeConfig) -> OccludeStatus {
    // SAFETY: caller's contract.
    guard(|| unsafe { put_required(config, OccludeConfig::defaults(), "config") })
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
        let cfg = unsafe { config.as_ref() }.copied().unwrap_or_else(OccludeConfig::defaults);
        let (map, fusion) = cfg.split();
        let recon = occlude_core::Reconstruction::new(map, fusion)?;
        let handle = Box::new(OccludeReconstruction {
            recon,
            announced: BTreeSet::new(),
            events: Vec::new(),
            merged: None,
            points_buf: Vec::new(),
            poisoned: false,
        });
        // SAFETY: as above.
        unsafe { *out = Box::into_raw(handle) };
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

/// Read a row-major 4×4 pose.
///
/// # Safety
/// `pose` must be null or readable for 16 doubles.
unsafe fn read_pose(pose: *const f64) -> Result<Pose, Fail> {
    // SAFETY: caller's contract.
    let m = unsafe { slice(pose, 16, "world_from_camera") }?;
    let mut rm = [0.0f64; 16];
    rm.copy_from_slice(m);
    Ok(Pose::from_row_major(&rm)?)
}

/// Read intrinsics and check the depth buffer length against them.
///
/// # Safety
/// `k` must be null or readable.
unsafe fn read_intrinsics(k: *const OccludeIntrinsics, depth_len: usize) -> Result<Intrinsics, Fail> {
    // SAFETY: caller's contract.
    let k = unsafe { k.as_ref() }.ok_or_else(|| invalid("intrinsics is null"))?;
    let k = Intrinsics { width: k.width, height: k.height, fx: k.fx, fy: k.fy, cx: k.cx, cy: k.cy };
    k.validate()?;
    if depth_len != k.pixels() {
        return Err(Error::BufferSize { what: "depth image", got: depth_len, expected: k.pixels() }.into());
    }
    Ok(k)
}

/// Fuse a frame read in place from the caller's buffer (no copy).
fn integrate_view(
    h: &mut OccludeReconstruction,
    view: DepthView<'_>,
    stats_out: *mut OccludeIntegrateStats,
) -> Result<(), Fail> {
    let s = h.recon.integrate(view)?;
    // SAFETY: the export's caller guarantees `stats_out` is null or writable.
    unsafe { put(stats_out, s.into()) };
    Ok(())
}

/// Fuse a `uint16` depth image (`width × height` samples, row-major, metres = value ×
/// `depth_scale_m`, 0 = invalid). `depth_len` is the number of samples (not bytes).
/// `world_from_camera` is 16 doubles, row-major. `stats_out` may be null. The frame is
/// validated first; on error the map is unchanged.
///
/// # Safety
/// Pointers must be valid for the sizes given (`depth` for `depth_len` samples,
/// `world_from_camera` for 16 doubles); `stats_out` null or writable.
#[no_mangle]
pub unsafe extern "C" fn occlude_integrate_depth_u16(
    handle: *mut OccludeReconstruction,
    depth: *const u16,
    depth_len: usize,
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
            let k = read_intrinsics(intrinsics, depth_len)?;
            let pose = read_pose(world_from_camera)?;
            let data = slice(depth, depth_len, "depth")?;
            let view = DepthView {
                intrinsics: k,
                depth: DepthSamples::U16 { data, scale_m: depth_scale_m },
                world_from_camera: pose,
                timestamp_s,
                camera_id,
            };
            integrate_view(h, view, stats_out)
        })
    }
}

/// Fuse a `float` depth image in metres (0, NaN and ±inf = invalid). Otherwise as
/// [`occlude_integrate_depth_u16`].
///
/// # Safety
/// As [`occlude_integrate_depth_u16`].
#[no_mangle]
pub unsafe extern "C" fn occlude_integrate_depth_f32(
    handle: *mut OccludeReconstruction,
    depth: *const f32,
    depth_len: usize,
    intrinsics: *const OccludeIntrinsics,
    world_from_camera: *const f64,
    timestamp_s: f64,
    camera_id: u32,
    stats_out: *mut OccludeIntegrateStats,
) -> OccludeStatus {
    // SAFETY: caller's contract, forwarded to each helper.
    unsafe {
        with_handle(handle, |h| {
            let k = read_intrinsics(intrinsics, depth_len)?;
            let pose = read_pose(world_from_camera)?;
            let data = slice(depth, depth_len, "depth")?;
            let view = DepthView {
                intrinsics: k,
                depth: DepthSamples::F32(data),
                world_from_camera: pose,
                timestamp_s,
                camera_id,
            };
            integrate_view(h, view, stats_out)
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
            let up = h.recon.update_mesh();
            h.events.clear();
            for &k in &up.updated {
                let kind =
                    if h.announced.insert(k) { OccludeMeshEventKind::Added } else { OccludeMeshEventKind::Updated };
                let m = h.recon.mesher.sector_mesh(k);
                h.events.push(OccludeMeshEvent {
                    key: OccludeSectorKey::of(k),
                    kind,
                    triangle_count: m.map_or(0, |m| m.triangle_count() as u32),
                    vertex_count: m.map_or(0, |m| m.positions.len() as u32),
                    version: h.recon.mesher.sector_version(k).unwrap_or(0),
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
            let (nv, ni) = mesh_sizes(h.recon.mesher.sector_mesh(key.core()));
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
                h.recon.mesher.sector_mesh(key.core()),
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
                bricks: h.recon.map.brick_count() as u64,
                sectors: h.recon.map.sector_keys().len() as u64,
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
            let p = occlude_core::stats::percentiles(h.recon.times.samples(stage));
            let t = OccludeTiming { p50_ms: p.p50, p95_ms: p.p95, p99_ms: p.p99, max_ms: p.max, count: p.count as u64 };
            put_required(out, t, "out")
        })
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn panics_become_status_and_message() {
        let s = guard(|| panic!("boom {}", 7));
        assert_eq!(s, OccludeStatus::Panic);
        let msg = LAST_ERROR.with(|e| e.borrow().clone());
        assert!(msg.contains("boom 7"), "{msg}");
    }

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

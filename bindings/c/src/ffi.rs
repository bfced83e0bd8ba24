//! Types both handles share and the pointer helpers every export uses: borrowed slices,
//! out pointers, sized structs (`struct_size`), strided depth, poses, paths.

use crate::status::{invalid, Fail, OccludeStatus};
use glam::IVec3;
use occlude_core::{Error, Intrinsics, Mesh, Pose, SectorKey};
use std::ffi::{c_char, CStr};
use std::path::PathBuf;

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
    pub(crate) fn core(self) -> SectorKey {
        SectorKey(IVec3::new(self.x, self.y, self.z))
    }
    pub(crate) fn of(k: SectorKey) -> Self {
        OccludeSectorKey { x: k.0.x, y: k.0.y, z: k.0.z }
    }
}

/// Three floats (a point or a box corner), metres.
#[repr(C)]
#[derive(Copy, Clone, Debug, Default, PartialEq)]
pub struct OccludeVec3 {
    /// x.
    pub x: f32,
    /// y.
    pub y: f32,
    /// z.
    pub z: f32,
}

impl From<glam::Vec3> for OccludeVec3 {
    fn from(v: glam::Vec3) -> Self {
        OccludeVec3 { x: v.x, y: v.y, z: v.z }
    }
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

impl From<occlude_core::stats::Percentiles> for OccludeTiming {
    fn from(p: occlude_core::stats::Percentiles) -> Self {
        OccludeTiming { p50_ms: p.p50, p95_ms: p.p95, p99_ms: p.p99, max_ms: p.max, count: p.count as u64 }
    }
}

/// A mesh owned by the library, read in place: `positions` and `normals` hold 3 floats
/// per vertex, `indices` 3 per triangle (counter-clockwise seen from free space, local
/// to this mesh). Pointers are null when the counts are 0. How long the memory stays
/// valid is said by the call that returned the view.
#[repr(C)]
#[derive(Copy, Clone, Debug, PartialEq, Eq)]
pub struct OccludeMeshView {
    /// `3 * vertex_count` floats.
    pub positions: *const f32,
    /// `3 * vertex_count` floats, unit normals pointing into free space.
    pub normals: *const f32,
    /// `index_count` vertex indices.
    pub indices: *const u32,
    /// Vertices.
    pub vertex_count: usize,
    /// Indices (3 per triangle).
    pub index_count: usize,
}

impl OccludeMeshView {
    pub(crate) const EMPTY: OccludeMeshView = OccludeMeshView {
        positions: std::ptr::null(),
        normals: std::ptr::null(),
        indices: std::ptr::null(),
        vertex_count: 0,
        index_count: 0,
    };
    /// A view of `m`; valid while `m` is neither dropped nor changed.
    pub(crate) fn of(m: &Mesh) -> Self {
        if m.positions.is_empty() && m.indices.is_empty() {
            return Self::EMPTY;
        }
        OccludeMeshView {
            positions: m.positions.as_ptr().cast::<f32>(),
            normals: m.normals.as_ptr().cast::<f32>(),
            indices: m.indices.as_ptr(),
            vertex_count: m.positions.len(),
            index_count: m.indices.len(),
        }
    }
}

/// Borrow `len` elements at `ptr`, rejecting null (an empty slice needs no pointer).
///
/// # Safety
/// `ptr` must be null or valid for reads of `len` elements.
pub(crate) unsafe fn slice<'a, T>(ptr: *const T, len: usize, what: &str) -> Result<&'a [T], Fail> {
    if len == 0 {
        return Ok(&[]);
    }
    if ptr.is_null() {
        return Err(invalid(format!("{what} is null")));
    }
    // SAFETY: non-null and valid for `len` reads per the caller's contract.
    Ok(unsafe { std::slice::from_raw_parts(ptr, len) })
}

/// Borrow `len` writable elements at `ptr` (caller-owned out arrays), rejecting null.
///
/// # Safety
/// `ptr` must be null or valid for writes of `len` elements, aliased by nothing else.
pub(crate) unsafe fn slice_mut<'a, T>(ptr: *mut T, len: usize, what: &str) -> Result<&'a mut [T], Fail> {
    if len == 0 {
        return Ok(&mut []);
    }
    if ptr.is_null() {
        return Err(invalid(format!("{what} is null")));
    }
    // SAFETY: non-null and valid for `len` writes per the caller's contract.
    Ok(unsafe { std::slice::from_raw_parts_mut(ptr, len) })
}

/// Write through an optional out pointer.
///
/// # Safety
/// `ptr` must be null or valid for one write.
pub(crate) unsafe fn put<T>(ptr: *mut T, value: T) {
    // SAFETY: caller's contract.
    if let Some(p) = unsafe { ptr.as_mut() } {
        *p = value;
    }
}

/// Write through a required out pointer.
///
/// # Safety
/// `ptr` must be null or valid for one write.
pub(crate) unsafe fn put_required<T>(ptr: *mut T, value: T, what: &str) -> Result<(), Fail> {
    // SAFETY: caller's contract.
    match unsafe { ptr.as_mut() } {
        Some(p) => {
            *p = value;
            Ok(())
        }
        None => Err(invalid(format!("{what} is null"))),
    }
}

/// A `#[repr(C)]` struct whose first field is `uint32_t struct_size`: the caller sets it
/// to `sizeof` its struct, so a library and a caller built against different headers
/// never read or write past the caller's struct. Fields are only ever appended;
/// `MIN_SIZE` is the size of the struct's first published version.
///
/// # Safety
/// Implementors hold only integers, floats and raw pointers (every bit pattern valid),
/// and start with the `u32` size field.
pub(crate) unsafe trait SizedStruct: Copy {
    /// Struct name for messages.
    const NAME: &'static str;
    /// Smallest `struct_size` accepted.
    const MIN_SIZE: usize;
    /// Set the size field.
    fn set_size(&mut self, size: u32);
}

fn struct_size_error(name: &str, got: usize, min: usize) -> Fail {
    Fail(
        OccludeStatus::StructSize,
        format!(
            "{name}.struct_size is {got}, this library needs at least {min}: set it to sizeof({name}) before the call"
        ),
    )
}

/// The caller's `struct_size` (checked against `T::MIN_SIZE`).
///
/// # Safety
/// `ptr` non-null and valid for reading its first 4 bytes.
unsafe fn caller_size<T: SizedStruct>(ptr: *const T) -> Result<usize, Fail> {
    // SAFETY: caller's contract; the size field is the first field.
    let size = unsafe { ptr.cast::<u32>().read() } as usize;
    if size < T::MIN_SIZE {
        return Err(struct_size_error(T::NAME, size, T::MIN_SIZE));
    }
    Ok(size)
}

/// Read a sized input struct: fields beyond the caller's `struct_size` (an older
/// caller) keep `defaults`; bytes beyond ours (a newer caller) are ignored.
///
/// # Safety
/// `ptr` null or valid for `struct_size` bytes.
pub(crate) unsafe fn read_sized<T: SizedStruct>(ptr: *const T, defaults: T, what: &str) -> Result<T, Fail> {
    if ptr.is_null() {
        return Err(invalid(format!("{what} is null")));
    }
    // SAFETY: caller's contract.
    let size = unsafe { caller_size(ptr) }?;
    let mut v = defaults;
    let n = size.min(std::mem::size_of::<T>());
    // SAFETY: `ptr` is valid for `size >= n` bytes, `v` for size_of::<T>() >= n; every
    // bit pattern is a valid T (trait contract).
    unsafe { std::ptr::copy_nonoverlapping(ptr.cast::<u8>(), (&mut v as *mut T).cast::<u8>(), n) };
    v.set_size(std::mem::size_of::<T>() as u32);
    Ok(v)
}

/// Write a sized output struct: at most the caller's `struct_size` bytes; afterwards
/// `struct_size` says how many bytes were filled.
///
/// # Safety
/// `ptr` null or valid for `struct_size` bytes of writes.
pub(crate) unsafe fn write_sized<T: SizedStruct>(ptr: *mut T, mut value: T, what: &str) -> Result<(), Fail> {
    if ptr.is_null() {
        return Err(invalid(format!("{what} is null")));
    }
    // SAFETY: caller's contract.
    let size = unsafe { caller_size(ptr) }?;
    let n = size.min(std::mem::size_of::<T>());
    value.set_size(n as u32);
    // SAFETY: `ptr` valid for `size >= n` bytes of writes.
    unsafe { std::ptr::copy_nonoverlapping((&value as *const T).cast::<u8>(), ptr.cast::<u8>(), n) };
    Ok(())
}

/// Read a row-major 4×4 pose.
///
/// # Safety
/// `pose` must be null or readable for 16 doubles.
pub(crate) unsafe fn read_pose(pose: *const f64) -> Result<Pose, Fail> {
    // SAFETY: caller's contract.
    let m = unsafe { slice(pose, 16, "world_from_camera") }?;
    let mut rm = [0.0f64; 16];
    rm.copy_from_slice(m);
    Ok(Pose::from_row_major(&rm)?)
}

/// Read and validate intrinsics.
///
/// # Safety
/// `k` must be null or readable.
pub(crate) unsafe fn read_intrinsics(k: *const OccludeIntrinsics) -> Result<Intrinsics, Fail> {
    // SAFETY: caller's contract.
    let k = unsafe { k.as_ref() }.ok_or_else(|| invalid("intrinsics is null"))?;
    let k = Intrinsics { width: k.width, height: k.height, fx: k.fx, fy: k.fy, cx: k.cx, cy: k.cy };
    k.validate()?;
    Ok(k)
}

/// A `width × height` depth image at `ptr` whose rows start `row_stride_bytes` apart
/// (0: packed, `width · sizeof(T)`), inside a buffer of `buffer_bytes`. Packed images
/// are borrowed in place; strided ones are copied row by row into `scratch`.
///
/// # Safety
/// `ptr` null or valid for `buffer_bytes` bytes of reads.
pub(crate) unsafe fn depth_samples<'a, T: Copy>(
    ptr: *const T,
    buffer_bytes: usize,
    row_stride_bytes: usize,
    k: &Intrinsics,
    scratch: &'a mut Vec<T>,
) -> Result<&'a [T], Fail> {
    let elem = std::mem::size_of::<T>();
    let (w, h) = (k.width as usize, k.height as usize);
    let row = w * elem;
    let stride = if row_stride_bytes == 0 { row } else { row_stride_bytes };
    if stride < row || stride % elem != 0 {
        return Err(invalid(format!(
            "row_stride_bytes {row_stride_bytes} must be 0 (packed) or a multiple of {elem} that is >= width * {elem} = {row}"
        )));
    }
    if ptr.is_null() {
        return Err(invalid("depth is null"));
    }
    if !ptr.is_aligned() {
        return Err(invalid(format!("depth is not aligned to {} bytes", std::mem::align_of::<T>())));
    }
    let need = h.saturating_sub(1).checked_mul(stride).and_then(|n| n.checked_add(row));
    match need {
        Some(need) if buffer_bytes >= need => {}
        _ => {
            return Err(Error::BufferSize {
                what: "depth image bytes ((height - 1) * row stride + width * sample size)",
                got: buffer_bytes,
                expected: need.unwrap_or(usize::MAX),
            }
            .into())
        }
    }
    if stride == row {
        // SAFETY: `ptr` is aligned and valid for `w * h` samples (checked above).
        return Ok(unsafe { std::slice::from_raw_parts(ptr, w * h) });
    }
    scratch.clear();
    scratch.reserve(w * h);
    for y in 0..h {
        // SAFETY: row y starts y * stride bytes in (a multiple of the sample size) and
        // its w samples end inside the buffer (checked above).
        let r = unsafe { std::slice::from_raw_parts(ptr.cast::<u8>().add(y * stride).cast::<T>(), w) };
        scratch.extend_from_slice(r);
    }
    Ok(scratch)
}

/// A NUL-terminated UTF-8 path.
///
/// # Safety
/// `path` null or a valid NUL-terminated string.
pub(crate) unsafe fn read_path(path: *const c_char, what: &str) -> Result<PathBuf, Fail> {
    if path.is_null() {
        return Err(invalid(format!("{what} is null")));
    }
    // SAFETY: caller's contract.
    let s = unsafe { CStr::from_ptr(path) }.to_str().map_err(|_| invalid(format!("{what} is not valid UTF-8")))?;
    Ok(PathBuf::from(s))
}

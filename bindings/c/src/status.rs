//! Status codes, the per-thread last-error message, the panic guard every export runs
//! under, and the version / status-string queries.

use occlude_core::Error;
use occlude_engine::EngineError;
use std::cell::RefCell;
use std::ffi::c_char;
use std::panic::{catch_unwind, AssertUnwindSafe};

/// Result of every call. Stable numbers: new codes are only ever appended, so treat an
/// unknown value as a failure (`occlude_status_string` names it "unknown status").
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
    /// Reading or writing a file (or the engine's sector store) failed.
    Io = 8,
    /// A Rust panic was caught (a bug); the handle is unusable and should be destroyed.
    Panic = 9,
    /// A sized struct's `struct_size` is smaller than this library needs (set it to
    /// `sizeof` the struct before the call); nothing was read or written.
    StructSize = 10,
    /// A map file is corrupt, truncated or of an incompatible format version.
    Format = 11,
    /// The backend failed (e.g. the GPU device was lost and fail-over is off).
    Backend = 12,
}

impl OccludeStatus {
    /// Every code, for `occlude_status_string` and the tests.
    const ALL: [OccludeStatus; 13] = [
        OccludeStatus::Ok,
        OccludeStatus::InvalidArgument,
        OccludeStatus::InvalidPose,
        OccludeStatus::InvalidIntrinsics,
        OccludeStatus::BufferSize,
        OccludeStatus::NoValidDepth,
        OccludeStatus::InvalidConfig,
        OccludeStatus::InvalidPointCloud,
        OccludeStatus::Io,
        OccludeStatus::Panic,
        OccludeStatus::StructSize,
        OccludeStatus::Format,
        OccludeStatus::Backend,
    ];

    /// NUL-terminated name (the header's enumerator) for `occlude_status_string`.
    fn name(self) -> &'static std::ffi::CStr {
        match self {
            OccludeStatus::Ok => c"OCCLUDE_STATUS_OK",
            OccludeStatus::InvalidArgument => c"OCCLUDE_STATUS_INVALID_ARGUMENT",
            OccludeStatus::InvalidPose => c"OCCLUDE_STATUS_INVALID_POSE",
            OccludeStatus::InvalidIntrinsics => c"OCCLUDE_STATUS_INVALID_INTRINSICS",
            OccludeStatus::BufferSize => c"OCCLUDE_STATUS_BUFFER_SIZE",
            OccludeStatus::NoValidDepth => c"OCCLUDE_STATUS_NO_VALID_DEPTH",
            OccludeStatus::InvalidConfig => c"OCCLUDE_STATUS_INVALID_CONFIG",
            OccludeStatus::InvalidPointCloud => c"OCCLUDE_STATUS_INVALID_POINT_CLOUD",
            OccludeStatus::Io => c"OCCLUDE_STATUS_IO",
            OccludeStatus::Panic => c"OCCLUDE_STATUS_PANIC",
            OccludeStatus::StructSize => c"OCCLUDE_STATUS_STRUCT_SIZE",
            OccludeStatus::Format => c"OCCLUDE_STATUS_FORMAT",
            OccludeStatus::Backend => c"OCCLUDE_STATUS_BACKEND",
        }
    }
}

thread_local! {
    static LAST_ERROR: RefCell<String> = const { RefCell::new(String::new()) };
}

pub(crate) fn set_last_error(msg: String) {
    LAST_ERROR.with(|e| *e.borrow_mut() = msg);
}

#[cfg(test)]
pub(crate) fn last_error_message() -> String {
    LAST_ERROR.with(|e| e.borrow().clone())
}

/// An error inside an export: its status and message.
#[derive(Debug)]
pub(crate) struct Fail(pub(crate) OccludeStatus, pub(crate) String);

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
            Error::InvalidSector(_) => OccludeStatus::Format,
            Error::Device { .. } | Error::Backend { .. } => OccludeStatus::Backend,
        };
        Fail(status, e.to_string())
    }
}

impl From<occlude_core::persist::PersistError> for Fail {
    fn from(e: occlude_core::persist::PersistError) -> Self {
        use occlude_core::persist::PersistError as P;
        match e {
            P::Core(c) => c.into(),
            P::Io { .. } => Fail(OccludeStatus::Io, e.to_string()),
            P::Format { .. } => Fail(OccludeStatus::Format, e.to_string()),
        }
    }
}

impl From<EngineError> for Fail {
    fn from(e: EngineError) -> Self {
        let status = match e {
            EngineError::Core(c) => return c.into(),
            EngineError::InvalidConfig(_) => OccludeStatus::InvalidConfig,
            EngineError::Io { .. } | EngineError::Store(_) => OccludeStatus::Io,
            EngineError::Format { .. } => OccludeStatus::Format,
            EngineError::Backend { .. } | EngineError::Device { .. } => OccludeStatus::Backend,
        };
        Fail(status, e.to_string())
    }
}

pub(crate) fn invalid(msg: impl Into<String>) -> Fail {
    Fail(OccludeStatus::InvalidArgument, msg.into())
}

pub(crate) fn panic_message(p: &(dyn std::any::Any + Send)) -> String {
    if let Some(s) = p.downcast_ref::<&str>() {
        (*s).to_string()
    } else if let Some(s) = p.downcast_ref::<String>() {
        s.clone()
    } else {
        "unknown panic payload".to_string()
    }
}

/// Run an export body: catch panics, record the message, return the status.
pub(crate) fn guard(f: impl FnOnce() -> Result<(), Fail>) -> OccludeStatus {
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

/// Copy a UTF-8 message into a caller buffer (NUL-terminated, truncated to
/// `capacity - 1` bytes); `*length_out` gets the full length. A truncated copy (or
/// `capacity` 0 with a non-empty message) is `BUFFER_SIZE`.
///
/// # Safety
/// `buffer` null or valid for `capacity` bytes; `length_out` null or writable.
pub(crate) unsafe fn copy_string_out(
    msg: &str,
    buffer: *mut c_char,
    capacity: usize,
    length_out: *mut usize,
) -> Result<(), Fail> {
    // SAFETY: caller's contract.
    unsafe { crate::ffi::put(length_out, msg.len()) };
    let truncated = || {
        Fail(
            OccludeStatus::BufferSize,
            format!("buffer of {capacity} bytes holds less than the {} bytes + NUL of the text", msg.len()),
        )
    };
    if buffer.is_null() || capacity == 0 {
        return if msg.is_empty() { Ok(()) } else { Err(truncated()) };
    }
    let n = msg.len().min(capacity - 1);
    // SAFETY: `buffer` is valid for `capacity` bytes and n + 1 <= capacity.
    unsafe {
        std::ptr::copy_nonoverlapping(msg.as_ptr(), buffer.cast::<u8>(), n);
        *buffer.add(n) = 0;
    }
    if n < msg.len() {
        Err(truncated())
    } else {
        Ok(())
    }
}

/// Copy the last error message of this thread into `buffer` (NUL-terminated, truncated
/// to `capacity - 1` bytes). `*length_out` (if not null) receives the full message
/// length in bytes without the NUL, so a caller can size the buffer. Returns
/// `OCCLUDE_STATUS_BUFFER_SIZE` when the message was truncated (the message itself is
/// kept). The message stays until the next failing call on this thread.
///
/// # Safety
/// `buffer` must be null or valid for `capacity` bytes; `length_out` null or writable.
#[no_mangle]
pub unsafe extern "C" fn occlude_last_error(
    buffer: *mut c_char,
    capacity: usize,
    length_out: *mut usize,
) -> OccludeStatus {
    let msg = LAST_ERROR.with(|e| e.borrow().clone());
    // Not through `guard`: a failure here must not replace the message being read.
    // SAFETY: caller's contract.
    match catch_unwind(AssertUnwindSafe(|| unsafe { copy_string_out(&msg, buffer, capacity, length_out) })) {
        Ok(Ok(())) => OccludeStatus::Ok,
        Ok(Err(Fail(s, _))) => s,
        Err(_) => OccludeStatus::Panic,
    }
}

/// The name of a status code (`"OCCLUDE_STATUS_IO"`), a static NUL-terminated string
/// that is never null and never freed; `"unknown status"` for a code this library does
/// not know (a newer library's code). Takes an `int` so any value is safe to pass.
#[no_mangle]
pub extern "C" fn occlude_status_string(status: i32) -> *const c_char {
    OccludeStatus::ALL.iter().find(|s| **s as i32 == status).map_or(c"unknown status".as_ptr(), |s| s.name().as_ptr())
}

/// Version of the library that runs (compare with the header's `OCCLUDE_VERSION_*`
/// macros, which say what the caller was compiled against: while the major version is
/// 0 the ABI is only compatible within one minor version).
///
/// # Safety
/// Each pointer must be null or writable.
#[no_mangle]
pub unsafe extern "C" fn occlude_version(major: *mut u32, minor: *mut u32, patch: *mut u32) -> OccludeStatus {
    guard(|| {
        let parse = |s: &str| s.parse::<u32>().unwrap_or(0);
        // SAFETY: caller's contract.
        unsafe {
            crate::ffi::put(major, parse(env!("CARGO_PKG_VERSION_MAJOR")));
            crate::ffi::put(minor, parse(env!("CARGO_PKG_VERSION_MINOR")));
            crate::ffi::put(patch, parse(env!("CARGO_PKG_VERSION_PATCH")));
        }
        Ok(())
    })
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn panics_become_status_and_message() {
        let s = guard(|| panic!("boom {}", 7));
        assert_eq!(s, OccludeStatus::Panic);
        assert!(last_error_message().contains("boom 7"));
    }

    #[test]
    fn every_status_has_its_header_name() {
        for (i, s) in OccludeStatus::ALL.iter().enumerate() {
            assert_eq!(*s as i32, i as i32, "codes are dense and append-only");
            // SAFETY: static NUL-terminated strings.
            let name = unsafe { std::ffi::CStr::from_ptr(occlude_status_string(*s as i32)) };
            assert!(name.to_str().is_ok_and(|n| n.starts_with("OCCLUDE_STATUS_")));
        }
        // SAFETY: as above.
        let unknown = unsafe { std::ffi::CStr::from_ptr(occlude_status_string(1000)) };
        assert_eq!(unknown.to_str().ok(), Some("unknown status"));
        // SAFETY: as above.
        let negative = unsafe { std::ffi::CStr::from_ptr(occlude_status_string(-1)) };
        assert_eq!(negative.to_str().ok(), Some("unknown status"));
    }
}

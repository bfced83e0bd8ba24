//! One error enum for the core crate. Every fallible public function returns it; user
//! input never panics.

/// Errors from validating input and operating on the map.
#[derive(Debug, thiserror::Error, Clone, PartialEq)]
pub enum Error {
    /// A pose had NaN/inf entries, a non-orthonormal rotation or a reflection.
    #[error("invalid pose: {0}")]
    InvalidPose(String),
    /// Intrinsics were unusable (zero/negative/NaN focal length, zero image size).
    #[error("invalid intrinsics: {0}")]
    InvalidIntrinsics(String),
    /// A buffer did not have the length its declared shape implies.
    #[error("buffer size mismatch: {what} has {got} elements, expected {expected}")]
    BufferSize {
        /// Which buffer.
        what: &'static str,
        /// Elements found.
        got: usize,
        /// Elements required.
        expected: usize,
    },
    /// A frame contained no usable depth at all; nothing was integrated.
    #[error("frame has no valid depth ({pixels} pixels, all invalid or out of range)")]
    NoValidDepth {
        /// Pixel count of the frame.
        pixels: usize,
    },
    /// A configuration value is out of its documented range.
    #[error("invalid config: {0}")]
    InvalidConfig(String),
    /// A point cloud had NaN/inf coordinates or mismatched lengths.
    #[error("invalid point cloud: {0}")]
    InvalidPointCloud(String),
    /// Sector voxels handed to a backend were malformed (word count, bricks outside the
    /// sector).
    #[error("invalid sector data: {0}")]
    InvalidSector(String),
    /// The device behind a backend can no longer be used (lost, out of device memory, its
    /// brick pool full): what it held may be gone, and a front end should move to the CPU
    /// backend.
    #[error("device fault ({backend}): {message}")]
    Device {
        /// Backend name ("gpu").
        backend: &'static str,
        /// What happened.
        message: String,
    },
    /// A backend failed in a way that is not a device fault.
    #[error("backend {backend}: {message}")]
    Backend {
        /// Backend name.
        backend: &'static str,
        /// What happened.
        message: String,
    },
    /// Writing an export failed.
    #[error("I/O error on {path}: {message}")]
    Io {
        /// File involved.
        path: String,
        /// OS message.
        message: String,
    },
}

/// Result alias for the core crate.
pub type Result<T, E = Error> = std::result::Result<T, E>;

impl Error {
    /// Whether this is a [`Error::Device`] fault (the backend's device is unusable).
    pub fn is_device_fault(&self) -> bool {
        matches!(self, Error::Device { .. })
    }
}

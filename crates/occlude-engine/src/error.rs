//! One error enum for the engine crate. User input never panics; every fallible public
//! function returns [`EngineError`].

use std::path::PathBuf;

/// Errors from the engine, its residency store and map files.
#[derive(Debug, thiserror::Error)]
pub enum EngineError {
    /// Bad input or config rejected by the core crate (pose, intrinsics, buffer size...).
    #[error(transparent)]
    Core(occlude_core::Error),
    /// The backend's device can no longer be used (lost, out of memory, pool full); the
    /// engine moves to the CPU backend when `fail_over_to_cpu` is set.
    #[error("device fault ({backend}): {message}")]
    Device {
        /// Backend name.
        backend: &'static str,
        /// What happened.
        message: String,
    },
    /// An engine config value is out of its documented range.
    #[error("invalid engine config: {0}")]
    InvalidConfig(String),
    /// A file operation failed.
    #[error("I/O error on {path}: {source}")]
    Io {
        /// File involved.
        path: PathBuf,
        /// OS error.
        #[source]
        source: std::io::Error,
    },
    /// The embedded sector store (redb) failed.
    #[error("sector store: {0}")]
    Store(String),
    /// A map file or a stored sector is not in the expected format, or its checksum fails.
    #[error("corrupt or incompatible data ({what}): {reason}")]
    Format {
        /// What was being read (a path or "sector (x, y, z)").
        what: String,
        /// Why it was rejected.
        reason: String,
    },
    /// A backend-specific failure that is not a device fault.
    #[error("backend {backend}: {message}")]
    Backend {
        /// Backend name.
        backend: &'static str,
        /// What happened.
        message: String,
    },
}

/// Result alias for the engine crate.
pub type Result<T, E = EngineError> = std::result::Result<T, E>;

impl From<occlude_core::Error> for EngineError {
    fn from(e: occlude_core::Error) -> Self {
        use occlude_core::Error as E;
        match e {
            E::Device { backend, message } => EngineError::Device { backend, message },
            E::Backend { backend, message } => EngineError::Backend { backend, message },
            e => EngineError::Core(e),
        }
    }
}

impl From<occlude_core::persist::PersistError> for EngineError {
    fn from(e: occlude_core::persist::PersistError) -> Self {
        use occlude_core::persist::PersistError as P;
        match e {
            P::Io { path, source } => EngineError::Io { path, source },
            P::Format { what, reason } => EngineError::Format { what, reason },
            P::Core(c) => EngineError::Core(c),
        }
    }
}

impl EngineError {
    /// Whether this error means the backend's device is unusable (the engine's cue to
    /// fail over to the CPU backend).
    pub fn is_device_fault(&self) -> bool {
        matches!(self, EngineError::Device { .. })
    }
    pub(crate) fn io(path: impl Into<PathBuf>, source: std::io::Error) -> Self {
        EngineError::Io { path: path.into(), source }
    }
    pub(crate) fn store(e: impl std::fmt::Display) -> Self {
        EngineError::Store(e.to_string())
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn device_faults_are_typed_not_strings() {
        let dev = EngineError::from(occlude_core::Error::Device { backend: "gpu", message: "lost".into() });
        assert!(matches!(dev, EngineError::Device { backend: "gpu", .. }) && dev.is_device_fault());
        let other = EngineError::from(occlude_core::Error::Backend { backend: "gpu", message: "device fault".into() });
        assert!(matches!(other, EngineError::Backend { .. }) && !other.is_device_fault());
        let input = EngineError::from(occlude_core::Error::InvalidConfig("x".into()));
        assert!(matches!(input, EngineError::Core(_)) && !input.is_device_fault());
    }
}

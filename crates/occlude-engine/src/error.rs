//! One error enum for the engine crate. User input never panics; every fallible public
//! function returns [`EngineError`].

use std::path::PathBuf;

/// Errors from the engine, its residency store and map files.
#[derive(Debug, thiserror::Error)]
pub enum EngineError {
    /// Bad input or config rejected by the core crate (pose, intrinsics, buffer size...).
    #[error(transparent)]
    Core(#[from] occlude_core::Error),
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
    /// A backend-specific failure (e.g. a GPU device lost).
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
    pub(crate) fn io(path: impl Into<PathBuf>, source: std::io::Error) -> Self {
        EngineError::Io { path: path.into(), source }
    }
    pub(crate) fn store(e: impl std::fmt::Display) -> Self {
        EngineError::Store(e.to_string())
    }
}

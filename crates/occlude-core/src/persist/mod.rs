//! Map persistence below the engine: the sector codec (one sector's voxels as a compact,
//! checksummed blob) and the map file (every sector of a map in one versioned, checksummed
//! file). [`crate::Reconstruction::save`] / [`crate::Reconstruction::load`] and the
//! engine's `save` / `load` read and write the same files, so a map saved from Python's
//! `Reconstruction` loads into the real-time engine and back.

pub mod codec;
mod file;

pub use file::{
    read_map_file, read_map_header, write_map_file, MapFileHeader, MapReader, SectorRecord, FORMAT_VERSION,
};

use crate::keys::{BrickKey, SectorKey, BRICK_VOXELS};
use std::path::PathBuf;

/// Errors from reading and writing sector blobs and map files.
#[derive(Debug, thiserror::Error)]
pub enum PersistError {
    /// A file operation failed.
    #[error("I/O error on {path}: {source}")]
    Io {
        /// File involved.
        path: PathBuf,
        /// OS error.
        #[source]
        source: std::io::Error,
    },
    /// A map file or a sector blob is not in the expected format, or its checksum fails.
    #[error("corrupt or incompatible data ({what}): {reason}")]
    Format {
        /// What was being read (a path or "sector (x, y, z)").
        what: String,
        /// Why it was rejected.
        reason: String,
    },
    /// The file's map or fusion config is invalid, or the map refused a sector.
    #[error(transparent)]
    Core(#[from] crate::Error),
}

/// Result alias for persistence.
pub type Result<T, E = PersistError> = std::result::Result<T, E>;

/// The voxels of one sector, in a backend-neutral form: brick keys (sorted) and their
/// 512 packed voxel words each, concatenated in the same order.
#[derive(Clone, Debug, PartialEq, Eq)]
pub struct SectorVoxels {
    /// The sector.
    pub key: SectorKey,
    /// Brick keys, sorted.
    pub bricks: Vec<BrickKey>,
    /// `bricks.len() × 512` voxel words.
    pub voxels: Vec<u32>,
}

impl SectorVoxels {
    /// Raw byte size of the voxel words.
    pub fn voxel_bytes(&self) -> usize {
        self.voxels.len() * 4
    }

    /// Check the shape before the voxels go anywhere: one 512-word block per brick, and
    /// every brick inside the sector (for sectors of `sector_bricks`³ bricks).
    pub fn check(&self, sector_bricks: i32) -> Result<()> {
        let what = || format!("sector {:?}", self.key.0.to_array());
        if self.voxels.len() != self.bricks.len() * BRICK_VOXELS {
            return Err(PersistError::Format {
                what: what(),
                reason: format!("{} voxel words for {} bricks", self.voxels.len(), self.bricks.len()),
            });
        }
        if let Some(b) = self.bricks.iter().find(|b| b.sector(sector_bricks) != self.key) {
            return Err(PersistError::Format {
                what: what(),
                reason: format!("brick {:?} lies outside the sector", b.0.to_array()),
            });
        }
        Ok(())
    }
}

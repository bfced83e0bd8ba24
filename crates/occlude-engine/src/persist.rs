//! Save / load of the whole map (every tier) in one versioned, checksummed file.
//!
//! Layout (little endian):
//! ```text
//! "OCCLMAP\0"            8 bytes magic
//! format version         u32 (= FORMAT_VERSION)
//! header length          u32, then the header as JSON (map + fusion config, counts)
//! per sector, sorted:    u64 mesh revision, u32 blob length, blob (see `codec`)
//! CRC-32                 u32 over every byte before it
//! "OCCLEND\0"            8 bytes
//! ```
//! Saving writes `<file>.tmp`, fsyncs it, renames it over the target and fsyncs the
//! folder, so an interrupted save leaves the previous file intact. Loading checks the
//! magic, version, length and CRC before it changes anything.

use crate::engine::Engine;
use crate::error::{EngineError, Result};
use occlude_core::{FusionConfig, MapConfig};
use std::io::Write;
use std::path::{Path, PathBuf};

/// Current map file version.
pub const FORMAT_VERSION: u32 = 1;
const MAGIC: &[u8; 8] = b"OCCLMAP\0";
const END: &[u8; 8] = b"OCCLEND\0";

/// The JSON header of a map file.
#[derive(Clone, Debug, PartialEq, serde::Serialize, serde::Deserialize)]
pub struct MapFileHeader {
    /// Map geometry the voxels belong to.
    pub map: MapConfig,
    /// Fusion parameters used to build it.
    pub fusion: FusionConfig,
    /// Number of sector records.
    pub sectors: u64,
    /// Frames fused into it so far.
    pub frames_fused: u64,
    /// Writer.
    pub writer: String,
}

fn tmp_path(path: &Path) -> PathBuf {
    let mut s = path.as_os_str().to_owned();
    s.push(".tmp");
    PathBuf::from(s)
}

/// Summary of a save.
#[derive(Copy, Clone, Debug, PartialEq, Eq, serde::Serialize)]
pub struct SaveReport {
    /// Sectors written.
    pub sectors: u64,
    /// File size, bytes.
    pub bytes: u64,
}

impl Engine {
    /// Save the whole map (resident, RAM-tier and disk-tier sectors) atomically.
    /// Queued frames are not part of the map; tick first to include them. A frame being
    /// fused in slices is finished first, so the file never holds part of a frame.
    pub fn save(&mut self, path: &Path) -> Result<SaveReport> {
        self.finish_fusion();
        let sectors = self.encoded_sectors()?;
        let header = MapFileHeader {
            map: self.config().map,
            fusion: self.config().fusion,
            sectors: sectors.len() as u64,
            frames_fused: self.frames_fused(),
            writer: format!("occlude-engine {}", env!("CARGO_PKG_VERSION")),
        };
        let json = serde_json::to_vec(&header)
            .map_err(|e| EngineError::Format { what: path.display().to_string(), reason: format!("header: {e}") })?;
        let tmp = tmp_path(path);
        let io = |e| EngineError::io(&tmp, e);
        let file = std::fs::File::create(&tmp).map_err(io)?;
        let mut w = std::io::BufWriter::with_capacity(1 << 20, file);
        let mut crc = crc32fast::Hasher::new();
        let mut total = 0u64;
        let mut put = |w: &mut std::io::BufWriter<std::fs::File>, b: &[u8]| -> std::io::Result<()> {
            crc.update(b);
            total += b.len() as u64;
            w.write_all(b)
        };
        put(&mut w, MAGIC).map_err(io)?;
        put(&mut w, &FORMAT_VERSION.to_le_bytes()).map_err(io)?;
        put(&mut w, &(json.len() as u32).to_le_bytes()).map_err(io)?;
        put(&mut w, &json).map_err(io)?;
        for (_, rev, blob) in &sectors {
            put(&mut w, &rev.to_le_bytes()).map_err(io)?;
            put(&mut w, &(blob.len() as u32).to_le_bytes()).map_err(io)?;
            put(&mut w, blob).map_err(io)?;
        }
        let c = crc.finalize();
        w.write_all(&c.to_le_bytes()).map_err(io)?;
        w.write_all(END).map_err(io)?;
        let file = w.into_inner().map_err(|e| EngineError::io(&tmp, e.into_error()))?;
        file.sync_all().map_err(io)?;
        drop(file);
        std::fs::rename(&tmp, path).map_err(|e| EngineError::io(path, e))?;
        if let Some(dir) = path.parent().filter(|d| !d.as_os_str().is_empty()) {
            // Make the rename itself durable.
            if let Ok(d) = std::fs::File::open(dir) {
                let _ = d.sync_all();
            }
        }
        Ok(SaveReport { sectors: sectors.len() as u64, bytes: total + 12 })
    }

    /// Load a map file into a fresh engine built from `config` and `backend`. The file's
    /// map geometry must equal `config.map`. Sectors arrive in the cold tiers and are
    /// restored as cameras need them, so loading respects the RAM budget.
    pub fn load(
        path: &Path,
        config: crate::config::EngineConfig,
        backend: Box<dyn crate::backend::FusionBackend>,
    ) -> Result<Engine> {
        let (header, records) = read_map_file(path)?;
        if header.map != config.map {
            return Err(EngineError::InvalidConfig(format!(
                "map file {} has map config {:?}, engine wants {:?}",
                path.display(),
                header.map,
                config.map
            )));
        }
        let mut e = Engine::new(config, backend)?;
        for (rev, blob) in records {
            let key = crate::codec::peek_key(&blob).ok_or_else(|| EngineError::Format {
                what: path.display().to_string(),
                reason: "sector record without a valid header".into(),
            })?;
            e.insert_cold(key, rev, blob)?;
        }
        e.set_frames_fused(header.frames_fused);
        Ok(e)
    }

    /// Load with the CPU backend.
    pub fn load_cpu(path: &Path, config: crate::config::EngineConfig) -> Result<Engine> {
        let backend = crate::backend::CpuBackend::new(config.map, config.fusion)?;
        Self::load(path, config, Box::new(backend))
    }
}

/// One sector record of a map file: mesh revision and encoded blob.
pub type SectorRecord = (u64, Vec<u8>);

/// Read and fully verify a map file: header and sector records `(revision, blob)`.
pub fn read_map_file(path: &Path) -> Result<(MapFileHeader, Vec<SectorRecord>)> {
    let bytes = std::fs::read(path).map_err(|e| EngineError::io(path, e))?;
    let fail = |reason: String| EngineError::Format { what: path.display().to_string(), reason };
    let min = 8 + 4 + 4 + 4 + 8;
    if bytes.len() < min || &bytes[..8] != MAGIC {
        return Err(fail("not an Occlude map file (bad magic or too short)".into()));
    }
    let n = bytes.len();
    if &bytes[n - 8..] != END {
        return Err(fail("truncated (end marker missing)".into()));
    }
    let body = &bytes[..n - 12];
    let stored = u32::from_le_bytes([bytes[n - 12], bytes[n - 11], bytes[n - 10], bytes[n - 9]]);
    if crc32fast::hash(body) != stored {
        return Err(fail("checksum mismatch (file damaged)".into()));
    }
    let u32_at = |at: usize| -> Result<u32> {
        body.get(at..at + 4)
            .map(|b| u32::from_le_bytes([b[0], b[1], b[2], b[3]]))
            .ok_or_else(|| fail("record runs past the end".into()))
    };
    let version = u32_at(8)?;
    if version != FORMAT_VERSION {
        return Err(fail(format!("format version {version}, this build reads {FORMAT_VERSION}")));
    }
    let hlen = u32_at(12)? as usize;
    let hjson = body.get(16..16 + hlen).ok_or_else(|| fail("header runs past the end".into()))?;
    let header: MapFileHeader = serde_json::from_slice(hjson).map_err(|e| fail(format!("header: {e}")))?;
    let mut at = 16 + hlen;
    // The header's count is untrusted: never reserve more records than the body can hold.
    let mut records = Vec::with_capacity((header.sectors as usize).min(body.len() / 12));
    while at < body.len() {
        let rev = body
            .get(at..at + 8)
            .map(|b| u64::from_le_bytes([b[0], b[1], b[2], b[3], b[4], b[5], b[6], b[7]]))
            .ok_or_else(|| fail("record runs past the end".into()))?;
        let len = u32_at(at + 8)? as usize;
        let blob = body.get(at + 12..at + 12 + len).ok_or_else(|| fail("record runs past the end".into()))?;
        records.push((rev, blob.to_vec()));
        at += 12 + len;
    }
    if records.len() as u64 != header.sectors {
        return Err(fail(format!("header says {} sectors, file has {}", header.sectors, records.len())));
    }
    Ok((header, records))
}

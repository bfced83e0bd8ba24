//! The map file (little endian):
//! ```text
//! "OCCLMAP\0"            8 bytes magic
//! format version         u32 (= FORMAT_VERSION)
//! header length          u32, then the header as JSON (map + fusion config, counts)
//! per sector, sorted:    u64 mesh revision, u32 blob length, blob (see `codec`)
//! CRC-32                 u32 over every byte before it
//! "OCCLEND\0"            8 bytes
//! ```
//! Writing goes through [`crate::atomic::write_atomic`]: a temp file unique to the save,
//! fsynced, renamed over the target, folder fsynced, under an advisory lock on
//! `<file>.lock`, so an interrupted save leaves the previous file intact and a second
//! concurrent save to the same file fails with a clear error instead of racing.
//!
//! Reading accepts regular files only (a FIFO, device or folder is refused before it is
//! read), checks magic, version, end marker and the header against the file size before it
//! reads on, bounds every record by the largest sector the header's geometry allows, and
//! streams records one at a time (no copy of the whole file); the CRC is checked at the end
//! and callers build nothing from a file that fails it.

use super::{codec, PersistError, Result};
use crate::config::{FusionConfig, MapConfig};
use std::io::{Read, Seek, SeekFrom, Write};
use std::path::Path;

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

/// Write a map file atomically: `records` are `(revision, blob)` in the order given
/// (callers sort them by sector key). Returns the file size in bytes.
pub fn write_map_file<'a>(
    path: &Path,
    header: &MapFileHeader,
    records: impl IntoIterator<Item = (u64, &'a [u8])>,
) -> Result<u64> {
    let json = serde_json::to_vec(header)
        .map_err(|e| PersistError::Format { what: path.display().to_string(), reason: format!("header: {e}") })?;
    let mut total = 0u64;
    crate::atomic::write_atomic(path, |w| {
        let mut crc = crc32fast::Hasher::new();
        let mut put = |w: &mut std::io::BufWriter<std::fs::File>, b: &[u8]| -> std::io::Result<()> {
            crc.update(b);
            total += b.len() as u64;
            w.write_all(b)
        };
        put(w, MAGIC)?;
        put(w, &FORMAT_VERSION.to_le_bytes())?;
        put(w, &(json.len() as u32).to_le_bytes())?;
        put(w, &json)?;
        for (rev, blob) in records {
            put(w, &rev.to_le_bytes())?;
            put(w, &(blob.len() as u32).to_le_bytes())?;
            put(w, blob)?;
        }
        w.write_all(&crc.finalize().to_le_bytes())?;
        w.write_all(END)
    })
    .map_err(|source| PersistError::Io { path: path.to_path_buf(), source })?;
    Ok(total + 12)
}

/// One sector record of a map file: mesh revision and encoded blob.
pub type SectorRecord = (u64, Vec<u8>);

/// Read and fully verify a map file: header and sector records `(revision, blob)`. Holds
/// every record in memory; [`MapReader`] streams instead, and [`read_map_header`]
/// reads only the header.
pub fn read_map_file(path: &Path) -> Result<(MapFileHeader, Vec<SectorRecord>)> {
    let mut reader = MapReader::open(path)?;
    // The header's count is untrusted, but `open` checked it against the file size.
    let mut records = Vec::with_capacity(reader.header.sectors as usize);
    while let Some(r) = reader.next_record()? {
        records.push(r);
    }
    reader.finish()?;
    Ok((reader.header, records))
}

/// Read a map file's header after the checks that need no more than the header (regular
/// file, magic, version, end marker, size against the sector count); the records and the
/// CRC are not read.
pub fn read_map_header(path: &Path) -> Result<MapFileHeader> {
    Ok(MapReader::open(path)?.header)
}

/// Longest header JSON accepted (a real one is a few hundred bytes).
const MAX_HEADER_BYTES: usize = 1 << 20;
/// Bytes of a record before its blob: revision and length.
const RECORD_HEAD: u64 = 12;
/// Bytes after the last record: CRC and end marker.
const TRAILER: u64 = 12;

/// Streaming, verifying reader of a map file.
pub struct MapReader<'a> {
    path: &'a Path,
    r: std::io::BufReader<std::fs::File>,
    crc: crc32fast::Hasher,
    header: MapFileHeader,
    /// Offset of the next unread byte.
    at: u64,
    /// Offset of the trailer (CRC + end marker).
    body_end: u64,
    stored_crc: u32,
    records_left: u64,
    max_blob: u64,
}

impl std::fmt::Debug for MapReader<'_> {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("MapReader")
            .field("path", &self.path)
            .field("at", &self.at)
            .field("records_left", &self.records_left)
            .finish_non_exhaustive()
    }
}

impl<'a> MapReader<'a> {
    pub fn fail(&self, reason: String) -> PersistError {
        PersistError::Format { what: self.path.display().to_string(), reason }
    }

    pub fn open(path: &'a Path) -> Result<MapReader<'a>> {
        let fail = |reason: String| PersistError::Format { what: path.display().to_string(), reason };
        let io = |source| PersistError::Io { path: path.to_path_buf(), source };
        // Refuse FIFOs, devices and folders before opening: opening a FIFO blocks until a
        // writer appears, and a device like /dev/zero never ends.
        let kind = |m: &std::fs::Metadata| -> Result<()> {
            if m.is_file() {
                Ok(())
            } else {
                Err(fail(format!("not a regular file ({:?}): map files must be regular files", m.file_type())))
            }
        };
        kind(&std::fs::metadata(path).map_err(io)?)?;
        let mut file = std::fs::File::open(path).map_err(io)?;
        let meta = file.metadata().map_err(io)?;
        kind(&meta)?;
        let len = meta.len();
        let min = 16 + TRAILER;
        let mut head = [0u8; 16];
        if len < min || file.read_exact(&mut head).is_err() || &head[..8] != MAGIC {
            return Err(fail("not an Occlude map file (bad magic or too short)".into()));
        }
        let version = u32::from_le_bytes([head[8], head[9], head[10], head[11]]);
        if version != FORMAT_VERSION {
            return Err(fail(format!("format version {version}, this build reads {FORMAT_VERSION}")));
        }
        let mut tail = [0u8; 12];
        file.seek(SeekFrom::Start(len - TRAILER)).map_err(io)?;
        file.read_exact(&mut tail).map_err(io)?;
        if &tail[4..] != END {
            return Err(fail("truncated (end marker missing)".into()));
        }
        let stored_crc = u32::from_le_bytes([tail[0], tail[1], tail[2], tail[3]]);
        let hlen = u32::from_le_bytes([head[12], head[13], head[14], head[15]]) as u64;
        if hlen > MAX_HEADER_BYTES as u64 || 16 + hlen > len - TRAILER {
            return Err(fail(format!("header length {hlen} runs past the end or over {MAX_HEADER_BYTES} bytes")));
        }
        file.seek(SeekFrom::Start(16)).map_err(io)?;
        let mut hjson = vec![0u8; hlen as usize];
        file.read_exact(&mut hjson).map_err(io)?;
        let header: MapFileHeader = serde_json::from_slice(&hjson).map_err(|e| fail(format!("header: {e}")))?;
        header.map.validate().map_err(|e| fail(format!("header: {e}")))?;
        let max_blob = codec::max_encoded_len(header.map.sector_bricks.pow(3) as usize) as u64;
        let body = len - TRAILER - 16 - hlen;
        let (min_rec, max_rec) = (RECORD_HEAD + codec::MIN_ENCODED_LEN as u64, RECORD_HEAD + max_blob);
        if header.sectors.checked_mul(min_rec).is_none_or(|b| b > body)
            || header.sectors.checked_mul(max_rec).is_some_and(|b| b < body)
        {
            return Err(fail(format!(
                "header says {} sectors, which cannot fill the {body} bytes of records in the file",
                header.sectors
            )));
        }
        let mut crc = crc32fast::Hasher::new();
        crc.update(&head);
        crc.update(&hjson);
        Ok(MapReader {
            path,
            r: std::io::BufReader::with_capacity(1 << 20, file),
            crc,
            records_left: header.sectors,
            header,
            at: 16 + hlen,
            body_end: len - TRAILER,
            stored_crc,
            max_blob,
        })
    }

    pub fn header(&self) -> &MapFileHeader {
        &self.header
    }

    fn read(&mut self, n: u64) -> Result<Vec<u8>> {
        if self.at + n > self.body_end {
            return Err(self.fail("record runs past the end".into()));
        }
        let mut b = vec![0u8; n as usize];
        self.r.read_exact(&mut b).map_err(|e| PersistError::Io { path: self.path.to_path_buf(), source: e })?;
        self.crc.update(&b);
        self.at += n;
        Ok(b)
    }

    /// The next record, or `None` after the header's count.
    pub fn next_record(&mut self) -> Result<Option<SectorRecord>> {
        if self.records_left == 0 {
            return Ok(None);
        }
        self.records_left -= 1;
        let r = self.record();
        r.map(Some).map_err(|e| self.damaged(e))
    }

    fn record(&mut self) -> Result<SectorRecord> {
        let h = self.read(RECORD_HEAD)?;
        let rev = u64::from_le_bytes([h[0], h[1], h[2], h[3], h[4], h[5], h[6], h[7]]);
        let len = u32::from_le_bytes([h[8], h[9], h[10], h[11]]) as u64;
        if len > self.max_blob {
            return Err(self.fail(format!("record of {len} bytes, a sector encodes to at most {}", self.max_blob)));
        }
        Ok((rev, self.read(len)?))
    }

    /// A malformed record is most likely damage: hash the rest of the body (in small
    /// chunks, nothing kept) and say "checksum mismatch" when the CRC fails, as a reader
    /// that checked the CRC first would; otherwise return `err` itself.
    fn damaged(&mut self, err: PersistError) -> PersistError {
        if !matches!(err, PersistError::Format { .. }) {
            return err;
        }
        match self.hash_rest() {
            Ok(true) => err,
            Ok(false) => self.fail("checksum mismatch (file damaged)".into()),
            Err(e) => e,
        }
    }

    /// Hash what is left of the body; true when the CRC matches.
    fn hash_rest(&mut self) -> Result<bool> {
        let mut buf = vec![0u8; 1 << 16];
        while self.at < self.body_end {
            let n = ((self.body_end - self.at) as usize).min(buf.len());
            self.r
                .read_exact(&mut buf[..n])
                .map_err(|e| PersistError::Io { path: self.path.to_path_buf(), source: e })?;
            self.crc.update(&buf[..n]);
            self.at += n as u64;
        }
        Ok(self.crc.clone().finalize() == self.stored_crc)
    }

    /// After the last record: CRC matches, no bytes left over.
    pub fn finish(&mut self) -> Result<()> {
        let left = self.body_end - self.at;
        if !self.hash_rest()? {
            return Err(self.fail("checksum mismatch (file damaged)".into()));
        }
        if left > 0 {
            return Err(self.fail(format!("header says {} sectors, but {left} bytes follow them", self.header.sectors)));
        }
        Ok(())
    }
}

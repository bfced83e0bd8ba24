//! Save / load of the whole engine map (every tier) in the map file format of
//! [`occlude_core::persist`], which `occlude_core::Reconstruction` reads and writes too.

use crate::engine::Engine;
use crate::error::{EngineError, Result};
use occlude_core::persist::{codec, write_map_file, MapReader};
pub use occlude_core::persist::{read_map_file, read_map_header, MapFileHeader, SectorRecord, FORMAT_VERSION};
pub use occlude_core::SaveReport;
use std::path::Path;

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
        let bytes = write_map_file(path, &header, sectors.iter().map(|(_, rev, blob)| (*rev, blob.as_slice())))?;
        Ok(SaveReport { sectors: sectors.len() as u64, bytes })
    }

    /// Load a map file into a fresh engine built from `config` and `backend`. The file's
    /// map geometry must equal `config.map`. Sectors arrive in the cold tiers and are
    /// restored as cameras need them, so loading respects the RAM budget.
    pub fn load(
        path: &Path,
        config: crate::config::EngineConfig,
        backend: Box<dyn crate::backend::FusionBackend>,
    ) -> Result<Engine> {
        let mut reader = MapReader::open(path)?;
        let header = reader.header().clone();
        if header.map != config.map {
            return Err(EngineError::InvalidConfig(format!(
                "map file {} has map config {:?}, engine wants {:?}",
                path.display(),
                header.map,
                config.map
            )));
        }
        let mut e = Engine::new(config, backend)?;
        // Records go straight into the cold tiers (RAM up to its budget, then disk). A
        // record that does not decode is most likely damage: read on so the CRC can say
        // so, and report the record's own error only when the checksum holds.
        let mut first_err = None;
        while let Some((rev, blob)) = reader.next_record()? {
            if first_err.is_some() {
                continue;
            }
            let r = match codec::peek_key(&blob) {
                Some(key) => e.insert_cold(key, rev, blob),
                None => Err(reader.fail("sector record without a valid header".into()).into()),
            };
            if let Err(err) = r {
                first_err = Some(err);
            }
        }
        reader.finish()?;
        if let Some(err) = first_err {
            return Err(err);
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

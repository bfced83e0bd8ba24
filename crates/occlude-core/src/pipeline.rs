//! The CPU reconstruction pipeline in one value: map + integrator + mesher, with
//! per-stage timings. The engine crate builds scheduling and residency on top of it.

use crate::colour::{ColourLayer, ColourView};
use crate::config::{FusionConfig, MapConfig};
use crate::error::{Error, Result};
use crate::fusion::{IntegrateStats, Integrator};
use crate::lod::{self, LodConfig};
use crate::map::{MapMemory, TsdfMap};
use crate::mesh::{Mesh, MeshUpdate, Mesher};
use crate::persist;
use crate::stats::StageTimes;
use crate::types::PointCloud;

/// Bytes held by a reconstruction, by kind.
#[derive(Copy, Clone, Debug, Default, PartialEq, Eq, serde::Serialize)]
pub struct MemoryReport {
    /// Voxel storage (pool capacity).
    pub voxels_bytes: usize,
    /// Voxel storage of live bricks.
    pub live_voxels_bytes: usize,
    /// Sector mesh buffers.
    pub mesh_bytes: usize,
    /// Hash map, sector index and lists.
    pub overhead_bytes: usize,
}

/// Summary of a save.
#[derive(Copy, Clone, Debug, PartialEq, Eq, serde::Serialize)]
pub struct SaveReport {
    /// Sectors written.
    pub sectors: u64,
    /// File size, bytes.
    pub bytes: u64,
}

/// Map, fusion and meshing together.
#[derive(Debug)]
pub struct Reconstruction {
    /// The TSDF map.
    pub map: TsdfMap,
    /// Fusion state.
    pub integrator: Integrator,
    /// Per-sector meshes.
    pub mesher: Mesher,
    /// Stage timings: `fusion` (= `fusion.allocate` + `fusion.integrate`), `meshing`
    /// (incremental update of dirty sectors).
    pub times: StageTimes,
    /// Frames (or clouds) integrated.
    pub frames: usize,
    /// Invalid pixels skipped so far.
    pub invalid_samples: usize,
    /// The colour layer: `None` (nothing held, meshes without colour) until the first
    /// [`Reconstruction::integrate_with_colour`]. Not saved by [`Reconstruction::save`].
    pub colour: Option<ColourLayer>,
}

impl Reconstruction {
    /// Empty reconstruction; validates both configs.
    pub fn new(map: MapConfig, fusion: FusionConfig) -> Result<Self> {
        Ok(Reconstruction {
            map: TsdfMap::new(map)?,
            mesher: Mesher::new(fusion.min_weight_for_mesh),
            integrator: Integrator::new(fusion)?,
            times: StageTimes::default(),
            frames: 0,
            invalid_samples: 0,
            colour: None,
        })
    }
    /// Fuse a depth frame (the map is untouched on error).
    pub fn integrate<'f>(&mut self, frame: impl Into<crate::types::DepthView<'f>>) -> Result<IntegrateStats> {
        let s = self.integrator.integrate_depth(&mut self.map, frame)?;
        self.record(&s);
        Ok(s)
    }
    /// Fuse a depth frame and its colour image (registered to it, or with its own camera:
    /// see [`crate::colour`]); the first call creates the colour layer. Both are checked
    /// before anything changes. Timed as `fusion.colour` beside `fusion`.
    pub fn integrate_with_colour<'f>(
        &mut self,
        frame: impl Into<crate::types::DepthView<'f>>,
        colour: &ColourView<'_>,
    ) -> Result<IntegrateStats> {
        let frame = frame.into();
        colour.validate(&frame.intrinsics)?;
        let s = self.integrate(frame)?;
        let layer = self.colour.get_or_insert_with(ColourLayer::new);
        let c = layer.fuse(&self.map, &frame, colour, self.integrator.config())?;
        self.times.record("fusion.colour", c.ms);
        Ok(s)
    }
    /// Fuse a point cloud (the map is untouched on error).
    pub fn integrate_points(&mut self, cloud: &PointCloud) -> Result<IntegrateStats> {
        let s = self.integrator.integrate_points(&mut self.map, cloud)?;
        self.record(&s);
        Ok(s)
    }
    fn record(&mut self, s: &IntegrateStats) {
        self.times.record("fusion", s.allocate_ms + s.integrate_ms);
        self.times.record("fusion.allocate", s.allocate_ms);
        self.times.record("fusion.integrate", s.integrate_ms);
        self.frames += 1;
        self.invalid_samples += s.invalid;
    }
    /// Re-mesh dirty sectors.
    pub fn update_mesh(&mut self) -> MeshUpdate {
        let up = self.mesher.update(&mut self.map);
        self.times.record("meshing", up.ms);
        up
    }
    /// The whole mesh, welded across sector borders, with per-vertex colour when there
    /// is a colour layer.
    pub fn mesh(&self) -> Mesh {
        self.painted(self.mesher.merged().welded())
    }
    fn painted(&self, mut mesh: Mesh) -> Mesh {
        if let Some(c) = &self.colour {
            c.paint(&self.map, &mut mesh);
        }
        mesh
    }
    /// The whole mesh with level of detail seen from `viewpoint` (world frame, metres):
    /// each sector is meshed at the level [`LodConfig::next_level`] gives for its distance
    /// to `viewpoint`, levels balanced so the mesh has no cracks at level borders (see
    /// [`crate::lod`]), welded. Built from the map on each call (the incremental sector
    /// meshes are full resolution); level 0 everywhere gives exactly [`Self::mesh`]'s
    /// result once [`Self::update_mesh`] has run. Rejects an out-of-range config or a
    /// non-finite viewpoint.
    pub fn mesh_lod(&self, config: &LodConfig, viewpoint: glam::Vec3) -> Result<Mesh> {
        config.validate().map_err(Error::InvalidConfig)?;
        if !viewpoint.is_finite() {
            return Err(Error::InvalidConfig(format!("lod viewpoint must be finite, got {viewpoint:?}")));
        }
        let levels = lod::levels_from(&self.map, config, viewpoint);
        Ok(self.painted(lod::mesh_map_lod(&self.map, &levels, self.integrator.config().min_weight_for_mesh)))
    }
    /// Save the map (voxels, map and fusion config, frame count) atomically in the map
    /// file format the engine also reads and writes (see [`crate::persist`]). Meshes are
    /// not stored: they are rebuilt from the voxels on load.
    pub fn save(&self, path: &std::path::Path) -> persist::Result<SaveReport> {
        let mut keys = self.map.sector_keys();
        keys.sort_unstable_by_key(|k| k.0.to_array());
        let blobs: Vec<(u64, Vec<u8>)> = keys
            .iter()
            .filter_map(|&k| {
                let data = self.map.sector_voxels(k)?;
                Some((self.map.sector(k).map_or(0, |s| s.version), persist::codec::encode(&data)))
            })
            .collect();
        let header = persist::MapFileHeader {
            map: *self.map.config(),
            fusion: *self.integrator.config(),
            sectors: blobs.len() as u64,
            frames_fused: self.frames as u64,
            writer: format!("occlude-core {}", env!("CARGO_PKG_VERSION")),
        };
        let bytes = persist::write_map_file(path, &header, blobs.iter().map(|(r, b)| (*r, b.as_slice())))?;
        Ok(SaveReport { sectors: blobs.len() as u64, bytes })
    }

    /// Load a map file written by [`Reconstruction::save`] or the engine's `save`: the
    /// map and fusion config come from the file, every sector is verified (CRC of the
    /// file and of each sector) before the reconstruction is returned, and the meshes are
    /// rebuilt (call [`Reconstruction::update_mesh`] — every sector is dirty).
    pub fn load(path: &std::path::Path) -> persist::Result<Reconstruction> {
        let mut reader = persist::MapReader::open(path)?;
        let header = reader.header().clone();
        let mut recon = Reconstruction::new(header.map, header.fusion)?;
        // Decode errors are reported only when the file's checksum holds (otherwise the
        // damage is the better explanation).
        let mut first_err = None;
        while let Some((_, blob)) = reader.next_record()? {
            if first_err.is_some() {
                continue;
            }
            let r = persist::codec::decode(&blob).and_then(|d| {
                if recon.map.sector(d.key).is_some_and(|s| !s.bricks.is_empty()) {
                    return Err(reader.fail(format!("sector {:?} appears twice", d.key.0.to_array())));
                }
                recon.map.write_sector_voxels(&d)
            });
            if let Err(e) = r {
                first_err = Some(e);
            }
        }
        reader.finish()?;
        if let Some(e) = first_err {
            return Err(e);
        }
        recon.frames = header.frames_fused as usize;
        Ok(recon)
    }

    /// Memory by kind.
    pub fn memory(&self) -> MemoryReport {
        let MapMemory { voxels_bytes, live_voxels_bytes, overhead_bytes } = self.map.memory();
        MemoryReport { voxels_bytes, live_voxels_bytes, mesh_bytes: self.mesher.bytes(), overhead_bytes }
    }
}

#[cfg(test)]
#[allow(clippy::unwrap_used)]
mod tests {
    use super::*;
    use crate::persist::PersistError;
    use crate::types::{DepthData, DepthFrame, Intrinsics, Pose};
    use glam::Vec3;

    fn wall_frames() -> Vec<DepthFrame> {
        let k = Intrinsics { width: 64, height: 48, fx: 50.0, fy: 50.0, cx: 31.5, cy: 23.5 };
        (0..3)
            .map(|i| DepthFrame {
                intrinsics: k,
                depth: DepthData::F32(vec![1.0 + 0.01 * i as f32; k.pixels()]),
                world_from_camera: Pose::look_at(Vec3::new(0.02 * i as f32, 0.0, -1.0), Vec3::ZERO, Vec3::Y),
                timestamp_s: i as f64,
                camera_id: 0,
            })
            .collect()
    }

    #[test]
    fn lod_mesh_is_full_resolution_near_coarser_far_and_closed() {
        let mut r =
            Reconstruction::new(MapConfig { voxel_size_m: 0.02, sector_bricks: 2 }, FusionConfig::default()).unwrap();
        for f in wall_frames() {
            r.integrate(&f).unwrap();
        }
        r.update_mesh();
        let full = r.mesh();
        let near = LodConfig { distances_m: [100.0, 200.0], leave_factor: 0.9 };
        assert_eq!(r.mesh_lod(&near, Vec3::ZERO).unwrap(), full, "level 0 everywhere is the plain mesh");
        // Seen from 1 m in front of the wall, sectors beyond 0.3 m / 0.6 m are coarser:
        // fewer triangles, still on the (fused) wall, and no more open edges than the full
        // mesh's rim (a crack at a level border would add some; closedness across levels
        // is proven on a sphere in `lod::tests`).
        let lod = LodConfig { distances_m: [0.3, 0.6], leave_factor: 0.9 };
        let coarse = r.mesh_lod(&lod, Vec3::new(0.0, 0.0, -1.0)).unwrap();
        assert!(coarse.triangle_count() > 0 && coarse.triangle_count() < full.triangle_count() / 2);
        let (lo, hi) = full.positions.iter().fold((f32::MAX, f32::MIN), |(a, b), p| (a.min(p.z), b.max(p.z)));
        assert!(coarse.positions.iter().all(|p| p.z > lo - 0.01 && p.z < hi + 0.01), "on the fused wall");
        let boundary = |m: &Mesh| {
            let mut edges: rustc_hash::FxHashMap<(u32, u32), i32> = Default::default();
            for t in m.indices.chunks_exact(3) {
                for k in 0..3 {
                    let (a, b) = (t[k], t[(k + 1) % 3]);
                    *edges.entry((a.min(b), a.max(b))).or_default() += 1;
                }
            }
            edges.values().filter(|&&n| n == 1).count()
        };
        assert!(boundary(&coarse) <= boundary(&full), "no cracks: {} vs {}", boundary(&coarse), boundary(&full));
        // Bad configs and viewpoints are errors.
        let bad = LodConfig { distances_m: [2.0, 1.0], leave_factor: 0.9 };
        assert!(matches!(r.mesh_lod(&bad, Vec3::ZERO), Err(Error::InvalidConfig(_))));
        assert!(matches!(r.mesh_lod(&lod, Vec3::NAN), Err(Error::InvalidConfig(_))));
    }

    #[test]
    fn save_and_load_round_trip_and_reject_damage() {
        let dir = std::env::temp_dir().join(format!("occlude-core-persist-{}", std::process::id()));
        std::fs::create_dir_all(&dir).unwrap();
        let path = dir.join("wall.occl");
        let mut r = Reconstruction::new(MapConfig::with_voxel_size(0.02), FusionConfig::default()).unwrap();
        for f in wall_frames() {
            r.integrate(&f).unwrap();
        }
        r.update_mesh();
        let rep = r.save(&path).unwrap();
        assert_eq!(rep.bytes, std::fs::metadata(&path).unwrap().len());
        let mut back = Reconstruction::load(&path).unwrap();
        assert_eq!(back.map.content_digest(), r.map.content_digest());
        assert_eq!(back.frames, 3);
        assert_eq!(back.integrator.config(), r.integrator.config());
        back.update_mesh();
        assert_eq!(back.mesh(), r.mesh(), "meshes rebuilt from the voxels are the same");

        // A flipped byte anywhere is a Format error, a missing file an Io error.
        let mut bytes = std::fs::read(&path).unwrap();
        let mid = bytes.len() / 2;
        bytes[mid] ^= 0x40;
        let bad = dir.join("bad.occl");
        std::fs::write(&bad, &bytes).unwrap();
        assert!(matches!(Reconstruction::load(&bad), Err(PersistError::Format { .. })));
        assert!(matches!(Reconstruction::load(&dir.join("missing.occl")), Err(PersistError::Io { .. })));
        std::fs::remove_dir_all(&dir).unwrap();
    }
}

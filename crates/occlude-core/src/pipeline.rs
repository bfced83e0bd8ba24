//! The synchronous `Reconstruction`: a thin wrapper over any [`Backend`] (the CPU oracle
//! by default, the GPU through `occlude_gpu::open_backend`) that fuses, keeps the
//! per-sector meshes the backend returns, times each stage, saves and loads map files
//! and meshes with level of detail. The engine builds scheduling and residency on the
//! same trait; this is the one-call-at-a-time front end Python and C use.
//!
//! The TSDF is the backend's. On a backend that keeps its voxels in host memory (the
//! CPU) [`Reconstruction::map`] is that map, live. On a device-resident backend (the
//! GPU) it is a host copy read back by [`Reconstruction::sync_map`]; queries
//! ([`crate::query`]), LoD meshes, and digests read that copy, so a front end calls
//! `sync_map` before them (Python and C do).

use crate::backend::{Backend, CpuBackend, MeshJob, SectorVoxels};
use crate::colour::{ColourLayer, ColourView};
use crate::config::{FusionConfig, MapConfig};
use crate::error::{Error, Result};
use crate::fusion::IntegrateStats;
use crate::keys::SectorKey;
use crate::lod::{self, LodConfig};
use crate::map::TsdfMap;
use crate::mesh::{Mesh, MeshUpdate};
use crate::persist;
use crate::stats::StageTimes;
use crate::types::{DepthView, PointCloud};
use rustc_hash::FxHashMap;
use std::time::Instant;

/// Bytes held by a reconstruction, by kind.
#[derive(Copy, Clone, Debug, Default, PartialEq, Eq, serde::Serialize)]
pub struct MemoryReport {
    /// Voxel storage (pool capacity; on a device-resident backend, the device's live
    /// voxels).
    pub voxels_bytes: usize,
    /// Voxel storage of live bricks.
    pub live_voxels_bytes: usize,
    /// Sector meshes held by the reconstruction (host copies).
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

/// The per-sector meshes of a reconstruction, each with the map version it was built
/// from; kept in step with the map by [`Reconstruction::update_mesh`].
#[derive(Debug, Default)]
pub struct SectorMeshes {
    sectors: FxHashMap<SectorKey, (Mesh, u64)>,
}

impl SectorMeshes {
    /// Mesh of one sector, if it has triangles.
    pub fn sector_mesh(&self, key: SectorKey) -> Option<&Mesh> {
        self.sectors.get(&key).map(|(m, _)| m)
    }
    /// Map version the sector's mesh was built from.
    pub fn sector_version(&self, key: SectorKey) -> Option<u64> {
        self.sectors.get(&key).map(|(_, v)| *v)
    }
    /// Keys of sectors with triangles, sorted.
    pub fn sector_keys(&self) -> Vec<SectorKey> {
        let mut v: Vec<SectorKey> = self.sectors.keys().copied().collect();
        v.sort_unstable();
        v
    }
    /// All sector meshes concatenated in sector order (border vertices duplicated; see
    /// [`Mesh::welded`]).
    pub fn merged(&self) -> Mesh {
        let mut out = Mesh::default();
        for k in self.sector_keys() {
            out.append(&self.sectors[&k].0);
        }
        out
    }
    /// Bytes held by all sector meshes.
    pub fn bytes(&self) -> usize {
        self.sectors.values().map(|(m, _)| m.bytes()).sum()
    }
    /// Total triangle count.
    pub fn triangle_count(&self) -> usize {
        self.sectors.values().map(|(m, _)| m.triangle_count()).sum()
    }
}

/// Host copy of a device-resident backend's map, refreshed per changed sector.
#[derive(Debug)]
struct HostCopy {
    map: CpuBackend,
    /// Backend sector version each copied sector was read at.
    versions: FxHashMap<SectorKey, u64>,
}

/// A backend plus the meshes, timings and counters of a synchronous front end.
#[derive(Debug)]
pub struct Reconstruction {
    backend: Box<dyn Backend>,
    fusion: FusionConfig,
    meshes: SectorMeshes,
    times: StageTimes,
    frames: usize,
    invalid_samples: usize,
    /// Used only when the backend has no host map.
    copy: HostCopy,
    /// `None` (nothing held, meshes without colour) until the first
    /// [`Reconstruction::integrate_with_colour`]. Not saved by [`Reconstruction::save`].
    colour: Option<ColourLayer>,
}

impl Reconstruction {
    /// Empty reconstruction on the CPU backend; validates both configs.
    pub fn new(map: MapConfig, fusion: FusionConfig) -> Result<Self> {
        Self::with_backend(Box::new(CpuBackend::new(map, fusion)?))
    }
    /// A reconstruction over `backend` (e.g. from `occlude_gpu::open_backend`), which
    /// should be empty: meshes, timings and counters start from zero.
    pub fn with_backend(backend: Box<dyn Backend>) -> Result<Self> {
        let fusion = backend.fusion_config();
        let copy = HostCopy { map: CpuBackend::new(backend.map_config(), fusion)?, versions: FxHashMap::default() };
        Ok(Reconstruction {
            backend,
            fusion,
            meshes: SectorMeshes::default(),
            times: StageTimes::default(),
            frames: 0,
            invalid_samples: 0,
            copy,
            colour: None,
        })
    }
    /// The backend (name, memory, adapter, sector versions).
    pub fn backend(&self) -> &dyn Backend {
        &*self.backend
    }
    /// The map geometry.
    pub fn map_config(&self) -> MapConfig {
        self.backend.map_config()
    }
    /// The fusion parameters.
    pub fn fusion_config(&self) -> &FusionConfig {
        &self.fusion
    }
    /// Stage timings: `fusion` (= `fusion.allocate` + `fusion.integrate`), `meshing`
    /// (incremental update of dirty sectors, meshes back on the host). A device backend's
    /// own stages (kernel times) are in `backend().stage_times()`.
    pub fn times(&self) -> &StageTimes {
        &self.times
    }
    /// [`Self::times`] followed by the backend's own stages that it does not also
    /// measure (on the GPU: `fusion.gpu`, `meshing.gpu`, ... kernel times).
    pub fn all_times(&self) -> StageTimes {
        let mut all = self.times.clone();
        if let Some(own) = self.backend.stage_times() {
            for (stage, _) in own.summary() {
                if self.times.samples(&stage).is_empty() {
                    for &ms in own.samples(&stage) {
                        all.record(&stage, ms);
                    }
                }
            }
        }
        all
    }
    /// Frames (or clouds) integrated, including those of a loaded file.
    pub fn frames(&self) -> usize {
        self.frames
    }
    /// Invalid pixels (points) skipped so far.
    pub fn invalid_samples(&self) -> usize {
        self.invalid_samples
    }
    /// Allocated bricks.
    pub fn brick_count(&self) -> usize {
        if let Some(map) = self.backend.host_map() {
            return map.brick_count();
        }
        self.backend.sector_keys().iter().map(|&k| self.backend.sector_bricks(k)).sum()
    }
    /// Sectors holding at least one brick, sorted.
    pub fn sector_keys(&self) -> Vec<SectorKey> {
        self.backend.sector_keys()
    }
    /// The per-sector meshes as of the last [`Self::update_mesh`].
    pub fn meshes(&self) -> &SectorMeshes {
        &self.meshes
    }
    /// The TSDF map: the backend's own on a host backend (the CPU), live; on a
    /// device-resident backend the host copy as of the last [`Self::sync_map`].
    pub fn map(&self) -> &TsdfMap {
        self.backend.host_map().unwrap_or_else(|| self.copy.map.map())
    }
    /// The TSDF map, current: [`Self::map`] after reading back, on a device-resident
    /// backend, every sector whose version changed since the last call (one batched
    /// readback; nothing on the CPU).
    pub fn sync_map(&mut self) -> Result<&TsdfMap> {
        if self.backend.host_map().is_none() {
            self.refresh_copy()?;
        }
        Ok(self.map())
    }
    fn refresh_copy(&mut self) -> Result<()> {
        let keys = self.backend.sector_keys();
        let live: rustc_hash::FxHashSet<SectorKey> = keys.iter().copied().collect();
        let gone: Vec<SectorKey> = self.copy.versions.keys().filter(|k| !live.contains(k)).copied().collect();
        for k in gone {
            self.copy.map.remove_sector(k);
            self.copy.versions.remove(&k);
        }
        let changed: Vec<(SectorKey, u64)> = keys
            .iter()
            .map(|&k| (k, self.backend.sector_version(k)))
            .filter(|(k, v)| self.copy.versions.get(k) != Some(v))
            .collect();
        let ks: Vec<SectorKey> = changed.iter().map(|(k, _)| *k).collect();
        for ((k, v), data) in changed.into_iter().zip(self.backend.read_sectors(&ks)?) {
            self.copy.map.remove_sector(k);
            if let Some(d) = data {
                self.copy.map.write_sector(&d)?;
            }
            self.copy.versions.insert(k, v);
        }
        Ok(())
    }

    /// Fuse a depth frame (the map is untouched on error).
    pub fn integrate<'f>(&mut self, frame: impl Into<DepthView<'f>>) -> Result<IntegrateStats> {
        let s = self.backend.integrate_depth(frame.into())?;
        self.record(&s);
        Ok(s)
    }
    /// Fuse a depth frame and its colour image (registered to it, or with its own camera:
    /// see [`crate::colour`]); the first call creates the colour layer. Both are checked
    /// before anything changes. Timed as `fusion.colour` beside `fusion`. The colour
    /// layer is keyed by the host map's brick slots, so a device-resident backend (the
    /// GPU) refuses it.
    pub fn integrate_with_colour<'f>(
        &mut self,
        frame: impl Into<DepthView<'f>>,
        colour: &ColourView<'_>,
    ) -> Result<IntegrateStats> {
        let frame = frame.into();
        if self.backend.host_map().is_none() {
            return Err(Error::Backend {
                backend: self.backend.name(),
                message: "colour fusion needs the voxels in host memory (the CPU backend)".into(),
            });
        }
        colour.validate(&frame.intrinsics)?;
        let s = self.integrate(frame)?;
        let layer = self.colour.get_or_insert_with(ColourLayer::new);
        if let Some(map) = self.backend.host_map() {
            let c = layer.fuse(map, &frame, colour, &self.fusion)?;
            self.times.record("fusion.colour", c.ms);
        }
        Ok(s)
    }
    /// The colour layer, once [`Self::integrate_with_colour`] has run.
    pub fn colour(&self) -> Option<&ColourLayer> {
        self.colour.as_ref()
    }
    /// Fuse a point cloud (the map is untouched on error).
    pub fn integrate_points(&mut self, cloud: &PointCloud) -> Result<IntegrateStats> {
        let s = self.backend.integrate_points(cloud)?;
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
    /// Re-mesh the sectors the backend reports dirty (full resolution), and drop the
    /// meshes of sectors that became empty.
    pub fn update_mesh(&mut self) -> Result<MeshUpdate> {
        let t0 = Instant::now();
        let jobs: Vec<MeshJob> = self.backend.dirty_sectors().into_iter().map(MeshJob::full).collect();
        let meshed = self.backend.mesh_sectors(&jobs)?;
        let mut up = MeshUpdate::default();
        for m in meshed {
            if m.mesh.indices.is_empty() {
                if self.meshes.sectors.remove(&m.key).is_some() {
                    up.removed.push(m.key);
                }
            } else {
                self.meshes.sectors.insert(m.key, (m.mesh, m.map_version));
                up.updated.push(m.key);
            }
        }
        up.ms = t0.elapsed().as_secs_f64() * 1e3;
        self.times.record("meshing", up.ms);
        Ok(up)
    }
    /// The whole mesh, welded across sector borders, with per-vertex colour when there
    /// is a colour layer.
    pub fn mesh(&self) -> Mesh {
        self.painted(self.meshes.merged().welded())
    }
    fn painted(&self, mut mesh: Mesh) -> Mesh {
        if let (Some(c), Some(map)) = (&self.colour, self.backend.host_map()) {
            c.paint(map, &mut mesh);
        }
        mesh
    }
    /// The whole mesh with level of detail seen from `viewpoint` (world frame, metres):
    /// each sector is meshed at the level [`LodConfig::next_level`] gives for its distance
    /// to `viewpoint`, levels balanced so the mesh has no cracks at level borders (see
    /// [`crate::lod`]), welded. Built from the map on each call ([`Self::sync_map`]'s:
    /// the incremental sector meshes are full resolution, and their dirty state is left
    /// alone); level 0 everywhere gives exactly [`Self::mesh`]'s result once
    /// [`Self::update_mesh`] has run. Rejects an out-of-range config or a non-finite
    /// viewpoint.
    pub fn mesh_lod(&mut self, config: &LodConfig, viewpoint: glam::Vec3) -> Result<Mesh> {
        config.validate().map_err(Error::InvalidConfig)?;
        if !viewpoint.is_finite() {
            return Err(Error::InvalidConfig(format!("lod viewpoint must be finite, got {viewpoint:?}")));
        }
        let min_weight = self.fusion.min_weight_for_mesh;
        let map = self.sync_map()?;
        let levels = lod::levels_from(map, config, viewpoint);
        let mesh = lod::mesh_map_lod(map, &levels, min_weight);
        Ok(self.painted(mesh))
    }
    /// Save the map (voxels, map and fusion config, frame count) atomically in the map
    /// file format the engine also reads and writes (see [`crate::persist`]), the voxels
    /// read through the backend (one batched readback on a GPU). Meshes are not stored:
    /// they are rebuilt from the voxels on load.
    pub fn save(&self, path: &std::path::Path) -> persist::Result<SaveReport> {
        let mut keys = self.backend.sector_keys();
        keys.sort_unstable_by_key(|k| k.0.to_array());
        let blobs: Vec<(u64, Vec<u8>)> = keys
            .iter()
            .zip(self.backend.read_sectors(&keys)?)
            .filter_map(|(&k, data)| Some((self.backend.sector_version(k), persist::codec::encode(&data?))))
            .collect();
        let header = persist::MapFileHeader {
            map: self.backend.map_config(),
            fusion: self.fusion,
            sectors: blobs.len() as u64,
            frames_fused: self.frames as u64,
            writer: format!("occlude-core {}", env!("CARGO_PKG_VERSION")),
        };
        let bytes = persist::write_map_file(path, &header, blobs.iter().map(|(r, b)| (*r, b.as_slice())))?;
        Ok(SaveReport { sectors: blobs.len() as u64, bytes })
    }

    /// Load a map file written by [`Reconstruction::save`] or the engine's `save` onto
    /// the CPU backend: see [`Self::load_with`].
    pub fn load(path: &std::path::Path) -> persist::Result<Reconstruction> {
        Self::load_with(path, |map, fusion| Ok(Box::new(CpuBackend::new(map, fusion)?)))
    }

    /// Load a map file onto the backend `open` makes for the file's map and fusion
    /// config: every sector is verified (CRC of the file and of each sector) and written
    /// through [`Backend::write_sector`] before the reconstruction is returned, and the
    /// meshes are rebuilt (call [`Reconstruction::update_mesh`] — every sector is dirty).
    pub fn load_with(
        path: &std::path::Path,
        open: impl FnOnce(MapConfig, FusionConfig) -> Result<Box<dyn Backend>>,
    ) -> persist::Result<Reconstruction> {
        let mut reader = persist::MapReader::open(path)?;
        let header = reader.header().clone();
        let mut recon = Reconstruction::with_backend(open(header.map, header.fusion)?)?;
        // Decode errors are reported only when the file's checksum holds (otherwise the
        // damage is the better explanation).
        let mut first_err = None;
        while let Some((_, blob)) = reader.next_record()? {
            if first_err.is_some() {
                continue;
            }
            let r = persist::codec::decode(&blob).and_then(|d: SectorVoxels| {
                if recon.backend.sector_bricks(d.key) > 0 {
                    return Err(reader.fail(format!("sector {:?} appears twice", d.key.0.to_array())));
                }
                recon.backend.write_sector(&d).map_err(|e| match e {
                    Error::InvalidSector(m) => reader.fail(m),
                    e => e.into(),
                })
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
        let mesh_bytes = self.meshes.bytes();
        if let Some(map) = self.backend.host_map() {
            let m = map.memory();
            return MemoryReport {
                voxels_bytes: m.voxels_bytes,
                live_voxels_bytes: m.live_voxels_bytes,
                mesh_bytes,
                overhead_bytes: m.overhead_bytes,
            };
        }
        let m = self.backend.memory();
        MemoryReport {
            voxels_bytes: m.device_voxel_bytes,
            live_voxels_bytes: m.device_voxel_bytes,
            mesh_bytes,
            overhead_bytes: m.overhead_bytes,
        }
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
        r.update_mesh().unwrap();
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
        r.update_mesh().unwrap();
        let rep = r.save(&path).unwrap();
        assert_eq!(rep.bytes, std::fs::metadata(&path).unwrap().len());
        let mut back = Reconstruction::load(&path).unwrap();
        assert_eq!(back.map().content_digest(), r.map().content_digest());
        assert_eq!(back.frames(), 3);
        assert_eq!(back.fusion_config(), r.fusion_config());
        back.update_mesh().unwrap();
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

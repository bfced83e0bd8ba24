//! Backend faults (issue 9, part 5) through the engine's backend seam: a backend that
//! reports "device lost" on fusion or "out of memory" when a sector is written back
//! (what a GPU backend returns on adapter loss or a failed buffer allocation). The
//! engine must report the fault, never corrupt or lose map state, and be able to stop
//! cleanly with the map saved and continue on the CPU backend from that file.
//!
//! (The GPU crate's own overflow guarantee, a sector mesh that overflows its buffer is
//! detected and re-meshed before it is ever drawn, is proven on lavapipe by
//! `occlude-gpu/tests/parity.rs::overflow_is_detected_and_remeshed_before_publishing`.)

#![allow(clippy::unwrap_used)]

mod common;

use occlude_core::keys::SectorKey;
use occlude_core::Error as CoreError;
use occlude_core::{DepthView, IntegrateStats, PointCloud};
use occlude_engine::{
    BackendMemory, CpuBackend, Engine, EngineError, FusionBackend, MeshJob, MeshedSector, SectorVoxels,
};
use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::Arc;

#[derive(Debug, Default)]
struct Faults {
    device_lost: AtomicBool,
    out_of_memory: AtomicBool,
}

/// The CPU backend with injectable faults.
#[derive(Debug)]
struct FaultyBackend {
    inner: CpuBackend,
    faults: Arc<Faults>,
}

impl FaultyBackend {
    fn lost(&self) -> Result<(), CoreError> {
        if self.faults.device_lost.load(Ordering::SeqCst) {
            return Err(CoreError::Backend { backend: "faulty-gpu", message: "device lost".into() });
        }
        Ok(())
    }
}

impl FusionBackend for FaultyBackend {
    fn name(&self) -> &'static str {
        "faulty-gpu"
    }
    fn map_config(&self) -> occlude_core::MapConfig {
        self.inner.map_config()
    }
    fn fusion_config(&self) -> occlude_core::FusionConfig {
        self.inner.fusion_config()
    }
    fn integrate_depth(&mut self, frame: DepthView<'_>) -> Result<IntegrateStats, CoreError> {
        self.lost()?;
        self.inner.integrate_depth(frame)
    }
    fn integrate_points(&mut self, cloud: &PointCloud) -> Result<IntegrateStats, CoreError> {
        self.lost()?;
        self.inner.integrate_points(cloud)
    }
    fn dirty_sectors(&self) -> Vec<SectorKey> {
        self.inner.dirty_sectors()
    }
    fn sector_keys(&self) -> Vec<SectorKey> {
        self.inner.sector_keys()
    }
    fn sector_bricks(&self, key: SectorKey) -> usize {
        self.inner.sector_bricks(key)
    }
    fn sector_version(&self, key: SectorKey) -> u64 {
        self.inner.sector_version(key)
    }
    fn mesh_sectors(&mut self, jobs: &[MeshJob]) -> Result<Vec<MeshedSector>, CoreError> {
        self.lost()?;
        self.inner.mesh_sectors(jobs)
    }
    fn read_sector(&self, key: SectorKey) -> Result<Option<SectorVoxels>, CoreError> {
        self.inner.read_sector(key)
    }
    fn write_sector(&mut self, data: &SectorVoxels) -> Result<(), CoreError> {
        self.lost()?;
        if self.faults.out_of_memory.load(Ordering::SeqCst) {
            return Err(CoreError::Backend { backend: "faulty-gpu", message: "out of device memory".into() });
        }
        self.inner.write_sector(data)
    }
    fn remove_sector(&mut self, key: SectorKey) -> bool {
        self.inner.remove_sector(key)
    }
    fn memory(&self) -> BackendMemory {
        self.inner.memory()
    }
}

fn faulty_engine() -> (Engine, Arc<Faults>) {
    let c = common::config();
    let faults = Arc::new(Faults::default());
    let b = FaultyBackend { inner: CpuBackend::new(c.map, c.fusion).unwrap(), faults: faults.clone() };
    (Engine::new(c, Box::new(b)).unwrap(), faults)
}

#[test]
fn device_lost_is_reported_map_untouched_then_saved_and_continued_on_cpu() {
    let frames = common::frames(6, 0);
    let (mut e, faults) = faulty_engine();
    let mut reference = common::engine();
    for f in &frames[..3] {
        e.submit(f.clone()).unwrap();
        e.tick(f64::INFINITY);
        reference.submit(f.clone()).unwrap();
        reference.tick(f64::INFINITY);
    }
    let before = e.content_digest().unwrap();
    faults.device_lost.store(true, Ordering::SeqCst);
    e.submit(frames[3].clone()).unwrap();
    let r = e.tick(f64::INFINITY);
    assert_eq!((r.frames_fused, r.frames_failed), (0, 1));
    assert!(r.errors.iter().any(|m| m.to_string().contains("device lost")), "{:?}", r.errors);
    assert_eq!(e.content_digest().unwrap(), before, "a lost device changed the map");
    // Meshing fails too (reported, nothing published from a dead device).
    let meshes = e.meshed_sectors();
    e.submit(frames[3].clone()).unwrap();
    let r = e.tick(f64::INFINITY);
    assert!(!r.errors.is_empty());
    assert_eq!(e.meshed_sectors(), meshes);
    // Stop cleanly with the map saved (reading the map does not need the device).
    let dir = tempfile::tempdir().unwrap();
    let path = dir.path().join("rescue.occl");
    e.save(&path).unwrap();
    drop(e);
    // Continue on the CPU backend from the saved map: equals an engine that never had a
    // fault and skipped the same frame.
    let mut cpu = Engine::load_cpu(&path, common::config()).unwrap();
    assert_eq!(cpu.content_digest().unwrap(), before);
    for f in &frames[4..] {
        cpu.submit(f.clone()).unwrap();
        cpu.tick(f64::INFINITY);
        reference.submit(f.clone()).unwrap();
        reference.tick(f64::INFINITY);
    }
    cpu.restore_all_for_tests();
    reference.restore_all_for_tests();
    assert_eq!(cpu.content_digest().unwrap(), reference.content_digest().unwrap());
}

#[test]
fn out_of_memory_on_restore_keeps_the_sector_cold_and_intact() {
    let frames = common::frames(3, 0);
    let (mut e, faults) = faulty_engine();
    for f in &frames {
        e.submit(f.clone()).unwrap();
        e.tick(f64::INFINITY);
    }
    let keys = e.resident_sectors();
    for k in &keys {
        e.evict_sector(*k);
    }
    e.spill_all().unwrap();
    // Half of them back in the RAM tier, half on disk.
    for k in &keys[..keys.len() / 2] {
        e.restore_sector(*k).unwrap();
        e.evict_sector(*k);
    }
    let digest = e.content_digest().unwrap();
    let cold = e.cold_sectors();
    let ram_before = e.memory().cold_ram_bytes;
    faults.out_of_memory.store(true, Ordering::SeqCst);
    for k in &cold {
        assert!(matches!(e.restore_sector(*k), Err(EngineError::Backend { .. })));
    }
    assert_eq!(e.cold_sectors(), cold, "a failed restore lost a sector");
    assert_eq!(e.memory().cold_ram_bytes, ram_before, "RAM-tier accounting drifted");
    assert_eq!(e.content_digest().unwrap(), digest);
    // A frame that needs them: the restore errors are reported and the frame is skipped
    // (fusing it would fork the sectors it could not bring back); nothing is lost.
    e.submit(frames[0].clone()).unwrap();
    let r = e.tick(f64::INFINITY);
    assert!(r.errors.iter().any(|m| m.to_string().contains("out of device memory")), "{:?}", r.errors);
    assert_eq!((r.frames_fused, r.frames_failed), (0, 1));
    assert_eq!(e.content_digest().unwrap(), digest);
    // With the fault gone every cold sector comes back bit-exact, and the next frame
    // fuses as it would have in an engine that never faulted.
    faults.out_of_memory.store(false, Ordering::SeqCst);
    e.restore_all_for_tests();
    assert!(e.cold_sectors().is_empty());
    assert_eq!(e.content_digest().unwrap(), digest);
    let mut fresh = common::engine();
    for f in frames.iter().chain(std::iter::once(&frames[1])) {
        fresh.submit(f.clone()).unwrap();
        fresh.tick(f64::INFINITY);
    }
    e.submit(frames[1].clone()).unwrap();
    assert_eq!(e.tick(f64::INFINITY).frames_fused, 1);
    assert_eq!(e.content_digest().unwrap(), fresh.content_digest().unwrap());
}

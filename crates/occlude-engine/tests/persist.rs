//! Save / load: bit-exact round trip, continuing to fuse after a load equals never
//! stopping, and an interrupted save never damages the previous file.

#![allow(clippy::unwrap_used)]

mod common;

use occlude_engine::{Engine, EngineConfig, EngineError};

#[test]
fn save_load_roundtrip_and_continue_fusing() {
    let dir = tempfile::tempdir().unwrap();
    let path = dir.path().join("map.occl");
    let frames = common::frames(6, 0);
    let mut a = common::engine();
    for f in &frames[..3] {
        a.submit(f.clone()).unwrap();
        a.tick(f64::INFINITY);
    }
    // Some sectors cold at save time: the file holds every tier.
    let some = a.resident_sectors()[..3].to_vec();
    for k in &some {
        a.evict_sector(*k);
    }
    let saved = a.content_digest().unwrap();
    let rep = a.save(&path).unwrap();
    assert_eq!(rep.sectors as usize, a.all_sectors().len());
    let mut b = Engine::load_cpu(&path, common::config()).unwrap();
    assert_eq!(b.content_digest().unwrap(), saved, "loaded map is bit-identical");
    assert_eq!(b.all_sectors(), a.all_sectors());
    for f in &frames[3..] {
        for e in [&mut a, &mut b] {
            e.submit(f.clone()).unwrap();
            e.tick(f64::INFINITY);
        }
    }
    assert_eq!(b.content_digest().unwrap(), a.content_digest().unwrap(), "load + continue == never stopped");
    assert_eq!(b.totals().frames_fused, a.totals().frames_fused);
}

#[test]
fn interrupted_save_leaves_previous_file_valid() {
    let dir = tempfile::tempdir().unwrap();
    let path = dir.path().join("map.occl");
    let frames = common::frames(4, 0);
    let mut e = common::engine();
    e.submit(frames[0].clone()).unwrap();
    e.tick(f64::INFINITY);
    e.save(&path).unwrap();
    let first = e.content_digest().unwrap();
    // A later save "crashes" half way: only a truncated temp file exists.
    e.submit(frames[1].clone()).unwrap();
    e.tick(f64::INFINITY);
    let tmp = dir.path().join("map.occl.tmp");
    e.save(&tmp.with_extension("full")).unwrap();
    let full = std::fs::read(tmp.with_extension("full")).unwrap();
    std::fs::write(&tmp, &full[..full.len() / 2]).unwrap();
    let loaded = Engine::load_cpu(&path, common::config()).unwrap();
    assert_eq!(loaded.content_digest().unwrap(), first, "previous save intact");
    // A truncated or damaged map file is rejected, never half-loaded.
    let bad = dir.path().join("bad.occl");
    std::fs::write(&bad, &full[..full.len() - 100]).unwrap();
    assert!(matches!(Engine::load_cpu(&bad, common::config()), Err(EngineError::Format { .. })));
    let mut flipped = full.clone();
    flipped[full.len() / 2] ^= 1;
    std::fs::write(&bad, &flipped).unwrap();
    assert!(matches!(Engine::load_cpu(&bad, common::config()), Err(EngineError::Format { .. })));
    // Saving again over a stale temp file works.
    e.save(&path).unwrap();
    assert_eq!(
        Engine::load_cpu(&path, common::config()).unwrap().content_digest().unwrap(),
        e.content_digest().unwrap()
    );
    assert!(!tmp.exists() || std::fs::metadata(&tmp).unwrap().len() as usize == full.len() / 2);
}

#[test]
fn load_rejects_other_geometry_and_missing_files() {
    let dir = tempfile::tempdir().unwrap();
    let path = dir.path().join("map.occl");
    let mut e = common::engine();
    e.submit(common::frames(1, 0).remove(0)).unwrap();
    e.tick(f64::INFINITY);
    e.save(&path).unwrap();
    let mut other = common::config();
    other.map.voxel_size_m = 0.05;
    assert!(matches!(Engine::load_cpu(&path, other), Err(EngineError::InvalidConfig(_))));
    assert!(matches!(
        Engine::load_cpu(&dir.path().join("nope.occl"), EngineConfig { ..common::config() }),
        Err(EngineError::Io { .. })
    ));
}

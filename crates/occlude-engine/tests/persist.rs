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

/// Issue 17 item 1: concurrent saves to one path used to share one fixed `<file>.tmp` and
/// could leave a damaged file while both reported success. Now every save that returns
/// Ok left a complete file, a refused one says why, and the file always loads.
#[test]
fn concurrent_saves_to_one_path_never_damage_it() {
    let dir = tempfile::tempdir().unwrap();
    let path = dir.path().join("map.occl");
    let frames = common::frames(3, 0);
    let mut engines: Vec<Engine> = (1..=2)
        .map(|n| {
            let mut e = common::engine();
            for f in &frames[..n] {
                e.submit(f.clone()).unwrap();
                e.tick(f64::INFINITY);
            }
            e
        })
        .collect();
    let digests: Vec<u64> = engines.iter().map(|e| e.content_digest().unwrap()).collect();
    assert_ne!(digests[0], digests[1]);
    let (mut oks, mut refused) = (0, 0);
    for _round in 0..30 {
        let barrier = std::sync::Barrier::new(2);
        let results: Vec<Result<_, EngineError>> = std::thread::scope(|s| {
            let hs: Vec<_> = engines
                .iter_mut()
                .map(|e| {
                    let (b, p) = (&barrier, &path);
                    s.spawn(move || {
                        b.wait();
                        e.save(p)
                    })
                })
                .collect();
            hs.into_iter().map(|h| h.join().unwrap()).collect()
        });
        let loaded =
            Engine::load_cpu(&path, common::config()).expect("the file loads after every round").content_digest();
        let d = loaded.unwrap();
        let ok: Vec<usize> = (0..2).filter(|&i| results[i].is_ok()).collect();
        assert!(!ok.is_empty(), "at least one save succeeds");
        assert!(ok.iter().any(|&i| digests[i] == d), "file holds a save that reported success");
        for r in &results {
            match r {
                Ok(_) => oks += 1,
                Err(EngineError::Io { source, .. }) if source.kind() == std::io::ErrorKind::WouldBlock => {
                    assert!(source.to_string().contains("in progress"), "{source}");
                    refused += 1;
                }
                Err(e) => panic!("unexpected save error: {e}"),
            }
        }
    }
    assert!(oks >= 30, "{oks} saves succeeded, {refused} refused");
    let names: Vec<_> = std::fs::read_dir(dir.path()).unwrap().map(|e| e.unwrap().file_name()).collect();
    assert_eq!(names, ["map.occl"], "no temp or lock files left");
}

/// Child half of `two_processes_saving_one_path` (runs only when that test starts it).
#[test]
#[ignore]
fn save_child() {
    let Ok(spec) = std::env::var("OCCLUDE_SAVE_CHILD") else { return };
    let (path, n) = spec.split_once('|').unwrap();
    let n: usize = n.parse().unwrap();
    let mut e = common::engine();
    for f in &common::frames(n, 0) {
        e.submit(f.clone()).unwrap();
        e.tick(f64::INFINITY);
    }
    // Save until 10 saves went through; a refused one (the other process holds the lock)
    // is retried. Once the other child is done this one always gets through.
    let (mut ok, mut refused) = (0, 0u64);
    while ok < 10 {
        match e.save(std::path::Path::new(path)) {
            Ok(_) => ok += 1,
            Err(EngineError::Io { source, .. }) if source.kind() == std::io::ErrorKind::WouldBlock => {
                refused += 1;
                std::thread::yield_now();
            }
            Err(err) => panic!("unexpected save error: {err}"),
        }
    }
    println!("saves-ok={ok} refused={refused} digest={}", e.content_digest().unwrap());
}

/// Issue 17 item 1, across processes: two processes saving to one path in a loop leave a
/// file that loads and equals one of them; the lock (flock) works between processes.
#[test]
fn two_processes_saving_one_path() {
    let dir = tempfile::tempdir().unwrap();
    let path = dir.path().join("map.occl");
    let exe = std::env::current_exe().unwrap();
    let children: Vec<_> = [1, 2]
        .iter()
        .map(|n| {
            std::process::Command::new(&exe)
                .args(["--exact", "save_child", "--ignored", "--nocapture", "--test-threads=1"])
                .env("OCCLUDE_SAVE_CHILD", format!("{}|{n}", path.display()))
                .stdout(std::process::Stdio::piped())
                .spawn()
                .unwrap()
        })
        .collect();
    let mut digests = Vec::new();
    for c in children {
        let out = c.wait_with_output().unwrap();
        let text = String::from_utf8_lossy(&out.stdout);
        assert!(out.status.success(), "child failed: {text}");
        let line = text
            .lines()
            .find_map(|l| l.find("saves-ok=").map(|i| &l[i..]))
            .unwrap_or_else(|| panic!("no report: {text}"));
        let (counts, d) = line.trim_start_matches("saves-ok=").split_once(" digest=").unwrap();
        assert!(counts.starts_with("10 "), "{line}");
        digests.push(d.parse::<u64>().unwrap());
    }
    let d = Engine::load_cpu(&path, common::config()).unwrap().content_digest().unwrap();
    assert!(digests.contains(&d), "file {d:#x} equals neither process ({digests:?})");
}

fn expect_format_error_fast(path: &std::path::Path, what: &str) -> String {
    // On a worker thread so that a loader that blocks (the FIFO case) fails the test
    // after a generous deadline instead of hanging it.
    let (tx, rx) = std::sync::mpsc::channel();
    let p = path.to_path_buf();
    std::thread::spawn(move || {
        let _ = tx.send(Engine::load_cpu(&p, common::config()).map(|_| ()));
    });
    let r = rx.recv_timeout(std::time::Duration::from_secs(120)).unwrap_or_else(|_| panic!("{what}: load hangs"));
    match r {
        Err(EngineError::Format { reason, .. }) => reason,
        other => panic!("{what}: expected a format error, got {other:?}"),
    }
}

/// Issue 17 item 5: the loader refuses what is not a regular file before reading it.
#[cfg(unix)]
#[test]
fn load_refuses_fifos_and_devices() {
    let dir = tempfile::tempdir().unwrap();
    let fifo = dir.path().join("fifo.occl");
    let st = std::process::Command::new("mkfifo").arg(&fifo).status().unwrap();
    assert!(st.success(), "mkfifo failed");
    let r = expect_format_error_fast(&fifo, "FIFO");
    assert!(r.contains("not a regular file"), "{r}");
    let zero = dir.path().join("zero.occl");
    std::os::unix::fs::symlink("/dev/zero", &zero).unwrap();
    let r = expect_format_error_fast(&zero, "link to /dev/zero");
    assert!(r.contains("not a regular file"), "{r}");
    let r = expect_format_error_fast(dir.path(), "folder");
    assert!(r.contains("not a regular file"), "{r}");
    assert!(occlude_engine::persist::read_map_header(&zero).is_err());
}

/// Issue 17 item 5: a huge sparse file is rejected from its first bytes, whether it has no
/// map header at all or a valid one followed by garbage, without reading the whole file
/// (the old loader read it all into memory first).
#[test]
fn load_rejects_huge_sparse_files_from_the_header() {
    let dir = tempfile::tempdir().unwrap();
    let mut e = common::engine();
    e.submit(common::frames(1, 0).remove(0)).unwrap();
    e.tick(f64::INFINITY);
    let good = dir.path().join("good.occl");
    e.save(&good).unwrap();
    let bytes = std::fs::read(&good).unwrap();
    let hlen = u32::from_le_bytes(bytes[12..16].try_into().unwrap()) as usize;
    let sparse = |name: &str, prefix: &[u8]| {
        let p = dir.path().join(name);
        let f = std::fs::File::create(&p).unwrap();
        std::io::Write::write_all(&mut &f, prefix).unwrap();
        // 1 TiB where the file system allows it, else 8 GiB: far more than is sane to read.
        if f.set_len(1 << 40).is_err() {
            f.set_len(8 << 30).unwrap();
        }
        p
    };
    let r = expect_format_error_fast(&sparse("zeros.occl", &[]), "sparse zeros");
    assert!(r.contains("bad magic"), "{r}");
    let r = expect_format_error_fast(&sparse("header.occl", &bytes[..16 + hlen]), "valid header, then zeros");
    assert!(r.contains("end marker") || r.contains("sectors"), "{r}");
    // With a plausible end marker too, the header's sector count cannot fill the file.
    let p = sparse("ended.occl", &bytes[..16 + hlen]);
    let len = std::fs::metadata(&p).unwrap().len();
    let f = std::fs::OpenOptions::new().write(true).open(&p).unwrap();
    std::os::unix::fs::FileExt::write_all_at(&f, &bytes[bytes.len() - 12..], len - 12).unwrap();
    let r = expect_format_error_fast(&p, "valid header and end, zeros between");
    assert!(r.contains("cannot fill"), "{r}");
}

/// Issue 17 item 5: a record may not claim more bytes than a sector can encode to.
#[test]
fn load_bounds_each_record() {
    let dir = tempfile::tempdir().unwrap();
    let mut e = common::engine();
    e.submit(common::frames(1, 0).remove(0)).unwrap();
    e.tick(f64::INFINITY);
    let good = dir.path().join("good.occl");
    let rep = e.save(&good).unwrap();
    assert!(rep.sectors >= 2);
    let mut bytes = std::fs::read(&good).unwrap();
    let hlen = u32::from_le_bytes(bytes[12..16].try_into().unwrap()) as usize;
    let at = 16 + hlen + 8;
    // A flipped byte inside a blob: the loader reads on and reports the checksum.
    let mut flipped = bytes.clone();
    flipped[at + 4 + 40] ^= 0x5a;
    let bad = dir.path().join("flipped.occl");
    std::fs::write(&bad, &flipped).unwrap();
    let r = expect_format_error_fast(&bad, "flipped blob byte");
    assert!(r.contains("checksum mismatch"), "{r}");
    assert!(occlude_engine::persist::read_map_file(&bad).unwrap_err().to_string().contains("checksum"));
    bytes[at..at + 4].copy_from_slice(&u32::MAX.to_le_bytes());
    let bad = dir.path().join("bad.occl");
    std::fs::write(&bad, &bytes).unwrap();
    // Damage is reported as damage, whatever field it hit.
    let r = expect_format_error_fast(&bad, "damaged record length");
    assert!(r.contains("checksum mismatch"), "{r}");
    // A forged record with a valid CRC is refused by its length bound.
    let n = bytes.len();
    let crc = crc32fast::hash(&bytes[..n - 12]);
    bytes[n - 12..n - 8].copy_from_slice(&crc.to_le_bytes());
    std::fs::write(&bad, &bytes).unwrap();
    let r = expect_format_error_fast(&bad, "oversized record");
    assert!(r.contains("at most"), "{r}");
    // Header-only reads see the header of a good file without reading the records.
    let h = occlude_engine::persist::read_map_header(&good).unwrap();
    assert_eq!(h.sectors, rep.sectors);
}

/// One map file format below the engine: a core `Reconstruction` (what Python's and C's
/// `Reconstruction` wrap) loads what the engine saved, and the engine loads what a
/// `Reconstruction` saved, voxel for voxel.
#[test]
fn reconstruction_and_engine_read_each_others_map_files() {
    let dir = tempfile::tempdir().unwrap();
    let cfg = common::config();
    let frames = common::frames(4, 0);
    let sorted = |mut v: Vec<occlude_core::SectorKey>| {
        v.sort_unstable_by_key(|k| k.0.to_array());
        v
    };

    let mut e = common::engine();
    for f in &frames {
        e.submit(f.clone()).unwrap();
        e.tick(f64::INFINITY);
    }
    let from_engine = dir.path().join("engine.occl");
    e.save(&from_engine).unwrap();
    let mut r = occlude_core::Reconstruction::load(&from_engine).unwrap();
    assert_eq!(r.frames() as u64, e.totals().frames_fused);
    assert_eq!(sorted(r.map().sector_keys()), sorted(e.all_sectors()));
    for k in e.all_sectors() {
        assert_eq!(r.map().sector_voxels(k), e.sector_voxels(k).unwrap(), "sector {k:?}");
    }
    r.update_mesh().unwrap();
    assert_eq!(r.mesh().triangle_count(), e.merged_mesh().triangle_count());

    let mut r2 = occlude_core::Reconstruction::new(cfg.map, cfg.fusion).unwrap();
    for f in &frames {
        r2.integrate(f).unwrap();
    }
    let from_core = dir.path().join("core.occl");
    let rep = r2.save(&from_core).unwrap();
    assert_eq!(rep.sectors as usize, r2.map().sector_keys().len());
    let e2 = Engine::load_cpu(&from_core, cfg).unwrap();
    assert_eq!(sorted(e2.all_sectors()), sorted(r2.map().sector_keys()));
    for k in r2.map().sector_keys() {
        assert_eq!(e2.sector_voxels(k).unwrap(), r2.map().sector_voxels(k), "sector {k:?}");
    }
    // The same frames give the same voxels either way.
    assert_eq!(e2.content_digest().unwrap(), e.content_digest().unwrap());
}

//! Map file loader (`Engine::load`): any file gives a loaded engine or an error, never a
//! panic or a huge allocation. The first byte picks a mode: odd values repair the CRC
//! and end marker after the input, so the fuzzer reaches the header JSON and the sector
//! records behind the checksum; even values load the bytes as they are.
#![no_main]
use libfuzzer_sys::fuzz_target;
use occlude_engine::{Engine, EngineConfig};
use std::io::Write;

fn config() -> EngineConfig {
    // The geometry of the seed corpus (see fuzz/README.md).
    EngineConfig {
        map: occlude_core::MapConfig { voxel_size_m: 0.04, sector_bricks: 2 },
        fusion: occlude_core::FusionConfig { max_depth_m: 4.0, ..Default::default() },
        active_range_m: 6.0,
        ram_budget_bytes: 64 << 20,
        ram_cache_bytes: 16 << 20,
        ..Default::default()
    }
}

fuzz_target!(|data: &[u8]| {
    let Some((&mode, body)) = data.split_first() else { return };
    let mut bytes = body.to_vec();
    if mode & 1 == 1 && bytes.len() >= 12 {
        // Body, then CRC-32 of the body, then the end marker.
        let n = bytes.len() - 12;
        let crc = crc32fast::hash(&bytes[..n]);
        bytes[n..n + 4].copy_from_slice(&crc.to_le_bytes());
        bytes[n + 4..].copy_from_slice(b"OCCLEND\0");
    }
    thread_local! {
        static PATH: std::path::PathBuf = {
            let dir = if std::path::Path::new("/dev/shm").is_dir() { "/dev/shm".into() } else { std::env::temp_dir() };
            dir.join(format!("occlude-fuzz-map-{}.occl", std::process::id()))
        };
    }
    PATH.with(|p| {
        std::fs::File::create(p).and_then(|mut f| f.write_all(&bytes)).expect("temp file");
        if let Ok(e) = Engine::load_cpu(p, config()) {
            // Whatever loads is fully readable.
            for k in e.all_sectors() {
                let _ = e.sector_voxels(k);
            }
            let _ = e.content_digest();
        }
    });
});

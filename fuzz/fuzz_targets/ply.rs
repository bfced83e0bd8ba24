//! PLY import (ASCII and binary): any bytes give a valid mesh or an error.
#![no_main]
use libfuzzer_sys::fuzz_target;
use std::path::Path;

fuzz_target!(|data: &[u8]| {
    if let Ok(m) = occlude_sim::mesh_io::TriMesh::from_ply_bytes(data, Path::new("fuzz.ply")) {
        // A mesh the reader accepts has every index in range.
        let n = m.positions.len();
        assert!(m.triangles.iter().flatten().all(|&i| (i as usize) < n));
    }
});

//! OBJ import: any text gives a valid mesh or an error.
#![no_main]
use libfuzzer_sys::fuzz_target;
use std::path::Path;

fuzz_target!(|data: &[u8]| {
    let text = String::from_utf8_lossy(data);
    if let Ok(m) = occlude_sim::mesh_io::TriMesh::from_obj_str(&text, Path::new("fuzz.obj")) {
        let n = m.positions.len();
        assert!(m.triangles.iter().flatten().all(|&i| (i as usize) < n));
    }
});

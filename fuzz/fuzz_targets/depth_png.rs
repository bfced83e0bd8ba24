//! Depth PNG reader: any bytes give a 16-bit image or an error, never a panic, and the
//! decoded sample count always matches the stated size.
#![no_main]
use libfuzzer_sys::fuzz_target;
use std::path::Path;

fuzz_target!(|data: &[u8]| {
    if let Ok((w, h, samples)) = occlude_sim::datasets::read_depth_png_bytes(data, Path::new("fuzz.png")) {
        assert_eq!(samples.len(), w as usize * h as usize);
    }
});

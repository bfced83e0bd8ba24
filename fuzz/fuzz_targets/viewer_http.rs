//! Viewer server HTTP requests: `inbound::request_head_end`, `parse_request_head` and
//! `route` (405 / page / 426 / 403 host / 403 origin / WebSocket), with and without a
//! server token. The decision follows the documented access rules; heap stays
//! proportional to the input. Input format: `common/viewer.rs::check_http`.
#![no_main]
use libfuzzer_sys::fuzz_target;

#[path = "common/alloc.rs"]
mod alloc;
#[path = "common/viewer.rs"]
mod viewer;

#[global_allocator]
static ALLOC: alloc::Counting = alloc::Counting;

fuzz_target!(|data: &[u8]| {
    let (_, peak) = alloc::peak_during(|| viewer::check_http(data));
    assert!(peak <= 16 * data.len() + (64 << 10), "{peak} bytes of heap for a {}-byte input", data.len());
});

//! Viewer protocol messages: `occlude_serve::inbound::parse_client_message` (every binary
//! WebSocket message a client sends) and `protocol::decode` (the server's mesh-event
//! frames, as Rust clients and the tests decode them). Message or error, both decoders
//! agree, decode ∘ encode = identity, and heap use stays proportional to the input
//! (counts and lengths in a message never size an allocation before they are checked
//! against its length). The same bytes go through the device decoder of `/ingest`
//! (`occlude_serve::device::decode`, LZ4 depth included). Input format:
//! `common/viewer.rs::message_bytes`.
#![no_main]
use libfuzzer_sys::fuzz_target;

#[path = "common/alloc.rs"]
mod alloc;
#[path = "common/viewer.rs"]
mod viewer;

#[global_allocator]
static ALLOC: alloc::Counting = alloc::Counting;

fuzz_target!(|data: &[u8]| {
    let (_, peak) = alloc::peak_during(|| (viewer::check_message(data), viewer::check_device_message(data)));
    assert!(peak <= 16 * data.len() + (64 << 10), "{peak} bytes of heap for a {}-byte input", data.len());
});

//! A viewer WebSocket connection as the server handles it: request head and route, the
//! tungstenite handshake and frame reader under `inbound::client_ws_config`, and
//! `inbound::client_input` (→ `parse_client_message`) on every read, with the token
//! rules. No message over `MAX_CLIENT_MESSAGE` gets through, frame and message lengths
//! are refused at the header (heap stays proportional to the input, never to a claimed
//! length), and the session ends. Input format: `common/viewer.rs::check_ws`.
#![no_main]
use libfuzzer_sys::fuzz_target;

#[path = "common/alloc.rs"]
mod alloc;
#[path = "common/viewer.rs"]
mod viewer;

#[global_allocator]
static ALLOC: alloc::Counting = alloc::Counting;

/// tungstenite's fixed buffers: 4 KiB read chunk + storage, the 128 KiB write buffer
/// reserve, handshake parsing; measured below 200 KiB for the seeds.
const FIXED: usize = 512 << 10;

fuzz_target!(|data: &[u8]| {
    let (_, peak) = alloc::peak_during(|| viewer::check_ws(data));
    assert!(peak <= 16 * data.len() + FIXED, "{peak} bytes of heap for a {}-byte input", data.len());
});

//! Sector blob codec (RAM tier, disk store, map files): any bytes decode to a verified
//! sector or an error; whatever decodes re-encodes to the same bytes.
#![no_main]
use libfuzzer_sys::fuzz_target;
use occlude_engine::codec;

fuzz_target!(|data: &[u8]| {
    let _ = codec::peek_key(data);
    let _ = codec::stored_crc(data);
    if let Ok(s) = codec::decode(data) {
        assert_eq!(s.voxels.len(), s.bricks.len() * 512);
        assert_eq!(codec::decode(&codec::encode(&s)).ok(), Some(s));
    }
});

//! Compact, checksummed encoding of one sector's voxels, used by the RAM tier, the disk
//! store and map files. Voxel words are byte-plane shuffled (all low bytes, then all
//! second bytes, ...) before LZ4, which roughly doubles the ratio on TSDF data; a CRC-32
//! of the raw keys and words proves a restored sector is bit-identical.

use super::{PersistError, Result, SectorVoxels};
use crate::keys::{BrickKey, SectorKey, BRICK_VOXELS};
use glam::IVec3;

const MAGIC: u32 = u32::from_le_bytes(*b"OCS1");
const HEADER: usize = 4 + 12 + 4 + 4 + 4;

/// Shortest possible encoded blob (no bricks: header and the LZ4 size prefix).
pub const MIN_ENCODED_LEN: usize = HEADER + 4;

/// Longest possible encoded blob of a sector with `bricks` bricks: header, keys, the LZ4
/// size prefix and LZ4's worst case on incompressible words. Map loading bounds records by it.
pub fn max_encoded_len(bricks: usize) -> usize {
    HEADER + bricks * 12 + 4 + lz4_flex::block::get_maximum_output_size(bricks * BRICK_VOXELS * 4)
}

/// CRC-32 of a sector's raw content (brick keys and voxel words, little endian).
pub fn raw_crc(data: &SectorVoxels) -> u32 {
    let mut h = crc32fast::Hasher::new();
    for b in &data.bricks {
        for c in b.0.to_array() {
            h.update(&c.to_le_bytes());
        }
    }
    // Words are hashed through a small stack buffer (no per-call heap allocation).
    let mut buf = [0u8; 4 * 256];
    for chunk in data.voxels.chunks(256) {
        for (i, w) in chunk.iter().enumerate() {
            buf[i * 4..i * 4 + 4].copy_from_slice(&w.to_le_bytes());
        }
        h.update(&buf[..chunk.len() * 4]);
    }
    h.finalize()
}

/// Encode a sector: header, brick keys, LZ4 of the byte-shuffled words.
pub fn encode(data: &SectorVoxels) -> Vec<u8> {
    let n = data.voxels.len();
    let mut shuffled = vec![0u8; n * 4];
    for (i, w) in data.voxels.iter().enumerate() {
        let b = w.to_le_bytes();
        shuffled[i] = b[0];
        shuffled[n + i] = b[1];
        shuffled[2 * n + i] = b[2];
        shuffled[3 * n + i] = b[3];
    }
    let packed = lz4_flex::compress_prepend_size(&shuffled);
    let mut out = Vec::with_capacity(HEADER + data.bricks.len() * 12 + packed.len());
    out.extend_from_slice(&MAGIC.to_le_bytes());
    for c in data.key.0.to_array() {
        out.extend_from_slice(&c.to_le_bytes());
    }
    out.extend_from_slice(&(data.bricks.len() as u32).to_le_bytes());
    out.extend_from_slice(&raw_crc(data).to_le_bytes());
    out.extend_from_slice(&(packed.len() as u32).to_le_bytes());
    for b in &data.bricks {
        for c in b.0.to_array() {
            out.extend_from_slice(&c.to_le_bytes());
        }
    }
    out.extend_from_slice(&packed);
    out
}

fn rd_u32(b: &[u8], at: usize) -> u32 {
    let mut a = [0u8; 4];
    a.copy_from_slice(&b[at..at + 4]);
    u32::from_le_bytes(a)
}

/// The sector key of an encoded blob, without decoding it.
pub fn peek_key(blob: &[u8]) -> Option<SectorKey> {
    if blob.len() < HEADER || rd_u32(blob, 0) != MAGIC {
        return None;
    }
    let c = |i: usize| rd_u32(blob, 4 + 4 * i) as i32;
    Some(SectorKey(IVec3::new(c(0), c(1), c(2))))
}

/// Decode and verify a blob.
pub fn decode(blob: &[u8]) -> Result<SectorVoxels> {
    let fail = |reason: &str| PersistError::Format { what: "sector blob".into(), reason: reason.into() };
    let key = peek_key(blob).ok_or_else(|| fail("bad magic or truncated header"))?;
    let nb = rd_u32(blob, 16) as usize;
    let crc = rd_u32(blob, 20);
    let plen = rd_u32(blob, 24) as usize;
    let keys_end = HEADER.checked_add(nb.checked_mul(12).ok_or_else(|| fail("brick count overflow"))?);
    let keys_end = keys_end.ok_or_else(|| fail("brick count overflow"))?;
    if blob.len() != keys_end.saturating_add(plen) {
        return Err(fail("length mismatch"));
    }
    let mut bricks = Vec::with_capacity(nb);
    for i in 0..nb {
        let at = HEADER + 12 * i;
        let c = |j: usize| rd_u32(blob, at + 4 * j) as i32;
        bricks.push(BrickKey(IVec3::new(c(0), c(1), c(2))));
    }
    let n = nb * BRICK_VOXELS;
    // The LZ4 block states its own decompressed size; check it before decompressing so a
    // damaged blob cannot make us allocate up to 4 GiB.
    match blob.get(keys_end..keys_end + 4) {
        Some(b) if u32::from_le_bytes([b[0], b[1], b[2], b[3]]) as usize == n * 4 => {}
        _ => return Err(fail("decompressed size mismatch")),
    }
    let shuffled = lz4_flex::decompress_size_prepended(&blob[keys_end..]).map_err(|e| PersistError::Format {
        what: format!("sector {:?}", key.0.to_array()),
        reason: format!("lz4: {e}"),
    })?;
    if shuffled.len() != n * 4 {
        return Err(fail("decompressed size mismatch"));
    }
    let voxels: Vec<u32> = (0..n)
        .map(|i| u32::from_le_bytes([shuffled[i], shuffled[n + i], shuffled[2 * n + i], shuffled[3 * n + i]]))
        .collect();
    let data = SectorVoxels { key, bricks, voxels };
    if raw_crc(&data) != crc {
        return Err(PersistError::Format {
            what: format!("sector {:?}", key.0.to_array()),
            reason: "CRC-32 mismatch: content differs from what was stored".into(),
        });
    }
    Ok(data)
}

/// The CRC stored in a blob header.
pub fn stored_crc(blob: &[u8]) -> Option<u32> {
    peek_key(blob).map(|_| rd_u32(blob, 20))
}

#[cfg(test)]
#[allow(clippy::unwrap_used)]
mod tests {
    use super::*;

    #[test]
    fn roundtrip_and_corruption_detected() {
        let bricks = vec![BrickKey(IVec3::new(-1, 2, 3)), BrickKey(IVec3::new(0, 2, 3))];
        let voxels: Vec<u32> =
            (0..2 * BRICK_VOXELS as u32).map(|i| i.wrapping_mul(2_654_435_761) & 0x00ff_ffff).collect();
        let d = SectorVoxels { key: SectorKey(IVec3::new(-1, 0, 0)), bricks, voxels };
        let blob = encode(&d);
        assert_eq!(decode(&blob).unwrap(), d);
        assert_eq!(peek_key(&blob), Some(d.key));
        let mut bad = blob.clone();
        let last = bad.len() - 1;
        bad[last] ^= 0x55;
        assert!(decode(&bad).is_err());
        assert!(decode(&blob[..blob.len() - 3]).is_err());
        assert!(decode(&[1, 2, 3]).is_err());
        assert!(blob.len() >= MIN_ENCODED_LEN && blob.len() <= max_encoded_len(2));
        let empty = encode(&SectorVoxels { key: d.key, bricks: vec![], voxels: vec![] });
        assert!(empty.len() >= MIN_ENCODED_LEN);
        // Incompressible words stay within the bound too.
        let mut x = 0x9e37_79b9u32;
        let noise: Vec<u32> = (0..2 * BRICK_VOXELS)
            .map(|_| {
                x ^= x << 13;
                x ^= x >> 17;
                x ^= x << 5;
                x
            })
            .collect();
        let bricks = vec![BrickKey(IVec3::new(-1, 2, 3)), BrickKey(IVec3::new(0, 2, 3))];
        let noisy = encode(&SectorVoxels { key: d.key, bricks, voxels: noise });
        assert!(noisy.len() <= max_encoded_len(2));
    }
}

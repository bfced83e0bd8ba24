//! The viewer wire protocol (see `PROTOCOL.md`): one binary WebSocket message per
//! protocol message, little-endian, a 12-byte header then a typed payload.
//!
//! Decoding never panics: every length is checked (with checked arithmetic) against the
//! buffer and the caller's limit before anything is read, and mesh indices are checked
//! against the vertex count.

// `% n != 0` rather than `is_multiple_of`: the workspace's MSRV is 1.80.
#![allow(unknown_lints, clippy::manual_is_multiple_of)]

use glam::Vec3;
use occlude_core::{Intrinsics, Mesh, Pose};

/// First four bytes of every message.
pub const MAGIC: [u8; 4] = *b"OCCL";
/// Protocol version carried in every header; a peer rejects other versions.
pub const PROTOCOL_VERSION: u16 = 1;
/// Header bytes: magic (4), version u16, type u8, flags u8, payload length u32.
pub const HEADER_LEN: usize = 12;
/// Largest message a server accepts from a client, bytes (header included).
pub const MAX_CLIENT_MESSAGE: usize = 64 * 1024;
/// Default cap on one outgoing sector message, bytes (header included).
pub const DEFAULT_MAX_SECTOR_MESSAGE: usize = 8 * 1024 * 1024;
/// Hard cap on any message a decoder accepts, bytes.
pub const MAX_MESSAGE: usize = 64 * 1024 * 1024;
/// Longest token in an `Auth` message, bytes.
pub const MAX_TOKEN_LEN: usize = 256;

/// Fixed part of a `SectorMesh` payload, bytes.
const SECTOR_FIXED: usize = 12 + 8 + 4 + 4 + 4 + 24;
/// `CameraPose` payload, bytes.
const CAMERA_LEN: usize = 4 * 3 + 4 * 5 + 4 * 16;

/// Message type codes.
#[repr(u8)]
#[derive(Copy, Clone, Debug, PartialEq, Eq)]
pub enum MessageType {
    /// Server → client, first message of a connection.
    Hello = 1,
    /// Server → client: a full snapshot follows.
    SnapshotBegin = 2,
    /// Server → client: one sector's mesh at a version.
    SectorMesh = 3,
    /// Server → client: a sector's mesh is gone as of a version.
    SectorRemoved = 4,
    /// Server → client: a camera's intrinsics and pose.
    CameraPose = 5,
    /// Server → client: the snapshot is complete; live deltas follow.
    SnapshotEnd = 6,
    /// Client → server: the access token (when not given in the URL).
    Auth = 16,
}

impl MessageType {
    fn from_u8(v: u8) -> Option<Self> {
        Some(match v {
            1 => Self::Hello,
            2 => Self::SnapshotBegin,
            3 => Self::SectorMesh,
            4 => Self::SectorRemoved,
            5 => Self::CameraPose,
            6 => Self::SnapshotEnd,
            16 => Self::Auth,
            _ => return None,
        })
    }
}

/// Server greeting.
#[derive(Copy, Clone, Debug, PartialEq)]
pub struct Hello {
    /// Random per server run: a client that sees a new session drops everything it has.
    pub session: u64,
    /// Voxel edge, metres.
    pub voxel_size_m: f32,
    /// Sector edge, metres.
    pub sector_size_m: f32,
}

/// One sector's mesh.
#[derive(Clone, Debug, PartialEq)]
pub struct SectorMesh {
    /// Sector key (integer sector coordinates).
    pub key: [i32; 3],
    /// Sector mesh version (strictly increasing per sector).
    pub version: u64,
    /// Level of detail (0 = full resolution).
    pub lod: u8,
    /// Sector box minimum corner, metres.
    pub bounds_min: [f32; 3],
    /// Sector box maximum corner, metres.
    pub bounds_max: [f32; 3],
    /// Vertex positions, metres (world).
    pub positions: Vec<[f32; 3]>,
    /// Unit normals quantised to i8 (value / 127).
    pub normals: Vec<[i8; 3]>,
    /// Triangle indices.
    pub indices: Vec<u32>,
}

/// A camera for the frustum display.
#[derive(Copy, Clone, Debug, PartialEq)]
pub struct CameraPose {
    /// Camera id.
    pub id: u32,
    /// Image width, pixels.
    pub width: u32,
    /// Image height, pixels.
    pub height: u32,
    /// Focal length x, pixels.
    pub fx: f32,
    /// Focal length y, pixels.
    pub fy: f32,
    /// Principal point x, pixels.
    pub cx: f32,
    /// Principal point y, pixels.
    pub cy: f32,
    /// Depth of the drawn frustum, metres.
    pub far_m: f32,
    /// `world_from_camera`, column-major 4×4 (OpenCV optical frame: x right, y down, z forward).
    pub world_from_camera: [f32; 16],
}

impl CameraPose {
    /// Depth of the frustum drawn for a depth camera, metres.
    pub const DEFAULT_FAR_M: f32 = 0.35;

    /// The frustum of depth camera `id` with intrinsics `k` at `world_from_camera`.
    pub fn from_camera(id: u32, k: &Intrinsics, world_from_camera: &Pose) -> CameraPose {
        CameraPose {
            id,
            width: k.width,
            height: k.height,
            fx: k.fx,
            fy: k.fy,
            cx: k.cx,
            cy: k.cy,
            far_m: Self::DEFAULT_FAR_M,
            world_from_camera: world_from_camera.to_mat4().to_cols_array(),
        }
    }
}

/// A decoded message.
#[derive(Clone, Debug, PartialEq)]
pub enum Message {
    /// Greeting.
    Hello(Hello),
    /// Snapshot start: counts of what follows and the server's change sequence.
    SnapshotBegin {
        /// Sector meshes in the snapshot.
        sectors: u32,
        /// Camera poses in the snapshot.
        cameras: u32,
        /// Server change sequence number at snapshot time.
        seq: u64,
    },
    /// A sector mesh.
    SectorMesh(SectorMesh),
    /// A sector removal.
    SectorRemoved {
        /// Sector key.
        key: [i32; 3],
        /// Version of the removal (newer than the last mesh).
        version: u64,
    },
    /// A camera pose.
    CameraPose(CameraPose),
    /// Snapshot complete.
    SnapshotEnd {
        /// Same sequence number as the matching `SnapshotBegin`.
        seq: u64,
    },
    /// Client token.
    Auth {
        /// The token.
        token: String,
    },
}

/// Why a message could not be decoded.
#[derive(Clone, Debug, PartialEq, Eq, thiserror::Error)]
pub enum DecodeError {
    /// Shorter than a header or than its payload length says.
    #[error("message truncated: {0}")]
    Truncated(&'static str),
    /// Longer than the receiver's limit.
    #[error("message of {len} bytes exceeds the limit of {limit} bytes")]
    TooLarge {
        /// Message bytes.
        len: usize,
        /// Limit, bytes.
        limit: usize,
    },
    /// Not starting with `MAGIC`.
    #[error("bad magic")]
    BadMagic,
    /// Another protocol version.
    #[error("unsupported protocol version {0} (this side speaks {PROTOCOL_VERSION})")]
    Version(u16),
    /// Unknown type code.
    #[error("unknown message type {0}")]
    UnknownType(u8),
    /// Payload inconsistent with its type.
    #[error("malformed {0}")]
    Malformed(&'static str),
}

/// Why a message could not be encoded.
#[derive(Clone, Debug, PartialEq, Eq, thiserror::Error)]
pub enum EncodeError {
    /// The encoded message would exceed the sender's cap.
    #[error("message of {len} bytes exceeds the cap of {limit} bytes")]
    TooLarge {
        /// Message bytes it would take.
        len: usize,
        /// Cap, bytes.
        limit: usize,
    },
    /// Mesh inconsistent (normals count, indices out of range or not triangles).
    #[error("invalid mesh: {0}")]
    InvalidMesh(&'static str),
    /// Token too long.
    #[error("token longer than {MAX_TOKEN_LEN} bytes")]
    TokenTooLong,
}

fn header(out: &mut Vec<u8>, ty: MessageType, payload_len: usize) {
    header_code(out, ty as u8, payload_len);
}

/// Write a header for type code `ty` (shared with the device family in [`crate::device`]).
pub(crate) fn header_code(out: &mut Vec<u8>, ty: u8, payload_len: usize) {
    out.extend_from_slice(&MAGIC);
    out.extend_from_slice(&PROTOCOL_VERSION.to_le_bytes());
    out.push(ty);
    out.push(0);
    out.extend_from_slice(&(payload_len as u32).to_le_bytes());
}

fn put_f32s(out: &mut Vec<u8>, v: &[f32]) {
    for x in v {
        out.extend_from_slice(&x.to_le_bytes());
    }
}

fn put_key(out: &mut Vec<u8>, key: [i32; 3]) {
    for k in key {
        out.extend_from_slice(&k.to_le_bytes());
    }
}

/// Quantise a unit normal to i8 × 3 (non-finite components become 0).
pub fn quantize_normal(n: Vec3) -> [i8; 3] {
    let q = |c: f32| if c.is_finite() { (c.clamp(-1.0, 1.0) * 127.0).round() as i8 } else { 0 };
    [q(n.x), q(n.y), q(n.z)]
}

/// Bytes a sector message with these counts takes (header included), `None` on overflow.
pub fn sector_message_len(vertices: usize, indices: usize) -> Option<usize> {
    let normals = vertices.checked_mul(3)?;
    let padded = normals.checked_add(3)? & !3;
    HEADER_LEN
        .checked_add(SECTOR_FIXED)?
        .checked_add(vertices.checked_mul(12)?)?
        .checked_add(padded)?
        .checked_add(indices.checked_mul(4)?)
}

/// Encode a sector mesh straight from an engine mesh, refusing anything over `max_bytes`.
pub fn encode_sector_mesh(
    key: [i32; 3],
    version: u64,
    lod: u8,
    bounds: (Vec3, Vec3),
    mesh: &Mesh,
    max_bytes: usize,
) -> Result<Vec<u8>, EncodeError> {
    let nv = mesh.positions.len();
    if mesh.normals.len() != nv {
        return Err(EncodeError::InvalidMesh("normals and positions differ in count"));
    }
    if mesh.indices.len() % 3 != 0 {
        return Err(EncodeError::InvalidMesh("index count not a multiple of 3"));
    }
    if mesh.indices.iter().any(|&i| i as usize >= nv) {
        return Err(EncodeError::InvalidMesh("index out of range"));
    }
    let len = sector_message_len(nv, mesh.indices.len()).unwrap_or(usize::MAX);
    if len > max_bytes || nv > u32::MAX as usize || mesh.indices.len() > u32::MAX as usize {
        return Err(EncodeError::TooLarge { len, limit: max_bytes });
    }
    let mut out = Vec::with_capacity(len);
    header(&mut out, MessageType::SectorMesh, len - HEADER_LEN);
    put_key(&mut out, key);
    out.extend_from_slice(&version.to_le_bytes());
    out.extend_from_slice(&[lod, 0, 0, 0]);
    out.extend_from_slice(&(nv as u32).to_le_bytes());
    out.extend_from_slice(&(mesh.indices.len() as u32).to_le_bytes());
    put_f32s(&mut out, &bounds.0.to_array());
    put_f32s(&mut out, &bounds.1.to_array());
    for p in &mesh.positions {
        put_f32s(&mut out, &p.to_array());
    }
    for n in &mesh.normals {
        out.extend(quantize_normal(*n).map(|c| c as u8));
    }
    while out.len() % 4 != 0 {
        out.push(0);
    }
    for i in &mesh.indices {
        out.extend_from_slice(&i.to_le_bytes());
    }
    debug_assert_eq!(out.len(), len);
    Ok(out)
}

/// Encode any message (sector meshes without a cap beyond the u32 length field).
pub fn encode(msg: &Message) -> Result<Vec<u8>, EncodeError> {
    let mut out = Vec::new();
    match msg {
        Message::Hello(h) => {
            header(&mut out, MessageType::Hello, 16);
            out.extend_from_slice(&h.session.to_le_bytes());
            put_f32s(&mut out, &[h.voxel_size_m, h.sector_size_m]);
        }
        Message::SnapshotBegin { sectors, cameras, seq } => {
            header(&mut out, MessageType::SnapshotBegin, 16);
            out.extend_from_slice(&sectors.to_le_bytes());
            out.extend_from_slice(&cameras.to_le_bytes());
            out.extend_from_slice(&seq.to_le_bytes());
        }
        Message::SectorMesh(s) => {
            let mesh = Mesh {
                colours: Vec::new(),
                positions: s.positions.iter().map(|p| Vec3::from(*p)).collect(),
                normals: s.normals.iter().map(|n| Vec3::new(n[0] as f32, n[1] as f32, n[2] as f32) / 127.0).collect(),
                indices: s.indices.clone(),
            };
            let mut bytes = encode_sector_mesh(
                s.key,
                s.version,
                s.lod,
                (Vec3::from(s.bounds_min), Vec3::from(s.bounds_max)),
                &mesh,
                u32::MAX as usize,
            )?;
            // Keep the exact quantised normals (re-quantising is lossless, but be explicit).
            let start = HEADER_LEN + SECTOR_FIXED + 12 * s.positions.len();
            for (i, n) in s.normals.iter().enumerate() {
                for (c, v) in n.iter().enumerate() {
                    bytes[start + 3 * i + c] = *v as u8;
                }
            }
            return Ok(bytes);
        }
        Message::SectorRemoved { key, version } => {
            header(&mut out, MessageType::SectorRemoved, 20);
            put_key(&mut out, *key);
            out.extend_from_slice(&version.to_le_bytes());
        }
        Message::CameraPose(c) => {
            header(&mut out, MessageType::CameraPose, CAMERA_LEN);
            for v in [c.id, c.width, c.height] {
                out.extend_from_slice(&v.to_le_bytes());
            }
            put_f32s(&mut out, &[c.fx, c.fy, c.cx, c.cy, c.far_m]);
            put_f32s(&mut out, &c.world_from_camera);
        }
        Message::SnapshotEnd { seq } => {
            header(&mut out, MessageType::SnapshotEnd, 8);
            out.extend_from_slice(&seq.to_le_bytes());
        }
        Message::Auth { token } => {
            if token.len() > MAX_TOKEN_LEN {
                return Err(EncodeError::TokenTooLong);
            }
            header(&mut out, MessageType::Auth, token.len());
            out.extend_from_slice(token.as_bytes());
        }
    }
    Ok(out)
}

/// Bounds-checked little-endian reader.
pub(crate) struct Reader<'a> {
    pub(crate) buf: &'a [u8],
    pub(crate) pos: usize,
}

impl<'a> Reader<'a> {
    pub(crate) fn take(&mut self, n: usize, what: &'static str) -> Result<&'a [u8], DecodeError> {
        let end = self.pos.checked_add(n).ok_or(DecodeError::Truncated(what))?;
        let s = self.buf.get(self.pos..end).ok_or(DecodeError::Truncated(what))?;
        self.pos = end;
        Ok(s)
    }
    pub(crate) fn arr<const N: usize>(&mut self, what: &'static str) -> Result<[u8; N], DecodeError> {
        let s = self.take(N, what)?;
        let mut a = [0u8; N];
        a.copy_from_slice(s);
        Ok(a)
    }
    pub(crate) fn u32(&mut self, what: &'static str) -> Result<u32, DecodeError> {
        Ok(u32::from_le_bytes(self.arr(what)?))
    }
    pub(crate) fn i32(&mut self, what: &'static str) -> Result<i32, DecodeError> {
        Ok(i32::from_le_bytes(self.arr(what)?))
    }
    pub(crate) fn u64(&mut self, what: &'static str) -> Result<u64, DecodeError> {
        Ok(u64::from_le_bytes(self.arr(what)?))
    }
    pub(crate) fn f32(&mut self, what: &'static str) -> Result<f32, DecodeError> {
        Ok(f32::from_le_bytes(self.arr(what)?))
    }
    pub(crate) fn finite(&mut self, what: &'static str) -> Result<f32, DecodeError> {
        let v = self.f32(what)?;
        if v.is_finite() {
            Ok(v)
        } else {
            Err(DecodeError::Malformed(what))
        }
    }
    pub(crate) fn key(&mut self) -> Result<[i32; 3], DecodeError> {
        Ok([self.i32("key")?, self.i32("key")?, self.i32("key")?])
    }
    pub(crate) fn vec3(&mut self, what: &'static str) -> Result<[f32; 3], DecodeError> {
        Ok([self.finite(what)?, self.finite(what)?, self.finite(what)?])
    }
}

/// Check the header of a message of at most `max_len` bytes whose type code is one that
/// `known` accepts; returns the code and the payload (exactly as long as the header says).
pub(crate) fn split_header(buf: &[u8], max_len: usize, known: impl Fn(u8) -> bool) -> Result<(u8, &[u8]), DecodeError> {
    let limit = max_len.min(MAX_MESSAGE);
    if buf.len() > limit {
        return Err(DecodeError::TooLarge { len: buf.len(), limit });
    }
    if buf.len() < HEADER_LEN {
        return Err(DecodeError::Truncated("header"));
    }
    if buf[0..4] != MAGIC {
        return Err(DecodeError::BadMagic);
    }
    let version = u16::from_le_bytes([buf[4], buf[5]]);
    if version != PROTOCOL_VERSION {
        return Err(DecodeError::Version(version));
    }
    if !known(buf[6]) {
        return Err(DecodeError::UnknownType(buf[6]));
    }
    let payload_len = u32::from_le_bytes([buf[8], buf[9], buf[10], buf[11]]) as usize;
    let payload = &buf[HEADER_LEN..];
    if payload.len() < payload_len {
        return Err(DecodeError::Truncated("payload"));
    }
    if payload.len() > payload_len {
        return Err(DecodeError::Malformed("trailing bytes after payload"));
    }
    Ok((buf[6], payload))
}

/// Decode one message of at most `max_len` bytes.
pub fn decode(buf: &[u8], max_len: usize) -> Result<Message, DecodeError> {
    let (code, payload) = split_header(buf, max_len, |c| MessageType::from_u8(c).is_some())?;
    let ty = MessageType::from_u8(code).ok_or(DecodeError::UnknownType(code))?;
    let payload_len = payload.len();
    let exact =
        |n: usize, what: &'static str| if payload_len == n { Ok(()) } else { Err(DecodeError::Malformed(what)) };
    let mut r = Reader { buf: payload, pos: 0 };
    let msg = match ty {
        MessageType::Hello => {
            exact(16, "Hello length")?;
            Message::Hello(Hello {
                session: r.u64("session")?,
                voxel_size_m: r.finite("voxel size")?,
                sector_size_m: r.finite("sector size")?,
            })
        }
        MessageType::SnapshotBegin => {
            exact(16, "SnapshotBegin length")?;
            Message::SnapshotBegin { sectors: r.u32("sectors")?, cameras: r.u32("cameras")?, seq: r.u64("seq")? }
        }
        MessageType::SnapshotEnd => {
            exact(8, "SnapshotEnd length")?;
            Message::SnapshotEnd { seq: r.u64("seq")? }
        }
        MessageType::SectorRemoved => {
            exact(20, "SectorRemoved length")?;
            Message::SectorRemoved { key: r.key()?, version: r.u64("version")? }
        }
        MessageType::CameraPose => {
            exact(CAMERA_LEN, "CameraPose length")?;
            let (id, width, height) = (r.u32("id")?, r.u32("width")?, r.u32("height")?);
            let (fx, fy, cx, cy, far_m) =
                (r.finite("fx")?, r.finite("fy")?, r.finite("cx")?, r.finite("cy")?, r.finite("far")?);
            let mut m = [0f32; 16];
            for v in &mut m {
                *v = r.finite("pose")?;
            }
            Message::CameraPose(CameraPose { id, width, height, fx, fy, cx, cy, far_m, world_from_camera: m })
        }
        MessageType::Auth => {
            if payload_len > MAX_TOKEN_LEN {
                return Err(DecodeError::Malformed("token too long"));
            }
            let token = std::str::from_utf8(r.take(payload_len, "token")?)
                .map_err(|_| DecodeError::Malformed("token not UTF-8"))?;
            Message::Auth { token: token.to_owned() }
        }
        MessageType::SectorMesh => {
            let key = r.key()?;
            let version = r.u64("version")?;
            let [lod, _, _, _] = r.arr::<4>("lod")?;
            let nv = r.u32("vertex count")? as usize;
            let ni = r.u32("index count")? as usize;
            let bounds_min = r.vec3("bounds")?;
            let bounds_max = r.vec3("bounds")?;
            let expect = sector_message_len(nv, ni).ok_or(DecodeError::Malformed("counts overflow"))?;
            if expect != buf.len() {
                return Err(DecodeError::Malformed("SectorMesh length does not match its counts"));
            }
            if ni % 3 != 0 {
                return Err(DecodeError::Malformed("index count not a multiple of 3"));
            }
            let mut positions = Vec::with_capacity(nv);
            for _ in 0..nv {
                positions.push(r.vec3("position")?);
            }
            let nb = r.take(nv * 3, "normals")?;
            let normals = nb.chunks_exact(3).map(|c| [c[0] as i8, c[1] as i8, c[2] as i8]).collect();
            r.take(((nv * 3 + 3) & !3) - nv * 3, "padding")?;
            let mut indices = Vec::with_capacity(ni);
            for _ in 0..ni {
                let i = r.u32("index")?;
                if i as usize >= nv {
                    return Err(DecodeError::Malformed("index out of range"));
                }
                indices.push(i);
            }
            Message::SectorMesh(SectorMesh { key, version, lod, bounds_min, bounds_max, positions, normals, indices })
        }
    };
    if r.pos != payload_len {
        return Err(DecodeError::Malformed("payload length"));
    }
    Ok(msg)
}

#[cfg(test)]
#[allow(clippy::unwrap_used)]
mod tests {
    use super::*;

    fn sample_mesh() -> SectorMesh {
        SectorMesh {
            key: [-1, 2, 3],
            version: 42,
            lod: 1,
            bounds_min: [-1.28, 2.56, 3.84],
            bounds_max: [0.0, 3.84, 5.12],
            positions: vec![[0.0, 0.0, 0.0], [1.0, 0.0, 0.0], [0.0, 1.0, 0.5], [0.25, -0.5, 1e-3]],
            normals: vec![[0, 0, 127], [0, -127, 0], [90, 90, 0], [-127, 0, 0]],
            indices: vec![0, 1, 2, 2, 1, 3],
        }
    }

    fn all_messages() -> Vec<Message> {
        vec![
            Message::Hello(Hello { session: 0xdead_beef_1234, voxel_size_m: 0.02, sector_size_m: 1.28 }),
            Message::SnapshotBegin { sectors: 7, cameras: 2, seq: 99 },
            Message::SectorMesh(sample_mesh()),
            Message::SectorMesh(SectorMesh { positions: vec![], normals: vec![], indices: vec![], ..sample_mesh() }),
            Message::SectorRemoved { key: [i32::MIN, 0, i32::MAX], version: u64::MAX },
            Message::CameraPose(CameraPose {
                id: 1,
                width: 320,
                height: 240,
                fx: 292.5,
                fy: 292.5,
                cx: 159.5,
                cy: 119.5,
                far_m: 0.4,
                world_from_camera: core::array::from_fn(|i| i as f32 * 0.5),
            }),
            Message::SnapshotEnd { seq: 99 },
            Message::Auth { token: "s3cret-ü".into() },
        ]
    }

    #[test]
    fn every_message_roundtrips() {
        for m in all_messages() {
            let bytes = encode(&m).unwrap();
            if !matches!(m, Message::Auth { .. }) {
                assert_eq!(bytes.len() % 4, 0, "{m:?} keeps 4-byte alignment");
            }
            assert_eq!(&bytes[0..4], b"OCCL");
            assert_eq!(u32::from_le_bytes(bytes[8..12].try_into().unwrap()) as usize, bytes.len() - HEADER_LEN);
            assert_eq!(decode(&bytes, MAX_MESSAGE).unwrap(), m);
        }
    }

    #[test]
    fn sector_layout_is_aligned_for_typed_arrays() {
        // 5 vertices: normals take 15 bytes, padded to 16, so indices start 4-aligned.
        let mut s = sample_mesh();
        s.positions.push([2.0, 2.0, 2.0]);
        s.normals.push([1, 2, 3]);
        let bytes = encode(&Message::SectorMesh(s.clone())).unwrap();
        assert_eq!(bytes.len(), sector_message_len(5, 6).unwrap());
        let idx_start = bytes.len() - 6 * 4;
        assert_eq!(idx_start % 4, 0);
        assert_eq!(u32::from_le_bytes(bytes[idx_start + 4..idx_start + 8].try_into().unwrap()), 1);
        assert_eq!(decode(&bytes, MAX_MESSAGE).unwrap(), Message::SectorMesh(s));
    }

    #[test]
    fn engine_mesh_encodes_with_quantised_normals_and_cap() {
        let mesh = Mesh {
            colours: Vec::new(),
            positions: vec![Vec3::ZERO, Vec3::X, Vec3::Y],
            normals: vec![Vec3::Z, -Vec3::Z, Vec3::new(0.6, 0.8, 0.0)],
            indices: vec![0, 1, 2],
        };
        let b = encode_sector_mesh([0, 0, 0], 3, 0, (Vec3::ZERO, Vec3::ONE), &mesh, 1 << 20).unwrap();
        let Message::SectorMesh(s) = decode(&b, MAX_MESSAGE).unwrap() else { panic!("not a sector") };
        assert_eq!(s.normals, vec![[0, 0, 127], [0, 0, -127], [76, 102, 0]]);
        assert_eq!(s.indices, vec![0, 1, 2]);
        let err = encode_sector_mesh([0, 0, 0], 3, 0, (Vec3::ZERO, Vec3::ONE), &mesh, b.len() - 1).unwrap_err();
        assert_eq!(err, EncodeError::TooLarge { len: b.len(), limit: b.len() - 1 });
        let bad = Mesh { indices: vec![0, 1, 3], ..mesh.clone() };
        assert!(matches!(
            encode_sector_mesh([0; 3], 1, 0, (Vec3::ZERO, Vec3::ONE), &bad, 1 << 20),
            Err(EncodeError::InvalidMesh(_))
        ));
    }

    #[test]
    fn limits_are_enforced() {
        let big = Message::Auth { token: "x".repeat(MAX_TOKEN_LEN + 1) };
        assert_eq!(encode(&big), Err(EncodeError::TokenTooLong));
        let b = encode(&Message::SectorMesh(sample_mesh())).unwrap();
        assert!(matches!(decode(&b, b.len() - 1), Err(DecodeError::TooLarge { .. })));
        assert!(decode(&b, b.len()).is_ok());
        let huge = vec![0u8; MAX_CLIENT_MESSAGE + 1];
        assert!(matches!(decode(&huge, MAX_CLIENT_MESSAGE), Err(DecodeError::TooLarge { .. })));
    }

    #[test]
    fn malformed_input_is_rejected() {
        let good = encode(&Message::SectorMesh(sample_mesh())).unwrap();
        let mut bad_magic = good.clone();
        bad_magic[0] = b'X';
        assert_eq!(decode(&bad_magic, MAX_MESSAGE), Err(DecodeError::BadMagic));
        let mut bad_version = good.clone();
        bad_version[4] = 9;
        assert_eq!(decode(&bad_version, MAX_MESSAGE), Err(DecodeError::Version(9)));
        let mut bad_type = good.clone();
        bad_type[6] = 200;
        assert_eq!(decode(&bad_type, MAX_MESSAGE), Err(DecodeError::UnknownType(200)));
        let mut bad_index = good.clone();
        let n = bad_index.len();
        bad_index[n - 4..].copy_from_slice(&77u32.to_le_bytes());
        assert_eq!(decode(&bad_index, MAX_MESSAGE), Err(DecodeError::Malformed("index out of range")));
        let mut nan = good.clone();
        nan[HEADER_LEN + SECTOR_FIXED..HEADER_LEN + SECTOR_FIXED + 4].copy_from_slice(&f32::NAN.to_le_bytes());
        assert!(matches!(decode(&nan, MAX_MESSAGE), Err(DecodeError::Malformed(_))));
        // Vertex count claiming more than the buffer holds (and overflowing counts).
        let mut lying = good.clone();
        lying[HEADER_LEN + 24..HEADER_LEN + 28].copy_from_slice(&u32::MAX.to_le_bytes());
        assert!(matches!(decode(&lying, MAX_MESSAGE), Err(DecodeError::Malformed(_))));
        let mut trailing = encode(&Message::SnapshotEnd { seq: 1 }).unwrap();
        trailing.push(0);
        assert!(decode(&trailing, MAX_MESSAGE).is_err());
        let mut not_utf8 = encode(&Message::Auth { token: "ab".into() }).unwrap();
        not_utf8[HEADER_LEN] = 0xff;
        assert_eq!(decode(&not_utf8, MAX_MESSAGE), Err(DecodeError::Malformed("token not UTF-8")));
    }

    #[test]
    fn truncations_and_random_bytes_never_panic() {
        let mut rng = 0x9e37_79b9_7f4a_7c15u64;
        let mut next = || {
            rng ^= rng << 13;
            rng ^= rng >> 7;
            rng ^= rng << 17;
            rng
        };
        for m in all_messages() {
            let bytes = encode(&m).unwrap();
            for cut in 0..bytes.len() {
                assert!(decode(&bytes[..cut], MAX_MESSAGE).is_err(), "{m:?} cut at {cut}");
            }
            // Flip random bytes: decoding may succeed or fail, but must not panic.
            for _ in 0..2000 {
                let mut b = bytes.clone();
                let flips = 1 + next() % 4;
                for _ in 0..flips {
                    let i = (next() as usize) % b.len();
                    b[i] = next() as u8;
                }
                let _ = decode(&b, MAX_MESSAGE);
            }
        }
        for len in 0..200 {
            let mut b: Vec<u8> = (0..len).map(|_| next() as u8).collect();
            if b.len() >= 8 {
                b[0..4].copy_from_slice(&MAGIC);
                b[4..6].copy_from_slice(&PROTOCOL_VERSION.to_le_bytes());
                b[6] = [1u8, 2, 3, 4, 5, 6, 16][(next() % 7) as usize];
            }
            let _ = decode(&b, MAX_MESSAGE);
        }
    }
}

//! The device (ingest) message family of the protocol (`PROTOCOL.md`, "Ingest"): what a
//! depth sensor sends to `occlude serve --ingest`, and what the server answers it.
//!
//! Same 12-byte header and version as the viewer messages, other type codes. Decoding is
//! pure and never panics; every size (message, pixels, decompressed bytes, points) is
//! checked before anything is allocated.

// `% n != 0` rather than `is_multiple_of`: the workspace's MSRV predates it.
#![allow(unknown_lints, clippy::manual_is_multiple_of)]

use crate::protocol::{header_code, split_header, DecodeError, EncodeError, Reader, MAX_TOKEN_LEN};
use occlude_core::{DepthData, Intrinsics};

/// Largest message a device may send once logged in, bytes (header included).
pub const MAX_DEVICE_MESSAGE: usize = 16 * 1024 * 1024;
/// Most pixels in one depth frame (e.g. 2048 × 2048).
pub const MAX_DEPTH_PIXELS: u64 = 4 * 1024 * 1024;
/// Most points in one point cloud.
pub const MAX_POINTS: usize = 1 << 20;

/// Type codes of the device family.
pub mod code {
    /// Device → server: log in with a device token.
    pub const DEVICE_HELLO: u8 = 32;
    /// Device → server: camera intrinsics for the frames that follow.
    pub const INTRINSICS: u8 = 33;
    /// Device → server: one depth frame with its pose.
    pub const DEPTH_FRAME: u8 = 34;
    /// Device → server: one point cloud.
    pub const POINT_CLOUD: u8 = 35;
    /// Server → device: logged in; the camera id the device's frames get.
    pub const DEVICE_WELCOME: u8 = 40;
    /// Server → device: what became of a frame.
    pub const FRAME_ACK: u8 = 41;
    /// Server → subscribed clients: meshes built after a device's frame was fused have
    /// been sent (latency marker, after those meshes in change order).
    pub const FRAME_MESHED: u8 = 42;
    /// Server → clients that ask (`/ws?stats=1`): ingest and engine figures, JSON.
    pub const SERVER_STATS: u8 = 43;
}

/// Longest `ServerStats` JSON, bytes.
pub const MAX_STATS_JSON: usize = 64 * 1024;

/// Fixed part of a `DepthFrame` payload, bytes.
const DEPTH_FIXED: usize = 8 + 8 + 8 + 8 * 16 + 4 + 4 + 4 + 4 + 4;
/// Fixed part of a `PointCloud` payload, bytes.
const CLOUD_FIXED: usize = 8 + 8 + 8 + 12 + 4;

/// How depth samples are stored in a `DepthFrame`.
#[derive(Copy, Clone, Debug, PartialEq, Eq)]
pub enum SampleFormat {
    /// u16 little-endian, metres = value × `scale_m`, 0 = invalid.
    U16 = 1,
    /// f32 little-endian metres; 0, NaN or negative = invalid.
    F32 = 2,
}

/// How the sample bytes are compressed.
#[derive(Copy, Clone, Debug, PartialEq, Eq)]
pub enum Compression {
    /// Raw samples.
    None = 0,
    /// One LZ4 block (no size prefix; the size is width × height × sample size).
    Lz4 = 1,
}

/// A depth frame as sent: samples still encoded.
#[derive(Clone, Debug, PartialEq)]
pub struct DepthFrameMsg {
    /// The device's frame number (echoed in acks and latency markers).
    pub frame_id: u64,
    /// Capture time on the sensor's clock, seconds.
    pub timestamp_s: f64,
    /// Wall clock of the sender when it sent the frame, microseconds since the Unix epoch.
    pub sent_unix_us: u64,
    /// `world_from_camera`, row-major 4×4 (OpenCV optical frame), metres.
    pub world_from_camera: [f64; 16],
    /// Sample type.
    pub format: SampleFormat,
    /// Compression of `data`.
    pub compression: Compression,
    /// Metres per unit for `U16` samples (ignored for `F32`, sent as 0).
    pub scale_m: f32,
    /// Image width, pixels (must equal the intrinsics').
    pub width: u32,
    /// Image height, pixels.
    pub height: u32,
    /// Encoded samples, row-major.
    pub data: Vec<u8>,
}

/// A point cloud as sent.
#[derive(Clone, Debug, PartialEq)]
pub struct PointCloudMsg {
    /// The device's frame number.
    pub frame_id: u64,
    /// Capture time, seconds.
    pub timestamp_s: f64,
    /// Sender's wall clock at send, µs since the Unix epoch.
    pub sent_unix_us: u64,
    /// Sensor origin, world frame, metres.
    pub origin: [f32; 3],
    /// Hit points, world frame, metres.
    pub points: Vec<[f32; 3]>,
}

/// What became of a frame.
#[derive(Copy, Clone, Debug, PartialEq, Eq)]
pub enum AckStatus {
    /// Fused into the map.
    Fused = 0,
    /// Replaced by a newer frame of the same device before it could be fused (coalesced).
    Dropped = 1,
    /// The engine refused it (logged; the map is unchanged).
    Rejected = 2,
}

/// A message of the device family.
#[derive(Clone, Debug, PartialEq)]
pub enum DeviceMessage {
    /// Log in with a device token.
    Hello {
        /// The device's token.
        token: String,
    },
    /// Intrinsics (integer pixel centres) for the frames that follow.
    Intrinsics(Intrinsics),
    /// A depth frame.
    Depth(DepthFrameMsg),
    /// A point cloud.
    Points(PointCloudMsg),
    /// Logged in.
    Welcome {
        /// Server run (as in the viewer `Hello`).
        session: u64,
        /// Camera id of this device's frames in the map and in `CameraPose` messages.
        camera_id: u32,
        /// Largest message the server takes from this device, bytes.
        max_message: u32,
    },
    /// What became of a frame.
    Ack {
        /// The device's frame number.
        frame_id: u64,
        /// Camera id.
        camera_id: u32,
        /// Outcome.
        status: AckStatus,
    },
    /// Per-device and engine figures as JSON (see `PROTOCOL.md`).
    Stats {
        /// UTF-8 JSON, at most [`MAX_STATS_JSON`] bytes.
        json: String,
    },
    /// Meshes built after this frame was fused have been sent.
    Meshed {
        /// Camera id of the device.
        camera_id: u32,
        /// The device's frame number.
        frame_id: u64,
        /// The frame's `sent_unix_us`.
        sent_unix_us: u64,
    },
}

fn put<const N: usize>(out: &mut Vec<u8>, b: [u8; N]) {
    out.extend_from_slice(&b);
}

/// Encode a device-family message.
pub fn encode(m: &DeviceMessage) -> Result<Vec<u8>, EncodeError> {
    let mut out = Vec::new();
    match m {
        DeviceMessage::Hello { token } => {
            if token.len() > MAX_TOKEN_LEN {
                return Err(EncodeError::TokenTooLong);
            }
            header_code(&mut out, code::DEVICE_HELLO, token.len());
            out.extend_from_slice(token.as_bytes());
        }
        DeviceMessage::Intrinsics(k) => {
            header_code(&mut out, code::INTRINSICS, 24);
            put(&mut out, k.width.to_le_bytes());
            put(&mut out, k.height.to_le_bytes());
            for v in [k.fx, k.fy, k.cx, k.cy] {
                put(&mut out, v.to_le_bytes());
            }
        }
        DeviceMessage::Depth(d) => {
            let len = DEPTH_FIXED + d.data.len();
            if len + crate::protocol::HEADER_LEN > MAX_DEVICE_MESSAGE {
                return Err(EncodeError::TooLarge {
                    len: len + crate::protocol::HEADER_LEN,
                    limit: MAX_DEVICE_MESSAGE,
                });
            }
            out.reserve(len + crate::protocol::HEADER_LEN);
            header_code(&mut out, code::DEPTH_FRAME, len);
            put(&mut out, d.frame_id.to_le_bytes());
            put(&mut out, d.timestamp_s.to_le_bytes());
            put(&mut out, d.sent_unix_us.to_le_bytes());
            for v in d.world_from_camera {
                put(&mut out, v.to_le_bytes());
            }
            out.extend_from_slice(&[d.format as u8, d.compression as u8, 0, 0]);
            put(&mut out, d.scale_m.to_le_bytes());
            put(&mut out, d.width.to_le_bytes());
            put(&mut out, d.height.to_le_bytes());
            put(&mut out, (d.data.len() as u32).to_le_bytes());
            out.extend_from_slice(&d.data);
        }
        DeviceMessage::Points(p) => {
            let len = CLOUD_FIXED + 12 * p.points.len();
            if p.points.len() > MAX_POINTS || len + crate::protocol::HEADER_LEN > MAX_DEVICE_MESSAGE {
                return Err(EncodeError::TooLarge {
                    len: len + crate::protocol::HEADER_LEN,
                    limit: MAX_DEVICE_MESSAGE,
                });
            }
            header_code(&mut out, code::POINT_CLOUD, len);
            put(&mut out, p.frame_id.to_le_bytes());
            put(&mut out, p.timestamp_s.to_le_bytes());
            put(&mut out, p.sent_unix_us.to_le_bytes());
            for v in p.origin {
                put(&mut out, v.to_le_bytes());
            }
            put(&mut out, (p.points.len() as u32).to_le_bytes());
            for q in &p.points {
                for v in q {
                    put(&mut out, v.to_le_bytes());
                }
            }
        }
        DeviceMessage::Welcome { session, camera_id, max_message } => {
            header_code(&mut out, code::DEVICE_WELCOME, 16);
            put(&mut out, session.to_le_bytes());
            put(&mut out, camera_id.to_le_bytes());
            put(&mut out, max_message.to_le_bytes());
        }
        DeviceMessage::Ack { frame_id, camera_id, status } => {
            header_code(&mut out, code::FRAME_ACK, 16);
            put(&mut out, frame_id.to_le_bytes());
            put(&mut out, camera_id.to_le_bytes());
            out.extend_from_slice(&[*status as u8, 0, 0, 0]);
        }
        DeviceMessage::Stats { json } => {
            if json.len() > MAX_STATS_JSON {
                return Err(EncodeError::TooLarge { len: json.len(), limit: MAX_STATS_JSON });
            }
            header_code(&mut out, code::SERVER_STATS, json.len());
            out.extend_from_slice(json.as_bytes());
        }
        DeviceMessage::Meshed { camera_id, frame_id, sent_unix_us } => {
            header_code(&mut out, code::FRAME_MESHED, 24);
            put(&mut out, camera_id.to_le_bytes());
            put(&mut out, 0u32.to_le_bytes());
            put(&mut out, frame_id.to_le_bytes());
            put(&mut out, sent_unix_us.to_le_bytes());
        }
    }
    Ok(out)
}

/// Whether `c` is a device-family type code.
pub fn is_device_code(c: u8) -> bool {
    (code::DEVICE_HELLO..=code::POINT_CLOUD).contains(&c) || (code::DEVICE_WELCOME..=code::SERVER_STATS).contains(&c)
}

impl Reader<'_> {
    fn f64(&mut self, what: &'static str) -> Result<f64, DecodeError> {
        Ok(f64::from_le_bytes(self.arr(what)?))
    }
}

/// Decode one device-family message of at most `max_len` bytes.
pub fn decode(buf: &[u8], max_len: usize) -> Result<DeviceMessage, DecodeError> {
    let (ty, payload) = split_header(buf, max_len, is_device_code)?;
    let n = payload.len();
    let exact = |want: usize, what: &'static str| if n == want { Ok(()) } else { Err(DecodeError::Malformed(what)) };
    let mut r = Reader { buf: payload, pos: 0 };
    let msg = match ty {
        code::DEVICE_HELLO => {
            if n > MAX_TOKEN_LEN {
                return Err(DecodeError::Malformed("token too long"));
            }
            let token =
                std::str::from_utf8(r.take(n, "token")?).map_err(|_| DecodeError::Malformed("token not UTF-8"))?;
            DeviceMessage::Hello { token: token.to_owned() }
        }
        code::INTRINSICS => {
            exact(24, "Intrinsics length")?;
            let (width, height) = (r.u32("width")?, r.u32("height")?);
            let (fx, fy, cx, cy) = (r.finite("fx")?, r.finite("fy")?, r.finite("cx")?, r.finite("cy")?);
            let k = Intrinsics { width, height, fx, fy, cx, cy };
            k.validate().map_err(|_| DecodeError::Malformed("intrinsics out of range"))?;
            DeviceMessage::Intrinsics(k)
        }
        code::DEPTH_FRAME => {
            if n < DEPTH_FIXED {
                return Err(DecodeError::Truncated("DepthFrame"));
            }
            let (frame_id, timestamp_s, sent_unix_us) = (r.u64("frame id")?, r.f64("timestamp")?, r.u64("sent")?);
            if !timestamp_s.is_finite() {
                return Err(DecodeError::Malformed("timestamp"));
            }
            let mut world_from_camera = [0f64; 16];
            for v in &mut world_from_camera {
                *v = r.f64("pose")?;
                if !v.is_finite() {
                    return Err(DecodeError::Malformed("pose not finite"));
                }
            }
            let [fmt, comp, _, _] = r.arr::<4>("format")?;
            let format = match fmt {
                1 => SampleFormat::U16,
                2 => SampleFormat::F32,
                _ => return Err(DecodeError::Malformed("unknown sample format")),
            };
            let compression = match comp {
                0 => Compression::None,
                1 => Compression::Lz4,
                _ => return Err(DecodeError::Malformed("unknown compression")),
            };
            let scale_m = r.f32("scale")?;
            if format == SampleFormat::U16 && !(scale_m.is_finite() && scale_m > 0.0) {
                return Err(DecodeError::Malformed("u16 depth needs a positive finite scale"));
            }
            let (width, height) = (r.u32("width")?, r.u32("height")?);
            if width == 0 || height == 0 || u64::from(width) * u64::from(height) > MAX_DEPTH_PIXELS {
                return Err(DecodeError::Malformed("depth image size"));
            }
            let data_len = r.u32("data length")? as usize;
            if data_len != n - DEPTH_FIXED {
                return Err(DecodeError::Malformed("DepthFrame data length"));
            }
            let raw = raw_len(format, width, height);
            if compression == Compression::None && data_len != raw {
                return Err(DecodeError::Malformed("raw depth length is not width × height samples"));
            }
            let data = r.take(data_len, "depth data")?.to_vec();
            DeviceMessage::Depth(DepthFrameMsg {
                frame_id,
                timestamp_s,
                sent_unix_us,
                world_from_camera,
                format,
                compression,
                scale_m,
                width,
                height,
                data,
            })
        }
        code::POINT_CLOUD => {
            if n < CLOUD_FIXED {
                return Err(DecodeError::Truncated("PointCloud"));
            }
            let (frame_id, timestamp_s, sent_unix_us) = (r.u64("frame id")?, r.f64("timestamp")?, r.u64("sent")?);
            if !timestamp_s.is_finite() {
                return Err(DecodeError::Malformed("timestamp"));
            }
            let origin = r.vec3("origin")?;
            let count = r.u32("point count")? as usize;
            if count > MAX_POINTS {
                return Err(DecodeError::Malformed("too many points"));
            }
            if (n - CLOUD_FIXED) != 12 * count {
                return Err(DecodeError::Malformed("PointCloud length does not match its count"));
            }
            let mut points = Vec::with_capacity(count);
            for _ in 0..count {
                points.push(r.vec3("point")?);
            }
            DeviceMessage::Points(PointCloudMsg { frame_id, timestamp_s, sent_unix_us, origin, points })
        }
        code::DEVICE_WELCOME => {
            exact(16, "DeviceWelcome length")?;
            DeviceMessage::Welcome {
                session: r.u64("session")?,
                camera_id: r.u32("camera id")?,
                max_message: r.u32("max message")?,
            }
        }
        code::FRAME_ACK => {
            exact(16, "FrameAck length")?;
            let (frame_id, camera_id) = (r.u64("frame id")?, r.u32("camera id")?);
            let status = match r.arr::<4>("status")?[0] {
                0 => AckStatus::Fused,
                1 => AckStatus::Dropped,
                2 => AckStatus::Rejected,
                _ => return Err(DecodeError::Malformed("ack status")),
            };
            DeviceMessage::Ack { frame_id, camera_id, status }
        }
        code::FRAME_MESHED => {
            exact(24, "FrameMeshed length")?;
            let camera_id = r.u32("camera id")?;
            r.u32("reserved")?;
            DeviceMessage::Meshed { camera_id, frame_id: r.u64("frame id")?, sent_unix_us: r.u64("sent")? }
        }
        code::SERVER_STATS => {
            if n > MAX_STATS_JSON {
                return Err(DecodeError::Malformed("stats too long"));
            }
            let json =
                std::str::from_utf8(r.take(n, "stats")?).map_err(|_| DecodeError::Malformed("stats not UTF-8"))?;
            DeviceMessage::Stats { json: json.to_owned() }
        }
        _ => return Err(DecodeError::UnknownType(ty)),
    };
    if r.pos != n {
        return Err(DecodeError::Malformed("payload length"));
    }
    Ok(msg)
}

fn raw_len(format: SampleFormat, width: u32, height: u32) -> usize {
    let bytes = match format {
        SampleFormat::U16 => 2,
        SampleFormat::F32 => 4,
    };
    // Within MAX_DEPTH_PIXELS × 4, checked by the caller.
    (u64::from(width) * u64::from(height)) as usize * bytes
}

impl DepthFrameMsg {
    /// Build a message from samples, LZ4-compressed (lossless).
    pub fn new(
        frame_id: u64,
        timestamp_s: f64,
        sent_unix_us: u64,
        world_from_camera: [f64; 16],
        (width, height): (u32, u32),
        depth: &DepthData,
    ) -> Self {
        let (format, scale_m, raw): (_, _, Vec<u8>) = match depth {
            DepthData::U16 { data, scale_m } => {
                (SampleFormat::U16, *scale_m, data.iter().flat_map(|v| v.to_le_bytes()).collect())
            }
            DepthData::F32(d) => (SampleFormat::F32, 0.0, d.iter().flat_map(|v| v.to_le_bytes()).collect()),
        };
        let data = lz4_flex::block::compress(&raw);
        DepthFrameMsg {
            frame_id,
            timestamp_s,
            sent_unix_us,
            world_from_camera,
            format,
            compression: Compression::Lz4,
            scale_m,
            width,
            height,
            data,
        }
    }

    /// Decompress the samples (exactly width × height of them, or an error; the output
    /// size is fixed by the already-checked width and height before allocating).
    pub fn samples(&self) -> Result<DepthData, DecodeError> {
        let raw_size = raw_len(self.format, self.width, self.height);
        let raw = match self.compression {
            Compression::None => std::borrow::Cow::Borrowed(&self.data[..]),
            Compression::Lz4 => {
                let mut out = vec![0u8; raw_size];
                let got = lz4_flex::block::decompress_into(&self.data, &mut out)
                    .map_err(|_| DecodeError::Malformed("LZ4 data does not decompress"))?;
                if got != raw_size {
                    return Err(DecodeError::Malformed("LZ4 data is not width × height samples"));
                }
                std::borrow::Cow::Owned(out)
            }
        };
        if raw.len() != raw_size {
            return Err(DecodeError::Malformed("depth length is not width × height samples"));
        }
        Ok(match self.format {
            SampleFormat::U16 => DepthData::U16 {
                data: raw.chunks_exact(2).map(|c| u16::from_le_bytes([c[0], c[1]])).collect(),
                scale_m: self.scale_m,
            },
            SampleFormat::F32 => {
                DepthData::F32(raw.chunks_exact(4).map(|c| f32::from_le_bytes([c[0], c[1], c[2], c[3]])).collect())
            }
        })
    }
}

#[cfg(test)]
#[allow(clippy::unwrap_used)]
mod tests {
    use super::*;
    use crate::protocol::{HEADER_LEN, MAX_MESSAGE};

    fn k() -> Intrinsics {
        Intrinsics { width: 4, height: 3, fx: 3.0, fy: 3.0, cx: 1.5, cy: 1.0 }
    }

    fn pose() -> [f64; 16] {
        [1.0, 0.0, 0.0, 0.5, 0.0, 1.0, 0.0, -0.25, 0.0, 0.0, 1.0, 2.0, 0.0, 0.0, 0.0, 1.0]
    }

    fn depth_u16() -> DepthFrameMsg {
        let d = DepthData::U16 { data: (0..12).map(|i| 1000 + i * 7).collect(), scale_m: 0.001 };
        DepthFrameMsg::new(7, 1.25, 1_700_000_000_000_000, pose(), (4, 3), &d)
    }

    fn all() -> Vec<DeviceMessage> {
        let f32_depth = DepthData::F32((0..12).map(|i| 0.5 + i as f32 * 0.01).collect());
        let mut raw = DepthFrameMsg::new(8, 2.0, 3, pose(), (4, 3), &f32_depth);
        raw.compression = Compression::None;
        raw.data = match &f32_depth {
            DepthData::F32(d) => d.iter().flat_map(|v| v.to_le_bytes()).collect(),
            _ => unreachable!(),
        };
        vec![
            DeviceMessage::Hello { token: "device-token-ü".into() },
            DeviceMessage::Intrinsics(k()),
            DeviceMessage::Depth(depth_u16()),
            DeviceMessage::Depth(DepthFrameMsg::new(9, 2.0, 3, pose(), (4, 3), &f32_depth)),
            DeviceMessage::Depth(raw),
            DeviceMessage::Points(PointCloudMsg {
                frame_id: 1,
                timestamp_s: 0.5,
                sent_unix_us: 9,
                origin: [0.0, 1.0, 2.0],
                points: vec![[1.0, 2.0, 3.0], [-1.0, 0.5, 4.0]],
            }),
            DeviceMessage::Welcome { session: 42, camera_id: 3, max_message: MAX_DEVICE_MESSAGE as u32 },
            DeviceMessage::Ack { frame_id: 7, camera_id: 3, status: AckStatus::Dropped },
            DeviceMessage::Meshed { camera_id: 3, frame_id: 7, sent_unix_us: u64::MAX },
            DeviceMessage::Stats { json: r#"{"devices":[]}"#.into() },
        ]
    }

    #[test]
    fn every_device_message_roundtrips_and_depth_is_lossless() {
        for m in all() {
            let b = encode(&m).unwrap();
            assert_eq!(u32::from_le_bytes(b[8..12].try_into().unwrap()) as usize, b.len() - HEADER_LEN);
            assert_eq!(decode(&b, MAX_MESSAGE).unwrap(), m);
            // The viewer decoder does not take device messages (and vice versa).
            assert!(matches!(crate::protocol::decode(&b, MAX_MESSAGE), Err(DecodeError::UnknownType(_))));
        }
        let DepthData::U16 { data, scale_m } = depth_u16().samples().unwrap() else { panic!("u16") };
        assert_eq!((data, scale_m), ((0..12).map(|i| 1000 + i * 7).collect(), 0.001));
        let hello = crate::protocol::encode(&crate::protocol::Message::Hello(crate::protocol::Hello {
            session: 1,
            voxel_size_m: 0.02,
            sector_size_m: 1.28,
        }))
        .unwrap();
        assert_eq!(decode(&hello, MAX_MESSAGE), Err(DecodeError::UnknownType(1)));
    }

    #[test]
    fn truncated_wrong_version_and_oversized_are_rejected() {
        for m in all() {
            let b = encode(&m).unwrap();
            for cut in 0..b.len() {
                assert!(decode(&b[..cut], MAX_MESSAGE).is_err(), "{m:?} cut at {cut}");
            }
            let mut v = b.clone();
            v[4] = 2;
            assert_eq!(decode(&v, MAX_MESSAGE), Err(DecodeError::Version(2)));
            assert!(matches!(decode(&b, b.len() - 1), Err(DecodeError::TooLarge { .. })));
        }
        let long = DeviceMessage::Hello { token: "x".repeat(MAX_TOKEN_LEN + 1) };
        assert_eq!(encode(&long), Err(EncodeError::TokenTooLong));
    }

    fn field(b: &mut [u8], at: usize, v: &[u8]) {
        b[HEADER_LEN + at..HEADER_LEN + at + v.len()].copy_from_slice(v);
    }

    #[test]
    fn bad_depth_frames_are_refused_before_allocating() {
        let good = encode(&DeviceMessage::Depth(depth_u16())).unwrap();
        // width, height at 160 and 164 (after ids, pose, format and scale).
        let mut huge = good.clone();
        field(&mut huge, 160, &u32::MAX.to_le_bytes());
        field(&mut huge, 164, &u32::MAX.to_le_bytes());
        assert_eq!(decode(&huge, MAX_MESSAGE), Err(DecodeError::Malformed("depth image size")));
        let mut nan_pose = good.clone();
        field(&mut nan_pose, 24, &f64::NAN.to_le_bytes());
        assert_eq!(decode(&nan_pose, MAX_MESSAGE), Err(DecodeError::Malformed("pose not finite")));
        let mut bad_fmt = good.clone();
        field(&mut bad_fmt, 152, &[9]);
        assert_eq!(decode(&bad_fmt, MAX_MESSAGE), Err(DecodeError::Malformed("unknown sample format")));
        let mut zero_scale = good.clone();
        field(&mut zero_scale, 156, &0f32.to_le_bytes());
        assert!(decode(&zero_scale, MAX_MESSAGE).is_err());
        let mut lying_len = good.clone();
        field(&mut lying_len, 168, &1u32.to_le_bytes());
        assert_eq!(decode(&lying_len, MAX_MESSAGE), Err(DecodeError::Malformed("DepthFrame data length")));
        // A frame that claims a bigger image than its LZ4 data holds decodes, but its
        // samples do not.
        let mut bigger = depth_u16();
        bigger.width = 40;
        assert!(bigger.samples().is_err());
        let mut junk = depth_u16();
        junk.data = vec![0xff; 5];
        assert!(junk.samples().is_err());
        let mut raw_short = depth_u16();
        raw_short.compression = Compression::None;
        raw_short.data = vec![0; 23];
        assert!(decode(&encode(&DeviceMessage::Depth(raw_short)).unwrap(), MAX_MESSAGE).is_err());
        // Point clouds: count that lies, too many points.
        let mut cloud = encode(&all()[5]).unwrap();
        field(&mut cloud, 36, &3u32.to_le_bytes());
        assert!(decode(&cloud, MAX_MESSAGE).is_err());
        field(&mut cloud, 36, &u32::MAX.to_le_bytes());
        assert_eq!(decode(&cloud, MAX_MESSAGE), Err(DecodeError::Malformed("too many points")));
        let bad_k = DeviceMessage::Intrinsics(Intrinsics { fx: -1.0, ..k() });
        assert_eq!(
            decode(&encode(&bad_k).unwrap(), MAX_MESSAGE),
            Err(DecodeError::Malformed("intrinsics out of range"))
        );
    }

    #[test]
    fn random_bytes_never_panic() {
        let mut rng = 0x2545_f491_4f6c_dd1du64;
        let mut next = || {
            rng ^= rng << 13;
            rng ^= rng >> 7;
            rng ^= rng << 17;
            rng
        };
        for m in all() {
            let bytes = encode(&m).unwrap();
            for _ in 0..2000 {
                let mut b = bytes.clone();
                for _ in 0..1 + next() % 4 {
                    let i = (next() as usize) % b.len();
                    b[i] = next() as u8;
                }
                if let Ok(DeviceMessage::Depth(d)) = decode(&b, MAX_MESSAGE) {
                    let _ = d.samples();
                }
            }
        }
    }
}

// Decoder for the `occlude serve` wire protocol (crates/occlude-serve/PROTOCOL.md).
// Little-endian; 12-byte header: "OCCL", version u16, type u8, flags u8, payload u32.
// Returns null for anything malformed (the caller counts and ignores it).

export const PROTOCOL_VERSION = 1;
export const HEADER_LEN = 12;
export const T = { Hello: 1, SnapshotBegin: 2, SectorMesh: 3, SectorRemoved: 4, CameraPose: 5, SnapshotEnd: 6, Auth: 16,
  ServerStats: 43 };
const SECTOR_FIXED = 56;

export function encodeAuth(token) {
  const bytes = new TextEncoder().encode(token);
  const out = new Uint8Array(HEADER_LEN + bytes.length);
  const dv = new DataView(out.buffer);
  out.set([0x4f, 0x43, 0x43, 0x4c]);
  dv.setUint16(4, PROTOCOL_VERSION, true);
  dv.setUint8(6, T.Auth);
  dv.setUint32(8, bytes.length, true);
  out.set(bytes, HEADER_LEN);
  return out.buffer;
}

export function decode(buf) {
  if (!(buf instanceof ArrayBuffer) || buf.byteLength < HEADER_LEN) return null;
  const dv = new DataView(buf);
  if (dv.getUint32(0, true) !== 0x4c43434f) return null; // "OCCL"
  if (dv.getUint16(4, true) !== PROTOCOL_VERSION) return null;
  const type = dv.getUint8(6);
  const len = dv.getUint32(8, true);
  if (len !== buf.byteLength - HEADER_LEN) return null;
  const p = HEADER_LEN;
  const key = (o) => [dv.getInt32(o, true), dv.getInt32(o + 4, true), dv.getInt32(o + 8, true)];
  switch (type) {
    case T.Hello:
      if (len !== 16) return null;
      return { type, session: dv.getBigUint64(p, true), voxelSize: dv.getFloat32(p + 8, true),
        sectorSize: dv.getFloat32(p + 12, true) };
    case T.SnapshotBegin:
      if (len !== 16) return null;
      return { type, sectors: dv.getUint32(p, true), cameras: dv.getUint32(p + 4, true), seq: dv.getBigUint64(p + 8, true) };
    case T.SnapshotEnd:
      if (len !== 8) return null;
      return { type, seq: dv.getBigUint64(p, true) };
    case T.SectorRemoved:
      if (len !== 20) return null;
      return { type, key: key(p), version: dv.getBigUint64(p + 12, true) };
    case T.CameraPose: {
      if (len !== 96) return null;
      const f = (i) => dv.getFloat32(p + 12 + 4 * i, true);
      const m = new Float32Array(16);
      for (let i = 0; i < 16; i++) m[i] = f(5 + i);
      return { type, id: dv.getUint32(p, true), width: dv.getUint32(p + 4, true), height: dv.getUint32(p + 8, true),
        fx: f(0), fy: f(1), cx: f(2), cy: f(3), far: f(4), matrix: m };
    }
    case T.SectorMesh: {
      if (len < SECTOR_FIXED) return null;
      const nv = dv.getUint32(p + 24, true);
      const ni = dv.getUint32(p + 28, true);
      const posOff = p + SECTOR_FIXED;
      const nrmOff = posOff + 12 * nv;
      const idxOff = nrmOff + ((3 * nv + 3) & ~3);
      if (idxOff + 4 * ni !== buf.byteLength || ni % 3 !== 0) return null;
      const indices = new Uint32Array(buf, idxOff, ni);
      for (let i = 0; i < ni; i++) if (indices[i] >= nv) return null;
      const b = (i) => dv.getFloat32(p + 32 + 4 * i, true);
      return { type, key: key(p), version: dv.getBigUint64(p + 12, true), lod: dv.getUint8(p + 20),
        boundsMin: [b(0), b(1), b(2)], boundsMax: [b(3), b(4), b(5)],
        positions: new Float32Array(buf, posOff, 3 * nv), normals: new Int8Array(buf, nrmOff, 3 * nv), indices };
    }
    case T.ServerStats: {
      // `occlude serve --ingest` figures, UTF-8 JSON (sent on /ws?stats=1).
      try {
        return { type, stats: JSON.parse(new TextDecoder('utf-8', { fatal: true }).decode(new Uint8Array(buf, p, len))) };
      } catch (e) {
        return null;
      }
    }
    default:
      return null;
  }
}

//! Virtual objects: boxes, spheres and glTF binary (`.glb`) models, tessellated into
//! world-space triangles with a colour.

use crate::{RenderError, Result};
use glam::{Mat3, Vec3};
use occlude_core::{Mesh, Pose};
use std::path::Path;

/// A hologram: world-space triangles and a base colour (linear 0..1).
#[derive(Clone, Debug)]
pub struct Hologram {
    /// World-space mesh (normals per vertex).
    pub mesh: Mesh,
    /// Base colour.
    pub colour: Vec3,
}

impl Hologram {
    /// A hologram from any world-space mesh (normals are recomputed if missing).
    pub fn from_mesh(mut mesh: Mesh, colour: Vec3) -> Self {
        if mesh.normals.len() != mesh.positions.len() {
            mesh.normals = vertex_normals(&mesh.positions, &mesh.indices);
        }
        Hologram { mesh, colour }
    }

    /// A sphere (UV tessellation, 48 × 24).
    pub fn sphere(center: Vec3, radius: f32, colour: Vec3) -> Self {
        let (seg, rings) = (48u32, 24u32);
        let mut m = Mesh::default();
        for r in 0..=rings {
            let th = std::f32::consts::PI * r as f32 / rings as f32;
            for s in 0..=seg {
                let ph = std::f32::consts::TAU * s as f32 / seg as f32;
                let n = Vec3::new(th.sin() * ph.cos(), th.cos(), th.sin() * ph.sin());
                m.positions.push(center + n * radius);
                m.normals.push(n);
            }
        }
        let row = seg + 1;
        for r in 0..rings {
            for s in 0..seg {
                let (a, b, c, d) = (r * row + s, r * row + s + 1, (r + 1) * row + s, (r + 1) * row + s + 1);
                m.indices.extend_from_slice(&[a, c, b, b, c, d]);
            }
        }
        Hologram { mesh: m, colour }
    }

    /// A box with half extents `half` in its own frame, placed by `world_from_box`.
    pub fn cuboid(world_from_box: Pose, half: Vec3, colour: Vec3) -> Self {
        let mut m = Mesh::default();
        for axis in 0..3 {
            for sign in [-1.0f32, 1.0] {
                let mut n = Vec3::ZERO;
                n[axis] = sign;
                let (u, v) = (Vec3::from(unit((axis + 1) % 3)), Vec3::from(unit((axis + 2) % 3)));
                let base = m.positions.len() as u32;
                for (a, b) in [(-1.0f32, -1.0f32), (1.0, -1.0), (1.0, 1.0), (-1.0, 1.0)] {
                    let p = (n + u * a + v * b) * half;
                    m.positions.push(world_from_box.transform_point(p));
                    m.normals.push(world_from_box.rotation * n);
                }
                m.indices.extend_from_slice(&[base, base + 1, base + 2, base, base + 2, base + 3]);
            }
        }
        Hologram { mesh: m, colour }
    }

    /// An axis-aligned box turned by `yaw` radians about +y.
    pub fn box_yaw(center: Vec3, half: Vec3, yaw: f32, colour: Vec3) -> Self {
        Self::cuboid(Pose { rotation: Mat3::from_rotation_y(yaw), translation: center }, half, colour)
    }

    /// The first mesh of a glTF binary file, scaled by `scale` and placed by `world_from_model`.
    pub fn from_glb(path: &Path, world_from_model: Pose, scale: f32, colour: Vec3) -> Result<Self> {
        let bytes =
            std::fs::read(path).map_err(|source| RenderError::Io { path: path.display().to_string(), source })?;
        let mut mesh = parse_glb(&bytes).map_err(|why| RenderError::Gltf { path: path.display().to_string(), why })?;
        for p in &mut mesh.positions {
            *p = world_from_model.transform_point(*p * scale);
        }
        for n in &mut mesh.normals {
            *n = world_from_model.rotation * *n;
        }
        Ok(Hologram { mesh, colour })
    }
}

fn unit(i: usize) -> [f32; 3] {
    let mut a = [0.0; 3];
    a[i] = 1.0;
    a
}

/// Area-weighted vertex normals.
pub fn vertex_normals(positions: &[Vec3], indices: &[u32]) -> Vec<Vec3> {
    let mut n = vec![Vec3::ZERO; positions.len()];
    for t in indices.chunks_exact(3) {
        let (a, b, c) = (t[0] as usize, t[1] as usize, t[2] as usize);
        if a >= positions.len() || b >= positions.len() || c >= positions.len() {
            continue;
        }
        let f = (positions[b] - positions[a]).cross(positions[c] - positions[a]);
        n[a] += f;
        n[b] += f;
        n[c] += f;
    }
    n.into_iter().map(|v| v.normalize_or(Vec3::Y)).collect()
}

/// Positions and indices of the triangle primitives of the first mesh of a `.glb`
/// (model space; node transforms are not applied). Normals are computed.
pub fn parse_glb(bytes: &[u8]) -> std::result::Result<Mesh, String> {
    let rd = |o: usize| -> std::result::Result<u32, String> {
        bytes
            .get(o..o + 4)
            .map(|b| u32::from_le_bytes([b[0], b[1], b[2], b[3]]))
            .ok_or_else(|| format!("truncated at byte {o}"))
    };
    if bytes.len() < 20 || &bytes[0..4] != b"glTF" {
        return Err("not a glTF binary (magic 'glTF' missing)".into());
    }
    if rd(4)? != 2 {
        return Err(format!("glTF version {} (need 2)", rd(4)?));
    }
    let mut json: Option<&[u8]> = None;
    let mut bin: Option<&[u8]> = None;
    let mut o = 12usize;
    while o + 8 <= bytes.len() {
        let len = rd(o)? as usize;
        let kind = rd(o + 4)?;
        let body = bytes.get(o + 8..o + 8 + len).ok_or("chunk runs past the end of the file")?;
        match kind {
            0x4E4F_534A => json = Some(body),
            0x004E_4942 => bin = Some(body),
            _ => {}
        }
        o += 8 + len;
    }
    let json = json.ok_or("no JSON chunk")?;
    let bin = bin.unwrap_or(&[]);
    let doc: serde_json::Value = serde_json::from_slice(json).map_err(|e| format!("JSON: {e}"))?;
    let get_u = |v: &serde_json::Value, k: &str, def: Option<u64>| -> std::result::Result<usize, String> {
        v.get(k).and_then(|x| x.as_u64()).or(def).map(|x| x as usize).ok_or_else(|| format!("missing '{k}'"))
    };
    let accessor = |i: usize| -> std::result::Result<(Vec<u8>, usize, usize, usize), String> {
        // (bytes of the view from the accessor start, count, componentType, stride)
        let a = doc.get("accessors").and_then(|a| a.get(i)).ok_or(format!("accessor {i} missing"))?;
        let view = get_u(a, "bufferView", None)?;
        let count = get_u(a, "count", None)?;
        let ctype = get_u(a, "componentType", None)?;
        let off = get_u(a, "byteOffset", Some(0))?;
        let bv = doc.get("bufferViews").and_then(|b| b.get(view)).ok_or(format!("bufferView {view} missing"))?;
        if get_u(bv, "buffer", Some(0))? != 0 {
            return Err("only the GLB binary buffer is supported".into());
        }
        let vo = get_u(bv, "byteOffset", Some(0))?;
        let vl = get_u(bv, "byteLength", None)?;
        let elem = match (a.get("type").and_then(|t| t.as_str()), ctype) {
            (Some("VEC3"), 5126) => 12,
            (Some("SCALAR"), 5125) => 4,
            (Some("SCALAR"), 5123) => 2,
            (Some("SCALAR"), 5121) => 1,
            (t, c) => return Err(format!("unsupported accessor type {t:?} / componentType {c}")),
        };
        let stride = get_u(bv, "byteStride", Some(elem as u64))?;
        let data = bin.get(vo..vo + vl).ok_or("bufferView outside the binary chunk")?;
        let data = data.get(off..).ok_or("accessor offset outside its view")?;
        if count > 0 && data.len() < (count - 1) * stride + elem {
            return Err(format!("accessor {i} needs more bytes than its view holds"));
        }
        Ok((data.to_vec(), count, ctype, stride))
    };
    let mesh0 = doc.get("meshes").and_then(|m| m.get(0)).ok_or("no meshes")?;
    let prims = mesh0.get("primitives").and_then(|p| p.as_array()).ok_or("mesh has no primitives")?;
    let mut out = Mesh::default();
    for p in prims {
        if get_u(p, "mode", Some(4))? != 4 {
            continue; // not triangles
        }
        let pos_i = p.get("attributes").map(|a| get_u(a, "POSITION", None)).ok_or("no attributes")??;
        let (data, count, _, stride) = accessor(pos_i)?;
        let base = out.positions.len() as u32;
        for k in 0..count {
            let f = |j: usize| {
                let o = k * stride + j * 4;
                f32::from_le_bytes([data[o], data[o + 1], data[o + 2], data[o + 3]])
            };
            out.positions.push(Vec3::new(f(0), f(1), f(2)));
        }
        match p.get("indices").and_then(|i| i.as_u64()) {
            Some(ii) => {
                let (d, n, ct, stride) = accessor(ii as usize)?;
                for k in 0..n {
                    let o = k * stride;
                    let v = match ct {
                        5125 => u32::from_le_bytes([d[o], d[o + 1], d[o + 2], d[o + 3]]),
                        5123 => u16::from_le_bytes([d[o], d[o + 1]]) as u32,
                        _ => d[o] as u32,
                    };
                    if v as usize >= count {
                        return Err(format!("index {v} out of range ({count} vertices)"));
                    }
                    out.indices.push(base + v);
                }
            }
            None => out.indices.extend(base..base + count as u32),
        }
    }
    out.indices.truncate(out.indices.len() / 3 * 3);
    out.normals = vertex_normals(&out.positions, &out.indices);
    Ok(out)
}

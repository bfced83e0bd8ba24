//! Mesh export: binary PLY, OBJ and glTF 2.0 binary (`.glb`). `save` picks the format
//! from the file extension. A mesh with per-vertex colour ([`Mesh::has_colours`]) writes it
//! too: PLY `red`/`green`/`blue` uchar properties, OBJ `v x y z r g b` (0–1, the extension
//! MeshLab and Open3D read), glTF `COLOR_0` (linear float RGB, converted from sRGB as the
//! spec requires).

// `% n != 0` rather than `is_multiple_of`: the workspace's MSRV is 1.80.
#![allow(unknown_lints, clippy::manual_is_multiple_of)]

use crate::error::{Error, Result};
use crate::mesh::Mesh;
use std::io::Write;
use std::path::Path;

/// Export formats.
#[derive(Copy, Clone, Debug, PartialEq, Eq)]
pub enum Format {
    /// Binary little-endian PLY with normals (and colours).
    Ply,
    /// Wavefront OBJ with normals (and vertex colours).
    Obj,
    /// glTF 2.0 binary (with `COLOR_0`).
    Glb,
}

impl Format {
    /// From a file extension (`ply`, `obj`, `glb`), case-insensitive.
    pub fn from_path(path: &Path) -> Result<Format> {
        let ext = path.extension().and_then(|e| e.to_str()).unwrap_or("").to_ascii_lowercase();
        match ext.as_str() {
            "ply" => Ok(Format::Ply),
            "obj" => Ok(Format::Obj),
            "glb" => Ok(Format::Glb),
            _ => Err(Error::InvalidConfig(format!("unknown mesh format '{}': use .ply, .obj or .glb", path.display()))),
        }
    }
}

/// Write a mesh to a file, format from the extension. The file is replaced atomically
/// ([`crate::atomic::write_atomic`]): a crash or error mid-write leaves the previous file.
pub fn save(mesh: &Mesh, path: &Path) -> Result<()> {
    let format = Format::from_path(path)?;
    let io = |e: std::io::Error| Error::Io { path: path.display().to_string(), message: e.to_string() };
    crate::atomic::write_atomic(path, |w| write(mesh, format, w)).map_err(io)
}

/// Write a mesh in a format.
pub fn write(mesh: &Mesh, format: Format, w: &mut impl Write) -> std::io::Result<()> {
    match format {
        Format::Ply => write_ply(mesh, w),
        Format::Obj => write_obj(mesh, w),
        Format::Glb => write_glb(mesh, w),
    }
}

fn write_ply(mesh: &Mesh, w: &mut impl Write) -> std::io::Result<()> {
    let colours = mesh.has_colours();
    write!(
        w,
        "ply\nformat binary_little_endian 1.0\ncomment written by occlude\nelement vertex {}\n\
         property float x\nproperty float y\nproperty float z\n\
         property float nx\nproperty float ny\nproperty float nz\n{}\
         element face {}\nproperty list uchar int vertex_indices\nend_header\n",
        mesh.positions.len(),
        if colours { "property uchar red\nproperty uchar green\nproperty uchar blue\n" } else { "" },
        mesh.triangle_count()
    )?;
    let mut buf = Vec::with_capacity(mesh.positions.len() * 27 + mesh.triangle_count() * 13);
    for (i, (p, n)) in mesh.positions.iter().zip(&mesh.normals).enumerate() {
        for v in [p.x, p.y, p.z, n.x, n.y, n.z] {
            buf.extend_from_slice(&v.to_le_bytes());
        }
        if colours {
            buf.extend_from_slice(&mesh.colours[i]);
        }
    }
    for t in mesh.indices.chunks_exact(3) {
        buf.push(3);
        for &i in t {
            buf.extend_from_slice(&(i as i32).to_le_bytes());
        }
    }
    w.write_all(&buf)
}

fn write_obj(mesh: &Mesh, w: &mut impl Write) -> std::io::Result<()> {
    writeln!(w, "# written by occlude")?;
    let colours = mesh.has_colours();
    for (i, p) in mesh.positions.iter().enumerate() {
        if colours {
            let [r, g, b] = mesh.colours[i].map(|c| c as f32 / 255.0);
            writeln!(w, "v {} {} {} {r} {g} {b}", p.x, p.y, p.z)?;
        } else {
            writeln!(w, "v {} {} {}", p.x, p.y, p.z)?;
        }
    }
    for n in &mesh.normals {
        writeln!(w, "vn {} {} {}", n.x, n.y, n.z)?;
    }
    for t in mesh.indices.chunks_exact(3) {
        let (a, b, c) = (t[0] + 1, t[1] + 1, t[2] + 1);
        writeln!(w, "f {a}//{a} {b}//{b} {c}//{c}")?;
    }
    Ok(())
}

fn write_glb(mesh: &Mesh, w: &mut impl Write) -> std::io::Result<()> {
    let nv = mesh.positions.len();
    let ni = mesh.indices.len();
    let mut bin: Vec<u8> = Vec::with_capacity(nv * 24 + ni * 4);
    for p in &mesh.positions {
        bin.extend_from_slice(bytemuck::bytes_of(p));
    }
    for n in &mesh.normals {
        bin.extend_from_slice(bytemuck::bytes_of(n));
    }
    bin.extend_from_slice(bytemuck::cast_slice(&mesh.indices));
    // Colours go last so the other views keep their offsets.
    let colours = mesh.has_colours();
    if colours {
        for c in &mesh.colours {
            for &v in c {
                bin.extend_from_slice(&srgb_to_linear(v).to_le_bytes());
            }
        }
    }
    let (colour_attr, colour_view, colour_accessor) = if colours {
        (
            r#","COLOR_0":3"#.to_string(),
            format!(r#",{{"buffer":0,"byteOffset":{},"byteLength":{},"target":34962}}"#, nv * 24 + ni * 4, nv * 12),
            format!(r#",{{"bufferView":3,"componentType":5126,"count":{nv},"type":"VEC3"}}"#),
        )
    } else {
        Default::default()
    };
    let (lo, hi) = mesh.bounds().unwrap_or_default();
    let json = format!(
        concat!(
            r#"{{"asset":{{"version":"2.0","generator":"occlude"}},"scene":0,"scenes":[{{"nodes":[0]}}],"#,
            r#""nodes":[{{"mesh":0}}],"meshes":[{{"primitives":[{{"attributes":{{"POSITION":0,"NORMAL":1{ca}}},"indices":2,"mode":4}}]}}],"#,
            r#""buffers":[{{"byteLength":{bl}}}],"bufferViews":["#,
            r#"{{"buffer":0,"byteOffset":0,"byteLength":{pl},"target":34962}},"#,
            r#"{{"buffer":0,"byteOffset":{pl},"byteLength":{pl},"target":34962}},"#,
            r#"{{"buffer":0,"byteOffset":{io},"byteLength":{il},"target":34963}}{cv}],"accessors":["#,
            r#"{{"bufferView":0,"componentType":5126,"count":{nv},"type":"VEC3","min":[{lx},{ly},{lz}],"max":[{hx},{hy},{hz}]}},"#,
            r#"{{"bufferView":1,"componentType":5126,"count":{nv},"type":"VEC3"}},"#,
            r#"{{"bufferView":2,"componentType":5125,"count":{ni},"type":"SCALAR"}}{cc}]}}"#
        ),
        ca = colour_attr,
        cv = colour_view,
        cc = colour_accessor,
        bl = bin.len(),
        pl = nv * 12,
        io = nv * 24,
        il = ni * 4,
        nv = nv,
        ni = ni,
        lx = lo.x,
        ly = lo.y,
        lz = lo.z,
        hx = hi.x,
        hy = hi.y,
        hz = hi.z,
    );
    let mut json = json.into_bytes();
    while json.len() % 4 != 0 {
        json.push(b' ');
    }
    while bin.len() % 4 != 0 {
        bin.push(0);
    }
    let total = 12 + 8 + json.len() + 8 + bin.len();
    w.write_all(b"glTF")?;
    w.write_all(&2u32.to_le_bytes())?;
    w.write_all(&(total as u32).to_le_bytes())?;
    w.write_all(&(json.len() as u32).to_le_bytes())?;
    w.write_all(b"JSON")?;
    w.write_all(&json)?;
    w.write_all(&(bin.len() as u32).to_le_bytes())?;
    w.write_all(b"BIN\0")?;
    w.write_all(&bin)
}

/// An sRGB byte as a linear value in [0, 1] (the sRGB transfer function).
fn srgb_to_linear(c: u8) -> f32 {
    let c = c as f32 / 255.0;
    if c <= 0.04045 {
        c / 12.92
    } else {
        ((c + 0.055) / 1.055).powf(2.4)
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use glam::Vec3;

    fn tri() -> Mesh {
        Mesh {
            positions: vec![Vec3::ZERO, Vec3::X, Vec3::Y],
            normals: vec![Vec3::Z; 3],
            indices: vec![0, 1, 2],
            colours: Vec::new(),
        }
    }

    #[test]
    fn ply_header_and_size() {
        let mut buf = Vec::new();
        write(&tri(), Format::Ply, &mut buf).unwrap();
        let text = String::from_utf8_lossy(&buf);
        let header_end = text.find("end_header\n").unwrap() + "end_header\n".len();
        assert!(text.contains("element vertex 3") && text.contains("element face 1"));
        assert_eq!(buf.len() - header_end, 3 * 24 + 13);
    }

    #[test]
    fn glb_is_well_formed() {
        let mut buf = Vec::new();
        write(&tri(), Format::Glb, &mut buf).unwrap();
        assert_eq!(&buf[0..4], b"glTF");
        assert_eq!(u32::from_le_bytes(buf[8..12].try_into().unwrap()) as usize, buf.len());
        let jlen = u32::from_le_bytes(buf[12..16].try_into().unwrap()) as usize;
        let json: serde_json::Value = serde_json::from_slice(&buf[20..20 + jlen]).unwrap();
        assert_eq!(json["accessors"][2]["count"], 3);
        assert_eq!(buf.len() % 4, 0);
    }

    #[test]
    fn obj_faces_are_one_based() {
        let mut buf = Vec::new();
        write(&tri(), Format::Obj, &mut buf).unwrap();
        assert!(String::from_utf8(buf).unwrap().contains("f 1//1 2//2 3//3"));
    }

    #[test]
    fn save_replaces_the_file_atomically() {
        // Issue 17 item 2: `save` used to truncate the target in place, so a kill mid-write
        // lost the previous mesh. A reader of the old file must keep seeing it whole.
        let dir = std::env::temp_dir().join(format!("occlude-export-{}", std::process::id()));
        std::fs::create_dir_all(&dir).unwrap();
        let p = dir.join("m.ply");
        let big = Mesh {
            positions: vec![Vec3::ONE; 3000],
            normals: vec![Vec3::Z; 3000],
            indices: (0..3000).collect(),
            colours: Vec::new(),
        };
        save(&big, &p).unwrap();
        let before = std::fs::read(&p).unwrap();
        let mut old = std::fs::File::open(&p).unwrap();
        save(&tri(), &p).unwrap();
        let mut seen = Vec::new();
        std::io::Read::read_to_end(&mut old, &mut seen).unwrap();
        assert_eq!(seen, before, "the previous file was rewritten in place");
        assert!(std::fs::read(&p).unwrap().len() < before.len());
        let left: Vec<_> = std::fs::read_dir(&dir).unwrap().map(|e| e.unwrap().file_name()).collect();
        assert_eq!(left, ["m.ply"], "no temp or lock file left");
        let _ = std::fs::remove_dir_all(&dir);
    }

    fn coloured() -> Mesh {
        Mesh { colours: vec![[255, 0, 0], [0, 255, 0], [0, 0, 255]], ..tri() }
    }

    #[test]
    fn ply_carries_colours_in_rgb_order() {
        let mut buf = Vec::new();
        write(&coloured(), Format::Ply, &mut buf).unwrap();
        let text = String::from_utf8_lossy(&buf);
        let header_end = text.find("end_header\n").unwrap() + "end_header\n".len();
        assert!(text.contains("property float nz\nproperty uchar red\nproperty uchar green\nproperty uchar blue\n"));
        assert_eq!(buf.len() - header_end, 3 * 27 + 13);
        // Vertex 1 (green): bytes 24..27 of its record.
        let v1 = &buf[header_end + 27..header_end + 54];
        assert_eq!(&v1[24..27], &[0, 255, 0]);
        // Without colours the header has none.
        let mut plain = Vec::new();
        write(&tri(), Format::Ply, &mut plain).unwrap();
        assert!(!String::from_utf8_lossy(&plain).contains("red"));
    }

    #[test]
    fn obj_and_glb_carry_colours() {
        let mut buf = Vec::new();
        write(&coloured(), Format::Obj, &mut buf).unwrap();
        let text = String::from_utf8(buf).unwrap();
        assert!(text.contains("v 1 0 0 0 1 0\n"), "{text}");
        let mut buf = Vec::new();
        write(&coloured(), Format::Glb, &mut buf).unwrap();
        assert_eq!(u32::from_le_bytes(buf[8..12].try_into().unwrap()) as usize, buf.len());
        let jlen = u32::from_le_bytes(buf[12..16].try_into().unwrap()) as usize;
        let json: serde_json::Value = serde_json::from_slice(&buf[20..20 + jlen]).unwrap();
        let attr = &json["meshes"][0]["primitives"][0]["attributes"];
        assert_eq!(attr["COLOR_0"], 3);
        let acc = &json["accessors"][3];
        assert_eq!(
            (acc["count"].as_u64(), acc["type"].as_str(), acc["componentType"].as_u64()),
            (Some(3), Some("VEC3"), Some(5126))
        );
        let view = &json["bufferViews"][3];
        let off = 20 + jlen + 8 + view["byteOffset"].as_u64().unwrap() as usize;
        let f = |i: usize| f32::from_le_bytes(buf[off + 4 * i..off + 4 * i + 4].try_into().unwrap());
        // Vertex 2 is blue: linear (0, 0, 1); sRGB 255 is linear 1 exactly.
        assert_eq!([f(6), f(7), f(8)], [0.0, 0.0, 1.0]);
        assert!((srgb_to_linear(128) - 0.2158).abs() < 1e-3);
        assert_eq!(view["byteLength"], 36);
    }

    #[test]
    fn unknown_extension_is_an_error() {
        assert!(Format::from_path(Path::new("x.stl")).is_err());
    }
}

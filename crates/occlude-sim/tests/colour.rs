//! Colour against a reference: the shipped Replica renders fused with their colour images,
//! vertex colours compared with the ground-truth mesh's vertex colours at the nearest
//! surface point.

#![allow(clippy::unwrap_used)]

use glam::Vec3;
use occlude_core::{ColourImage, FusionConfig, MapConfig, Mesh, Reconstruction};
use occlude_sim::bvh::Bvh;
use occlude_sim::datasets::{Dataset, DatasetFormat};
use occlude_sim::mesh_io::TriMesh;
use std::path::{Path, PathBuf};

fn shared_data() -> Option<PathBuf> {
    let p = Path::new(env!("CARGO_MANIFEST_DIR")).join("../../../shared/data");
    if p.is_dir() {
        Some(p)
    } else {
        eprintln!("skipping: ../shared/data missing ({})", p.display());
        None
    }
}

/// Vertex colours of a binary little-endian PLY whose vertex element has float x, y, z
/// and uchar red, green, blue (and any other float/uchar properties).
fn ply_vertex_colours(bytes: &[u8]) -> Vec<[u8; 3]> {
    let end = bytes.windows(11).position(|w| w == b"end_header\n").expect("PLY header") + 11;
    let header = std::str::from_utf8(&bytes[..end]).expect("ascii header");
    assert!(header.contains("binary_little_endian"));
    let mut count = 0usize;
    let (mut offsets, mut stride, mut in_vertex) = ([usize::MAX; 3], 0usize, false);
    for line in header.lines() {
        let t: Vec<&str> = line.split_whitespace().collect();
        match t.as_slice() {
            ["element", "vertex", n] => {
                count = n.parse().expect("count");
                in_vertex = true;
            }
            ["element", ..] => in_vertex = false,
            ["property", ty, name] if in_vertex => {
                let slot = ["red", "green", "blue"].iter().position(|c| c == name);
                if let Some(i) = slot {
                    offsets[i] = stride;
                }
                stride += match *ty {
                    "float" | "float32" | "int" | "uint" => 4,
                    "uchar" | "uint8" | "char" => 1,
                    other => panic!("property type {other}"),
                };
            }
            _ => {}
        }
    }
    assert!(offsets.iter().all(|&o| o != usize::MAX), "PLY without vertex colours");
    (0..count)
        .map(|v| {
            let base = end + v * stride;
            [bytes[base + offsets[0]], bytes[base + offsets[1]], bytes[base + offsets[2]]]
        })
        .collect()
}

struct Reference {
    mesh: TriMesh,
    colours: Vec<[u8; 3]>,
    bvh: Bvh,
}

impl Reference {
    /// Ground-truth colour at the surface point nearest to `p` (barycentric blend of the
    /// triangle's vertex colours), if within `max_m`.
    fn colour_at(&self, p: Vec3, max_m: f32) -> Option<Vec3> {
        let c = self.bvh.closest(p, max_m)?;
        let t = self.mesh.triangles[c.triangle as usize];
        let [a, b, d] = t.map(|i| self.mesh.positions[i as usize]);
        let (v0, v1, v2) = (b - a, d - a, c.point - a);
        let (d00, d01, d11, d20, d21) = (v0.dot(v0), v0.dot(v1), v1.dot(v1), v2.dot(v0), v2.dot(v1));
        let den = d00 * d11 - d01 * d01;
        let (wb, wd) =
            if den.abs() > 1e-12 { ((d11 * d20 - d01 * d21) / den, (d00 * d21 - d01 * d20) / den) } else { (0.0, 0.0) };
        let wa = 1.0 - wb - wd;
        let col = |i: u32| {
            let [r, g, b] = self.colours[i as usize];
            Vec3::new(r as f32, g as f32, b as f32)
        };
        Some(col(t[0]) * wa + col(t[1]) * wb + col(t[2]) * wd)
    }
}

/// sRGB encoding of a linear value in [0, 1].
fn srgb_encode(x: f32) -> f32 {
    if x <= 0.003_130_8 {
        12.92 * x
    } else {
        1.055 * x.powf(1.0 / 2.4) - 0.055
    }
}

/// Pairs (ours, ground truth) of every `step`-th vertex within 1 cm of the reference
/// surface, ours sRGB-encoded: the shipped renders hold linear values (an sRGB encoding
/// then one gain fits the mesh's vertex colours best: MAE 18 against 43 for a gain alone,
/// 116–122 for none).
fn colour_pairs(mesh: &Mesh, reference: &Reference, step: usize, encode: bool) -> Vec<(Vec3, Vec3)> {
    let tone = |c: u8| if encode { 255.0 * srgb_encode(c as f32 / 255.0) } else { c as f32 };
    mesh.positions
        .iter()
        .zip(&mesh.colours)
        .step_by(step)
        .filter_map(|(p, c)| Some((Vec3::new(tone(c[0]), tone(c[1]), tone(c[2])), reference.colour_at(*p, 0.01)?)))
        .collect()
}

/// Mean absolute error per channel after scaling ours by `gain`.
fn mae(pairs: &[(Vec3, Vec3)], gain: f32) -> Vec3 {
    pairs.iter().map(|(o, g)| (*o * gain - *g).abs()).sum::<Vec3>() / pairs.len().max(1) as f32
}

/// The one gain (all channels alike) that best maps ours onto the reference, least squares:
/// the renders are exposed darker than the mesh's vertex colours.
fn exposure_gain(pairs: &[(Vec3, Vec3)]) -> f32 {
    let (num, den) = pairs.iter().fold((0.0f64, 0.0f64), |(n, d), (o, g)| (n + o.dot(*g) as f64, d + o.dot(*o) as f64));
    (num / den.max(1e-9)) as f32
}

fn fuse(ds: &Dataset, colours: &[ColourImage]) -> Mesh {
    let fusion = FusionConfig { truncation_voxels: 4.0, ..FusionConfig::default() };
    let mut recon = Reconstruction::new(MapConfig::with_voxel_size(0.01), fusion).unwrap();
    for (i, c) in colours.iter().enumerate() {
        recon.integrate_with_colour(&ds.load_frame(i).unwrap(), &c.view()).unwrap();
    }
    recon.update_mesh().unwrap();
    recon.mesh()
}

#[test]
fn shipped_replica_colours_match_the_ground_truth_mesh() {
    let Some(root) = shared_data().map(|d| d.join("replica-office0")) else { return };
    let ply = std::fs::read(root.join("office0_mesh.ply")).unwrap();
    let mesh = TriMesh::from_ply_bytes(&ply, Path::new("office0_mesh.ply")).unwrap();
    let colours = ply_vertex_colours(&ply);
    assert_eq!(colours.len(), mesh.positions.len());
    let bvh = Bvh::build(&mesh);
    let reference = Reference { mesh, colours, bvh };
    let ds = Dataset::open(DatasetFormat::Replica, &root).unwrap();
    let images: Vec<ColourImage> = (0..ds.len()).map(|i| ds.load_colour(i).unwrap().unwrap()).collect();

    let ours = fuse(&ds, &images);
    assert!(ours.has_colours() && ours.positions.len() > 100_000);
    let pairs = colour_pairs(&ours, &reference, 7, true);
    let n = pairs.len();
    let gain = exposure_gain(&pairs);
    let raw = mae(&colour_pairs(&ours, &reference, 7, false), 1.0);
    let exposed = mae(&pairs, gain);
    // The same colours with red and blue swapped (what a BGR decode would give).
    let swapped: Vec<(Vec3, Vec3)> = pairs.iter().map(|(o, g)| (Vec3::new(o.z, o.y, o.x), *g)).collect();
    let swapped = mae(&swapped, exposure_gain(&swapped));
    // A misregistered image: every colour image shifted 12 px to the right.
    let shifted_images: Vec<ColourImage> = images
        .iter()
        .map(|img| {
            let (w, h) = (img.width as usize, img.height as usize);
            let mut rgb = img.rgb.clone();
            for v in 0..h {
                for u in 0..w {
                    let src = u.saturating_sub(12);
                    rgb[3 * (v * w + u)..][..3].copy_from_slice(&img.rgb[3 * (v * w + src)..][..3]);
                }
            }
            ColourImage { rgb, ..img.clone() }
        })
        .collect();
    let shifted = colour_pairs(&fuse(&ds, &shifted_images), &reference, 7, true);
    let shifted = mae(&shifted, exposure_gain(&shifted));
    let mean = |m: Vec3| (m.x + m.y + m.z) / 3.0;
    eprintln!(
        "Replica colour over {n} vertices: MAE per channel as decoded {:.1} {:.1} {:.1}; sRGB-encoded, after one exposure gain {gain:.2}: \
         {:.1} {:.1} {:.1} (mean {:.1}); R/B swapped {:.1}; image shifted 12 px {:.1}",
        raw.x,
        raw.y,
        raw.z,
        exposed.x,
        exposed.y,
        exposed.z,
        mean(exposed),
        mean(swapped),
        mean(shifted)
    );
    assert!(n > 10_000, "{n} vertices compared");
    // Measured 18.2 (per channel 19.4, 18.8, 16.5); swapped 25.4, shifted 24.9. The
    // reference is a decimated mesh whose vertex colours are coarser than the renders.
    assert!(mean(exposed) <= MAE_MAX, "colour MAE {exposed}");
    assert!(exposed.max_element() <= MAE_MAX + 3.0, "one channel is off: {exposed}");
    assert!(mean(swapped) > MAE_MAX, "a swapped channel would not be caught: {swapped} vs {exposed}");
    assert!(mean(shifted) > MAE_MAX, "misregistration would not be caught: {shifted} vs {exposed}");
}

/// Largest mean absolute error per channel (0–255) the test accepts.
const MAE_MAX: f32 = 21.5;

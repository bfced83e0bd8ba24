//! Preview pictures: ray-cast a mesh (or the ground-truth scene) and colour it by normal
//! direction, the thesis's angle colouring, with a headlight so shape reads clearly.

use anyhow::{Context, Result};
use glam::Vec3;
use occlude_core::{Intrinsics, Mesh, Pose};
use occlude_sim::bvh::Bvh;
use occlude_sim::mesh_io::TriMesh;
use occlude_sim::scene::Scene;
use rayon::prelude::*;
use std::path::Path;

/// RGB image, row-major.
pub struct Image {
    pub width: u32,
    pub height: u32,
    pub rgb: Vec<u8>,
}

fn shade(n: Vec3, dir: Vec3) -> [u8; 3] {
    let n = if n.dot(dir) > 0.0 { -n } else { n };
    let light = 0.35 + 0.65 * (-n.dot(dir)).max(0.0);
    let c = (n * 0.5 + 0.5) * light;
    [(c.x * 255.0) as u8, (c.y * 255.0) as u8, (c.z * 255.0) as u8]
}

fn render(k: &Intrinsics, pose: &Pose, hit: impl Fn(Vec3, Vec3) -> Option<Vec3> + Sync) -> Image {
    let w = k.width as usize;
    let mut rgb = vec![24u8; k.pixels() * 3];
    rgb.par_chunks_mut(w * 3).enumerate().for_each(|(v, row)| {
        for u in 0..w {
            let dir = (pose.rotation * k.unproject(u as f32, v as f32)).normalize();
            if let Some(n) = hit(pose.translation, dir) {
                row[u * 3..u * 3 + 3].copy_from_slice(&shade(n, dir));
            }
        }
    });
    Image { width: k.width, height: k.height, rgb }
}

/// Render a reconstructed mesh (face normals).
pub fn render_mesh(mesh: &Mesh, k: &Intrinsics, pose: &Pose) -> Image {
    let tri = TriMesh {
        positions: mesh.positions.clone(),
        triangles: mesh.indices.chunks_exact(3).map(|t| [t[0], t[1], t[2]]).collect(),
    };
    let bvh = Bvh::build(&tri);
    render(k, pose, |o, d| {
        let h = bvh.raycast(o, d, 50.0)?;
        let [a, b, c] = tri.triangles[h.triangle as usize].map(|i| tri.positions[i as usize]);
        Some((b - a).cross(c - a).normalize_or(Vec3::Z))
    })
}

/// Render a ground-truth scene (normals from the distance field's gradient).
pub fn render_scene(scene: &dyn Scene, sdf: &(dyn Fn(Vec3) -> f32 + Sync), k: &Intrinsics, pose: &Pose) -> Image {
    render(k, pose, |o, d| {
        let t = scene.raycast(o, d, 50.0)?;
        let p = o + d * t;
        let e = 1e-3;
        let g = Vec3::new(
            sdf(p + Vec3::X * e) - sdf(p - Vec3::X * e),
            sdf(p + Vec3::Y * e) - sdf(p - Vec3::Y * e),
            sdf(p + Vec3::Z * e) - sdf(p - Vec3::Z * e),
        );
        Some(g.normalize_or(Vec3::Z))
    })
}

/// Two images side by side with a thin gap.
pub fn side_by_side(a: &Image, b: &Image) -> Image {
    let gap = 8u32;
    let width = a.width + gap + b.width;
    let height = a.height.max(b.height);
    let mut rgb = vec![255u8; (width * height * 3) as usize];
    for (img, x0) in [(a, 0), (b, a.width + gap)] {
        for y in 0..img.height {
            let src = &img.rgb[(y * img.width * 3) as usize..((y + 1) * img.width * 3) as usize];
            let d = ((y * width + x0) * 3) as usize;
            rgb[d..d + src.len()].copy_from_slice(src);
        }
    }
    Image { width, height, rgb }
}

/// Write an RGB PNG.
pub fn save_png(img: &Image, path: &Path) -> Result<()> {
    let file = std::fs::File::create(path).with_context(|| format!("creating {}", path.display()))?;
    let mut enc = png::Encoder::new(std::io::BufWriter::new(file), img.width, img.height);
    enc.set_color(png::ColorType::Rgb);
    enc.set_depth(png::BitDepth::Eight);
    enc.write_header()?.write_image_data(&img.rgb)?;
    Ok(())
}

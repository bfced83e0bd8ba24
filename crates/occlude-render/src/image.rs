//! PNG output and a synthetic camera colour image for video see-through.

use crate::camera::Camera;
use crate::{RenderError, Result};
use glam::Vec3;
use rayon::prelude::*;
use std::path::Path;

/// Write an RGBA8 image as PNG.
pub fn write_png(path: &Path, width: u32, height: u32, rgba: &[u8]) -> Result<()> {
    let io = |source| RenderError::Io { path: path.display().to_string(), source };
    let file = std::fs::File::create(path).map_err(io)?;
    let mut enc = png::Encoder::new(std::io::BufWriter::new(file), width, height);
    enc.set_color(png::ColorType::Rgba);
    enc.set_depth(png::BitDepth::Eight);
    let mut wr = enc.write_header().map_err(|e| RenderError::Png(e.to_string()))?;
    wr.write_image_data(rgba).map_err(|e| RenderError::Png(e.to_string()))?;
    Ok(())
}

/// A plausible camera colour image of a scene given by its ray cast (distance along a unit
/// ray from an origin, up to a range) and its signed distance (the synthetic stand-in for
/// a video see-through camera): surfaces shaded by their SDF-gradient normal and a checker
/// by world position, sky grey where nothing is hit. Also returns the z-depth.
pub fn synthetic_colour(
    raycast: impl Fn(Vec3, Vec3, f32) -> Option<f32> + Sync,
    sdf: impl Fn(Vec3) -> f32 + Sync,
    cam: &Camera,
    max_range_m: f32,
) -> (Vec<u8>, Vec<f32>) {
    let k = cam.intrinsics;
    let w = k.width as usize;
    let mut rgba = vec![0u8; k.pixels() * 4];
    let mut depth = vec![0.0f32; k.pixels()];
    let light = Vec3::new(0.4, 1.0, 0.3).normalize();
    rgba.par_chunks_mut(w * 4).zip(depth.par_chunks_mut(w)).enumerate().for_each(|(v, (row, drow))| {
        for u in 0..w {
            let (dir, len) = cam.ray(u as f32, v as f32);
            let o = cam.world_from_camera.translation;
            let c = match raycast(o, dir, max_range_m) {
                Some(t) => {
                    drow[u] = t / len;
                    let p = o + dir * t;
                    let e = 1e-3;
                    let g = Vec3::new(
                        sdf(p + Vec3::X * e) - sdf(p - Vec3::X * e),
                        sdf(p + Vec3::Y * e) - sdf(p - Vec3::Y * e),
                        sdf(p + Vec3::Z * e) - sdf(p - Vec3::Z * e),
                    )
                    .normalize_or(Vec3::Y);
                    let chk = ((p.x * 4.0).floor() + (p.y * 4.0).floor() + (p.z * 4.0).floor()) as i32 & 1;
                    let base = if chk == 0 { Vec3::new(0.78, 0.74, 0.68) } else { Vec3::new(0.66, 0.62, 0.58) };
                    base * (0.35 + 0.65 * g.dot(light).abs())
                }
                None => Vec3::splat(0.5),
            };
            let q = |x: f32| (x.clamp(0.0, 1.0) * 255.0 + 0.5) as u8;
            row[u * 4..u * 4 + 4].copy_from_slice(&[q(c.x), q(c.y), q(c.z), 255]);
        }
    });
    (rgba, depth)
}

//! The CPU renderer: the rasteriser of [`crate::raster`] for the occluder pre-pass and the
//! holograms, then the shared per-pixel rules of [`crate::view`]. Used where no adapter
//! exists and as the oracle the GPU renderer is tested against.

use crate::camera::Camera;
use crate::hologram::Hologram;
use crate::raster::{barycentric, rasterise, NO_TRIANGLE};
use crate::view::{
    composite_pixel, headlight, hybrid_depth, DebugView, Occluder, RenderSettings, ViewInput, ViewOutput,
};
use crate::Result;
use glam::Vec3;
use occlude_core::Mesh;
use rayon::prelude::*;
use std::time::Instant;

/// CPU occlusion renderer.
#[derive(Debug, Default)]
pub struct CpuRenderer {
    occluders: Vec<Occluder>,
    holograms: Vec<Hologram>,
}

/// Map a global triangle id to (mesh index, triangle index in the mesh).
fn locate(firsts: &[u32], id: u32) -> (usize, usize) {
    let m = firsts.partition_point(|&f| f <= id) - 1;
    (m, (id - firsts[m]) as usize)
}

fn firsts_of<'a>(meshes: impl Iterator<Item = &'a Mesh>) -> Vec<u32> {
    let mut f = vec![0u32];
    for m in meshes {
        let last = f[f.len() - 1];
        f.push(last + (m.indices.len() / 3) as u32);
    }
    f
}

/// Interpolated, normalised world normal of triangle `t` of `m` at pixel (u, v).
fn normal_at(cam: &Camera, m: &Mesh, t: usize, u: f32, v: f32) -> Vec3 {
    let ix = &m.indices[t * 3..t * 3 + 3];
    let p = [0, 1, 2].map(|i| cam.to_camera(m.positions[ix[i] as usize]));
    let face = (m.positions[ix[1] as usize] - m.positions[ix[0] as usize])
        .cross(m.positions[ix[2] as usize] - m.positions[ix[0] as usize])
        .normalize_or(Vec3::Z);
    if m.normals.len() != m.positions.len() {
        return face;
    }
    let b = barycentric(cam, p, u, v);
    let n = m.normals[ix[0] as usize] * b.x + m.normals[ix[1] as usize] * b.y + m.normals[ix[2] as usize] * b.z;
    n.normalize_or(face)
}

impl CpuRenderer {
    /// Empty renderer.
    pub fn new() -> Self {
        Self::default()
    }
    /// Replace the occluder meshes.
    pub fn set_occluders(&mut self, occluders: &[Occluder]) {
        self.occluders = occluders.to_vec();
    }
    /// Replace the holograms.
    pub fn set_holograms(&mut self, holograms: &[Hologram]) {
        self.holograms = holograms.to_vec();
    }

    /// Render every view.
    pub fn render(&mut self, views: &[ViewInput<'_>], s: &RenderSettings) -> Result<Vec<ViewOutput>> {
        views.iter().map(|v| self.render_view(v, s)).collect()
    }

    fn render_view(&self, view: &ViewInput<'_>, s: &RenderSettings) -> Result<ViewOutput> {
        view.validate()?;
        let t0 = Instant::now();
        let cam = view.camera;
        let k = cam.intrinsics;
        let w = k.width as usize;
        let occ_meshes: Vec<&Mesh> = self.occluders.iter().map(|o| &o.mesh).collect();
        let holo_meshes: Vec<&Mesh> = self.holograms.iter().map(|h| &h.mesh).collect();
        let occ = rasterise(&cam, &s.projection, &occ_meshes);
        let holo = rasterise(&cam, &s.projection, &holo_meshes);
        let hfirst = firsts_of(holo_meshes.iter().copied());
        let rot_t = cam.world_from_camera.rotation.transpose();
        let n = k.pixels();
        let mut composite = vec![0u8; n * 4];
        let mut mask = vec![0u8; n];
        let mut occ_z = vec![f32::INFINITY; n];
        composite.par_chunks_mut(w * 4).zip(mask.par_chunks_mut(w)).zip(occ_z.par_chunks_mut(w)).enumerate().for_each(
            |(y, ((crow, mrow), zrow))| {
                for x in 0..w {
                    let i = y * w + x;
                    let live = view.live_depth.map(|d| d[i]).unwrap_or(0.0);
                    let oz = match s.hybrid_tolerance_m {
                        Some(tol) => hybrid_depth(occ.z[i], live, tol),
                        None => occ.z[i],
                    };
                    zrow[x] = oz;
                    let hz = holo.z[i];
                    let colour = if holo.id[i] != NO_TRIANGLE {
                        let (hm, t) = locate(&hfirst, holo.id[i]);
                        let nw = normal_at(&cam, &self.holograms[hm].mesh, t, x as f32, y as f32);
                        self.holograms[hm].colour * headlight((rot_t * nw).z)
                    } else {
                        Vec3::ZERO
                    };
                    let bg = view.colour.map(|c| [c[i * 4], c[i * 4 + 1], c[i * 4 + 2], c[i * 4 + 3]]);
                    let (px, m) = composite_pixel(s.mode, s.hologram_alpha, hz, colour, oz, bg);
                    crow[x * 4..x * 4 + 4].copy_from_slice(&px);
                    mrow[x] = m;
                }
            },
        );
        let ofirst = firsts_of(occ_meshes.iter().copied());
        let debug = s
            .debug
            .iter()
            .map(|&dv| {
                let mut img = vec![0u8; n * 4];
                img.par_chunks_mut(w * 4).enumerate().for_each(|(y, row)| {
                    for x in 0..w {
                        let id = occ.id[y * w + x];
                        let px = if id == NO_TRIANGLE {
                            [0, 0, 0, 255]
                        } else {
                            let (om, t) = locate(&ofirst, id);
                            let o = &self.occluders[om];
                            let nw = normal_at(&cam, &o.mesh, t, x as f32, y as f32);
                            debug_pixel(dv, nw, (rot_t * nw).z, Occluder::debug_colour(o.sector, o.lod, dv))
                        };
                        row[x * 4..x * 4 + 4].copy_from_slice(&px);
                    }
                });
                (dv, img)
            })
            .collect();
        Ok(ViewOutput {
            width: k.width,
            height: k.height,
            composite,
            mask,
            hologram_depth: holo.z,
            occluder_depth: occ_z,
            debug,
            render_ms: t0.elapsed().as_secs_f64() * 1e3,
        })
    }
}

/// Colour of an occluder pixel in a debug view (shared rule; the WGSL mirrors it).
pub fn debug_pixel(view: DebugView, n_world: Vec3, n_cam_z: f32, flat: Vec3) -> [u8; 4] {
    let c = match view {
        DebugView::Normal => n_world * 0.5 + Vec3::splat(0.5),
        DebugView::Lod | DebugView::Sector => flat * headlight(n_cam_z),
    };
    let q = |x: f32| (x.clamp(0.0, 1.0) * 255.0 + 0.5) as u8;
    [q(c.x), q(c.y), q(c.z), 255]
}

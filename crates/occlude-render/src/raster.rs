//! CPU z-buffer rasteriser: the same triangles at the same pixel centres as the GPU pass.
//!
//! Triangles are taken to the camera frame, clipped against the near plane, projected to
//! pixel coordinates (`u = fx·x/z + cx`, centres at integers) and binned into bands of
//! rows; bands are rasterised in parallel (rayon) with edge functions and a top-left fill
//! rule. 1/z is affine in screen space, so the depth of every covered pixel is exact for
//! the planar triangle (as it is on the GPU). The output is a visibility buffer: z-depth
//! and the id of the nearest triangle per pixel; attributes are reconstructed per pixel
//! from the triangle id ([`barycentric`]).

use crate::camera::{Camera, Projection};
use glam::Vec3;
use occlude_core::Mesh;
use rayon::prelude::*;

/// No triangle at this pixel.
pub const NO_TRIANGLE: u32 = u32::MAX;
const BAND_ROWS: usize = 8;

/// Visibility buffer of one view.
#[derive(Clone, Debug, Default)]
pub struct VisBuffer {
    /// z-depth, metres (infinity where empty).
    pub z: Vec<f32>,
    /// Global triangle id (triangles of all meshes numbered in order), or [`NO_TRIANGLE`].
    pub id: Vec<u32>,
}

#[derive(Copy, Clone, Debug)]
struct ScreenTri {
    u: [f32; 3],
    v: [f32; 3],
    iz: [f32; 3],
    id: u32,
    bbox: [i32; 4], // u0, u1, v0, v1 inclusive
}

/// Rasterise the triangles of `meshes` (world space) for a camera.
pub fn rasterise(cam: &Camera, proj: &Projection, meshes: &[&Mesh]) -> VisBuffer {
    let k = cam.intrinsics;
    let (w, h) = (k.width as usize, k.height as usize);
    let mut tris: Vec<ScreenTri> = Vec::new();
    let mut first = 0u32;
    for m in meshes {
        let cam_pts: Vec<Vec3> = m.positions.par_iter().map(|&p| cam.to_camera(p)).collect();
        let part: Vec<ScreenTri> = m
            .indices
            .par_chunks_exact(3)
            .enumerate()
            .flat_map_iter(|(t, ix)| {
                let p = [cam_pts[ix[0] as usize], cam_pts[ix[1] as usize], cam_pts[ix[2] as usize]];
                setup(p, first + t as u32, cam, proj, w, h)
            })
            .collect();
        tris.extend(part);
        first += (m.indices.len() / 3) as u32;
    }
    // Bin by row band.
    let bands = h.div_ceil(BAND_ROWS);
    let mut bins: Vec<Vec<u32>> = vec![Vec::new(); bands];
    for (i, t) in tris.iter().enumerate() {
        for bin in &mut bins[(t.bbox[2] as usize / BAND_ROWS)..=(t.bbox[3] as usize / BAND_ROWS)] {
            bin.push(i as u32);
        }
    }
    let mut out = VisBuffer { z: vec![f32::INFINITY; w * h], id: vec![NO_TRIANGLE; w * h] };
    out.z.par_chunks_mut(w * BAND_ROWS).zip(out.id.par_chunks_mut(w * BAND_ROWS)).enumerate().for_each(
        |(b, (zs, ids))| {
            let v0 = (b * BAND_ROWS) as i32;
            let v1 = v0 + (zs.len() / w) as i32 - 1;
            for &ti in &bins[b] {
                raster_tri(&tris[ti as usize], v0, v1, w, proj, zs, ids);
            }
        },
    );
    out
}

fn setup(p: [Vec3; 3], id: u32, cam: &Camera, proj: &Projection, w: usize, h: usize) -> Vec<ScreenTri> {
    let n = proj.near_m;
    if p.iter().all(|q| q.z < n) || p.iter().all(|q| q.z > proj.far_m) {
        return Vec::new();
    }
    // Clip against z = near (Sutherland–Hodgman, one plane).
    let mut poly: Vec<Vec3> = Vec::with_capacity(4);
    if p.iter().all(|q| q.z >= n) {
        poly.extend_from_slice(&p);
    } else {
        for i in 0..3 {
            let (a, b) = (p[i], p[(i + 1) % 3]);
            let (ina, inb) = (a.z >= n, b.z >= n);
            if ina {
                poly.push(a);
            }
            if ina != inb {
                let t = (n - a.z) / (b.z - a.z);
                let mut q = a + (b - a) * t;
                q.z = n;
                poly.push(q);
            }
        }
    }
    let k = cam.intrinsics;
    let proj_pt = |q: Vec3| (k.fx * q.x / q.z + k.cx, k.fy * q.y / q.z + k.cy, 1.0 / q.z);
    let mut out = Vec::new();
    for i in 1..poly.len().saturating_sub(1) {
        let (a, b, c) = (proj_pt(poly[0]), proj_pt(poly[i]), proj_pt(poly[i + 1]));
        let u = [a.0, b.0, c.0];
        let v = [a.1, b.1, c.1];
        let iz = [a.2, b.2, c.2];
        let umin = u.iter().copied().fold(f32::INFINITY, f32::min).ceil().max(0.0);
        let umax = u.iter().copied().fold(f32::NEG_INFINITY, f32::max).floor().min(w as f32 - 1.0);
        let vmin = v.iter().copied().fold(f32::INFINITY, f32::min).ceil().max(0.0);
        let vmax = v.iter().copied().fold(f32::NEG_INFINITY, f32::max).floor().min(h as f32 - 1.0);
        if !(umin <= umax && vmin <= vmax) {
            continue;
        }
        out.push(ScreenTri { u, v, iz, id, bbox: [umin as i32, umax as i32, vmin as i32, vmax as i32] });
    }
    out
}

#[inline]
fn top_left(dx: f32, dy: f32) -> bool {
    // Image y points down; with positive-area (clockwise on screen) winding a top edge
    // runs right (dy == 0, dx > 0) and a left edge runs up (dy < 0).
    dy < 0.0 || (dy == 0.0 && dx > 0.0)
}

fn raster_tri(t: &ScreenTri, v0: i32, v1: i32, w: usize, proj: &Projection, zs: &mut [f32], ids: &mut [u32]) {
    let (mut u, mut v, mut iz) = (t.u, t.v, t.iz);
    let mut area = (u[1] - u[0]) * (v[2] - v[0]) - (v[1] - v[0]) * (u[2] - u[0]);
    if area == 0.0 || !area.is_finite() {
        return;
    }
    if area < 0.0 {
        u.swap(1, 2);
        v.swap(1, 2);
        iz.swap(1, 2);
        area = -area;
    }
    let inv_area = 1.0 / area;
    // Edge i is opposite vertex i: from vertex (i+1) to (i+2).
    let e = |i: usize| {
        let (a, b) = ((i + 1) % 3, (i + 2) % 3);
        (u[a], v[a], u[b] - u[a], v[b] - v[a])
    };
    let edges = [e(0), e(1), e(2)];
    let bias: [bool; 3] =
        [top_left(edges[0].2, edges[0].3), top_left(edges[1].2, edges[1].3), top_left(edges[2].2, edges[2].3)];
    let (ya, yb) = (t.bbox[2].max(v0), t.bbox[3].min(v1));
    let (near, far) = (proj.near_m, proj.far_m);
    for y in ya..=yb {
        let py = y as f32;
        let row = (y - v0) as usize * w;
        for x in t.bbox[0]..=t.bbox[1] {
            let px = x as f32;
            let mut wsum = [0.0f32; 3];
            let mut inside = true;
            for i in 0..3 {
                let (ax, ay, dx, dy) = edges[i];
                let ef = dx * (py - ay) - dy * (px - ax);
                if ef < 0.0 || (ef == 0.0 && !bias[i]) {
                    inside = false;
                    break;
                }
                wsum[i] = ef;
            }
            if !inside {
                continue;
            }
            let inv_z = (wsum[0] * iz[0] + wsum[1] * iz[1] + wsum[2] * iz[2]) * inv_area;
            let z = 1.0 / inv_z;
            if !(near..=far).contains(&z) {
                continue;
            }
            let o = row + x as usize;
            if z < zs[o] {
                zs[o] = z;
                ids[o] = t.id;
            }
        }
    }
}

/// Barycentric coordinates of the point where the ray through pixel centre (u, v) meets
/// the plane of the camera-space triangle `p` (perspective-correct by construction).
pub fn barycentric(cam: &Camera, p: [Vec3; 3], u: f32, v: f32) -> Vec3 {
    let d = cam.intrinsics.unproject(u, v);
    let (e1, e2) = (p[1] - p[0], p[2] - p[0]);
    let n = e1.cross(e2);
    let denom = n.dot(d);
    if denom.abs() < 1e-20 {
        return Vec3::splat(1.0 / 3.0);
    }
    let t = n.dot(p[0]) / denom;
    let q = d * t - p[0];
    let nn = n.length_squared();
    let b1 = q.cross(e2).dot(n) / nn;
    let b2 = e1.cross(q).dot(n) / nn;
    Vec3::new(1.0 - b1 - b2, b1, b2)
}

#[cfg(test)]
mod tests {
    use super::*;
    use occlude_core::{Intrinsics, Pose};

    #[test]
    fn quad_covers_its_pixels_once_with_exact_depth() {
        let k = Intrinsics { width: 40, height: 30, fx: 30.0, fy: 30.0, cx: 19.5, cy: 14.5 };
        let cam = Camera::new(k, Pose::IDENTITY);
        // A tilted quad across the whole view.
        let m = Mesh {
            colours: Vec::new(),
            positions: vec![
                Vec3::new(-5.0, -5.0, 2.0),
                Vec3::new(5.0, -5.0, 2.0),
                Vec3::new(5.0, 5.0, 4.0),
                Vec3::new(-5.0, 5.0, 4.0),
            ],
            normals: vec![Vec3::Z; 4],
            indices: vec![0, 1, 2, 0, 2, 3],
        };
        let vb = rasterise(&cam, &Projection::default(), &[&m]);
        assert!(vb.id.iter().all(|&i| i != NO_TRIANGLE));
        for v in 0..30 {
            for u in 0..40 {
                let d = k.unproject(u as f32, v as f32);
                // plane z = 3 + 0.2 y  →  z = 3 / (1 - 0.2 dy)
                let z = 3.0 / (1.0 - 0.2 * d.y);
                assert!((vb.z[v * 40 + u] - z).abs() < 1e-4, "{u},{v}");
            }
        }
    }

    #[test]
    fn near_plane_clipping_keeps_the_visible_part() {
        let k = Intrinsics { width: 20, height: 20, fx: 10.0, fy: 10.0, cx: 9.5, cy: 9.5 };
        let cam = Camera::new(k, Pose::IDENTITY);
        // A floor-like triangle starting behind the camera.
        let m = Mesh {
            colours: Vec::new(),
            positions: vec![Vec3::new(-10.0, 1.0, -5.0), Vec3::new(10.0, 1.0, -5.0), Vec3::new(0.0, 1.0, 20.0)],
            normals: vec![Vec3::Y; 3],
            indices: vec![0, 1, 2],
        };
        let vb = rasterise(&cam, &Projection::default(), &[&m]);
        // Bottom rows see the floor at z = 1 / (dy) = fy / (v - cy).
        let v = 19usize;
        let z = vb.z[v * 20 + 10];
        assert!((z - 10.0 / (v as f32 - 9.5)).abs() < 1e-3, "{z}");
        assert!(vb.id[0] == NO_TRIANGLE);
    }
}

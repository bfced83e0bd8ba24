//! Cameras and the projection onto wgpu's clip space.
//!
//! Our cameras are OpenCV pinholes: x right, y down, z forward, pixel centre `(u, v)` at
//! integer coordinates, `u = fx·x/z + cx`. wgpu's framebuffer has the centre of pixel `i`
//! at `i + 0.5`, NDC x = 2·fb_x/W − 1 and NDC y = 1 − 2·fb_y/H (y up), depth in [0, 1].
//! [`Projection::clip_from_camera`] maps one onto the other exactly, so a point that
//! projects to pixel centre (u, v) lands on the centre of framebuffer pixel (u, v).
//! Depth is standard (near → 0, far → 1) with `d = a + b / z`.

use glam::{Mat4, Vec3, Vec4};
use occlude_core::{Intrinsics, Pose};

/// A view: intrinsics and `world_from_camera` pose.
#[derive(Copy, Clone, Debug, PartialEq)]
pub struct Camera {
    /// Image size and pinhole parameters.
    pub intrinsics: Intrinsics,
    /// Pose of the camera in the world (OpenCV optical frame).
    pub world_from_camera: Pose,
}

impl Camera {
    /// Camera from its parts.
    pub fn new(intrinsics: Intrinsics, world_from_camera: Pose) -> Self {
        Camera { intrinsics, world_from_camera }
    }
    /// World point to camera frame.
    #[inline]
    pub fn to_camera(&self, p: Vec3) -> Vec3 {
        let r = self.world_from_camera.rotation;
        r.transpose() * (p - self.world_from_camera.translation)
    }
    /// Unit world-space ray direction through pixel centre (u, v), and the ray length per
    /// metre of z-depth.
    #[inline]
    pub fn ray(&self, u: f32, v: f32) -> (Vec3, f32) {
        let d = self.intrinsics.unproject(u, v);
        let len = d.length();
        (self.world_from_camera.rotation * (d / len), len)
    }
}

/// Near and far planes, metres.
#[derive(Copy, Clone, Debug, PartialEq)]
pub struct Projection {
    /// Near plane (z-depth), metres. Default 0.05.
    pub near_m: f32,
    /// Far plane (z-depth), metres. Default 50.
    pub far_m: f32,
}

impl Default for Projection {
    fn default() -> Self {
        Projection { near_m: 0.05, far_m: 50.0 }
    }
}

impl Projection {
    /// `(a, b)` with NDC depth `d = a + b / z`.
    pub fn depth_coeffs(&self) -> (f32, f32) {
        let (n, f) = (self.near_m, self.far_m);
        let b = n * f / (n - f);
        (f / (f - n), b)
    }
    /// z-depth of an NDC depth value; infinity for the cleared value 1.
    pub fn linear_depth(&self, d: f32) -> f32 {
        if d >= 1.0 {
            return f32::INFINITY;
        }
        let (a, b) = self.depth_coeffs();
        b / (d - a)
    }
    /// Clip space from the OpenCV camera frame, for an image of the given intrinsics.
    pub fn clip_from_camera(&self, k: &Intrinsics) -> Mat4 {
        let (w, h) = (k.width as f32, k.height as f32);
        let (a, b) = self.depth_coeffs();
        // Columns of the matrix (glam is column-major); rows are x_c, y_c, z_c, w_c.
        Mat4::from_cols(
            Vec4::new(2.0 * k.fx / w, 0.0, 0.0, 0.0),
            Vec4::new(0.0, -2.0 * k.fy / h, 0.0, 0.0),
            Vec4::new(2.0 * (k.cx + 0.5) / w - 1.0, 1.0 - 2.0 * (k.cy + 0.5) / h, a, 1.0),
            Vec4::new(0.0, 0.0, b, 0.0),
        )
    }
    /// Clip space from the world for a camera.
    pub fn clip_from_world(&self, cam: &Camera) -> Mat4 {
        self.clip_from_camera(&cam.intrinsics) * cam.world_from_camera.inverse().to_mat4()
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn pixel_centres_map_to_framebuffer_centres() {
        let k = Intrinsics { width: 64, height: 48, fx: 50.0, fy: 55.0, cx: 31.5, cy: 23.5 };
        let proj = Projection::default();
        let m = proj.clip_from_camera(&k);
        for (u, v, z) in [(0.0f32, 0.0f32, 1.0f32), (10.0, 40.0, 2.5), (63.0, 47.0, 7.0)] {
            let p = k.unproject(u, v) * z;
            let c = m * p.extend(1.0);
            let ndc = c.truncate() / c.w;
            let fb_x = (ndc.x + 1.0) * 0.5 * k.width as f32;
            let fb_y = (1.0 - ndc.y) * 0.5 * k.height as f32;
            assert!((fb_x - (u + 0.5)).abs() < 1e-3, "{fb_x} vs {u}");
            assert!((fb_y - (v + 0.5)).abs() < 1e-3, "{fb_y} vs {v}");
            assert!((proj.linear_depth(ndc.z) - z).abs() < 1e-4 * z);
        }
        let (a, b) = proj.depth_coeffs();
        assert!((a + b / proj.near_m).abs() < 1e-6 && (a + b / proj.far_m - 1.0).abs() < 1e-6);
    }
}

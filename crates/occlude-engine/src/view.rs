//! Cameras as the engine sees them: a pinhole view with a far distance, its frustum
//! (for culling updates and draw lists), and axis-aligned boxes for sectors.

use glam::{Vec3, Vec4};
use occlude_core::keys::{SectorKey, BRICK_SIDE};
use occlude_core::{Intrinsics, MapConfig, Pose};

/// Axis-aligned box, metres.
#[derive(Copy, Clone, Debug, PartialEq, serde::Serialize)]
pub struct Aabb {
    /// Minimum corner.
    pub min: Vec3,
    /// Maximum corner.
    pub max: Vec3,
}

impl Aabb {
    /// Box of a sector: the cells of its voxels (voxel centres ± half a voxel).
    pub fn of_sector(key: SectorKey, map: &MapConfig) -> Aabb {
        let vs = map.voxel_size_m;
        let n = map.sector_bricks * BRICK_SIDE;
        let lo = (key.0 * n).as_vec3() * vs - 0.5 * vs;
        Aabb { min: lo, max: lo + Vec3::splat(n as f32 * vs) }
    }
    /// Centre.
    pub fn center(&self) -> Vec3 {
        (self.min + self.max) * 0.5
    }
    /// Grown by `m` on every side.
    pub fn expanded(&self, m: f32) -> Aabb {
        Aabb { min: self.min - Vec3::splat(m), max: self.max + Vec3::splat(m) }
    }
    /// Euclidean distance from a point to the box (0 inside).
    pub fn distance(&self, p: Vec3) -> f32 {
        (self.min - p).max(p - self.max).max(Vec3::ZERO).length()
    }
    /// Whether two boxes overlap.
    pub fn intersects(&self, o: &Aabb) -> bool {
        self.min.cmple(o.max).all() && o.min.cmple(self.max).all()
    }
}

/// A camera the engine tracks: what it sees decides what is fused, meshed first,
/// kept resident and drawn.
#[derive(Copy, Clone, Debug, PartialEq)]
pub struct CameraView {
    /// Camera id (as in `DepthFrame::camera_id`).
    pub camera_id: u32,
    /// Pinhole model.
    pub intrinsics: Intrinsics,
    /// `world_from_camera`.
    pub pose: Pose,
    /// Far distance (z), metres.
    pub far_m: f32,
}

impl CameraView {
    /// Camera position.
    pub fn position(&self) -> Vec3 {
        self.pose.translation
    }
    /// The view frustum (apex at the camera, no near plane, far plane at `far_m`).
    pub fn frustum(&self) -> Frustum {
        let k = self.intrinsics;
        let (u0, u1) = (-0.5, k.width as f32 - 0.5);
        let (v0, v1) = (-0.5, k.height as f32 - 0.5);
        let c = [k.unproject(u0, v0), k.unproject(u1, v0), k.unproject(u1, v1), k.unproject(u0, v1)];
        let r = self.pose.rotation;
        let o = self.pose.translation;
        let mut planes = [Vec4::ZERO; 5];
        // Side planes through the apex; corners run clockwise in the image (y down), so
        // cross(c[i], c[i+1]) points into the frustum.
        for i in 0..4 {
            let n = (r * c[i].cross(c[(i + 1) % 4])).normalize();
            planes[i] = n.extend(-n.dot(o));
        }
        let fwd = r.z_axis;
        // −fwd · p + (fwd · o + far) ≥ 0 inside.
        planes[4] = (-fwd).extend(fwd.dot(o) + self.far_m);
        Frustum { planes }
    }
}

/// Five inward-facing planes `n · p + d ≥ 0`.
#[derive(Copy, Clone, Debug, PartialEq)]
pub struct Frustum {
    /// Planes as (normal, d).
    pub planes: [Vec4; 5],
}

impl Frustum {
    /// Conservative box test: false only when the box is certainly outside.
    pub fn intersects(&self, b: &Aabb) -> bool {
        self.planes.iter().all(|p| {
            let n = p.truncate();
            let pv = Vec3::select(n.cmpge(Vec3::ZERO), b.max, b.min);
            n.dot(pv) + p.w >= 0.0
        })
    }
    /// Point test.
    pub fn contains(&self, q: Vec3) -> bool {
        self.planes.iter().all(|p| p.truncate().dot(q) + p.w >= 0.0)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn frustum_contains_what_camera_sees() {
        let k = Intrinsics { width: 64, height: 48, fx: 50.0, fy: 50.0, cx: 31.5, cy: 23.5 };
        let pose = Pose::look_at(Vec3::new(1.0, 1.0, 1.0), Vec3::new(3.0, 1.0, 1.0), Vec3::Y);
        let v = CameraView { camera_id: 0, intrinsics: k, pose, far_m: 5.0 };
        let f = v.frustum();
        assert!(f.contains(Vec3::new(3.0, 1.0, 1.0)));
        assert!(!f.contains(Vec3::new(-1.0, 1.0, 1.0)), "behind");
        assert!(!f.contains(Vec3::new(7.0, 1.0, 1.0)), "beyond far");
        assert!(!f.contains(Vec3::new(2.0, 1.0, 4.0)), "off to the side");
        // Every pixel ray at mid range is inside.
        for (u, v_) in [(0.0, 0.0), (63.0, 0.0), (63.0, 47.0), (0.0, 47.0)] {
            let p = pose.transform_point(k.unproject(u, v_) * 2.0);
            assert!(f.contains(p));
        }
        let b = Aabb { min: Vec3::new(2.5, 0.5, 0.5), max: Vec3::new(2.6, 0.6, 0.6) };
        assert!(f.intersects(&b));
        let far = Aabb { min: Vec3::new(-5.0, 0.0, 0.0), max: Vec3::new(-4.0, 1.0, 1.0) };
        assert!(!f.intersects(&far));
    }
}

//! Catches the most common pose mistake: a `camera_from_world` matrix (Open3D's
//! "extrinsic", OpenCV's `[R|t]` from `solvePnP`) passed where Occlude expects
//! `world_from_camera`. Both are valid rigid transforms, so validation cannot tell them
//! apart, and the map is silently wrong.
//!
//! The check uses the data itself: a sparse grid of the previous frame's depth points is
//! moved into the current camera under each reading of the poses, projected, and compared
//! with the current depth. The reading the sensor agrees with wins the frame. Frames where
//! the camera barely moved agree under both readings and cast no vote, so a static camera
//! never triggers it. The cost is a few hundred projections per frame.

use crate::types::{DepthSamples, DepthView, Intrinsics, Pose};
use glam::Vec3;
use std::collections::HashMap;

/// Grid of sampled pixels per frame (columns × rows).
const GRID: (u32, u32) = (32, 24);
/// A frame votes only when at least this many points tell the two readings apart ...
const MIN_POINTS: usize = 40;
/// ... and this share of them side with one reading.
const FRAME_MAJORITY: f32 = 0.7;
/// Votes needed before a verdict, and the share of them the inverted reading must win.
const MIN_VOTES: u32 = 3;
const INVERTED_SHARE: f32 = 0.8;

/// What the check concluded.
#[derive(Copy, Clone, Debug, PartialEq)]
pub struct PoseVerdict {
    /// Frames that voted (the camera moved enough to tell the readings apart).
    pub votes: u32,
    /// Of those, frames whose depth agreed better with the poses read as `camera_from_world`.
    pub inverted_votes: u32,
    /// Mean share of the deciding points explained better by the poses as given, over the
    /// voting frames.
    pub agree_as_given: f32,
    /// Mean share explained better by the poses inverted.
    pub agree_inverted: f32,
}

impl PoseVerdict {
    /// True when the data says the poses are `camera_from_world`.
    pub fn looks_inverted(&self) -> bool {
        self.votes >= MIN_VOTES && self.inverted_votes as f32 >= INVERTED_SHARE * self.votes as f32
    }
    /// A message for the user, naming the evidence and the fix.
    pub fn message(&self) -> String {
        format!(
            "the poses look like camera_from_world (e.g. Open3D's extrinsic), not world_from_camera: \
             in {} of {} frames with enough camera motion the depth agreed better with the inverted \
             poses ({:.0} % of the deciding points vs {:.0} % as given); pass the inverse (numpy.linalg.inv(extrinsic))",
            self.inverted_votes,
            self.votes,
            100.0 * self.agree_inverted,
            100.0 * self.agree_as_given
        )
    }
}

/// The sparse points kept from a camera's previous frame.
#[derive(Clone, Debug)]
struct Previous {
    pose: Pose,
    points: Vec<Vec3>,
}

/// Watches the frames of each camera and keeps a running verdict.
#[derive(Clone, Debug, Default)]
pub struct PoseConventionCheck {
    previous: HashMap<u32, Previous>,
    votes: u32,
    inverted_votes: u32,
    agree_given_sum: f32,
    agree_inverted_sum: f32,
}

impl PoseConventionCheck {
    /// A check that has seen nothing.
    pub fn new() -> Self {
        Self::default()
    }

    /// Look at one (already validated) frame; returns the verdict so far once at least one
    /// frame has voted.
    pub fn observe(&mut self, view: &DepthView<'_>) -> Option<PoseVerdict> {
        let k = view.intrinsics;
        let points = sample_points(view);
        let pose = view.world_from_camera;
        if let Some(prev) = self.previous.get(&view.camera_id) {
            // As given: cam1_from_cam0 = (world_from_cam1)^-1 · world_from_cam0.
            let as_given = pose.inverse().mul(&prev.pose);
            // Inverted: the matrices are cam_from_world, so cam1_from_cam0 = P1 · P0^-1.
            let inverted = pose.mul(&prev.pose.inverse());
            if let Some((a, b)) = duel(&prev.points, &as_given, &inverted, view, &k) {
                let decided = a + b;
                // A frame votes when enough points tell the readings apart and most of
                // them side with one.
                if decided >= MIN_POINTS && a.max(b) as f32 >= FRAME_MAJORITY * decided as f32 {
                    self.votes += 1;
                    self.inverted_votes += u32::from(b > a);
                    self.agree_given_sum += a as f32 / decided as f32;
                    self.agree_inverted_sum += b as f32 / decided as f32;
                }
            }
        }
        self.previous.insert(view.camera_id, Previous { pose, points });
        self.verdict()
    }

    /// The verdict so far (None until a frame has voted).
    pub fn verdict(&self) -> Option<PoseVerdict> {
        (self.votes > 0).then(|| PoseVerdict {
            votes: self.votes,
            inverted_votes: self.inverted_votes,
            agree_as_given: self.agree_given_sum / self.votes as f32,
            agree_inverted: self.agree_inverted_sum / self.votes as f32,
        })
    }
}

/// Depth in metres at pixel (u, v), None when invalid.
fn depth_at(view: &DepthView<'_>, u: u32, v: u32) -> Option<f32> {
    let i = v as usize * view.intrinsics.width as usize + u as usize;
    let d = match view.depth {
        DepthSamples::U16 { data, scale_m } => {
            let raw = *data.get(i)?;
            // 65535 is the "no return" marker of several sensors (7-Scenes, Kinect).
            if raw == 0 || raw == u16::MAX {
                return None;
            }
            raw as f32 * scale_m
        }
        DepthSamples::F32(data) => *data.get(i)?,
    };
    (d.is_finite() && d > 0.0).then_some(d)
}

/// Camera-frame points of a sparse pixel grid with valid depth.
fn sample_points(view: &DepthView<'_>) -> Vec<Vec3> {
    let k = view.intrinsics;
    let (gx, gy) = GRID;
    let mut out = Vec::with_capacity((gx * gy) as usize);
    for j in 0..gy {
        for i in 0..gx {
            // Cell centres, so the grid stays inside the image at any size.
            let u = ((2 * i + 1) * k.width / (2 * gx)).min(k.width - 1);
            let v = ((2 * j + 1) * k.height / (2 * gy)).min(k.height - 1);
            if let Some(z) = depth_at(view, u, v) {
                out.push(k.unproject(u as f32, v as f32) * z);
            }
        }
    }
    out
}

/// Where a previous-frame point lands in the current camera, and the depth residual
/// there; None when it leaves the image or meets no valid depth.
fn residual(p: Vec3, cam1_from_cam0: &Pose, view: &DepthView<'_>, k: &Intrinsics) -> Option<f32> {
    let q = cam1_from_cam0.transform_point(p);
    if q.z <= 1e-3 {
        return None;
    }
    let u = k.fx * q.x / q.z + k.cx;
    let v = k.fy * q.y / q.z + k.cy;
    if !(u >= 0.0 && v >= 0.0 && u < k.width as f32 - 0.5 && v < k.height as f32 - 0.5) {
        return None;
    }
    let d = depth_at(view, (u + 0.5) as u32, (v + 0.5) as u32)?;
    Some((d - q.z).abs())
}

/// Point by point, which reading of the poses explains the current depth better:
/// `(won as given, won inverted)` over the points where the two residuals differ by more
/// than sensor noise (a point that leaves the view counts as a large residual). None when
/// the previous frame had too few points to judge by.
fn duel(
    points: &[Vec3],
    given: &Pose,
    inverted: &Pose,
    view: &DepthView<'_>,
    k: &Intrinsics,
) -> Option<(usize, usize)> {
    if points.len() < MIN_POINTS {
        return None;
    }
    const LOST: f32 = 1.0e3;
    let (mut a, mut b) = (0, 0);
    for p in points {
        let ra = residual(*p, given, view, k).unwrap_or(LOST);
        let rb = residual(*p, inverted, view, k).unwrap_or(LOST);
        // Differences below ~1 cm (growing with range like Kinect noise) decide nothing.
        let noise = 0.01 + 0.005 * p.z * p.z;
        if ra + noise < rb {
            a += 1;
        } else if rb + noise < ra {
            b += 1;
        }
    }
    Some((a, b))
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::types::DepthSamples;

    const K: Intrinsics = Intrinsics { width: 96, height: 72, fx: 80.0, fy: 80.0, cx: 47.5, cy: 35.5 };

    /// z-depth of a box room [-2, 2] × [-1.5, 1.5] × [-2, 2] seen from `pose`.
    fn room_depth(pose: &Pose) -> Vec<f32> {
        let mut out = vec![0.0; K.pixels()];
        for v in 0..K.height {
            for u in 0..K.width {
                let dir_c = K.unproject(u as f32, v as f32);
                let dir = pose.rotation * dir_c;
                let o = pose.translation;
                let half = Vec3::new(2.0, 1.5, 2.0);
                // Distance to the first wall the ray leaves through.
                let mut t = f32::INFINITY;
                for a in 0..3 {
                    if dir[a].abs() > 1e-6 {
                        let wall = if dir[a] > 0.0 { half[a] } else { -half[a] };
                        t = t.min((wall - o[a]) / dir[a]);
                    }
                }
                out[(v * K.width + u) as usize] = t; // z-depth, since dir_c.z = 1
            }
        }
        out
    }

    fn poses() -> Vec<Pose> {
        (0..8)
            .map(|i| {
                let a = i as f32 * 0.08;
                let eye = Vec3::new(0.3 * a, 0.1, -0.5 + 0.2 * a);
                let target = eye + Vec3::new(a.sin(), 0.1 * a, a.cos());
                Pose::look_at(eye, target, Vec3::Y)
            })
            .collect()
    }

    fn run(invert: bool) -> Option<PoseVerdict> {
        let mut check = PoseConventionCheck::new();
        let mut last = None;
        for p in poses() {
            let depth = room_depth(&p);
            let given = if invert { p.inverse() } else { p };
            let view = DepthView {
                intrinsics: K,
                depth: DepthSamples::F32(&depth),
                world_from_camera: given,
                timestamp_s: 0.0,
                camera_id: 0,
            };
            last = check.observe(&view);
        }
        last
    }

    #[test]
    fn correct_poses_are_not_flagged() {
        let v = run(false).expect("the camera moves enough to vote");
        assert!(!v.looks_inverted(), "{v:?}");
        assert_eq!(v.inverted_votes, 0, "{v:?}");
        assert!(v.agree_as_given > 0.9, "{v:?}");
    }

    #[test]
    fn camera_from_world_poses_are_flagged() {
        let v = run(true).expect("the camera moves enough to vote");
        assert!(v.looks_inverted(), "{v:?}");
        assert!(v.message().contains("camera_from_world"));
    }

    #[test]
    fn a_static_camera_never_votes() {
        let mut check = PoseConventionCheck::new();
        let p = poses()[3];
        let depth = room_depth(&p);
        for _ in 0..5 {
            let view = DepthView {
                intrinsics: K,
                depth: DepthSamples::F32(&depth),
                world_from_camera: p.inverse(),
                timestamp_s: 0.0,
                camera_id: 0,
            };
            assert_eq!(check.observe(&view), None);
        }
    }
}

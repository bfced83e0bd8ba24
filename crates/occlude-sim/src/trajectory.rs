//! Camera trajectories: an orbit around a target and a walk-through with head bob.

use glam::Vec3;
use occlude_core::Pose;

/// A timed pose.
#[derive(Copy, Clone, Debug, PartialEq)]
pub struct TimedPose {
    /// Time, seconds.
    pub t_s: f64,
    /// Camera (or rig) pose.
    pub pose: Pose,
}

/// Circle around `target` at `radius` and `height`, looking at the target.
pub fn orbit(target: Vec3, radius: f32, height: f32, frames: usize, rate_hz: f32, revolutions: f32) -> Vec<TimedPose> {
    (0..frames)
        .map(|i| {
            let a = revolutions * std::f32::consts::TAU * i as f32 / frames.max(1) as f32;
            let eye = Vec3::new(target.x + radius * a.cos(), height, target.z + radius * a.sin());
            TimedPose { t_s: i as f64 / rate_hz as f64, pose: Pose::look_at(eye, target, Vec3::Y) }
        })
        .collect()
}

/// Walk through `waypoints` (x/z at eye height `eye_height_m`) at `speed_mps`, with a
/// vertical head bob (2 cm at 2 Hz) and a gentle look-around in yaw; `look_down_rad`
/// tilts the view towards the floor.
pub fn walk(
    waypoints: &[Vec3],
    speed_mps: f32,
    rate_hz: f32,
    eye_height_m: f32,
    look_down_rad: f32,
    duration_s: f32,
) -> Vec<TimedPose> {
    let mut lengths = vec![0.0f32];
    for w in waypoints.windows(2) {
        let l = lengths[lengths.len() - 1] + (w[1] - w[0]).length();
        lengths.push(l);
    }
    let total = *lengths.last().unwrap_or(&0.0);
    let frames = (duration_s * rate_hz) as usize;
    let at = |s: f32| -> (Vec3, Vec3) {
        // Ping-pong along the polyline so any duration works.
        let s = if total > 0.0 { s % (2.0 * total) } else { 0.0 };
        let s = if s > total { 2.0 * total - s } else { s };
        let i = lengths.partition_point(|&l| l <= s).clamp(1, waypoints.len().max(2) - 1);
        let (a, b) = (waypoints[i - 1], waypoints[i]);
        let seg = (lengths[i] - lengths[i - 1]).max(1e-6);
        let f = (s - lengths[i - 1]) / seg;
        (a.lerp(b, f), (b - a).normalize_or(Vec3::Z))
    };
    (0..frames)
        .map(|i| {
            let t = i as f32 / rate_hz;
            let (p, mut dir) = at(t * speed_mps);
            // Look ahead smoothly: blend the direction a little ahead on the path.
            let (_, ahead) = at(t * speed_mps + 0.5);
            dir = (dir + ahead).normalize_or(dir);
            let yaw = 0.35 * (t * 0.7).sin();
            let dir = glam::Mat3::from_rotation_y(yaw) * dir;
            let bob = 0.02 * (t * std::f32::consts::TAU * 2.0).sin();
            let eye = Vec3::new(p.x, eye_height_m + bob, p.z);
            let target = eye + Vec3::new(dir.x, -look_down_rad.tan(), dir.z);
            TimedPose { t_s: t as f64, pose: Pose::look_at(eye, target, Vec3::Y) }
        })
        .collect()
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn walk_poses_are_rigid_and_follow_path() {
        let wp = [Vec3::new(-2.0, 0.0, 0.0), Vec3::new(2.0, 0.0, 0.0)];
        let tr = walk(&wp, 1.0, 30.0, 1.6, 0.3, 2.0);
        assert_eq!(tr.len(), 60);
        for p in &tr {
            p.pose.validate().unwrap();
            assert!((p.pose.translation.y - 1.6).abs() <= 0.021);
        }
        assert!((tr[59].pose.translation.x - (-2.0 + 59.0 / 30.0)).abs() < 1e-3);
    }

    #[test]
    fn orbit_looks_at_target() {
        for p in orbit(Vec3::ZERO, 2.0, 1.0, 10, 30.0, 1.0) {
            let fwd = p.pose.rotation.z_axis;
            assert!(fwd.dot((-p.pose.translation).normalize()) > 0.999);
        }
    }
}

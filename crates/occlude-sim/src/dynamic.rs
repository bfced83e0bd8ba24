//! Worlds that change over time, with ground truth per frame: a person-sized box walking
//! through the room, a door swinging open, a hand-sized object moving in front of the
//! camera. Plus the ghost metric: mesh area that no current surface explains, and how
//! long a vacated spot takes to clear.

use crate::scene::{Shape, ShapeScene};
use glam::{Vec2, Vec3};
use occlude_core::{Intrinsics, Mesh, Pose};

/// One moving solid: box keyframes (time, centre, yaw) interpolated linearly, present
/// from the first keyframe until `vanish_s` (it walks out of the scene).
#[derive(Clone, Debug, PartialEq)]
pub struct Mover {
    /// Name used in reports.
    pub name: String,
    /// Box half extents.
    pub half: Vec3,
    /// (time s, centre, yaw rad), increasing in time; held before the first and after the last.
    pub keys: Vec<(f64, Vec3, f32)>,
    /// Gone from this time on.
    pub vanish_s: Option<f64>,
}

impl Mover {
    /// The solid at time `t`, if present.
    pub fn shape_at(&self, t: f64) -> Option<Shape> {
        if self.vanish_s.is_some_and(|v| t >= v) || self.keys.is_empty() {
            return None;
        }
        let i = self.keys.partition_point(|k| k.0 <= t);
        let (c, yaw) = if i == 0 {
            (self.keys[0].1, self.keys[0].2)
        } else if i == self.keys.len() {
            let k = self.keys[i - 1];
            (k.1, k.2)
        } else {
            let (a, b) = (self.keys[i - 1], self.keys[i]);
            let f = ((t - a.0) / (b.0 - a.0)) as f32;
            (a.1.lerp(b.1, f), a.2 + (b.2 - a.2) * f)
        };
        Some(Shape::Box { center: c, half: self.half, yaw })
    }
}

/// A spot a mover occupied and then left: its ghost there is measured until it clears.
#[derive(Clone, Debug, PartialEq)]
pub struct Vacated {
    /// Which mover, and which spot.
    pub name: String,
    /// The mover's solid while it stood there.
    pub shape: Shape,
    /// When it no longer overlaps the spot, seconds.
    pub left_s: f64,
}

/// A static world plus movers, and a camera trajectory that watches them.
#[derive(Clone, Debug)]
pub struct DynamicWorld {
    /// Scenario name.
    pub name: String,
    /// The parts that never move.
    pub static_scene: ShapeScene,
    /// The parts that do.
    pub movers: Vec<Mover>,
    /// Spots to measure time-to-clear on.
    pub vacated: Vec<Vacated>,
    /// Duration, seconds.
    pub duration_s: f64,
    /// Camera pose at time t.
    camera: fn(f64) -> Pose,
}

impl DynamicWorld {
    /// Ground truth at time t.
    pub fn at(&self, t: f64) -> ShapeScene {
        let mut s = self.static_scene.clone();
        s.shapes.extend(self.movers.iter().filter_map(|m| m.shape_at(t)));
        s
    }
    /// Camera pose at time t.
    pub fn camera(&self, t: f64) -> Pose {
        (self.camera)(t)
    }
    /// Distance to the volume any mover swept through over the run (sampled every 20 ms).
    pub fn swept_distance(&self, p: Vec3) -> f32 {
        let steps = (self.duration_s / 0.02) as usize;
        (0..=steps)
            .flat_map(|i| self.movers.iter().filter_map(move |m| m.shape_at(i as f64 * 0.02)))
            .map(|s| s.sdf(p))
            .fold(f32::INFINITY, f32::min)
    }
    /// The mesh without triangles within `margin_m` of the swept volume: what the
    /// static scene's accuracy is measured on (ghosts are the ghost metric's business).
    pub fn static_part_of(&self, mesh: &Mesh, margin_m: f32) -> Mesh {
        let mut out = Mesh {
            positions: mesh.positions.clone(),
            normals: mesh.normals.clone(),
            indices: Vec::new(),
            colours: Vec::new(),
        };
        for t in mesh.indices.chunks_exact(3) {
            let c =
                (mesh.positions[t[0] as usize] + mesh.positions[t[1] as usize] + mesh.positions[t[2] as usize]) / 3.0;
            if self.swept_distance(c) > margin_m {
                out.indices.extend_from_slice(t);
            }
        }
        // Keep only referenced vertices so accuracy is over the kept surface.
        let mut used = vec![u32::MAX; out.positions.len()];
        let mut m = Mesh::default();
        for i in out.indices.iter_mut() {
            if used[*i as usize] == u32::MAX {
                used[*i as usize] = m.positions.len() as u32;
                m.positions.push(out.positions[*i as usize]);
                m.normals.push(out.normals[*i as usize]);
            }
            *i = used[*i as usize];
        }
        m.indices = out.indices;
        m
    }

    /// A person (0.5 × 1.8 × 0.3 m box) stands still for 1 s, walks 2.2 m across the
    /// room at about 1.5 m/s, and leaves the scene at 2.5 s; the camera watches from the
    /// other side of the room, swaying slightly.
    pub fn person() -> Self {
        let half = Vec3::new(0.25, 0.9, 0.15);
        let a = Vec3::new(0.6, 0.9, 1.3);
        let b = Vec3::new(-1.6, 0.9, 1.3);
        let mover =
            Mover { name: "person".into(), half, keys: vec![(1.0, a, 0.0), (2.5, b, 0.0)], vanish_s: Some(2.5) };
        let left_a = 1.0 + (2.0 * half.x as f64) / ((a - b).length() as f64 / 1.5);
        DynamicWorld {
            name: "person".into(),
            static_scene: ShapeScene::room(),
            vacated: vec![
                Vacated {
                    name: "person: start".into(),
                    shape: Shape::Box { center: a, half, yaw: 0.0 },
                    left_s: left_a,
                },
                Vacated { name: "person: exit".into(), shape: Shape::Box { center: b, half, yaw: 0.0 }, left_s: 2.5 },
            ],
            movers: vec![mover],
            duration_s: 4.0,
            camera: |t| {
                let s = 0.15 * (t as f32 * 1.3).sin();
                Pose::look_at(Vec3::new(s, 1.6, -2.1), Vec3::new(-0.4 + s, 0.8, 1.6), Vec3::Y)
            },
        }
    }

    /// A door (0.9 × 2.0 × 0.04 m) in a partition wall swings 90° open towards the camera
    /// between 1.0 and 1.8 s; the room behind the doorway is seen through it.
    pub fn door() -> Self {
        let mut scene = ShapeScene::room();
        let b = |c: [f32; 3], h: [f32; 3]| Shape::Box { center: Vec3::from(c), half: Vec3::from(h), yaw: 0.0 };
        // Partition at z = 1.0 with a doorway between x = 0.5 and 1.4.
        scene.shapes.push(b([-1.25, 1.35, 1.0], [1.75, 1.35, 0.05]));
        scene.shapes.push(b([2.2, 1.35, 1.0], [0.8, 1.35, 0.05]));
        let half = Vec3::new(0.45, 1.0, 0.02);
        let hinge = Vec2::new(1.4, 0.97);
        // The panel rotates about the hinge; sample the arc densely.
        let keys: Vec<(f64, Vec3, f32)> = (0..=16)
            .map(|i| {
                let f = i as f32 / 16.0;
                let angle = f * std::f32::consts::FRAC_PI_2;
                // Closed: centre 0.45 m from the hinge along −x; open: along −z (towards the camera).
                let dir = Vec2::new(-angle.cos(), -angle.sin());
                let c = hinge + dir * 0.45;
                (1.0 + 0.8 * f as f64, Vec3::new(c.x, 1.0, c.y), -angle)
            })
            .collect();
        let closed = Shape::Box { center: keys[0].1, half, yaw: 0.0 };
        DynamicWorld {
            name: "door".into(),
            static_scene: scene,
            movers: vec![Mover { name: "door".into(), half, keys, vanish_s: None }],
            vacated: vec![Vacated { name: "door: closed position".into(), shape: closed, left_s: 1.45 }],
            duration_s: 3.3,
            camera: |t| {
                let s = 0.1 * (t as f32 * 1.1).sin();
                Pose::look_at(Vec3::new(0.4 + s, 1.5, -1.8), Vec3::new(0.95, 1.0, 1.5), Vec3::Y)
            },
        }
    }

    /// A hand-sized object (8 cm cube) held 40 cm in front of the camera for 1 s, moved
    /// 30 cm sideways over 0.4 s, then taken out of view at 1.8 s.
    pub fn hand() -> Self {
        let half = Vec3::splat(0.04);
        let cam_eye = Vec3::new(0.0, 1.5, -2.0);
        let a = cam_eye + Vec3::new(-0.05, -0.05, 0.4);
        let b = cam_eye + Vec3::new(0.25, -0.05, 0.5);
        DynamicWorld {
            name: "hand".into(),
            static_scene: ShapeScene::room(),
            movers: vec![Mover {
                name: "hand".into(),
                half,
                keys: vec![(1.0, a, 0.0), (1.4, b, 0.3)],
                vanish_s: Some(1.8),
            }],
            vacated: vec![
                Vacated { name: "hand: held".into(), shape: Shape::Box { center: a, half, yaw: 0.0 }, left_s: 1.11 },
                Vacated { name: "hand: last".into(), shape: Shape::Box { center: b, half, yaw: 0.3 }, left_s: 1.8 },
            ],
            duration_s: 3.0,
            camera: |_| Pose::look_at(Vec3::new(0.0, 1.5, -2.0), Vec3::new(0.0, 1.3, 1.0), Vec3::Y),
        }
    }

    /// All three scenarios.
    pub fn all() -> Vec<DynamicWorld> {
        vec![Self::person(), Self::door(), Self::hand()]
    }
}

/// The current view of the sensor, to restrict the ghost metric to what it can see.
#[derive(Copy, Clone, Debug)]
pub struct View<'a> {
    /// Camera intrinsics.
    pub intrinsics: &'a Intrinsics,
    /// Camera pose.
    pub world_from_camera: &'a Pose,
    /// Noise-free depth of the current ground truth (0 = no hit).
    pub clean_depth: &'a [f32],
}

impl View<'_> {
    /// Whether the sensor clearly sees a point: it projects into the image and neither
    /// its pixel nor the 8 around it are hidden behind a true surface. Points right at an
    /// occluding edge are thereby left out, where any sensor sees free space only
    /// intermittently.
    pub fn sees(&self, p: Vec3) -> bool {
        let k = self.intrinsics;
        let q = self.world_from_camera.inverse().transform_point(p);
        if q.z <= 0.0 {
            return false;
        }
        let (u, v) = ((k.fx * q.x / q.z + k.cx).round() as i64, (k.fy * q.y / q.z + k.cy).round() as i64);
        if u < 1 || v < 1 || u + 1 >= k.width as i64 || v + 1 >= k.height as i64 {
            return false;
        }
        (-1..=1).all(|dv| {
            (-1..=1).all(|du| {
                let d = self.clean_depth[(v + dv) as usize * k.width as usize + (u + du) as usize];
                d <= 0.0 || q.z < d
            })
        })
    }
}

/// Area of mesh triangles whose centroid is farther than `max_dist_m` from every surface
/// of `truth` (the ghost area); optionally only inside `region` (grown by the same
/// distance) and only where `view` can see them.
pub fn ghost_area_m2(
    mesh: &Mesh,
    truth: &ShapeScene,
    max_dist_m: f32,
    region: Option<&Shape>,
    view: Option<View>,
) -> f64 {
    use rayon::prelude::*;
    mesh.indices
        .par_chunks_exact(3)
        .map(|t| {
            let [a, b, c] = [t[0], t[1], t[2]].map(|i| mesh.positions[i as usize]);
            let centroid = (a + b + c) / 3.0;
            if region.is_some_and(|r| r.sdf(centroid) > max_dist_m) {
                return 0.0;
            }
            if truth.sdf(centroid).abs() > max_dist_m && view.is_none_or(|v| v.sees(centroid)) {
                0.5 * (b - a).cross(c - a).length() as f64
            } else {
                0.0
            }
        })
        .sum()
}

/// Ghosts are measured as mesh farther than this many voxels from every current surface.
pub const GHOST_DIST_VOXELS: f32 = 2.0;
/// A vacated spot counts as clear when less than this much ghost area remains (20 cm²).
pub const CLEAR_AREA_M2: f64 = 0.002;

/// What one run of a dynamic world measured.
#[derive(Debug)]
pub struct DynamicRun {
    /// The reconstruction at the end.
    pub recon: occlude_core::Reconstruction,
    /// Observed static ground-truth samples.
    pub coverage: crate::eval::Coverage,
    /// Per frame: (time s, ghost area m² anywhere in the mesh, visible or not).
    pub ghost_area_m2: Vec<(f64, f64)>,
    /// Per vacated spot: seconds from the mover leaving until the ghost the sensor can
    /// see there stayed under [`CLEAR_AREA_M2`] (None: never within the run).
    pub time_to_clear_s: Vec<(String, Option<f64>)>,
}

/// Per-frame ghost bookkeeping of a run: ghost area anywhere, and for each vacated spot
/// since when the ghost the sensor can see there stayed under [`CLEAR_AREA_M2`]. Any
/// backend's loop feeds it one mesh per frame.
#[derive(Debug)]
pub struct GhostTracker {
    ghost_dist_m: f32,
    clear_since: Vec<Option<f64>>,
    series: Vec<(f64, f64)>,
}

impl GhostTracker {
    /// For `world` at voxel size `voxel_m` (ghosts are mesh beyond
    /// [`GHOST_DIST_VOXELS`] voxels from every current surface).
    pub fn new(world: &DynamicWorld, voxel_m: f32) -> Self {
        GhostTracker {
            ghost_dist_m: GHOST_DIST_VOXELS * voxel_m,
            clear_since: vec![None; world.vacated.len()],
            series: Vec::new(),
        }
    }

    /// Record the mesh after the frame at time `t_s`, with the ground truth then and the
    /// view that frame was taken from.
    pub fn observe(&mut self, world: &DynamicWorld, t_s: f64, mesh: &Mesh, truth: &ShapeScene, view: View<'_>) {
        self.series.push((t_s, ghost_area_m2(mesh, truth, self.ghost_dist_m, None, None)));
        for (k, v) in world.vacated.iter().enumerate() {
            if t_s < v.left_s {
                continue;
            }
            // Only what the sensor can see now can be expected to clear.
            if ghost_area_m2(mesh, truth, self.ghost_dist_m, Some(&v.shape), Some(view)) >= CLEAR_AREA_M2 {
                self.clear_since[k] = None;
            } else if self.clear_since[k].is_none() {
                self.clear_since[k] = Some(t_s);
            }
        }
    }

    /// Ghost area per frame `(t, m²)` and time-to-clear per vacated spot.
    #[allow(clippy::type_complexity)]
    pub fn finish(self, world: &DynamicWorld) -> (Vec<(f64, f64)>, Vec<(String, Option<f64>)>) {
        let ttc = world
            .vacated
            .iter()
            .zip(&self.clear_since)
            .map(|(v, c)| (v.name.clone(), c.map(|c| (c - v.left_s).max(0.0))))
            .collect();
        (self.series, ttc)
    }
}

impl DynamicWorld {
    /// Scan the world with `camera` at 30 Hz, re-meshing after every frame. With
    /// `with_movers` false only the static part is shown (the reference run).
    pub fn run(
        &self,
        camera: &crate::sensor::DepthCamera,
        map: occlude_core::MapConfig,
        fusion: occlude_core::FusionConfig,
        with_movers: bool,
    ) -> occlude_core::Result<DynamicRun> {
        let mut recon = occlude_core::Reconstruction::new(map, fusion)?;
        let mut coverage = crate::eval::Coverage::new(&self.static_scene, 60_000, 11);
        let frames = (self.duration_s * 30.0) as usize;
        let mut ghosts = GhostTracker::new(self, map.voxel_size_m);
        for i in 0..frames {
            let t = i as f64 / 30.0;
            let truth = if with_movers { self.at(t) } else { self.static_scene.clone() };
            let pose = self.camera(t);
            let (frame, clean) = camera.capture(&truth, pose, t, 0, i as u64);
            recon.integrate(&frame)?;
            coverage.observe(&camera.intrinsics, &pose, &clean, fusion.max_depth_m, 0.01);
            recon.update_mesh()?;
            if with_movers {
                let view = View { intrinsics: &camera.intrinsics, world_from_camera: &pose, clean_depth: &clean };
                ghosts.observe(self, t, &recon.meshes().merged(), &truth, view);
            }
        }
        let (ghost_series, time_to_clear_s) = ghosts.finish(self);
        Ok(DynamicRun { recon, coverage, ghost_area_m2: ghost_series, time_to_clear_s })
    }

    /// Static-scene quality of a run: the mesh away from where movers went (2 voxels
    /// margin) against the static ground truth, over observed samples away from it too.
    pub fn static_metrics(&self, run: &DynamicRun) -> crate::eval::SurfaceMetrics {
        let voxel = run.recon.map().voxel_size_m();
        let margin = GHOST_DIST_VOXELS * voxel;
        let mesh = self.static_part_of(&run.recon.mesh(), margin);
        let mut coverage = run.coverage.clone();
        for (p, o) in coverage.samples.iter().zip(coverage.observed.iter_mut()) {
            *o = *o && self.swept_distance(*p) > margin;
        }
        crate::eval::evaluate(&mesh, &self.static_scene, &coverage, voxel)
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::scene::Scene;

    #[test]
    fn movers_follow_keyframes_and_vanish() {
        let w = DynamicWorld::person();
        let m = &w.movers[0];
        assert!(
            matches!(m.shape_at(0.5), Some(Shape::Box { center, .. }) if (center - Vec3::new(0.6, 0.9, 1.3)).length() < 1e-6)
        );
        assert!(m.shape_at(2.6).is_none());
        assert_eq!(w.at(0.0).shapes.len(), ShapeScene::room().shapes.len() + 1);
        // The camera sees the person at the start.
        let pose = w.camera(0.0);
        let dir = (Vec3::new(0.6, 0.9, 1.3) - pose.translation).normalize();
        let t = w.at(0.0).raycast(pose.translation, dir, 10.0).unwrap();
        assert!(t < (Vec3::new(0.6, 0.9, 1.3) - pose.translation).length());
    }

    #[test]
    fn door_ends_open_and_left_its_closed_spot() {
        let w = DynamicWorld::door();
        let closed = &w.vacated[0].shape;
        let open = w.movers[0].shape_at(3.0).unwrap();
        if let Shape::Box { center, .. } = open {
            assert!(closed.sdf(center) > 0.2, "open door centre is away from the closed spot");
        }
        // At the recorded leave time the panel no longer overlaps the closed spot much.
        let Some(Shape::Box { center, .. }) = w.movers[0].shape_at(w.vacated[0].left_s) else { panic!() };
        assert!(closed.sdf(center) > 0.0);
    }
}

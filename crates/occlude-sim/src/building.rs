//! A synthetic office floor for large-scale tests: 54 × 40 m (2,160 m² of floor), a main
//! corridor and a cross corridor, 32 rooms with doors (inner rooms open onto the
//! corridor, back rooms onto their inner room), and simple furniture. Walls are thin
//! boxes, so ray casts stay exact; a uniform grid over the floor plan keeps rendering
//! fast (a ray only tests the shapes of the cells it crosses).

use crate::scene::{Scene, Shape};
use crate::trajectory::{walk, TimedPose};
use glam::{Vec2, Vec3};

/// Floor plan extent along x, metres.
pub const BUILDING_X_M: f32 = 54.0;
/// Floor plan extent along z, metres.
pub const BUILDING_Z_M: f32 = 40.0;
/// Floor-to-ceiling height, metres.
pub const CEILING_M: f32 = 2.8;
/// Wall thickness, metres.
pub const WALL_M: f32 = 0.12;
/// Door width and height, metres.
pub const DOOR_W_M: f32 = 1.0;
/// Door height, metres.
pub const DOOR_H_M: f32 = 2.1;

const CORRIDOR_Z: (f32, f32) = (18.8, 21.2);
const CROSS_X: (f32, f32) = (25.8, 28.2);
const BACK_Z: [f32; 2] = [9.4, 30.6];
const GRID_M: f32 = 2.0;

/// A room: interior rectangle (x/z) and the centre of its door.
#[derive(Copy, Clone, Debug, PartialEq)]
pub struct Room {
    /// Minimum corner (x, z).
    pub min: Vec2,
    /// Maximum corner (x, z).
    pub max: Vec2,
    /// Door centre (x, z) on the wall it opens through.
    pub door: Vec2,
}

/// The building: shapes plus a uniform grid over the floor plan.
#[derive(Clone, Debug)]
pub struct BuildingScene {
    /// All solids (walls, lintels, slabs, furniture).
    pub shapes: Vec<Shape>,
    /// Rooms (inner rooms first, then back rooms), for trajectories and tests.
    pub rooms: Vec<Room>,
    bounds: Vec<(Vec3, Vec3)>,
    global: Vec<u32>,
    cells: Vec<Vec<u32>>,
    nx: usize,
    nz: usize,
}

fn wall_x(shapes: &mut Vec<Shape>, z: f32, x0: f32, x1: f32, y0: f32, y1: f32) {
    if x1 - x0 > 1e-3 {
        shapes.push(Shape::Box {
            center: Vec3::new((x0 + x1) * 0.5, (y0 + y1) * 0.5, z),
            half: Vec3::new((x1 - x0) * 0.5, (y1 - y0) * 0.5, WALL_M * 0.5),
            yaw: 0.0,
        });
    }
}

fn wall_z(shapes: &mut Vec<Shape>, x: f32, z0: f32, z1: f32, y0: f32, y1: f32) {
    if z1 - z0 > 1e-3 {
        shapes.push(Shape::Box {
            center: Vec3::new(x, (y0 + y1) * 0.5, (z0 + z1) * 0.5),
            half: Vec3::new(WALL_M * 0.5, (y1 - y0) * 0.5, (z1 - z0) * 0.5),
            yaw: 0.0,
        });
    }
}

/// A wall along x at `z` from `x0` to `x1` with door openings centred at `doors`.
fn wall_x_doors(shapes: &mut Vec<Shape>, z: f32, x0: f32, x1: f32, doors: &[f32]) {
    let mut x = x0;
    for &d in doors {
        wall_x(shapes, z, x, d - DOOR_W_M * 0.5, 0.0, CEILING_M);
        wall_x(shapes, z, d - DOOR_W_M * 0.5, d + DOOR_W_M * 0.5, DOOR_H_M, CEILING_M);
        x = d + DOOR_W_M * 0.5;
    }
    wall_x(shapes, z, x, x1, 0.0, CEILING_M);
}

fn shape_bounds(s: &Shape) -> (Vec3, Vec3) {
    match *s {
        Shape::Box { center, half, yaw } => {
            let r = glam::Mat3::from_rotation_y(yaw);
            let e = r.x_axis.abs() * half.x + r.y_axis.abs() * half.y + r.z_axis.abs() * half.z;
            (center - e, center + e)
        }
        Shape::Sphere { center, radius } => (center - radius, center + radius),
        Shape::Cylinder { base, radius, height } => {
            (base - Vec3::new(radius, 0.0, radius), base + Vec3::new(radius, height, radius))
        }
        // Unbounded or large shapes are tested for every ray.
        _ => (Vec3::splat(f32::NEG_INFINITY), Vec3::splat(f32::INFINITY)),
    }
}

impl BuildingScene {
    /// The office floor.
    pub fn office() -> Self {
        let mut shapes = Vec::new();
        let (xm, zm) = (BUILDING_X_M, BUILDING_Z_M);
        // Floor and ceiling slabs.
        shapes.push(Shape::Box {
            center: Vec3::new(xm * 0.5, -0.05, zm * 0.5),
            half: Vec3::new(xm * 0.5 + 0.2, 0.05, zm * 0.5 + 0.2),
            yaw: 0.0,
        });
        shapes.push(Shape::Box {
            center: Vec3::new(xm * 0.5, CEILING_M + 0.05, zm * 0.5),
            half: Vec3::new(xm * 0.5 + 0.2, 0.05, zm * 0.5 + 0.2),
            yaw: 0.0,
        });
        // Exterior walls.
        wall_x(&mut shapes, 0.0, 0.0, xm, 0.0, CEILING_M);
        wall_x(&mut shapes, zm, 0.0, xm, 0.0, CEILING_M);
        wall_z(&mut shapes, 0.0, 0.0, zm, 0.0, CEILING_M);
        wall_z(&mut shapes, xm, 0.0, zm, 0.0, CEILING_M);
        // Rooms: 4 per half along x, on both sides of the main corridor, two deep.
        let halves = [(0.0, CROSS_X.0), (CROSS_X.1, xm)];
        let mut inner = Vec::new();
        let mut back = Vec::new();
        let mut corridor_doors: [Vec<f32>; 2] = [Vec::new(), Vec::new()];
        for &(hx0, hx1) in &halves {
            let w = (hx1 - hx0) / 4.0;
            for i in 0..4 {
                let x0 = hx0 + w * i as f32;
                let x1 = x0 + w;
                // Room dividers along z on both sides (full height).
                if i > 0 {
                    wall_z(&mut shapes, x0, 0.0, CORRIDOR_Z.0, 0.0, CEILING_M);
                    wall_z(&mut shapes, x0, CORRIDOR_Z.1, zm, 0.0, CEILING_M);
                }
                let door_x = x0 + 1.2 + 0.4 * (i % 2) as f32;
                let back_door_x = x1 - 1.4;
                // South side (z < corridor): inner room 9.4..18.8, back room 0..9.4.
                corridor_doors[0].push(door_x);
                inner.push(Room {
                    min: Vec2::new(x0, BACK_Z[0]),
                    max: Vec2::new(x1, CORRIDOR_Z.0),
                    door: Vec2::new(door_x, CORRIDOR_Z.0),
                });
                back.push(Room {
                    min: Vec2::new(x0, 0.0),
                    max: Vec2::new(x1, BACK_Z[0]),
                    door: Vec2::new(back_door_x, BACK_Z[0]),
                });
                wall_x_doors(&mut shapes, BACK_Z[0], x0, x1, &[back_door_x]);
                // North side: inner room 21.2..30.6, back room 30.6..40.
                corridor_doors[1].push(door_x);
                inner.push(Room {
                    min: Vec2::new(x0, CORRIDOR_Z.1),
                    max: Vec2::new(x1, BACK_Z[1]),
                    door: Vec2::new(door_x, CORRIDOR_Z.1),
                });
                back.push(Room {
                    min: Vec2::new(x0, BACK_Z[1]),
                    max: Vec2::new(x1, zm),
                    door: Vec2::new(back_door_x, BACK_Z[1]),
                });
                wall_x_doors(&mut shapes, BACK_Z[1], x0, x1, &[back_door_x]);
            }
        }
        // Corridor walls, open where the cross corridor meets them.
        for (side, z) in [(0usize, CORRIDOR_Z.0), (1, CORRIDOR_Z.1)] {
            let (left, right): (Vec<f32>, Vec<f32>) = corridor_doors[side].iter().partition(|&&d| d < CROSS_X.0);
            wall_x_doors(&mut shapes, z, 0.0, CROSS_X.0, &left);
            wall_x_doors(&mut shapes, z, CROSS_X.1, xm, &right);
        }
        // Cross corridor walls.
        for x in [CROSS_X.0, CROSS_X.1] {
            wall_z(&mut shapes, x, 0.0, CORRIDOR_Z.0, 0.0, CEILING_M);
            wall_z(&mut shapes, x, CORRIDOR_Z.1, zm, 0.0, CEILING_M);
        }
        // Furniture: a desk, a cabinet and a column-like box per room, placed away from
        // the doors.
        let mut rooms = inner;
        rooms.extend(back);
        for (i, r) in rooms.iter().enumerate() {
            let c = (r.min + r.max) * 0.5;
            let s = if i % 2 == 0 { 1.0 } else { -1.0 };
            shapes.push(Shape::Box {
                center: Vec3::new(c.x + 0.8 * s, 0.375, c.y),
                half: Vec3::new(0.7, 0.375, 0.4),
                yaw: 0.25 * s,
            });
            shapes.push(Shape::Box {
                center: Vec3::new(r.max.x - 0.45, 0.9, r.min.y + 1.2 + 0.3 * (i % 3) as f32),
                half: Vec3::new(0.25, 0.9, 0.5),
                yaw: 0.0,
            });
            shapes.push(Shape::Cylinder {
                base: Vec3::new(r.min.x + 1.0, 0.0, c.y + 1.5 * s),
                radius: 0.3,
                height: 0.9,
            });
        }
        Self::from_shapes(shapes, rooms)
    }

    /// Index a set of shapes (any shapes; unbounded ones are tested for every ray).
    pub fn from_shapes(shapes: Vec<Shape>, rooms: Vec<Room>) -> Self {
        let nx = (BUILDING_X_M / GRID_M).ceil() as usize + 2;
        let nz = (BUILDING_Z_M / GRID_M).ceil() as usize + 2;
        let mut cells = vec![Vec::new(); nx * nz];
        let mut global = Vec::new();
        let bounds: Vec<(Vec3, Vec3)> = shapes.iter().map(shape_bounds).collect();
        for (i, &(lo, hi)) in bounds.iter().enumerate() {
            let span = (hi.x - lo.x).max(hi.z - lo.z);
            if !span.is_finite() || span > 0.5 * BUILDING_X_M.min(BUILDING_Z_M) {
                global.push(i as u32);
                continue;
            }
            let (cx0, cz0) = Self::cell_of(lo.x, lo.z, nx, nz);
            let (cx1, cz1) = Self::cell_of(hi.x, hi.z, nx, nz);
            for cz in cz0..=cz1 {
                for cx in cx0..=cx1 {
                    cells[cz * nx + cx].push(i as u32);
                }
            }
        }
        BuildingScene { shapes, rooms, bounds, global, cells, nx, nz }
    }

    fn cell_of(x: f32, z: f32, nx: usize, nz: usize) -> (usize, usize) {
        // Cell 0 is [-GRID_M, 0); everything outside the plan clamps to the border cells.
        let cx = ((x / GRID_M).floor() as i64 + 1).clamp(0, nx as i64 - 1) as usize;
        let cz = ((z / GRID_M).floor() as i64 + 1).clamp(0, nz as i64 - 1) as usize;
        (cx, cz)
    }

    /// Floor area inside the exterior walls, m².
    pub fn floor_area_m2(&self) -> f32 {
        BUILDING_X_M * BUILDING_Z_M
    }

    /// Signed distance of the union (negative inside a solid).
    pub fn sdf(&self, p: Vec3) -> f32 {
        let (cx, cz) = Self::cell_of(p.x, p.z, self.nx, self.nz);
        let mut best = f32::INFINITY;
        for &i in &self.global {
            best = best.min(self.shapes[i as usize].sdf(p));
        }
        for dz in -1i64..=1 {
            for dx in -1i64..=1 {
                let (x, z) = (cx as i64 + dx, cz as i64 + dz);
                if x < 0 || z < 0 || x >= self.nx as i64 || z >= self.nz as i64 {
                    continue;
                }
                for &i in &self.cells[z as usize * self.nx + x as usize] {
                    best = best.min(self.shapes[i as usize].sdf(p));
                }
            }
        }
        if best <= GRID_M {
            return best;
        }
        // Far from everything nearby: the exact answer needs every shape.
        self.shapes.iter().map(|s| s.sdf(p)).fold(f32::INFINITY, f32::min)
    }

    /// A walk-through at eye height: along the main corridor, into every inner room
    /// on one side and some back rooms, across to the other side, and back to the start
    /// (so the first rooms are revisited). Waypoints are in x/z (y = 0).
    pub fn walkthrough_waypoints(&self) -> Vec<Vec3> {
        let zc = (CORRIDOR_Z.0 + CORRIDOR_Z.1) * 0.5;
        let mut w = vec![Vec3::new(1.5, 0.0, zc)];
        let inner_south: Vec<&Room> =
            self.rooms.iter().filter(|r| r.max.y <= CORRIDOR_Z.0 + 1e-3 && r.min.y > 1.0).collect();
        for (i, r) in inner_south.iter().enumerate() {
            let d = r.door;
            w.push(Vec3::new(d.x, 0.0, zc));
            w.push(Vec3::new(d.x, 0.0, d.y - 1.5));
            if i % 3 == 0 {
                // Through the back door into the back room and out again.
                let back = Vec2::new(r.max.x - 1.4, BACK_Z[0]);
                w.push(Vec3::new(back.x, 0.0, back.y + 1.2));
                w.push(Vec3::new(back.x, 0.0, back.y - 2.5));
                w.push(Vec3::new(back.x, 0.0, back.y + 1.2));
            }
            w.push(Vec3::new(d.x, 0.0, d.y - 1.5));
            w.push(Vec3::new(d.x, 0.0, zc));
        }
        // Down the cross corridor and back, then home along the main corridor.
        let xc = (CROSS_X.0 + CROSS_X.1) * 0.5;
        w.push(Vec3::new(xc, 0.0, zc));
        w.push(Vec3::new(xc, 0.0, 36.0));
        w.push(Vec3::new(xc, 0.0, zc));
        w.push(Vec3::new(1.5, 0.0, zc));
        w
    }

    /// Total length of the walk-through path, metres.
    pub fn walkthrough_length_m(&self) -> f32 {
        self.walkthrough_waypoints().windows(2).map(|p| (p[1] - p[0]).length()).sum()
    }

    /// Timed poses along [`Self::walkthrough_waypoints`] at 1.6 m eye height.
    pub fn walkthrough(&self, speed_mps: f32, rate_hz: f32, duration_s: f32) -> Vec<TimedPose> {
        walk(&self.walkthrough_waypoints(), speed_mps, rate_hz, 1.6, 0.25, duration_s)
    }

    fn raycast_shapes(&self, ids: &[u32], o: Vec3, d: Vec3, best: &mut f32) -> bool {
        let mut hit = false;
        for &i in ids {
            if let Some(t) = self.shapes[i as usize].raycast(o, d, *best) {
                if t <= *best {
                    *best = t;
                    hit = true;
                }
            }
        }
        hit
    }

    fn box_area(half: Vec3) -> f32 {
        8.0 * (half.x * half.y + half.y * half.z + half.x * half.z)
    }
}

impl Scene for BuildingScene {
    fn raycast(&self, o: Vec3, d: Vec3, t_max: f32) -> Option<f32> {
        let mut best = t_max;
        let mut hit = self.raycast_shapes(&self.global, o, d, &mut best);
        // 2-D DDA over the grid cells the ray crosses in x/z.
        let g = |v: f32| v / GRID_M + 1.0;
        let (mut cx, mut cz) = (g(o.x).floor() as i64, g(o.z).floor() as i64);
        let step_x = if d.x > 0.0 { 1 } else { -1 };
        let step_z = if d.z > 0.0 { 1 } else { -1 };
        let inv = |v: f32| if v.abs() > 1e-12 { GRID_M / v.abs() } else { f32::INFINITY };
        let (dtx, dtz) = (inv(d.x), inv(d.z));
        let frac = |v: f32, c: i64, s: i64| if s > 0 { (c + 1) as f32 - v } else { v - c as f32 };
        let mut tx = frac(g(o.x), cx, step_x) * dtx;
        let mut tz = frac(g(o.z), cz, step_z) * dtz;
        let mut t_enter = 0.0f32;
        let (nx, nz) = (self.nx as i64, self.nz as i64);
        while t_enter <= best {
            if cx >= 0 && cz >= 0 && cx < nx && cz < nz {
                let ids = &self.cells[cz as usize * self.nx + cx as usize];
                hit |= self.raycast_shapes(ids, o, d, &mut best);
            } else if (cx < 0 && step_x < 0)
                || (cz < 0 && step_z < 0)
                || (cx >= nx && step_x > 0)
                || (cz >= nz && step_z > 0)
            {
                break; // leaving the grid for good
            }
            if tx < tz {
                t_enter = tx;
                tx += dtx;
                cx += step_x;
            } else {
                t_enter = tz;
                tz += dtz;
                cz += step_z;
            }
            if !t_enter.is_finite() {
                break;
            }
        }
        hit.then_some(best)
    }

    fn distance(&self, p: Vec3) -> f32 {
        self.sdf(p).abs()
    }

    fn sample_surface(&self, n: usize, seed: u64) -> Vec<Vec3> {
        // Boxes only carry furniture, walls and slabs; cylinders are sampled by their
        // bounding box faces that lie on them is not exact, so they are skipped.
        let areas: Vec<f32> = self
            .shapes
            .iter()
            .map(|s| if let Shape::Box { half, .. } = s { Self::box_area(*half) } else { 0.0 })
            .collect();
        let total: f32 = areas.iter().sum();
        let mut rng = crate::rng::Rng::new(seed);
        let mut out = Vec::with_capacity(n);
        for (s, &a) in self.shapes.iter().zip(&areas) {
            let Shape::Box { center, half, yaw } = *s else { continue };
            let k = ((a / total) * n as f32).round() as usize;
            let r = glam::Mat3::from_rotation_y(yaw);
            let faces = [half.y * half.z, half.x * half.z, half.x * half.y];
            let fsum = faces.iter().sum::<f32>();
            for _ in 0..k {
                let u = |rng: &mut crate::rng::Rng| rng.uniform() * 2.0 - 1.0;
                let pick = rng.uniform() * fsum;
                let axis = if pick < faces[0] {
                    0
                } else if pick < faces[0] + faces[1] {
                    1
                } else {
                    2
                };
                let mut q = Vec3::new(u(&mut rng) * half.x, u(&mut rng) * half.y, u(&mut rng) * half.z);
                q[axis] = if rng.uniform() < 0.5 { -half[axis] } else { half[axis] };
                let p = center + r * q;
                if self.sdf(p) > -1e-4 {
                    out.push(p);
                }
            }
        }
        out
    }

    fn bounds(&self) -> (Vec3, Vec3) {
        let mut lo = Vec3::splat(f32::INFINITY);
        let mut hi = Vec3::splat(f32::NEG_INFINITY);
        for &(a, b) in &self.bounds {
            if a.is_finite() && b.is_finite() {
                lo = lo.min(a);
                hi = hi.max(b);
            }
        }
        (lo, hi)
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::rng::Rng;
    use crate::scene::ShapeScene;

    #[test]
    fn big_enough_and_fully_indexed() {
        let b = BuildingScene::office();
        assert!(b.floor_area_m2() >= 2000.0);
        assert_eq!(b.rooms.len(), 32);
        assert!(b.shapes.len() < 400, "{} shapes", b.shapes.len());
        assert!(b.walkthrough_length_m() > 100.0);
    }

    #[test]
    fn grid_raycast_matches_brute_force() {
        let b = BuildingScene::office();
        let brute = ShapeScene { shapes: b.shapes.clone() };
        let mut rng = Rng::new(5);
        for i in 0..3000 {
            let o = Vec3::new(rng.uniform() * 54.0, 0.2 + rng.uniform() * 2.4, rng.uniform() * 40.0);
            let mut d = Vec3::new(rng.normal(), rng.normal() * 0.3, rng.normal()).normalize();
            if i % 50 == 0 {
                d = Vec3::new(0.0, -1.0, 0.0); // straight down: no x/z motion
            }
            if brute.sdf(o) < 0.01 {
                continue; // origin inside a solid
            }
            let a = b.raycast(o, d, 30.0);
            let c = brute.raycast(o, d, 30.0);
            match (a, c) {
                (Some(x), Some(y)) => assert!((x - y).abs() < 1e-4, "ray {i}: {x} vs {y}"),
                (None, None) => {}
                _ => panic!("ray {i}: grid {a:?} vs brute {c:?}"),
            }
        }
    }

    #[test]
    fn walkthrough_stays_in_free_space() {
        let b = BuildingScene::office();
        for p in b.walkthrough(1.2, 5.0, b.walkthrough_length_m() / 1.2) {
            let e = p.pose.translation;
            assert!(b.sdf(e) > 0.15, "eye {e:?} too close to a wall ({})", b.sdf(e));
        }
    }
}

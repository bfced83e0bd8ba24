//! Ground-truth worlds: analytic shapes (exact ray hits and distances) and triangle
//! meshes. Every scene answers the three questions the simulator and the evaluator
//! ask: where does a ray hit, how far is a point from the surface, and where are
//! uniform samples of the surface.

use crate::rng::Rng;
use glam::{Mat3, Vec2, Vec3};

/// A ground-truth world.
pub trait Scene: Sync + Send {
    /// Distance along the unit direction `dir` from `origin` to the first surface hit.
    fn raycast(&self, origin: Vec3, dir: Vec3, t_max: f32) -> Option<f32>;
    /// Unsigned distance from a point to the nearest surface, metres.
    fn distance(&self, p: Vec3) -> f32;
    /// About `n` area-uniform samples of the surface (deterministic for a seed).
    fn sample_surface(&self, n: usize, seed: u64) -> Vec<Vec3>;
    /// Axis-aligned bounds of the surface.
    fn bounds(&self) -> (Vec3, Vec3);
}

/// One analytic solid. Orientation: y is up; boxes may be turned about y.
#[derive(Clone, Debug, PartialEq)]
pub enum Shape {
    /// Solid box: centre, half extents, yaw about +y in radians.
    Box {
        /// Centre.
        center: Vec3,
        /// Half extents.
        half: Vec3,
        /// Rotation about +y, radians.
        yaw: f32,
    },
    /// Solid sphere.
    Sphere {
        /// Centre.
        center: Vec3,
        /// Radius.
        radius: f32,
    },
    /// Solid upright cylinder standing on `base`.
    Cylinder {
        /// Centre of the bottom cap.
        base: Vec3,
        /// Radius.
        radius: f32,
        /// Height.
        height: f32,
    },
    /// The inside of a room: solid everywhere outside the box (walls, floor, ceiling).
    Room {
        /// Interior minimum corner.
        min: Vec3,
        /// Interior maximum corner.
        max: Vec3,
    },
    /// Uneven ground patch: solid below `y = base_y + amplitude·sin(kx·x)·cos(kz·z)` over
    /// a rectangle in x/z, down to `base_y − depth`.
    Bumps {
        /// Rectangle minimum (x, z).
        min: Vec2,
        /// Rectangle maximum (x, z).
        max: Vec2,
        /// Mean height.
        base_y: f32,
        /// Bump amplitude.
        amplitude: f32,
        /// Spatial frequency, rad/m.
        frequency: f32,
        /// Thickness below the mean height.
        depth: f32,
    },
}

fn box_sdf(p: Vec3, half: Vec3) -> f32 {
    let q = p.abs() - half;
    q.max(Vec3::ZERO).length() + q.max_element().min(0.0)
}

/// Slab test; returns (t_enter, t_exit) when the ray overlaps the box.
fn slab(o: Vec3, d: Vec3, lo: Vec3, hi: Vec3) -> Option<(f32, f32)> {
    let inv = d.recip();
    let t0 = (lo - o) * inv;
    let t1 = (hi - o) * inv;
    let tmin = t0.min(t1).max_element();
    let tmax = t0.max(t1).min_element();
    (tmax >= tmin.max(0.0)).then_some((tmin, tmax))
}

impl Shape {
    fn yaw_rot(yaw: f32) -> Mat3 {
        Mat3::from_rotation_y(yaw)
    }
    /// Signed distance (negative inside the solid). Exact for all but `Bumps`, where it
    /// is the first-order (gradient-normalised) approximation.
    pub fn sdf(&self, p: Vec3) -> f32 {
        match *self {
            Shape::Box { center, half, yaw } => box_sdf(Self::yaw_rot(-yaw) * (p - center), half),
            Shape::Sphere { center, radius } => (p - center).length() - radius,
            Shape::Cylinder { base, radius, height } => {
                let q = p - base;
                let dr = Vec2::new(q.x, q.z).length() - radius;
                let dy = (q.y - height * 0.5).abs() - height * 0.5;
                let w = Vec2::new(dr, dy);
                w.max(Vec2::ZERO).length() + w.max_element().min(0.0)
            }
            Shape::Room { min, max } => {
                let c = (min + max) * 0.5;
                -box_sdf(p - c, (max - min) * 0.5)
            }
            Shape::Bumps { min, max, base_y, amplitude, frequency, depth } => {
                let h = base_y + amplitude * (frequency * p.x).sin() * (frequency * p.z).cos();
                let gx = amplitude * frequency * (frequency * p.x).cos() * (frequency * p.z).cos();
                let gz = -amplitude * frequency * (frequency * p.x).sin() * (frequency * p.z).sin();
                let top = (p.y - h) / (1.0 + gx * gx + gz * gz).sqrt();
                let c = Vec3::new((min.x + max.x) * 0.5, base_y - depth * 0.5, (min.y + max.y) * 0.5);
                let half = Vec3::new((max.x - min.x) * 0.5, depth * 0.5 + amplitude, (max.y - min.y) * 0.5);
                let side = box_sdf(p - c, half);
                // Inside the footprint the top surface dominates; outside, the box walls.
                let inside_xz = p.x > min.x && p.x < max.x && p.z > min.y && p.z < max.y;
                if inside_xz && p.y > base_y - depth {
                    top.max(side.min(0.0))
                } else {
                    side.max(top)
                }
            }
        }
    }

    /// First hit along a unit ray (origin outside the solid, except for `Room`).
    pub fn raycast(&self, o: Vec3, d: Vec3, t_max: f32) -> Option<f32> {
        let t = match *self {
            Shape::Box { center, half, yaw } => {
                let r = Self::yaw_rot(-yaw);
                let (t0, _) = slab(r * (o - center), r * d, -half, half)?;
                t0
            }
            Shape::Sphere { center, radius } => {
                let oc = o - center;
                let b = oc.dot(d);
                let c = oc.length_squared() - radius * radius;
                let disc = b * b - c;
                if disc < 0.0 {
                    return None;
                }
                let s = disc.sqrt();
                if -b - s > 0.0 {
                    -b - s
                } else {
                    -b + s
                }
            }
            Shape::Cylinder { base, radius, height } => {
                let q = o - base;
                let mut best = f32::INFINITY;
                let (a, b, c) = (d.x * d.x + d.z * d.z, q.x * d.x + q.z * d.z, q.x * q.x + q.z * q.z - radius * radius);
                if a > 1e-12 {
                    let disc = b * b - a * c;
                    if disc >= 0.0 {
                        let t = (-b - disc.sqrt()) / a;
                        let y = q.y + t * d.y;
                        if t > 0.0 && (0.0..=height).contains(&y) {
                            best = t;
                        }
                    }
                }
                for cap in [0.0, height] {
                    if d.y.abs() > 1e-12 {
                        let t = (cap - q.y) / d.y;
                        let h = q + d * t;
                        if t > 0.0 && h.x * h.x + h.z * h.z <= radius * radius {
                            best = best.min(t);
                        }
                    }
                }
                best
            }
            Shape::Room { min, max } => slab(o, d, min, max)?.1,
            Shape::Bumps { min, max, base_y, amplitude, depth, .. } => {
                let lo = Vec3::new(min.x, base_y - depth, min.y);
                let hi = Vec3::new(max.x, base_y + amplitude, max.y);
                let (t0, t1) = slab(o, d, lo, hi)?;
                let (mut ta, t1) = (t0.max(0.0), t1.min(t_max));
                let f = |t: f32| self.sdf(o + d * t);
                if f(ta) <= 0.0 {
                    return (ta <= t_max).then_some(ta);
                }
                let step = 0.005;
                let mut found = None;
                while ta < t1 {
                    let tb = (ta + step).min(t1);
                    if f(tb) <= 0.0 {
                        let (mut lo, mut hi) = (ta, tb);
                        for _ in 0..30 {
                            let mid = 0.5 * (lo + hi);
                            if f(mid) > 0.0 {
                                lo = mid
                            } else {
                                hi = mid
                            }
                        }
                        found = Some(0.5 * (lo + hi));
                        break;
                    }
                    ta = tb;
                }
                found?
            }
        };
        (t.is_finite() && t >= 0.0 && t <= t_max).then_some(t)
    }

    /// Surface area, m² (the `Bumps` top is approximated by its flat area).
    fn area(&self) -> f32 {
        match *self {
            Shape::Box { half, .. } => 8.0 * (half.x * half.y + half.y * half.z + half.x * half.z),
            Shape::Sphere { radius, .. } => 4.0 * std::f32::consts::PI * radius * radius,
            Shape::Cylinder { radius, height, .. } => std::f32::consts::TAU * radius * (radius + height),
            Shape::Room { min, max } => {
                let e = max - min;
                2.0 * (e.x * e.y + e.y * e.z + e.x * e.z)
            }
            Shape::Bumps { min, max, .. } => (max.x - min.x) * (max.y - min.y),
        }
    }

    /// One uniform surface sample.
    fn sample(&self, rng: &mut Rng) -> Vec3 {
        let u = |r: &mut Rng| r.uniform() * 2.0 - 1.0;
        match *self {
            Shape::Box { center, half, yaw } => center + Self::yaw_rot(yaw) * sample_box(half, rng),
            Shape::Sphere { center, radius } => loop {
                let v = Vec3::new(u(rng), u(rng), u(rng));
                let l = v.length();
                if l > 1e-3 && l <= 1.0 {
                    return center + v / l * radius;
                }
            },
            Shape::Cylinder { base, radius, height } => {
                let side = std::f32::consts::TAU * radius * height;
                let caps = 2.0 * std::f32::consts::PI * radius * radius;
                if rng.uniform() * (side + caps) < side {
                    let a = rng.uniform() * std::f32::consts::TAU;
                    base + Vec3::new(radius * a.cos(), rng.uniform() * height, radius * a.sin())
                } else {
                    let r = radius * rng.uniform().sqrt();
                    let a = rng.uniform() * std::f32::consts::TAU;
                    let y = if rng.uniform() < 0.5 { 0.0 } else { height };
                    base + Vec3::new(r * a.cos(), y, r * a.sin())
                }
            }
            Shape::Room { min, max } => (min + max) * 0.5 + sample_box((max - min) * 0.5, rng),
            Shape::Bumps { min, max, base_y, amplitude, frequency, .. } => {
                let x = min.x + (max.x - min.x) * rng.uniform();
                let z = min.y + (max.y - min.y) * rng.uniform();
                Vec3::new(x, base_y + amplitude * (frequency * x).sin() * (frequency * z).cos(), z)
            }
        }
    }
}

fn sample_box(half: Vec3, rng: &mut Rng) -> Vec3 {
    let areas = [half.y * half.z, half.x * half.z, half.x * half.y];
    let total: f32 = areas.iter().sum();
    let mut pick = rng.uniform() * total;
    let mut axis = 2;
    for (i, a) in areas.iter().enumerate() {
        if pick < *a {
            axis = i;
            break;
        }
        pick -= a;
    }
    let mut p = Vec3::new(rng.uniform() * 2.0 - 1.0, rng.uniform() * 2.0 - 1.0, rng.uniform() * 2.0 - 1.0) * half;
    p[axis] = if rng.uniform() < 0.5 { -half[axis] } else { half[axis] };
    p
}

/// A union of analytic solids.
#[derive(Clone, Debug, Default, PartialEq)]
pub struct ShapeScene {
    /// The solids.
    pub shapes: Vec<Shape>,
}

impl ShapeScene {
    /// Signed distance of the union.
    pub fn sdf(&self, p: Vec3) -> f32 {
        self.shapes.iter().map(|s| s.sdf(p)).fold(f32::INFINITY, f32::min)
    }

    /// The built-in room: 6 × 2.7 × 5 m, with box furniture (one turned), a sphere, a
    /// cylinder, a 1 cm thin plate and an uneven floor patch.
    pub fn room() -> Self {
        let b = |c: [f32; 3], h: [f32; 3], yaw: f32| Shape::Box { center: Vec3::from(c), half: Vec3::from(h), yaw };
        ShapeScene {
            shapes: vec![
                Shape::Room { min: Vec3::new(-3.0, 0.0, -2.5), max: Vec3::new(3.0, 2.7, 2.5) },
                // Table top and legs.
                b([0.8, 0.74, 0.6], [0.6, 0.02, 0.4], 0.0),
                b([0.25, 0.36, 0.25], [0.03, 0.36, 0.03], 0.0),
                b([1.35, 0.36, 0.25], [0.03, 0.36, 0.03], 0.0),
                b([0.25, 0.36, 0.95], [0.03, 0.36, 0.03], 0.0),
                b([1.35, 0.36, 0.95], [0.03, 0.36, 0.03], 0.0),
                // A turned cabinet and a low box.
                b([-2.2, 0.6, -1.6], [0.4, 0.6, 0.3], 0.5),
                b([-1.0, 0.25, 1.5], [0.5, 0.25, 0.35], -0.3),
                Shape::Sphere { center: Vec3::new(0.8, 0.96, 0.6), radius: 0.2 },
                Shape::Cylinder { base: Vec3::new(2.2, 0.0, -1.5), radius: 0.25, height: 1.1 },
                // A 1 cm plate standing on edge: thinner than a 2 cm voxel.
                b([-0.5, 0.5, -1.8], [0.4, 0.5, 0.005], 0.0),
                Shape::Bumps {
                    min: Vec2::new(1.0, -2.3),
                    max: Vec2::new(2.8, -0.5),
                    base_y: 0.05,
                    amplitude: 0.04,
                    frequency: 6.0,
                    depth: 0.05,
                },
            ],
        }
    }
}

impl Scene for ShapeScene {
    fn raycast(&self, o: Vec3, d: Vec3, t_max: f32) -> Option<f32> {
        let mut best = t_max;
        let mut hit = false;
        for s in &self.shapes {
            if let Some(t) = s.raycast(o, d, best) {
                if t <= best {
                    best = t;
                    hit = true;
                }
            }
        }
        hit.then_some(best)
    }
    fn distance(&self, p: Vec3) -> f32 {
        self.sdf(p).abs()
    }
    fn sample_surface(&self, n: usize, seed: u64) -> Vec<Vec3> {
        let total: f32 = self.shapes.iter().map(Shape::area).sum();
        let mut rng = Rng::new(seed);
        let mut out = Vec::with_capacity(n);
        for s in &self.shapes {
            let k = ((s.area() / total) * n as f32).round() as usize;
            for _ in 0..k {
                let p = s.sample(&mut rng);
                // Keep only points on the union's surface (not buried in another solid).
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
        for p in self.sample_surface(20_000, 1) {
            lo = lo.min(p);
            hi = hi.max(p);
        }
        (lo, hi)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn raycast_agrees_with_sdf() {
        let scene = ShapeScene::room();
        let o = Vec3::new(0.0, 1.5, -1.0);
        let mut rng = Rng::new(3);
        for _ in 0..2000 {
            let d = Vec3::new(rng.normal(), rng.normal(), rng.normal()).normalize();
            let t = scene.raycast(o, d, 20.0).expect("closed room: every ray hits");
            let p = o + d * t;
            assert!(scene.sdf(p).abs() < 2e-3, "hit off the surface: sdf {}", scene.sdf(p));
            // Nothing solid before the hit.
            for k in 1..20 {
                assert!(scene.sdf(o + d * (t * k as f32 / 20.0 - 2e-3)) > -1e-3);
            }
        }
    }

    #[test]
    fn samples_lie_on_surface() {
        let scene = ShapeScene::room();
        let s = scene.sample_surface(5000, 7);
        assert!(s.len() > 3000);
        assert!(s.iter().all(|p| scene.distance(*p) < 2e-3));
    }
}

//! Bounding volume hierarchy over a [`TriMesh`] for ray casting (simulated depth sensors)
//! and closest-point queries (accuracy metrics against a ground-truth mesh).
//!
//! Build: binned SAH (12 bins per axis) over triangle centroids, leaves of at most
//! [`MAX_LEAF`] triangles, nodes in one flat array with the two children of a node stored
//! next to each other. Below depth 64 the build switches to median splits, which bounds the
//! tree depth (and so the fixed traversal stacks) for any input.
//!
//! Queries are single precision, iterative, and visit the nearer child first.

use crate::mesh_io::TriMesh;
use glam::Vec3;

/// Most triangles in one leaf.
pub const MAX_LEAF: usize = 8;
const BINS: usize = 12;
const MAX_SAH_DEPTH: usize = 64;
/// Traversal stack size; the build guarantees depth ≤ MAX_SAH_DEPTH + 33.
const STACK: usize = 128;
/// SAH cost of one traversal step relative to one triangle test.
const TRAVERSAL_COST: f32 = 1.0;
/// Barycentric slack so rays through a shared edge cannot slip between two triangles.
const BARY_EPS: f32 = 1e-6;

/// Closest ray hit.
#[derive(Copy, Clone, Debug, PartialEq)]
pub struct Hit {
    /// Ray parameter: hit point = origin + t · dir (in units of `dir`'s length).
    pub t: f32,
    /// Index of the triangle in the source mesh's `triangles`.
    pub triangle: u32,
    /// Barycentric coordinate of the hit along the triangle's second vertex.
    pub u: f32,
    /// Barycentric coordinate of the hit along the triangle's third vertex.
    pub v: f32,
}

/// Result of a closest-point query.
#[derive(Copy, Clone, Debug, PartialEq)]
pub struct Closest {
    /// Euclidean distance from the query point.
    pub dist: f32,
    /// Closest point on the mesh surface.
    pub point: Vec3,
    /// Index of the triangle in the source mesh's `triangles`.
    pub triangle: u32,
}

#[derive(Copy, Clone, Debug, Default)]
struct Node {
    min: Vec3,
    /// Leaf: first triangle in `tris`; interior: index of the left child (right = left + 1).
    left_or_first: u32,
    max: Vec3,
    /// Triangles in a leaf; 0 for an interior node.
    count: u32,
}

/// A BVH over the triangles of one mesh (the mesh is copied in; it need not outlive it).
#[derive(Clone, Debug, Default)]
pub struct Bvh {
    nodes: Vec<Node>,
    /// Triangle corners in leaf order.
    tris: Vec<[Vec3; 3]>,
    /// Source-mesh triangle index for each entry of `tris`.
    ids: Vec<u32>,
    depth: usize,
}

#[derive(Copy, Clone, Debug)]
struct Aabb {
    min: Vec3,
    max: Vec3,
}

impl Aabb {
    const EMPTY: Aabb = Aabb { min: Vec3::splat(f32::INFINITY), max: Vec3::splat(f32::NEG_INFINITY) };
    #[inline]
    fn grow(&mut self, p: Vec3) {
        self.min = self.min.min(p);
        self.max = self.max.max(p);
    }
    #[inline]
    fn union(&mut self, b: &Aabb) {
        self.min = self.min.min(b.min);
        self.max = self.max.max(b.max);
    }
    /// Half the surface area (the SAH only needs ratios).
    #[inline]
    fn half_area(&self) -> f32 {
        let d = (self.max - self.min).max(Vec3::ZERO);
        d.x * d.y + d.y * d.z + d.z * d.x
    }
}

struct BuildInput {
    bounds: Vec<Aabb>,
    centroids: Vec<Vec3>,
}

impl Bvh {
    /// Build over all triangles of `mesh`. Triangles with an out-of-range index or a
    /// non-finite corner are left out (they can never be hit); degenerate ones are kept.
    pub fn build(mesh: &TriMesh) -> Bvh {
        let mut tris = Vec::with_capacity(mesh.triangles.len());
        let mut ids = Vec::with_capacity(mesh.triangles.len());
        for (i, t) in mesh.triangles.iter().enumerate() {
            let corner = |k: usize| mesh.positions.get(t[k] as usize).copied().filter(|p| p.is_finite());
            if let (Some(a), Some(b), Some(c)) = (corner(0), corner(1), corner(2)) {
                tris.push([a, b, c]);
                ids.push(i as u32);
            }
        }
        let n = tris.len();
        if n == 0 {
            return Bvh::default();
        }
        let input = BuildInput {
            bounds: tris
                .iter()
                .map(|t| Aabb { min: t[0].min(t[1]).min(t[2]), max: t[0].max(t[1]).max(t[2]) })
                .collect(),
            centroids: tris.iter().map(|t| (t[0] + t[1] + t[2]) * (1.0 / 3.0)).collect(),
        };
        let mut order: Vec<u32> = (0..n as u32).collect();
        let mut nodes = Vec::with_capacity(n);
        nodes.push(Node::default());
        let mut work = vec![(0usize, 0usize, n, 0usize)];
        let mut max_depth = 0;
        while let Some((ni, start, end, depth)) = work.pop() {
            max_depth = max_depth.max(depth);
            let mut nb = Aabb::EMPTY;
            let mut cb = Aabb::EMPTY;
            for &i in &order[start..end] {
                nb.union(&input.bounds[i as usize]);
                cb.grow(input.centroids[i as usize]);
            }
            nodes[ni].min = nb.min;
            nodes[ni].max = nb.max;
            match choose_split(&input, &mut order[start..end], &nb, &cb, depth) {
                None => {
                    nodes[ni].left_or_first = start as u32;
                    nodes[ni].count = (end - start) as u32;
                }
                Some(rel_mid) => {
                    let l = nodes.len();
                    nodes.push(Node::default());
                    nodes.push(Node::default());
                    nodes[ni].left_or_first = l as u32;
                    nodes[ni].count = 0;
                    let mid = start + rel_mid;
                    work.push((l + 1, mid, end, depth + 1));
                    work.push((l, start, mid, depth + 1));
                }
            }
        }
        debug_assert!(max_depth < STACK);
        let tris = order.iter().map(|&i| tris[i as usize]).collect();
        let ids = order.iter().map(|&i| ids[i as usize]).collect();
        Bvh { nodes, tris, ids, depth: max_depth }
    }

    /// Number of triangles indexed.
    pub fn triangle_count(&self) -> usize {
        self.tris.len()
    }

    /// Number of nodes (interior + leaves).
    pub fn node_count(&self) -> usize {
        self.nodes.len()
    }

    /// Depth of the deepest leaf (root = 0).
    pub fn depth(&self) -> usize {
        self.depth
    }

    /// Bounds `(min, max)` of all indexed triangles, `None` when empty.
    pub fn bounds(&self) -> Option<(Vec3, Vec3)> {
        self.nodes.first().map(|n| (n.min, n.max))
    }

    /// Closest intersection of the ray `origin + t·dir` with `0 < t ≤ t_max`; both triangle
    /// faces count. `dir` need not be normalised (`t` is in units of its length).
    #[inline]
    pub fn raycast(&self, origin: Vec3, dir: Vec3, t_max: f32) -> Option<Hit> {
        let mut best: Option<Hit> = None;
        self.traverse_ray(origin, dir, t_max, |tri, id, t_best| {
            let (t, u, v) = intersect(tri, origin, dir, t_best)?;
            best = Some(Hit { t, triangle: id, u, v });
            Some(t)
        });
        best
    }

    /// Whether anything lies on the ray within `0 < t ≤ t_max` (any hit; faster than
    /// [`raycast`](Self::raycast) for visibility tests).
    #[inline]
    pub fn occluded(&self, origin: Vec3, dir: Vec3, t_max: f32) -> bool {
        let mut hit = false;
        self.traverse_ray(origin, dir, t_max, |tri, _, t_best| {
            intersect(tri, origin, dir, t_best).map(|_| {
                hit = true;
                // Shrinking t to 0 ends the traversal.
                0.0
            })
        });
        hit
    }

    /// Walk leaves along the ray, nearest first. `visit` tests one triangle against the
    /// current best `t` and returns a new (smaller) best `t` on a hit.
    #[inline]
    fn traverse_ray(
        &self,
        origin: Vec3,
        dir: Vec3,
        t_max: f32,
        mut visit: impl FnMut(&[Vec3; 3], u32, f32) -> Option<f32>,
    ) {
        if self.nodes.is_empty() || t_max.is_nan() || t_max <= 0.0 || !origin.is_finite() || !dir.is_finite() {
            return;
        }
        let inv = safe_recip(dir);
        let mut best_t = t_max;
        if slab(&self.nodes[0], origin, inv, best_t).is_none() {
            return;
        }
        let mut stack = [(0u32, 0.0f32); STACK];
        let mut sp = 0usize;
        let mut node = 0usize;
        loop {
            let n = &self.nodes[node];
            if n.count > 0 {
                let first = n.left_or_first as usize;
                for k in first..first + n.count as usize {
                    if let Some(t) = visit(&self.tris[k], self.ids[k], best_t) {
                        best_t = t;
                    }
                }
                if best_t <= 0.0 {
                    return;
                }
            } else {
                let l = n.left_or_first as usize;
                let tl = slab(&self.nodes[l], origin, inv, best_t);
                let tr = slab(&self.nodes[l + 1], origin, inv, best_t);
                match (tl, tr) {
                    (Some(a), Some(b)) => {
                        let (near, far, tf) = if a <= b { (l, l + 1, b) } else { (l + 1, l, a) };
                        if sp < STACK {
                            stack[sp] = (far as u32, tf);
                            sp += 1;
                        }
                        node = near;
                        continue;
                    }
                    (Some(_), None) => {
                        node = l;
                        continue;
                    }
                    (None, Some(_)) => {
                        node = l + 1;
                        continue;
                    }
                    (None, None) => {}
                }
            }
            loop {
                if sp == 0 {
                    return;
                }
                sp -= 1;
                let (nd, t) = stack[sp];
                if t <= best_t {
                    node = nd as usize;
                    break;
                }
            }
        }
    }

    /// Closest point on the mesh to `p` if it is within `max_dist` (use `f32::INFINITY`
    /// for no limit): `(distance, point)`.
    #[inline]
    pub fn closest_point(&self, p: Vec3, max_dist: f32) -> Option<(f32, Vec3)> {
        self.closest(p, max_dist).map(|c| (c.dist, c.point))
    }

    /// Like [`closest_point`](Self::closest_point), also reporting the triangle.
    pub fn closest(&self, p: Vec3, max_dist: f32) -> Option<Closest> {
        if self.nodes.is_empty() || !p.is_finite() || max_dist.is_nan() || max_dist < 0.0 {
            return None;
        }
        let mut best_d2 = max_dist * max_dist;
        let mut best: Option<(Vec3, u32)> = None;
        let root_d2 = box_dist2(&self.nodes[0], p);
        if root_d2 > best_d2 {
            return None;
        }
        let mut stack = [(0u32, 0.0f32); STACK];
        let mut sp = 0usize;
        let mut node = 0usize;
        loop {
            let n = &self.nodes[node];
            if n.count > 0 {
                let first = n.left_or_first as usize;
                for k in first..first + n.count as usize {
                    let [a, b, c] = self.tris[k];
                    let q = closest_on_triangle(p, a, b, c);
                    let d2 = (q - p).length_squared();
                    if d2 <= best_d2 {
                        best_d2 = d2;
                        best = Some((q, self.ids[k]));
                    }
                }
            } else {
                let l = n.left_or_first as usize;
                let dl = box_dist2(&self.nodes[l], p);
                let dr = box_dist2(&self.nodes[l + 1], p);
                let (near, dn, far, df) = if dl <= dr { (l, dl, l + 1, dr) } else { (l + 1, dr, l, dl) };
                if dn <= best_d2 {
                    if df <= best_d2 && sp < STACK {
                        stack[sp] = (far as u32, df);
                        sp += 1;
                    }
                    node = near;
                    continue;
                }
            }
            loop {
                if sp == 0 {
                    return best.map(|(point, triangle)| Closest { dist: best_d2.sqrt(), point, triangle });
                }
                sp -= 1;
                let (nd, d2) = stack[sp];
                if d2 <= best_d2 {
                    node = nd as usize;
                    break;
                }
            }
        }
    }
}

/// Pick a split of `order` (a node's triangles); returns the split position within the
/// slice after partitioning it, or `None` to make a leaf.
fn choose_split(input: &BuildInput, order: &mut [u32], nb: &Aabb, cb: &Aabb, depth: usize) -> Option<usize> {
    let count = order.len();
    if count <= 1 {
        return None;
    }
    let extent = cb.max - cb.min;
    let axis_max = if extent.x >= extent.y && extent.x >= extent.z {
        0
    } else if extent.y >= extent.z {
        1
    } else {
        2
    };
    let median = |order: &mut [u32]| -> usize {
        let mid = order.len() / 2;
        if extent[axis_max] > 0.0 {
            let c = &input.centroids;
            order.select_nth_unstable_by(mid, |&a, &b| c[a as usize][axis_max].total_cmp(&c[b as usize][axis_max]));
        }
        mid
    };
    // Centroid extents are finite and ≥ 0 (corners were checked finite).
    if depth >= MAX_SAH_DEPTH || extent[axis_max] <= 0.0 {
        return if count <= MAX_LEAF { None } else { Some(median(order)) };
    }

    // Binned SAH over all axes with a non-zero centroid extent.
    let mut best: Option<(f32, usize, usize)> = None; // (cost, axis, last bin of the left side)
    for axis in 0..3 {
        if extent[axis] <= 0.0 {
            continue;
        }
        let scale = BINS as f32 / extent[axis];
        let mut counts = [0u32; BINS];
        let mut boxes = [Aabb::EMPTY; BINS];
        for &i in order.iter() {
            let b = bin_of(input.centroids[i as usize][axis], cb.min[axis], scale);
            counts[b] += 1;
            boxes[b].union(&input.bounds[i as usize]);
        }
        let mut right_cost = [0.0f32; BINS];
        let mut acc = Aabb::EMPTY;
        let mut n = 0u32;
        for b in (1..BINS).rev() {
            acc.union(&boxes[b]);
            n += counts[b];
            right_cost[b] = if n > 0 { acc.half_area() * n as f32 } else { f32::INFINITY };
        }
        let mut acc = Aabb::EMPTY;
        let mut n = 0u32;
        for b in 0..BINS - 1 {
            acc.union(&boxes[b]);
            n += counts[b];
            if n == 0 || n as usize == count {
                continue;
            }
            let cost = acc.half_area() * n as f32 + right_cost[b + 1];
            let better = match best {
                None => true,
                Some((c, _, _)) => cost < c,
            };
            if cost.is_finite() && better {
                best = Some((cost, axis, b));
            }
        }
    }
    let Some((cost, axis, split_bin)) = best else {
        return if count <= MAX_LEAF { None } else { Some(median(order)) };
    };
    let area = nb.half_area();
    if count <= MAX_LEAF && TRAVERSAL_COST * area + cost >= count as f32 * area {
        return None;
    }
    let scale = BINS as f32 / extent[axis];
    let (mut i, mut j) = (0usize, count);
    while i < j {
        if bin_of(input.centroids[order[i] as usize][axis], cb.min[axis], scale) <= split_bin {
            i += 1;
        } else {
            j -= 1;
            order.swap(i, j);
        }
    }
    if i == 0 || i == count {
        return Some(median(order));
    }
    Some(i)
}

#[inline]
fn bin_of(c: f32, min: f32, scale: f32) -> usize {
    (((c - min) * scale) as usize).min(BINS - 1)
}

/// `min` / `max` that compile to single instructions (inputs are never NaN here).
#[inline(always)]
fn fmin(a: f32, b: f32) -> f32 {
    if a < b {
        a
    } else {
        b
    }
}
#[inline(always)]
fn fmax(a: f32, b: f32) -> f32 {
    if a > b {
        a
    } else {
        b
    }
}

/// Reciprocal direction with infinities replaced by ±1e30, so the slab products stay
/// finite (no 0 · ∞ = NaN when the origin lies on a box plane).
#[inline]
fn safe_recip(d: Vec3) -> Vec3 {
    let r = |x: f32| {
        if x == 0.0 {
            1e30f32.copysign(x)
        } else {
            (1.0 / x).clamp(-1e30, 1e30)
        }
    };
    Vec3::new(r(d.x), r(d.y), r(d.z))
}

/// Ray/box slab test: entry parameter (≥ 0) if the ray meets the box within `t_max`.
#[inline(always)]
fn slab(n: &Node, origin: Vec3, inv: Vec3, t_max: f32) -> Option<f32> {
    let tx1 = (n.min.x - origin.x) * inv.x;
    let tx2 = (n.max.x - origin.x) * inv.x;
    let ty1 = (n.min.y - origin.y) * inv.y;
    let ty2 = (n.max.y - origin.y) * inv.y;
    let tz1 = (n.min.z - origin.z) * inv.z;
    let tz2 = (n.max.z - origin.z) * inv.z;
    let t_enter = fmax(fmax(fmin(tx1, tx2), fmin(ty1, ty2)), fmax(fmin(tz1, tz2), 0.0));
    let t_exit = fmin(fmin(fmax(tx1, tx2), fmax(ty1, ty2)), fmin(fmax(tz1, tz2), t_max));
    if t_enter <= t_exit {
        Some(t_enter)
    } else {
        None
    }
}

/// Möller–Trumbore, no culling: `(t, u, v)` for a hit with `0 < t < t_best`.
#[inline(always)]
fn intersect(tri: &[Vec3; 3], origin: Vec3, dir: Vec3, t_best: f32) -> Option<(f32, f32, f32)> {
    let e1 = tri[1] - tri[0];
    let e2 = tri[2] - tri[0];
    let pvec = dir.cross(e2);
    let det = e1.dot(pvec);
    if det.abs() < 1e-30 {
        return None;
    }
    let inv_det = 1.0 / det;
    let tvec = origin - tri[0];
    let u = tvec.dot(pvec) * inv_det;
    if !(-BARY_EPS..=1.0 + BARY_EPS).contains(&u) {
        return None;
    }
    let qvec = tvec.cross(e1);
    let v = dir.dot(qvec) * inv_det;
    if v < -BARY_EPS || u + v > 1.0 + BARY_EPS {
        return None;
    }
    let t = e2.dot(qvec) * inv_det;
    if t > 0.0 && t < t_best {
        Some((t, u, v))
    } else {
        None
    }
}

/// Squared distance from `p` to a node's box (0 inside).
#[inline(always)]
fn box_dist2(n: &Node, p: Vec3) -> f32 {
    (n.min - p).max(p - n.max).max(Vec3::ZERO).length_squared()
}

/// Closest point to `p` on segment `a`–`b` (a point when `a == b`).
#[inline]
fn closest_on_segment(p: Vec3, a: Vec3, b: Vec3) -> Vec3 {
    let ab = b - a;
    let len2 = ab.length_squared();
    if len2 <= 0.0 {
        return a;
    }
    a + ab * ((p - a).dot(ab) / len2).clamp(0.0, 1.0)
}

/// Exact closest point to `p` on triangle `abc`, by Voronoi region of the triangle
/// (vertex, edge or face). Degenerate triangles fall back to their three edges.
#[inline]
pub fn closest_on_triangle(p: Vec3, a: Vec3, b: Vec3, c: Vec3) -> Vec3 {
    let ab = b - a;
    let ac = c - a;
    let n2 = ab.cross(ac).length_squared();
    if n2.is_nan() || n2 <= 1e-12 * ab.length_squared() * ac.length_squared() {
        let candidates = [closest_on_segment(p, a, b), closest_on_segment(p, b, c), closest_on_segment(p, c, a)];
        return candidates
            .into_iter()
            .min_by(|x, y| (*x - p).length_squared().total_cmp(&(*y - p).length_squared()))
            .unwrap_or(a);
    }
    // Vertex region a.
    let ap = p - a;
    let d1 = ab.dot(ap);
    let d2 = ac.dot(ap);
    if d1 <= 0.0 && d2 <= 0.0 {
        return a;
    }
    // Vertex region b.
    let bp = p - b;
    let d3 = ab.dot(bp);
    let d4 = ac.dot(bp);
    if d3 >= 0.0 && d4 <= d3 {
        return b;
    }
    // Edge region ab.
    let vc = d1 * d4 - d3 * d2;
    if vc <= 0.0 && d1 >= 0.0 && d3 <= 0.0 {
        return a + ab * (d1 / (d1 - d3));
    }
    // Vertex region c.
    let cp = p - c;
    let d5 = ab.dot(cp);
    let d6 = ac.dot(cp);
    if d6 >= 0.0 && d5 <= d6 {
        return c;
    }
    // Edge region ac.
    let vb = d5 * d2 - d1 * d6;
    if vb <= 0.0 && d2 >= 0.0 && d6 <= 0.0 {
        return a + ac * (d2 / (d2 - d6));
    }
    // Edge region bc.
    let va = d3 * d6 - d5 * d4;
    let (e4, e5) = (d4 - d3, d5 - d6);
    if va <= 0.0 && e4 >= 0.0 && e5 >= 0.0 {
        return b + (c - b) * (e4 / (e4 + e5));
    }
    // Face region.
    let denom = 1.0 / (va + vb + vc);
    a + ab * (vb * denom) + ac * (vc * denom)
}

#[cfg(test)]
mod tests {
    use super::*;
    use std::path::PathBuf;

    fn data_dir() -> Option<PathBuf> {
        let d = PathBuf::from(concat!(env!("CARGO_MANIFEST_DIR"), "/../../../shared/data"));
        if d.is_dir() {
            Some(d)
        } else {
            println!("skipping: ../shared/data missing");
            None
        }
    }

    /// Test PRNG (xorshift64*), independent of the one in mesh_io.
    struct XorShift(u64);
    impl XorShift {
        fn f(&mut self) -> f32 {
            self.0 ^= self.0 >> 12;
            self.0 ^= self.0 << 25;
            self.0 ^= self.0 >> 27;
            (self.0.wrapping_mul(0x2545_f491_4f6c_dd1d) >> 40) as f32 / (1u64 << 24) as f32
        }
        fn v(&mut self, lo: f32, hi: f32) -> Vec3 {
            Vec3::new(self.f(), self.f(), self.f()) * (hi - lo) + Vec3::splat(lo)
        }
        fn dir(&mut self) -> Vec3 {
            loop {
                let d = self.v(-1.0, 1.0);
                if d.length_squared() > 0.01 && d.length_squared() <= 1.0 {
                    return d.normalize();
                }
            }
        }
    }

    fn unit_cube() -> TriMesh {
        let positions =
            (0..8).map(|i| Vec3::new((i & 1) as f32, ((i >> 1) & 1) as f32, ((i >> 2) & 1) as f32)).collect();
        let quads = [[0, 1, 3, 2], [4, 6, 7, 5], [0, 4, 5, 1], [2, 3, 7, 6], [0, 2, 6, 4], [1, 5, 7, 3]];
        let triangles = quads.iter().flat_map(|q| [[q[0], q[1], q[2]], [q[0], q[2], q[3]]]).collect();
        TriMesh { positions, triangles }
    }

    fn random_mesh(rng: &mut XorShift, n: usize) -> TriMesh {
        let mut m = TriMesh::default();
        for i in 0..n {
            let c = rng.v(-2.0, 2.0);
            for _ in 0..3 {
                m.positions.push(c + rng.v(-0.3, 0.3));
            }
            let b = 3 * i as u32;
            m.triangles.push([b, b + 1, b + 2]);
        }
        m
    }

    /// Independent reference: project onto the plane, else nearest of the three edges.
    fn reference_closest(p: Vec3, [a, b, c]: [Vec3; 3]) -> Vec3 {
        let n = (b - a).cross(c - a);
        if n.length_squared() > 0.0 {
            let n = n.normalize();
            let q = p - n * (p - a).dot(n);
            let inside = [(a, b), (b, c), (c, a)].iter().all(|&(u, v)| (v - u).cross(q - u).dot(n) >= 0.0);
            if inside {
                return q;
            }
        }
        [closest_on_segment(p, a, b), closest_on_segment(p, b, c), closest_on_segment(p, c, a)]
            .into_iter()
            .min_by(|x, y| (*x - p).length().total_cmp(&(*y - p).length()))
            .expect("three candidates")
    }

    fn brute_ray(m: &TriMesh, o: Vec3, d: Vec3, t_max: f32) -> Option<f32> {
        (0..m.triangles.len()).filter_map(|i| intersect(&m.triangle(i), o, d, t_max).map(|h| h.0)).reduce(f32::min)
    }

    fn brute_closest(m: &TriMesh, p: Vec3) -> f32 {
        (0..m.triangles.len()).map(|i| (reference_closest(p, m.triangle(i)) - p).length()).fold(f32::INFINITY, f32::min)
    }

    #[test]
    fn cube_rays() {
        let bvh = Bvh::build(&unit_cube());
        assert_eq!(bvh.triangle_count(), 12);
        let h = bvh.raycast(Vec3::new(-1.0, 0.5, 0.5), Vec3::X, 10.0).expect("hit");
        assert!((h.t - 1.0).abs() < 1e-6, "{h:?}");
        // Unnormalised direction: t is in units of dir.
        let h = bvh.raycast(Vec3::new(0.3, 0.4, 3.0), Vec3::new(0.0, 0.0, -2.0), 10.0).expect("hit");
        assert!((h.t - 1.0).abs() < 1e-6, "{h:?}");
        // From inside: the far face counts (no back-face culling).
        let h = bvh.raycast(Vec3::splat(0.5), Vec3::Y, 10.0).expect("inside hit");
        assert!((h.t - 0.5).abs() < 1e-6);
        let p = Vec3::splat(0.5) + Vec3::Y * h.t;
        assert!((p.y - 1.0).abs() < 1e-6);
        // Diagonal through a vertex region edge.
        let d = Vec3::new(1.0, 1.0, 0.0).normalize();
        let h = bvh.raycast(Vec3::new(-1.0, -1.0, 0.5), d, 10.0).expect("edge hit");
        assert!((h.t - 2f32.sqrt()).abs() < 1e-5, "{h:?}");
        // Misses: pointing away, passing beside, too short.
        assert!(bvh.raycast(Vec3::new(-1.0, 0.5, 0.5), -Vec3::X, 10.0).is_none());
        assert!(bvh.raycast(Vec3::new(-1.0, 1.5, 0.5), Vec3::X, 10.0).is_none());
        assert!(bvh.raycast(Vec3::new(-1.0, 0.5, 0.5), Vec3::X, 0.9).is_none());
        assert!(bvh.occluded(Vec3::new(-1.0, 0.5, 0.5), Vec3::X, 1.1));
        assert!(!bvh.occluded(Vec3::new(-1.0, 0.5, 0.5), Vec3::X, 0.9));
        assert!(bvh.raycast(Vec3::new(-1.0, 0.5, 0.5), Vec3::ZERO, 10.0).is_none());
        assert!(Bvh::build(&TriMesh::default()).raycast(Vec3::ZERO, Vec3::X, 1.0).is_none());
    }

    #[test]
    fn closest_on_triangle_regions() {
        let (a, b, c) = (Vec3::ZERO, Vec3::new(2.0, 0.0, 0.0), Vec3::new(0.0, 2.0, 0.0));
        // Interior: straight down.
        assert!((closest_on_triangle(Vec3::new(0.5, 0.5, 3.0), a, b, c) - Vec3::new(0.5, 0.5, 0.0)).length() < 1e-6);
        // Edge ab, edge bc, edge ca.
        assert!((closest_on_triangle(Vec3::new(1.0, -1.0, 1.0), a, b, c) - Vec3::new(1.0, 0.0, 0.0)).length() < 1e-6);
        assert!((closest_on_triangle(Vec3::new(2.0, 2.0, 0.0), a, b, c) - Vec3::new(1.0, 1.0, 0.0)).length() < 1e-6);
        assert!((closest_on_triangle(Vec3::new(-1.0, 1.5, 0.0), a, b, c) - Vec3::new(0.0, 1.5, 0.0)).length() < 1e-6);
        // Vertices.
        assert_eq!(closest_on_triangle(Vec3::new(-1.0, -1.0, 0.5), a, b, c), a);
        assert_eq!(closest_on_triangle(Vec3::new(3.0, -0.5, 0.0), a, b, c), b);
        assert_eq!(closest_on_triangle(Vec3::new(-0.1, 5.0, 0.0), a, b, c), c);
        // Degenerate: collinear and point triangles.
        let q = closest_on_triangle(Vec3::new(1.0, 1.0, 0.0), a, b, Vec3::new(1.0, 0.0, 0.0));
        assert!((q - Vec3::new(1.0, 0.0, 0.0)).length() < 1e-6);
        assert_eq!(closest_on_triangle(Vec3::ONE, b, b, b), b);
        // Random against the reference.
        let mut rng = XorShift(99);
        for _ in 0..20_000 {
            let t = [rng.v(-1.0, 1.0), rng.v(-1.0, 1.0), rng.v(-1.0, 1.0)];
            let p = rng.v(-2.0, 2.0);
            let d = (closest_on_triangle(p, t[0], t[1], t[2]) - p).length();
            let r = (reference_closest(p, t) - p).length();
            assert!((d - r).abs() < 1e-4, "{d} vs {r} for {t:?} {p}");
        }
    }

    #[test]
    fn random_mesh_matches_brute_force() {
        let mut rng = XorShift(12345);
        let m = random_mesh(&mut rng, 500);
        let bvh = Bvh::build(&m);
        assert!(bvh.depth() < STACK);
        let mut hits = 0;
        for _ in 0..2000 {
            let o = rng.v(-3.0, 3.0);
            let d = rng.dir();
            let want = brute_ray(&m, o, d, 100.0);
            let got = bvh.raycast(o, d, 100.0);
            assert_eq!(want.is_some(), got.is_some(), "{o} {d}");
            if let (Some(w), Some(g)) = (want, got) {
                hits += 1;
                assert!((w - g.t).abs() < 1e-5, "{w} vs {g:?}");
                let hit_tri = m.triangle(g.triangle as usize);
                assert!(intersect(&hit_tri, o, d, f32::INFINITY).is_some());
                assert!(bvh.occluded(o, d, 100.0));
            }
        }
        assert!(hits > 200, "only {hits} hits");
        for _ in 0..1000 {
            let p = rng.v(-3.0, 3.0);
            let want = brute_closest(&m, p);
            let (d, q) = bvh.closest_point(p, f32::INFINITY).expect("closest");
            assert!((want - d).abs() < 1e-5, "{want} vs {d}");
            assert!(((q - p).length() - d).abs() < 1e-5);
            // A limit below the distance finds nothing; above it, the same answer.
            assert!(bvh.closest_point(p, want * 0.99 - 1e-4).is_none() || want < 1e-3);
            let lim = bvh.closest_point(p, want + 0.01).expect("within limit");
            assert!((lim.0 - d).abs() < 1e-6);
        }
    }

    #[test]
    fn bunny_matches_brute_force() {
        let Some(dir) = data_dir() else { return };
        let m = TriMesh::load(&dir.join("models/stanford-bunny.obj")).expect("bunny");
        let bvh = Bvh::build(&m);
        assert_eq!(bvh.triangle_count(), m.triangles.len());
        let (lo, hi) = m.bounds();
        let centre = (lo + hi) * 0.5;
        let size = (hi - lo).max_element();
        let mut rng = XorShift(7);
        let mut hits = 0;
        for _ in 0..150 {
            let o = centre + rng.dir() * size * 1.5;
            let d = (centre + rng.v(-0.3, 0.3) * size - o).normalize();
            let want = brute_ray(&m, o, d, f32::INFINITY);
            let got = bvh.raycast(o, d, f32::INFINITY);
            assert_eq!(want.is_some(), got.is_some());
            if let (Some(w), Some(g)) = (want, got) {
                hits += 1;
                assert!((w - g.t).abs() < 1e-6, "{w} vs {}", g.t);
            }
        }
        assert!(hits > 50);
        for k in 0..150 {
            // Near-surface and far queries.
            let p = if k % 2 == 0 { centre + rng.v(-0.7, 0.7) * size } else { centre + rng.dir() * size * 3.0 };
            let want = brute_closest(&m, p);
            let (d, _) = bvh.closest_point(p, f32::INFINITY).expect("closest");
            assert!((want - d).abs() < 1e-6, "{want} vs {d}");
        }
    }

    #[test]
    fn replica_build_and_cast_speed() {
        let Some(dir) = data_dir() else { return };
        let m = TriMesh::load(&dir.join("replica-office0/office0_mesh.ply")).expect("replica mesh");
        let t0 = std::time::Instant::now();
        let bvh = Bvh::build(&m);
        let build = t0.elapsed().as_secs_f64();
        println!(
            "replica: {} tris, {} nodes, depth {}, build {:.1} ms",
            m.triangles.len(),
            bvh.node_count(),
            bvh.depth(),
            build * 1e3
        );
        assert!(build < 1.0, "build took {build} s");
        let (lo, hi) = m.bounds();
        let centre = (lo + hi) * 0.5;
        let mut rng = XorShift(3);
        let dirs: Vec<Vec3> = (0..200_000).map(|_| rng.dir()).collect();
        let t0 = std::time::Instant::now();
        let hits = dirs.iter().filter(|&&d| bvh.raycast(centre, d, 100.0).is_some()).count();
        let dt = t0.elapsed().as_secs_f64();
        println!(
            "replica: {} rays in {:.1} ms ({:.2} Mrays/s, 1 thread), {hits} hits",
            dirs.len(),
            dt * 1e3,
            dirs.len() as f64 / dt / 1e6
        );
        assert!(hits > dirs.len() / 2);
        for &d in dirs.iter().take(30) {
            let want = brute_ray(&m, centre, d, 100.0);
            assert_eq!(want, bvh.raycast(centre, d, 100.0).map(|h| h.t));
        }
    }
}

#[cfg(test)]
mod bench {
    use super::*;
    use crate::datasets::replica_poses;
    use std::path::PathBuf;

    /// `cargo test -p occlude-sim --lib bvh::bench -- --ignored --nocapture`
    #[test]
    #[ignore]
    fn camera_rays_replica() {
        let d = PathBuf::from(concat!(env!("CARGO_MANIFEST_DIR"), "/../../../shared/data/replica-office0"));
        if !d.is_dir() {
            println!("skipping: ../shared/data missing");
            return;
        }
        let m = TriMesh::load(&d.join("office0_mesh.ply")).expect("mesh");
        let (k, poses) = replica_poses(&d).expect("poses");
        let bvh = Bvh::build(&m);
        let t0 = std::time::Instant::now();
        let mut n = 0usize;
        let mut hits = 0usize;
        for pose in poses.iter().step_by(400) {
            for v in 0..k.height {
                for u in 0..k.width {
                    let dir = pose.rotation * k.unproject(u as f32, v as f32);
                    n += 1;
                    hits += bvh.raycast(pose.translation, dir, 20.0).is_some() as usize;
                }
            }
        }
        let dt = t0.elapsed().as_secs_f64();
        println!("{n} camera rays, {hits} hits, {:.2} Mrays/s on 1 thread", n as f64 / dt / 1e6);
    }
}

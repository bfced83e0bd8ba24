//! Plane anchors (floors, table tops, walls) from the mesh: a vote over (normal
//! direction, offset) bins on vertices with TSDF normals, least-squares refinement on
//! the inliers of each peak, then connected regions on a grid in the plane so that two
//! table tops at the same height become two anchors. Extents are convex polygons.

use crate::mesh::Mesh;
use glam::{Vec2, Vec3};
use rustc_hash::{FxHashMap, FxHashSet};

/// Orientation class of a plane relative to `up`.
#[derive(Copy, Clone, Debug, PartialEq, Eq, serde::Serialize)]
pub enum PlaneKind {
    /// Normal along +up (floors, table tops, seats).
    HorizontalUp,
    /// Normal along −up (ceilings, undersides).
    HorizontalDown,
    /// Normal perpendicular to up (walls, cabinet fronts).
    Vertical,
}

/// One detected plane.
#[derive(Clone, Debug, PartialEq)]
pub struct Plane {
    /// Orientation class.
    pub kind: PlaneKind,
    /// Unit normal, pointing into free space.
    pub normal: Vec3,
    /// Offset: points on the plane satisfy `normal · p = offset` (metres).
    pub offset_m: f32,
    /// Mean of the inlier vertices.
    pub centroid: Vec3,
    /// Area covered by the region's grid cells, m².
    pub area_m2: f32,
    /// Convex extent polygon on the plane, counter-clockwise seen from free space.
    pub polygon: Vec<Vec3>,
    /// Mesh vertices supporting the plane.
    pub inliers: usize,
}

/// Plane detection parameters.
#[derive(Copy, Clone, Debug, PartialEq)]
pub struct PlaneConfig {
    /// World up (gravity opposite), normalised here. Default +y.
    pub up: Vec3,
    /// Largest angle between a vertex normal and the plane class, degrees. Default 10.
    pub normal_tolerance_deg: f32,
    /// Largest distance of an inlier from the plane, metres. Default 0.02.
    pub distance_tolerance_m: f32,
    /// Regions smaller than this are dropped, m². Default 0.05.
    pub min_area_m2: f32,
    /// Grid cell for region growing and area, metres. Default 0.05.
    pub cell_m: f32,
}

impl Default for PlaneConfig {
    fn default() -> Self {
        PlaneConfig {
            up: Vec3::Y,
            normal_tolerance_deg: 10.0,
            distance_tolerance_m: 0.02,
            min_area_m2: 0.05,
            cell_m: 0.05,
        }
    }
}

/// Horizontal and vertical planes of a mesh (normals pointing into free space, as the
/// mesher writes them), largest first. An empty or degenerate mesh gives no planes;
/// a non-finite or zero `up` or a non-positive tolerance gives none either.
pub fn detect_planes(mesh: &Mesh, config: &PlaneConfig) -> Vec<Plane> {
    let Some(up) = config.up.try_normalize() else { return Vec::new() };
    let c = config;
    if !(c.normal_tolerance_deg > 0.0 && c.distance_tolerance_m > 0.0 && c.cell_m > 0.0 && c.min_area_m2 >= 0.0) {
        return Vec::new();
    }
    let cos_tol = c.normal_tolerance_deg.to_radians().cos();
    let sin_tol = c.normal_tolerance_deg.to_radians().sin();
    // An orthonormal frame (e1, e2, up) for azimuths of vertical normals.
    let e1 = up.any_orthonormal_vector();
    let e2 = up.cross(e1);
    let bin = c.distance_tolerance_m;
    // Votes: (class, azimuth bin, offset bin) -> count.
    const AZ_BINS: i32 = 90;
    let mut votes: FxHashMap<(u8, i32, i32), u32> = FxHashMap::default();
    let mut candidates = Vec::new();
    for (p, n) in mesh.positions.iter().zip(&mesh.normals) {
        if !(p.is_finite() && n.is_finite()) {
            continue;
        }
        let h = n.dot(up);
        let key = if h >= cos_tol {
            (0u8, 0, (p.dot(up) / bin).round() as i32)
        } else if h <= -cos_tol {
            (1u8, 0, (-p.dot(up) / bin).round() as i32)
        } else if h.abs() <= sin_tol {
            let az = n.dot(e2).atan2(n.dot(e1));
            let a = ((az / std::f32::consts::TAU * AZ_BINS as f32).round() as i32).rem_euclid(AZ_BINS);
            let nh = (n - up * h).normalize_or_zero();
            (2u8, a, (p.dot(nh) / bin).round() as i32)
        } else {
            continue;
        };
        *votes.entry(key).or_default() += 1;
        candidates.push((*p, *n));
    }
    // Peaks, strongest first (ties broken by key for determinism).
    let mut peaks: Vec<((u8, i32, i32), u32)> = votes.iter().map(|(k, v)| (*k, *v)).collect();
    peaks.sort_by(|a, b| b.1.cmp(&a.1).then(a.0.cmp(&b.0)));
    let min_votes = ((c.min_area_m2 / (c.cell_m * c.cell_m)).ceil() as u32).max(8);
    let mut used = vec![false; candidates.len()];
    let mut planes = Vec::new();
    for ((class, a, o), count) in peaks {
        if count < min_votes {
            break;
        }
        let normal0 = match class {
            0 => up,
            1 => -up,
            _ => {
                let az = a as f32 / AZ_BINS as f32 * std::f32::consts::TAU;
                e1 * az.cos() + e2 * az.sin()
            }
        };
        let offset0 = o as f32 * bin;
        // Inliers of the peak, refined twice: normal = mean of inlier normals (the TSDF
        // gradients are smooth on flat parts), offset = mean of n · p.
        let (mut normal, mut offset) = (normal0, offset0);
        let mut idx = Vec::new();
        for _ in 0..3 {
            idx.clear();
            let (mut nsum, mut dsum) = (Vec3::ZERO, 0.0f64);
            for (i, (p, n)) in candidates.iter().enumerate() {
                if !used[i] && n.dot(normal) >= cos_tol && (p.dot(normal) - offset).abs() <= c.distance_tolerance_m {
                    idx.push(i);
                    nsum += *n;
                }
            }
            let Some(nn) = nsum.try_normalize() else { break };
            normal = nn;
            for &i in &idx {
                dsum += candidates[i].0.dot(normal) as f64;
            }
            offset = (dsum / idx.len().max(1) as f64) as f32;
        }
        if (idx.len() as u32) < min_votes {
            continue;
        }
        // Regions: 8-connected grid cells in the plane's own 2-D frame.
        let u = normal.any_orthonormal_vector();
        let v = normal.cross(u);
        let cell_of = |p: Vec3| ((p.dot(u) / c.cell_m).floor() as i32, (p.dot(v) / c.cell_m).floor() as i32);
        let mut cells: FxHashMap<(i32, i32), Vec<usize>> = FxHashMap::default();
        for &i in &idx {
            cells.entry(cell_of(candidates[i].0)).or_default().push(i);
        }
        let mut keys: Vec<(i32, i32)> = cells.keys().copied().collect();
        keys.sort_unstable();
        let mut seen: FxHashSet<(i32, i32)> = FxHashSet::default();
        for start in keys {
            if !seen.insert(start) {
                continue;
            }
            let mut stack = vec![start];
            let mut region = Vec::new();
            while let Some(k) = stack.pop() {
                region.push(k);
                for dx in -1..=1 {
                    for dy in -1..=1 {
                        let nk = (k.0 + dx, k.1 + dy);
                        if cells.contains_key(&nk) && seen.insert(nk) {
                            stack.push(nk);
                        }
                    }
                }
            }
            let area = region.len() as f32 * c.cell_m * c.cell_m;
            if area < c.min_area_m2 {
                continue;
            }
            let members: Vec<usize> = region.iter().flat_map(|k| cells[k].iter().copied()).collect();
            for &i in &members {
                used[i] = true;
            }
            // Per-region offset: a region's own height, not the peak's average.
            let off = members.iter().map(|&i| candidates[i].0.dot(normal) as f64).sum::<f64>() / members.len() as f64;
            let off = off as f32;
            let centroid = members.iter().map(|&i| candidates[i].0).sum::<Vec3>() / members.len() as f32;
            let pts: Vec<Vec2> =
                members.iter().map(|&i| Vec2::new(candidates[i].0.dot(u), candidates[i].0.dot(v))).collect();
            let polygon = convex_hull(pts).into_iter().map(|q| u * q.x + v * q.y + normal * off).collect();
            let kind = match class {
                0 => PlaneKind::HorizontalUp,
                1 => PlaneKind::HorizontalDown,
                _ => PlaneKind::Vertical,
            };
            planes.push(Plane {
                kind,
                normal,
                offset_m: off,
                centroid,
                area_m2: area,
                polygon,
                inliers: members.len(),
            });
        }
    }
    planes.sort_by(|a, b| b.area_m2.total_cmp(&a.area_m2).then(a.offset_m.total_cmp(&b.offset_m)));
    planes
}

/// Convex hull, counter-clockwise (monotone chain); (u, v, n) is right-handed, so this
/// is counter-clockwise seen from the normal's side.
fn convex_hull(mut pts: Vec<Vec2>) -> Vec<Vec2> {
    pts.sort_by(|a, b| a.x.total_cmp(&b.x).then(a.y.total_cmp(&b.y)));
    pts.dedup();
    if pts.len() < 3 {
        return pts;
    }
    let cross = |o: Vec2, a: Vec2, b: Vec2| (a - o).perp_dot(b - o);
    let mut hull: Vec<Vec2> = Vec::with_capacity(2 * pts.len());
    for pass in 0..2 {
        let start = hull.len();
        let iter: Box<dyn Iterator<Item = &Vec2>> =
            if pass == 0 { Box::new(pts.iter()) } else { Box::new(pts.iter().rev()) };
        for &p in iter {
            while hull.len() >= start + 2 && cross(hull[hull.len() - 2], hull[hull.len() - 1], p) <= 0.0 {
                hull.pop();
            }
            hull.push(p);
        }
        hull.pop();
    }
    hull
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn degenerate_input_gives_no_planes_and_hull_is_convex() {
        assert!(detect_planes(&Mesh::default(), &PlaneConfig::default()).is_empty());
        let mesh = Mesh {
            positions: vec![Vec3::ZERO; 3],
            normals: vec![Vec3::Y; 3],
            indices: vec![0, 1, 2],
            colours: Vec::new(),
        };
        assert!(detect_planes(&mesh, &PlaneConfig { up: Vec3::ZERO, ..Default::default() }).is_empty());
        assert!(detect_planes(&mesh, &PlaneConfig { up: Vec3::NAN, ..Default::default() }).is_empty());
        assert!(detect_planes(&mesh, &PlaneConfig { cell_m: 0.0, ..Default::default() }).is_empty());
        let sq = [Vec2::ZERO, Vec2::X, Vec2::ONE, Vec2::Y, Vec2::splat(0.5), Vec2::X];
        let hull = convex_hull(sq.to_vec());
        assert_eq!(hull, vec![Vec2::ZERO, Vec2::X, Vec2::ONE, Vec2::Y]);
    }
}

//! Point clouds (the ray sensor): (brick, point) pairs grouped by brick, each brick
//! owned by one task that applies its rays in ascending point order.

use super::{fast_floor, observation_weight, split_bricks, IntegrateStats, Integrator};
use crate::config::FusionConfig;
use crate::error::{Error, Result};
use crate::keys::{BrickKey, BRICK_SIDE};
use crate::map::TsdfMap;
use crate::types::PointCloud;
use crate::voxel;
use glam::{IVec3, Vec3};
use rayon::prelude::*;
use rustc_hash::FxHashMap;
use std::time::Instant;

impl Integrator {
    /// Fuse a point cloud along rays from its sensor origin (the thesis's ray sensor).
    /// Voxels the ray passes through within the truncation band of its hit point get a
    /// ray-distance TSDF. Points are grouped by brick and each brick is owned by one task,
    /// so updates are race-free and deterministic.
    pub fn integrate_points(&mut self, map: &mut TsdfMap, cloud: &PointCloud) -> Result<IntegrateStats> {
        let cfg = self.config;
        let vs = map.voxel_size_m();
        let trunc = cfg.truncation_m(map.config());
        let o = cloud.origin;
        let t0 = Instant::now();
        let valid = cloud_brick_pairs(map.config(), &cfg, cloud, &mut self.pairs)?;
        group_by_brick(&mut self.pairs, &mut self.grouping);
        let mut allocated = 0;
        let mut groups: Vec<(u32, usize, usize)> = Vec::new();
        let mut start = 0;
        while start < self.pairs.len() {
            let key = self.pairs[start].0;
            let mut end = start;
            while end < self.pairs.len() && self.pairs[end].0 == key {
                end += 1;
            }
            let (slot, new) = map.allocate(key);
            allocated += new as usize;
            groups.push((slot, start, end));
            start = end;
        }
        let allocate_ms = t0.elapsed().as_secs_f64() * 1e3;
        let t1 = Instant::now();
        // Hand each grouped brick its own mutable slice: split the pool into bricks and
        // pick the visited ones in slot order.
        groups.sort_unstable_by_key(|g| g.0);
        let pairs = &self.pairs;
        let points = &cloud.points;
        let slots: Vec<u32> = groups.iter().map(|g| g.0).collect();
        let bricks: Vec<(&mut [u32], BrickKey, usize, usize)> = split_bricks(map.voxels_mut(), &slots)
            .into_iter()
            .zip(&groups)
            .map(|(vox, &(_, s, e))| (vox, pairs[s].0, s, e))
            .collect();
        let changed: Vec<(BrickKey, bool)> = bricks
            .into_par_iter()
            .map(|(vox, key, s, e)| {
                let mut changed = false;
                for &(_, pi) in &pairs[s..e] {
                    changed |= integrate_ray_in_brick(vox, key, vs, trunc, o, points[pi as usize], &cfg);
                }
                (key, changed)
            })
            .collect();
        let mut bricks_changed = 0;
        for (key, c) in changed {
            if c {
                bricks_changed += 1;
                map.mark_changed(key);
            }
        }
        Ok(IntegrateStats {
            valid,
            invalid: cloud.points.len() - valid,
            bricks_allocated: allocated,
            bricks_visited: groups.len(),
            bricks_changed,
            allocate_ms,
            integrate_ms: t1.elapsed().as_secs_f64() * 1e3,
        })
    }
}

/// Scratch of [`group_by_brick`].
#[derive(Debug, Default)]
pub(super) struct Grouping {
    ids: FxHashMap<u64, u32>,
    /// Distinct bricks in order of first appearance, with their pair counts.
    bricks: Vec<(BrickKey, u32)>,
    order: Vec<u32>,
    next: Vec<u32>,
    group: Vec<u32>,
    out: Vec<(BrickKey, u32)>,
}

/// Reorder (brick, point) pairs listed in ascending point order into ascending brick
/// order, points ascending within a brick: exactly what sorting them gives, for one hash
/// lookup per pair and a sort of the distinct bricks only (a counting sort).
fn group_by_brick(pairs: &mut Vec<(BrickKey, u32)>, g: &mut Grouping) {
    g.ids.clear();
    g.bricks.clear();
    g.group.clear();
    for &(key, _) in pairs.iter() {
        let next = g.bricks.len() as u32;
        let id = *g.ids.entry(key.packed()).or_insert(next);
        if id == next {
            g.bricks.push((key, 0));
        }
        g.bricks[id as usize].1 += 1;
        g.group.push(id);
    }
    g.order.clear();
    g.order.extend(0..g.bricks.len() as u32);
    let bricks = &g.bricks;
    g.order.sort_unstable_by_key(|&i| bricks[i as usize].0);
    g.next.clear();
    g.next.resize(bricks.len(), 0);
    let mut at = 0;
    for &i in &g.order {
        g.next[i as usize] = at;
        at += bricks[i as usize].1;
    }
    g.out.clear();
    g.out.resize(pairs.len(), (BrickKey(IVec3::ZERO), 0));
    for (&pair, &id) in pairs.iter().zip(&g.group) {
        let slot = &mut g.next[id as usize];
        g.out[*slot as usize] = pair;
        *slot += 1;
    }
    std::mem::swap(pairs, &mut g.out);
}

/// Update the voxels of one brick that the ray from `o` to `hit` passes through within
/// the truncation band around `hit`.
fn integrate_ray_in_brick(
    vox: &mut [u32],
    key: BrickKey,
    vs: f32,
    trunc: f32,
    o: Vec3,
    hit: Vec3,
    cfg: &FusionConfig,
) -> bool {
    let r = (hit - o).length();
    let dir = (hit - o) / r;
    let a = o + dir * (r - trunc).max(0.0);
    let b = o + dir * (r + trunc);
    let base = key.origin_voxel().0;
    let w = observation_weight(r, cfg.weighting);
    let inv_trunc = 1.0 / trunc;
    let mut changed = false;
    let mut entered = false;
    traverse_cells(a / vs + 0.5, b / vs + 0.5, |c| {
        let l = c - base;
        if l.min_element() < 0 || l.max_element() >= BRICK_SIDE {
            // Cells run monotonically along each axis, so a ray that has left the brick
            // never comes back: stop there.
            return !entered;
        }
        entered = true;
        let centre = c.as_vec3() * vs;
        let sdf = r - (centre - o).dot(dir);
        let i = crate::keys::brick_local_index(l.x as usize, l.y as usize, l.z as usize);
        let new = voxel::fuse(vox[i], (sdf * inv_trunc).clamp(-1.0, 1.0), w, cfg.max_weight);
        changed |= new != vox[i];
        vox[i] = new;
        true
    });
    changed
}

/// Visit every unit cell of the integer grid that the segment `a → b` (grid units)
/// crosses, in order (Amanatides–Woo).
pub fn traverse_grid(a: Vec3, b: Vec3, mut f: impl FnMut(IVec3)) {
    walk_cells(a.floor().as_ivec3(), b.floor().as_ivec3(), a, b, |c| {
        f(c);
        true
    });
}

/// [`traverse_grid`] for finite points inside the map extent (floor without libm calls,
/// exact there), stopping early where `f` returns false.
fn traverse_cells(a: Vec3, b: Vec3, f: impl FnMut(IVec3) -> bool) {
    let floor = |p: Vec3| IVec3::new(fast_floor(p.x), fast_floor(p.y), fast_floor(p.z));
    walk_cells(floor(a), floor(b), a, b, f);
}

/// The traversal from cell `start` (holding `a`) to cell `end` (holding `b`).
#[inline(always)]
fn walk_cells(start: IVec3, end: IVec3, a: Vec3, b: Vec3, mut f: impl FnMut(IVec3) -> bool) {
    let mut cell = start;
    let d = b - a;
    let step = IVec3::new(d.x.signum() as i32, d.y.signum() as i32, d.z.signum() as i32);
    let next_boundary = |a: f32, c: i32, s: i32| if s > 0 { (c + 1) as f32 - a } else { a - c as f32 };
    let inv = |x: f32| if x != 0.0 { 1.0 / x.abs() } else { f32::INFINITY };
    let t_delta = Vec3::new(inv(d.x), inv(d.y), inv(d.z));
    let mut t_max = Vec3::new(
        next_boundary(a.x, cell.x, step.x) * t_delta.x,
        next_boundary(a.y, cell.y, step.y) * t_delta.y,
        next_boundary(a.z, cell.z, step.z) * t_delta.z,
    );
    let max_steps = (end - cell).abs().element_sum() + 1;
    for _ in 0..=max_steps {
        if !f(cell) || cell == end {
            break;
        }
        if t_max.x < t_max.y && t_max.x < t_max.z {
            cell.x += step.x;
            t_max.x += t_delta.x;
        } else if t_max.y < t_max.z {
            cell.y += step.y;
            t_max.y += t_delta.y;
        } else {
            cell.z += step.z;
            t_max.z += t_delta.z;
        }
    }
}

/// Validate a point cloud and list, for each point in range, the bricks its ray crosses
/// within the truncation band around the hit, as (brick, point index) pairs — the
/// grouping that makes ray integration race-free on the CPU and the GPU alike. Returns
/// the number of points in range; none is an error and nothing was touched.
pub fn cloud_brick_pairs(
    map: &crate::config::MapConfig,
    cfg: &FusionConfig,
    cloud: &PointCloud,
    pairs: &mut Vec<(BrickKey, u32)>,
) -> Result<usize> {
    cloud.validate()?;
    check_cloud_extent(map, cfg, cloud)?;
    let vs = map.voxel_size_m;
    let trunc = cfg.truncation_m(map);
    let o = cloud.origin;
    pairs.clear();
    let mut valid = 0;
    for (i, p) in cloud.points.iter().enumerate() {
        let r = (*p - o).length();
        if !(r >= cfg.min_depth_m && r <= cfg.max_depth_m) {
            continue;
        }
        valid += 1;
        let dir = (*p - o) / r;
        let a = o + dir * (r - trunc).max(0.0);
        let b = o + dir * (r + trunc);
        // Brick grid coordinates: voxel centres at integers, bricks of 8 voxels.
        let to_grid = |x: Vec3| (x / vs + 0.5) / BRICK_SIDE as f32;
        let mut last = None;
        traverse_cells(to_grid(a), to_grid(b), |c| {
            let key = BrickKey(c);
            if last != Some(key) {
                pairs.push((key, i as u32));
                last = Some(key);
            }
            true
        });
    }
    if valid == 0 {
        return Err(Error::NoValidDepth { pixels: cloud.points.len() });
    }
    Ok(valid)
}

/// Reject a point cloud whose origin or points (plus the truncation band) lie past the
/// map's addressable extent (see [`MapConfig::extent_m`]).
pub fn check_cloud_extent(map: &crate::config::MapConfig, cfg: &FusionConfig, cloud: &PointCloud) -> Result<()> {
    let reach = cfg.truncation_m(map) + map.brick_size_m();
    match std::iter::once(&cloud.origin).chain(&cloud.points).find(|p| !map.within_extent(**p, reach)) {
        None => Ok(()),
        Some(p) => Err(crate::error::Error::InvalidPointCloud(format!(
            "point {p} m lies outside the map extent of ±{} m",
            map.extent_m()
        ))),
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn grouping_by_brick_equals_sorting() {
        let mut state = 7u64;
        let mut pairs = Vec::new();
        for point in 0..3000u32 {
            state = state.wrapping_mul(6_364_136_223_846_793_005).wrapping_add(1_442_695_040_888_963_407);
            let c =
                IVec3::new((state >> 33) as i32 % 9 - 4, (state >> 45) as i32 % 5 - 2, (state >> 55) as i32 % 3 - 1);
            for k in 0..1 + (state >> 20) as i32 % 3 {
                pairs.push((BrickKey(c + IVec3::new(k, 0, 0)), point));
            }
        }
        let mut sorted = pairs.clone();
        sorted.sort_unstable();
        let mut g = Grouping::default();
        group_by_brick(&mut pairs, &mut g);
        assert_eq!(pairs, sorted);
        let mut twice = sorted.clone();
        group_by_brick(&mut twice, &mut g);
        assert_eq!(twice, sorted, "scratch reused");
    }

    #[test]
    fn traversal_is_connected_and_ends() {
        let mut cells = Vec::new();
        traverse_grid(Vec3::new(0.5, 0.5, 0.5), Vec3::new(3.7, -2.2, 1.1), |c| cells.push(c));
        assert_eq!(cells.first(), Some(&IVec3::new(0, 0, 0)));
        assert_eq!(cells.last(), Some(&IVec3::new(3, -3, 1)));
        for w in cells.windows(2) {
            assert_eq!((w[1] - w[0]).abs().element_sum(), 1, "face-connected steps");
        }
    }
}

//! CPU TSDF fusion (rayon over bricks): allocation of the truncation band from subsampled
//! depth, projective integration of depth frames, ray integration of point clouds, and
//! optional space carving. Every voxel is written by exactly one task, so the result is
//! identical for any thread count.

use crate::config::{FusionConfig, Weighting};
use crate::error::{Error, Result};
use crate::keys::{BrickKey, BRICK_SIDE, BRICK_VOXELS};
use crate::map::TsdfMap;
use crate::types::{DepthData, DepthFrame, PointCloud};
use crate::voxel;
use glam::{IVec3, Mat3, Vec3};
use rayon::prelude::*;
use rustc_hash::FxHashSet;
use std::time::Instant;

/// What one integration call did.
#[derive(Copy, Clone, Debug, Default, PartialEq, serde::Serialize)]
pub struct IntegrateStats {
    /// Pixels (or points) used.
    pub valid: usize,
    /// Pixels (or points) skipped: 0, NaN, or outside [min_depth_m, max_depth_m].
    pub invalid: usize,
    /// Bricks newly allocated.
    pub bricks_allocated: usize,
    /// Bricks visited by the integration kernel.
    pub bricks_visited: usize,
    /// Bricks whose voxels changed.
    pub bricks_changed: usize,
    /// Time finding and allocating bricks, ms.
    pub allocate_ms: f64,
    /// Time in the integration kernel, ms.
    pub integrate_ms: f64,
}

/// Reusable fusion state: config plus caller-owned scratch, so steady-state frames do
/// not allocate.
#[derive(Debug)]
pub struct Integrator {
    config: FusionConfig,
    depth_m: Vec<f32>,
    row_keys: Vec<Vec<BrickKey>>,
    band: FxHashSet<BrickKey>,
    sorted: Vec<BrickKey>,
    visit: Vec<bool>,
    changed: Vec<bool>,
    pairs: Vec<(BrickKey, u32)>,
}

/// Camera constants for the projective kernel.
#[derive(Copy, Clone, Debug)]
struct Projection {
    rot: Mat3,
    trans: Vec3,
    fx: f32,
    fy: f32,
    cx: f32,
    cy: f32,
    width: usize,
    height: usize,
}

impl Integrator {
    /// Build with a validated config.
    pub fn new(config: FusionConfig) -> Result<Self> {
        config.validate()?;
        Ok(Integrator {
            config,
            depth_m: Vec::new(),
            row_keys: Vec::new(),
            band: FxHashSet::default(),
            sorted: Vec::new(),
            visit: Vec::new(),
            changed: Vec::new(),
            pairs: Vec::new(),
        })
    }

    /// The fusion config.
    pub fn config(&self) -> &FusionConfig {
        &self.config
    }

    /// Validate a depth frame, mask its depth and allocate its truncation band (plus, with
    /// carving, the existing bricks along free-space rays) without integrating anything.
    /// Afterwards [`Integrator::visited_keys`] lists the bricks the kernel would visit and
    /// [`Integrator::masked_depth_m`] holds the masked depth image; a GPU backend uploads
    /// both and runs the same kernel there. The returned stats have `integrate_ms` and
    /// `bricks_changed` zero. On error the map is unchanged.
    pub fn allocate_depth(&mut self, map: &mut TsdfMap, frame: &DepthFrame) -> Result<IntegrateStats> {
        let t0 = Instant::now();
        frame.validate()?;
        let cfg = self.config;
        let k = frame.intrinsics;
        let (w, h) = (k.width as usize, k.height as usize);
        // Convert to metres once, masking invalid samples with 0 (NaN fails both tests).
        let (lo, hi) = (cfg.min_depth_m, cfg.max_depth_m);
        let keep = |d: f32| if d >= lo && d <= hi { d } else { 0.0 };
        self.depth_m.clear();
        match &frame.depth {
            DepthData::U16 { data, scale_m } => self.depth_m.extend(data.iter().map(|&v| keep(v as f32 * scale_m))),
            DepthData::F32(data) => self.depth_m.extend(data.iter().map(|&d| keep(d))),
        }
        let valid = self.depth_m.iter().filter(|&&d| d > 0.0).count();
        if valid == 0 {
            return Err(Error::NoValidDepth { pixels: w * h });
        }
        let vs = map.voxel_size_m();
        let trunc = cfg.truncation_m(map.config());
        let pose = frame.world_from_camera;
        let stride = cfg.allocation_stride_px as usize;
        let carve = cfg.carve_weight > 0.0;
        // Band walk over subsampled pixels, rows split into chunks with reused buffers.
        let chunks = (rayon::current_num_threads() * 4).max(1);
        self.row_keys.resize_with(chunks, Vec::new);
        let rows: Vec<usize> = (0..h).step_by(stride).collect();
        let per = rows.len().div_ceil(chunks).max(1);
        let depth = &self.depth_m;
        let band_step = 0.5 * map.config().brick_size_m();
        let inv_vs = 1.0 / vs;
        self.row_keys.par_iter_mut().enumerate().for_each(|(ci, out)| {
            out.clear();
            // A small direct-mapped cache of recent keys drops most duplicates (nearby
            // pixels hit the same bricks) before they reach the shared set.
            let mut recent = [u64::MAX; 64];
            let mut push = |key: BrickKey, out: &mut Vec<BrickKey>| {
                let packed = key.packed();
                let slot = &mut recent[(packed.wrapping_mul(0x9e37_79b9_7f4a_7c15) >> 58) as usize];
                if *slot != packed {
                    *slot = packed;
                    out.push(key);
                }
            };
            for &v in rows.iter().skip(ci * per).take(per) {
                for u in (0..w).step_by(stride) {
                    let d = depth[v * w + u];
                    if d <= 0.0 {
                        continue;
                    }
                    let ray_w = pose.rotation * k.unproject(u as f32, v as f32);
                    let z0 = (d - trunc).max(cfg.min_depth_m);
                    let z1 = d + trunc;
                    let n = ((z1 - z0) / band_step).ceil().max(1.0) as usize;
                    for i in 0..=n {
                        let z = z0 + (z1 - z0) * (i as f32 / n as f32);
                        let p = pose.translation + ray_w * z;
                        push(brick_of_point(p, inv_vs), out);
                    }
                }
            }
        });
        self.band.clear();
        for keys in &self.row_keys {
            self.band.extend(keys.iter().copied());
        }
        let band_len = self.band.len();
        self.sorted.clear();
        self.sorted.extend(self.band.iter().copied());
        if carve {
            // Existing bricks along the free-space part of coarser rays: visited, never allocated.
            let cstride = stride * 2;
            for v in (0..h).step_by(cstride) {
                for u in (0..w).step_by(cstride) {
                    let d = depth[v * w + u];
                    if d <= 0.0 {
                        continue;
                    }
                    let ray_w = pose.rotation * k.unproject(u as f32, v as f32);
                    let z1 = d - trunc;
                    let mut z = cfg.min_depth_m;
                    while z < z1 {
                        let key = brick_of_point(pose.translation + ray_w * z, inv_vs);
                        if map.slot(key).is_some() && self.band.insert(key) {
                            self.sorted.push(key);
                        }
                        z += band_step;
                    }
                }
            }
        }
        // Sorted allocation order makes slot assignment independent of thread count.
        self.sorted[..band_len].sort_unstable();
        let mut allocated = 0;
        self.visit.clear();
        for &key in &self.sorted {
            let (slot, new) = map.allocate(key);
            allocated += new as usize;
            if self.visit.len() <= slot as usize {
                self.visit.resize(map.pool.capacity(), false);
            }
            self.visit[slot as usize] = true;
        }
        self.visit.resize(map.pool.capacity(), false);
        let allocate_ms = t0.elapsed().as_secs_f64() * 1e3;
        Ok(IntegrateStats {
            valid,
            invalid: w * h - valid,
            bricks_allocated: allocated,
            bricks_visited: self.sorted.len(),
            bricks_changed: 0,
            allocate_ms,
            integrate_ms: 0.0,
        })
    }

    /// Bricks visited by the last [`Integrator::allocate_depth`] (or `integrate_depth`)
    /// call: the sorted truncation band, then carving-only bricks.
    pub fn visited_keys(&self) -> &[BrickKey] {
        &self.sorted
    }

    /// The last depth frame in metres after masking (0 = invalid or out of range).
    pub fn masked_depth_m(&self) -> &[f32] {
        &self.depth_m
    }

    /// Fuse one depth frame. Input is validated first; on error the map is unchanged.
    pub fn integrate_depth(&mut self, map: &mut TsdfMap, frame: &DepthFrame) -> Result<IntegrateStats> {
        let IntegrateStats { valid, bricks_allocated: allocated, allocate_ms, .. } = self.allocate_depth(map, frame)?;
        let cfg = self.config;
        let k = frame.intrinsics;
        let (w, h) = (k.width as usize, k.height as usize);
        let vs = map.voxel_size_m();
        let trunc = cfg.truncation_m(map.config());
        let pose = frame.world_from_camera;

        let t1 = Instant::now();
        let cam = pose.inverse();
        let proj = Projection {
            rot: cam.rotation,
            trans: cam.translation,
            fx: k.fx,
            fy: k.fy,
            cx: k.cx,
            cy: k.cy,
            width: w,
            height: h,
        };
        self.changed.clear();
        self.changed.resize(map.pool.capacity(), false);
        let keys = &map.pool.keys;
        let visit = &self.visit;
        let depth = &self.depth_m;
        map.pool.voxels.par_chunks_mut(BRICK_VOXELS).zip(self.changed.par_iter_mut()).enumerate().for_each(
            |(slot, (vox, changed))| {
                if visit[slot] {
                    *changed = integrate_brick(vox, keys[slot], vs, trunc, &proj, depth, &cfg);
                }
            },
        );
        let mut bricks_changed = 0;
        for (slot, &c) in self.changed.iter().enumerate() {
            if c {
                bricks_changed += 1;
                let key = map.pool.keys[slot];
                map.mark_changed(key);
            }
        }
        Ok(IntegrateStats {
            valid,
            invalid: w * h - valid,
            bricks_allocated: allocated,
            bricks_visited: self.sorted.len(),
            bricks_changed,
            allocate_ms,
            integrate_ms: t1.elapsed().as_secs_f64() * 1e3,
        })
    }

    /// Fuse a point cloud along rays from its sensor origin (the thesis's ray sensor).
    /// Voxels the ray passes through within the truncation band of its hit point get a
    /// ray-distance TSDF. Points are grouped by brick and each brick is owned by one task,
    /// so updates are race-free and deterministic.
    pub fn integrate_points(&mut self, map: &mut TsdfMap, cloud: &PointCloud) -> Result<IntegrateStats> {
        cloud.validate()?;
        let cfg = self.config;
        let vs = map.voxel_size_m();
        let trunc = cfg.truncation_m(map.config());
        let o = cloud.origin;
        let t0 = Instant::now();
        self.pairs.clear();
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
            traverse_grid(to_grid(a), to_grid(b), |c| {
                let key = BrickKey(c);
                if last != Some(key) {
                    self.pairs.push((key, i as u32));
                    last = Some(key);
                }
            });
        }
        if valid == 0 {
            return Err(Error::NoValidDepth { pixels: cloud.points.len() });
        }
        self.pairs.sort_unstable();
        let mut allocated = 0;
        self.visit.clear();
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
        let mut bricks: Vec<(&mut [u32], BrickKey, usize, usize)> = Vec::with_capacity(groups.len());
        {
            let mut it = map.pool.voxels.chunks_mut(BRICK_VOXELS).enumerate();
            for &(slot, s, e) in &groups {
                for (i, chunk) in it.by_ref() {
                    if i == slot as usize {
                        bricks.push((chunk, pairs[s].0, s, e));
                        break;
                    }
                }
            }
        }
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

/// Floor without a libm call (baseline x86-64 has no SSE4.1 `roundss`).
#[inline(always)]
fn fast_floor(x: f32) -> i32 {
    let i = x as i32;
    i - (x < i as f32) as i32
}

/// Brick holding the voxel nearest to a world point (voxel centres at integer multiples
/// of the voxel size, so the voxel grid is offset by half a voxel).
#[inline]
fn brick_of_point(p: Vec3, inv_voxel: f32) -> BrickKey {
    let q = (p * inv_voxel + 0.5) * (1.0 / BRICK_SIDE as f32);
    BrickKey(IVec3::new(fast_floor(q.x), fast_floor(q.y), fast_floor(q.z)))
}

#[inline]
fn observation_weight(z: f32, weighting: Weighting) -> f32 {
    match weighting {
        Weighting::Constant => 1.0,
        Weighting::InverseDepthSquared => (1.0 / (z * z)).clamp(0.05, 4.0),
    }
}

/// Projective update of one brick. The camera-space position is stepped incrementally
/// (one rotation column per voxel) rather than transformed per voxel.
fn integrate_brick(
    vox: &mut [u32],
    key: BrickKey,
    vs: f32,
    trunc: f32,
    p: &Projection,
    depth: &[f32],
    cfg: &FusionConfig,
) -> bool {
    let origin = key.origin_voxel().0.as_vec3() * vs;
    let pc0 = p.rot * origin + p.trans;
    let (ax, ay, az) = (p.rot.x_axis * vs, p.rot.y_axis * vs, p.rot.z_axis * vs);
    // Cull bricks entirely behind the camera or outside the image.
    let mut umin = f32::MAX;
    let mut umax = f32::MIN;
    let mut vmin = f32::MAX;
    let mut vmax = f32::MIN;
    let mut any_front = false;
    for c in 0..8 {
        let q = pc0
            + ax * if c & 1 != 0 { 7.5 } else { -0.5 }
            + ay * if c & 2 != 0 { 7.5 } else { -0.5 }
            + az * if c & 4 != 0 { 7.5 } else { -0.5 };
        if q.z > cfg.min_depth_m {
            any_front = true;
            let u = p.fx * q.x / q.z + p.cx;
            let v = p.fy * q.y / q.z + p.cy;
            umin = umin.min(u);
            umax = umax.max(u);
            vmin = vmin.min(v);
            vmax = vmax.max(v);
        } else {
            // A corner behind the camera: projected bounds are unbounded.
            umin = f32::MIN;
            umax = f32::MAX;
            vmin = f32::MIN;
            vmax = f32::MAX;
        }
    }
    if !any_front || umax < -0.5 || vmax < -0.5 || umin > p.width as f32 - 0.5 || vmin > p.height as f32 - 0.5 {
        return false;
    }
    let inv_trunc = 1.0 / trunc;
    let carve = cfg.carve_weight > 0.0;
    let (wmax, hmax) = (p.width as f32 - 0.5, p.height as f32 - 0.5);
    // Homogeneous pixel coordinates (u·z, v·z, z) are linear in the voxel position, so
    // stepping one voxel along x adds a constant: one division per voxel remains.
    let lin = |q: Vec3| Vec3::new(p.fx * q.x + p.cx * q.z, p.fy * q.y + p.cy * q.z, q.z);
    let (hx, hy, hz) = (lin(ax), lin(ay), lin(az));
    let h0 = lin(pc0);
    let constant_weight = matches!(cfg.weighting, Weighting::Constant);
    let mut changed = false;
    let (mut zs, mut us, mut vs_) = ([0.0f32; 8], [0.0f32; 8], [0.0f32; 8]);
    let mut ds = [0.0f32; 8];
    for z in 0..8 {
        for y in 0..8 {
            let h = h0 + hz * z as f32 + hy * y as f32;
            // Project the row of 8 voxels in straight-line code the compiler vectorises.
            for i in 0..8 {
                let c = h + hx * i as f32;
                zs[i] = c.z;
                let inv = 1.0 / c.z;
                us[i] = c.x * inv;
                vs_[i] = c.y * inv;
            }
            for i in 0..8 {
                let (u, v) = (us[i], vs_[i]);
                ds[i] = if zs[i] > cfg.min_depth_m && u >= -0.5 && v >= -0.5 && u < wmax && v < hmax {
                    depth[(v + 0.5) as usize * p.width + (u + 0.5) as usize]
                } else {
                    0.0
                };
            }
            let row = &mut vox[8 * y + 64 * z..][..8];
            if carve {
                changed |= fuse_row_carving(row, &ds, &zs, trunc, cfg);
                continue;
            }
            // Branch-free update: every voxel computes its fused value and keeps it only
            // when it saw valid depth within the band (mispredicted branches on the
            // band test used to cost more than the arithmetic).
            for i in 0..8 {
                let (d, old) = (ds[i], row[i]);
                let sdf = d - zs[i];
                let w = if constant_weight { 1.0 } else { observation_weight(d, cfg.weighting) };
                let fused = voxel::fuse(old, (sdf * inv_trunc).min(1.0), w, cfg.max_weight);
                let keep = d > 0.0 && sdf >= -trunc;
                let new = if keep { fused } else { old };
                changed |= new != old;
                row[i] = new;
            }
        }
    }
    changed
}

/// Row update with space carving: free-space voxels lose weight instead of being fused.
fn fuse_row_carving(row: &mut [u32], ds: &[f32; 8], zs: &[f32; 8], trunc: f32, cfg: &FusionConfig) -> bool {
    let mut changed = false;
    for (i, cell) in row.iter_mut().enumerate() {
        let d = ds[i];
        let sdf = d - zs[i];
        if d <= 0.0 || sdf < -trunc {
            continue;
        }
        let w = observation_weight(d, cfg.weighting);
        let new = if sdf > trunc {
            if *cell == 0 {
                continue;
            }
            voxel::carve(*cell, cfg.carve_weight * w)
        } else {
            voxel::fuse(*cell, sdf / trunc, w, cfg.max_weight)
        };
        changed |= new != *cell;
        *cell = new;
    }
    changed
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
    traverse_grid(a / vs + 0.5, b / vs + 0.5, |c| {
        let l = c - base;
        if l.min_element() < 0 || l.max_element() >= BRICK_SIDE {
            return;
        }
        let centre = c.as_vec3() * vs;
        let sdf = r - (centre - o).dot(dir);
        let i = crate::keys::brick_local_index(l.x as usize, l.y as usize, l.z as usize);
        let new = voxel::fuse(vox[i], (sdf * inv_trunc).clamp(-1.0, 1.0), w, cfg.max_weight);
        changed |= new != vox[i];
        vox[i] = new;
    });
    changed
}

/// Visit every unit cell of the integer grid that the segment `a → b` (grid units)
/// crosses, in order (Amanatides–Woo).
pub fn traverse_grid(a: Vec3, b: Vec3, mut f: impl FnMut(IVec3)) {
    let mut cell = a.floor().as_ivec3();
    let end = b.floor().as_ivec3();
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
        f(cell);
        if cell == end {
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

#[cfg(test)]
mod tests {
    use super::*;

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

//! Band allocation: the truncation band of subsampled pixels (and, with carving or
//! decay, the existing bricks along free-space rays or in view) found and allocated in
//! sorted order, so slots do not depend on the thread count.

use super::windows::min_filter_3x3;
use super::{check_frame_extent, fast_floor, traverse_grid, IntegrateStats, Integrator, FAR_DEPTH};
use crate::error::{Error, Result};
use crate::keys::{BrickKey, BRICK_SIDE};
use crate::map::BrickIndex;
use crate::types::{DepthSamples, DepthView};
use glam::{IVec3, Vec3};
use rayon::prelude::*;
use std::time::Instant;

impl Integrator {
    /// Validate a depth frame, mask its depth and allocate its truncation band (plus, with
    /// carving, the existing bricks along free-space rays) without integrating anything.
    /// Afterwards [`Integrator::visited_keys`] lists the bricks the kernel would visit and
    /// [`Integrator::masked_depth_m`] holds the masked depth image; a GPU backend uploads
    /// both and runs the same kernel there. The returned stats have `integrate_ms` and
    /// `bricks_changed` zero. On error the map is unchanged.
    pub fn allocate_depth<'f>(
        &mut self,
        map: &mut BrickIndex,
        frame: impl Into<DepthView<'f>>,
    ) -> Result<IntegrateStats> {
        let frame = frame.into();
        let t0 = Instant::now();
        frame.validate()?;
        let cfg = self.config;
        check_frame_extent(map.config(), &cfg, frame)?;
        let k = frame.intrinsics;
        let (w, h) = (k.width as usize, k.height as usize);
        // Convert to metres once, masking invalid samples with 0 (NaN fails every test)
        // and returns beyond range with FAR_DEPTH: no surface, but free space up to the
        // range limit, which the moving-object mechanisms use.
        let (lo, hi) = (cfg.min_depth_m, cfg.max_depth_m);
        let keep = |d: f32| {
            if d >= lo && d <= hi {
                d
            } else if d > hi && d.is_finite() {
                FAR_DEPTH
            } else {
                0.0
            }
        };
        self.depth_m.clear();
        match frame.depth {
            DepthSamples::U16 { data, scale_m } => self.depth_m.extend(data.iter().map(|&v| keep(v as f32 * scale_m))),
            DepthSamples::F32(data) => self.depth_m.extend(data.iter().map(|&d| keep(d))),
        }
        let valid = self.depth_m.iter().filter(|&&d| d > 0.0).count();
        if valid == 0 {
            return Err(Error::NoValidDepth { pixels: w * h });
        }
        let vs = map.voxel_size_m();
        let trunc = cfg.truncation_m(map.config());
        let pose = frame.world_from_camera;
        let stride = cfg.allocation_stride_px as usize;
        let carve = cfg.carve_weight > 0.0 || cfg.dynamic.visit_free_space;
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
            // Existing bricks along the free-space part of coarser rays: visited, never
            // allocated. An exact brick-grid traversal so no brick a ray crosses is
            // stepped over; rows in parallel, read-only lookups.
            let cstride = stride * 2;
            let crow: Vec<usize> = (0..h).step_by(cstride).collect();
            let per = crow.len().div_ceil(chunks).max(1);
            let map_ref: &BrickIndex = map;
            self.row_keys.par_iter_mut().enumerate().for_each(|(ci, out)| {
                out.clear();
                let mut recent = [u64::MAX; 64];
                for &v in crow.iter().skip(ci * per).take(per) {
                    for u in (0..w).step_by(cstride) {
                        let d = depth[v * w + u];
                        let d = if d == FAR_DEPTH { cfg.max_depth_m } else { d };
                        if d <= 0.0 {
                            continue;
                        }
                        let ray_w = pose.rotation * k.unproject(u as f32, v as f32);
                        let z1 = d - trunc;
                        if z1 <= cfg.min_depth_m {
                            continue;
                        }
                        let to_grid = |x: Vec3| (x * inv_vs + 0.5) * (1.0 / BRICK_SIDE as f32);
                        let a = to_grid(pose.translation + ray_w * cfg.min_depth_m);
                        let b = to_grid(pose.translation + ray_w * z1);
                        traverse_grid(a, b, |c| {
                            let key = BrickKey(c);
                            let packed = key.packed();
                            let slot = &mut recent[(packed.wrapping_mul(0x9e37_79b9_7f4a_7c15) >> 58) as usize];
                            if *slot != packed && map_ref.slot(key).is_some() {
                                *slot = packed;
                                out.push(key);
                            }
                        });
                    }
                }
            });
            for keys in &self.row_keys {
                for &key in keys {
                    if self.band.insert(key) {
                        self.sorted.push(key);
                    }
                }
            }
        }
        if cfg.dynamic.decay_weight > 0.0 {
            // Decay needs the bricks in view even where no depth came back.
            let cam = pose.inverse();
            let half = 0.5 * map.config().brick_size_m();
            for key in map.brick_keys() {
                let c = cam.transform_point((key.origin_voxel().0.as_vec3() + 3.5) * vs);
                let (u, v) = (k.fx * c.x / c.z + k.cx, k.fy * c.y / c.z + k.cy);
                let inside = c.z > cfg.min_depth_m - half
                    && c.z < cfg.max_depth_m + half
                    && u > -0.5 - k.fx * half / c.z.max(1e-3)
                    && u < w as f32 - 0.5 + k.fx * half / c.z.max(1e-3)
                    && v > -0.5 - k.fy * half / c.z.max(1e-3)
                    && v < h as f32 - 0.5 + k.fy * half / c.z.max(1e-3);
                if inside && self.band.insert(key) {
                    self.sorted.push(key);
                }
            }
        }
        if cfg.dynamic.change_min_voxels > 0 {
            min_filter_3x3(&self.depth_m, w, h, cfg.max_depth_m, &mut self.depth_min3);
        }
        // Sorted allocation order makes slot assignment independent of thread count.
        self.sorted[..band_len].sort_unstable();
        let mut allocated = 0;
        for &key in &self.sorted {
            allocated += map.allocate(key).1 as usize;
        }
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
}

/// Brick holding the voxel nearest to a world point (voxel centres at integer multiples
/// of the voxel size, so the voxel grid is offset by half a voxel).
#[inline]
fn brick_of_point(p: Vec3, inv_voxel: f32) -> BrickKey {
    let q = (p * inv_voxel + 0.5) * (1.0 / BRICK_SIDE as f32);
    BrickKey(IVec3::new(fast_floor(q.x), fast_floor(q.y), fast_floor(q.z)))
}

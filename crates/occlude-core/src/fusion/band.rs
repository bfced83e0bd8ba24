//! Band allocation: the truncation band of subsampled pixels (and, with carving or
//! decay, the existing bricks along free-space rays or in view) found and allocated in
//! sorted order, so slots do not depend on the thread count.

use super::windows::min_filter_3x3;
use super::{check_frame_extent, fast_floor, traverse_grid, IntegrateStats, Integrator, FAR_DEPTH};
use crate::error::{Error, Result};
use crate::keys::{BrickKey, BRICK_SIDE};
use crate::map::BrickIndex;
use crate::types::{DepthSamples, DepthView, Intrinsics};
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
        if cfg.normal_band() {
            self.depth_m.resize(2 * w * h, 1.0);
            let (depth, scale) = self.depth_m.split_at_mut(w * h);
            band_scale(depth, &k, cfg.normal_band_min_cos, scale);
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
        let (depth, scale) = self.depth_m.split_at(w * h);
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
                    // The band along the ray: truncation over the pixel's cosine.
                    let t = scale.get(v * w + u).map_or(trunc, |&s| trunc / s);
                    let z0 = (d - t).max(cfg.min_depth_m);
                    let z1 = d + t;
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
                        let z1 = d - scale.get(v * w + u).map_or(trunc, |&s| trunc / s);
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
            min_filter_3x3(&self.depth_m[..w * h], w, h, cfg.max_depth_m, &mut self.depth_min3);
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

/// Pixels between the centre and each neighbour of the normal's central differences: 2
/// halves the effect of depth noise on fronto-parallel surfaces against 1.
const NORMAL_BASELINE_PX: usize = 2;

/// Per-pixel band scale: |cos| of the angle between the viewing ray and the surface
/// normal from central differences of the back-projected depth, clamped to
/// `[min_cos, 1]`. 1 (the projective band) where a neighbour is invalid or the
/// neighbourhood is not planar: inverse depth is affine in the pixel coordinates on a
/// plane, so a second difference well above the first marks a depth edge. Rows in
/// parallel, each pixel on its own: the same bits for any thread count.
fn band_scale(depth: &[f32], k: &Intrinsics, min_cos: f32, out: &mut [f32]) {
    let (w, h) = (k.width as usize, k.height as usize);
    let r = NORMAL_BASELINE_PX;
    let point = |u: usize, v: usize, d: f32| k.unproject(u as f32, v as f32) * d;
    out.par_chunks_mut(w).enumerate().for_each(|(v, row)| {
        for (u, out) in row.iter_mut().enumerate() {
            *out = 1.0;
            if u < r || v < r || u + r >= w || v + r >= h {
                continue;
            }
            let at = |u: usize, v: usize| depth[v * w + u];
            let (d0, dl, dr, dt, db) = (at(u, v), at(u - r, v), at(u + r, v), at(u, v - r), at(u, v + r));
            // Valid surfaces only (0 = invalid, FAR_DEPTH < 0 = beyond range).
            if !(d0 > 0.0 && dl > 0.0 && dr > 0.0 && dt > 0.0 && db > 0.0) {
                continue;
            }
            let planar = |a: f32, b: f32| {
                let (i0, ia, ib) = (1.0 / d0, 1.0 / a, 1.0 / b);
                (ia + ib - 2.0 * i0).abs() <= 0.25 * (ib - ia).abs() + 0.02 * i0
            };
            if !(planar(dl, dr) && planar(dt, db)) {
                continue;
            }
            let tu = point(u + r, v, dr) - point(u - r, v, dl);
            let tv = point(u, v + r, db) - point(u, v - r, dt);
            let n = tu.cross(tv);
            let ray = k.unproject(u as f32, v as f32);
            let c = n.dot(ray).abs() / (n.length() * ray.length());
            if c.is_finite() {
                *out = c.clamp(min_cos, 1.0);
            }
        }
    });
}

/// Brick holding the voxel nearest to a world point (voxel centres at integer multiples
/// of the voxel size, so the voxel grid is offset by half a voxel).
#[inline]
fn brick_of_point(p: Vec3, inv_voxel: f32) -> BrickKey {
    let q = (p * inv_voxel + 0.5) * (1.0 / BRICK_SIDE as f32);
    BrickKey(IVec3::new(fast_floor(q.x), fast_floor(q.y), fast_floor(q.z)))
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::config::{FusionConfig, MapConfig};
    use crate::map::TsdfMap;
    use crate::query::MapQuery;
    use crate::types::{DepthData, DepthFrame, Pose};

    const K: Intrinsics = Intrinsics { width: 160, height: 120, fx: 125.0, fy: 125.0, cx: 79.5, cy: 59.5 };

    /// Camera-frame plane through (0, 0, 2) whose normal meets the optical axis at
    /// `angle_deg` from the surface plane: depth per pixel (0 where it lies behind or
    /// beyond 5 m), and the unit normal.
    fn tilted_plane(angle_deg: f32) -> (Vec<f32>, Vec3) {
        let a = angle_deg.to_radians();
        let n = Vec3::new(0.0, a.cos(), -a.sin());
        let c = n.dot(Vec3::new(0.0, 0.0, 2.0));
        let depth = (0..K.width * K.height)
            .map(|i| {
                let t = c / n.dot(K.unproject((i % K.width) as f32, (i / K.width) as f32));
                if (0.1..5.0).contains(&t) {
                    t
                } else {
                    0.0
                }
            })
            .collect();
        (depth, n)
    }

    #[test]
    fn band_scale_is_the_ray_normal_cosine_and_one_at_depth_edges() {
        let (depth, n) = tilted_plane(25.0);
        let mut scale = vec![0.0; depth.len()];
        band_scale(&depth, &K, 0.2, &mut scale);
        let mut checked = 0;
        for v in 2..K.height as usize - 2 {
            for u in 2..K.width as usize - 2 {
                let i = v * K.width as usize + u;
                let valid = (-2..=2).all(|d: isize| {
                    depth[(i as isize + d) as usize] > 0.0 && depth[(i as isize + d * K.width as isize) as usize] > 0.0
                });
                if valid {
                    let truth = n.dot(K.unproject(u as f32, v as f32).normalize()).abs().clamp(0.2, 1.0);
                    assert!((scale[i] - truth).abs() < 1e-3, "pixel ({u}, {v}): {} vs {truth}", scale[i]);
                    checked += 1;
                } else {
                    assert_eq!(scale[i], 1.0, "pixel ({u}, {v}) next to invalid depth");
                }
            }
        }
        assert!(checked > 5000, "{checked} pixels checked");
        // A step from 1 m to 2 m: no normal across it.
        let step: Vec<f32> = (0..K.width * K.height).map(|i| if i % K.width < 80 { 1.0 } else { 2.0 }).collect();
        band_scale(&step, &K, 0.2, &mut scale);
        for v in 2..K.height as usize - 2 {
            // Central differences over ±2 px cross the step from u = 78 to 81.
            for u in 78..82 {
                assert_eq!(scale[v * K.width as usize + u], 1.0, "pixel ({u}, {v}) at the step");
            }
            assert!((scale[v * K.width as usize + 40] - K.unproject(40.0, v as f32).normalize().z).abs() < 1e-4);
        }
    }

    /// Share of the rays through the pixels seeing the plane between 1 and 3 m that hit
    /// the fused TSDF within a voxel of the plane, after one frame.
    fn hit_share(angle_deg: f32, min_cos: f32) -> f64 {
        let (depth, n) = tilted_plane(angle_deg);
        let vs = 0.02;
        let mut map = TsdfMap::new(MapConfig { voxel_size_m: vs, ..Default::default() }).unwrap();
        let cfg = FusionConfig { normal_band_min_cos: min_cos, ..Default::default() };
        let frame = DepthFrame {
            intrinsics: K,
            depth: DepthData::F32(depth.clone()),
            world_from_camera: Pose::IDENTITY,
            timestamp_s: 0.0,
            camera_id: 0,
        };
        Integrator::new(cfg).unwrap().integrate_depth(&mut map, &frame).unwrap();
        let q = MapQuery::new(&map, cfg.truncation_voxels).unwrap();
        let (mut rays, mut hits) = (0, 0);
        for (i, &d) in depth.iter().enumerate() {
            if !(1.0..3.0).contains(&d) {
                continue;
            }
            rays += 1;
            let ray = K.unproject((i % K.width as usize) as f32, (i / K.width as usize) as f32);
            if let Some(hit) = q.raycast(Vec3::ZERO, ray, 5.0, 1.0).unwrap() {
                hits += ((hit.position - ray * d).dot(n).abs() <= vs) as usize;
            }
        }
        assert!(rays > 1000, "{rays} rays");
        hits as f64 / rays as f64
    }

    #[test]
    fn a_plane_seen_at_grazing_angles_fuses_without_holes() {
        // Measured: the projective band hits 0.69 / 0.86 / 0.84 / 0.92 of the rays at
        // 10 / 12 / 15 / 30°, the normal band 0.97 / 0.98 / 0.98 / 0.96.
        for angle in [10.0, 12.0, 15.0, 30.0] {
            let (proj, normal) = (hit_share(angle, 1.0), hit_share(angle, 0.2));
            eprintln!("{angle}°: projective band {proj:.4}, normal band {normal:.4}");
            assert!(normal >= 0.95, "{angle}°: {normal} of the rays hit the plane");
        }
    }
}

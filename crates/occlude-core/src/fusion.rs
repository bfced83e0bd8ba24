//! CPU TSDF fusion (rayon over bricks): allocation of the truncation band from subsampled
//! depth, projective integration of depth frames, ray integration of point clouds, and
//! optional space carving. Every voxel is written by exactly one task, so the result is
//! identical for any thread count.

use crate::config::{FusionConfig, Weighting};
use crate::error::{Error, Result};
use crate::keys::{BrickKey, BRICK_SIDE, BRICK_VOXELS};
use crate::map::{BrickIndex, TsdfMap};
use crate::types::{DepthSamples, DepthView, PointCloud};
use crate::voxel;
use glam::{IVec3, Mat3, Vec3};
use rayon::prelude::*;
use rustc_hash::{FxHashMap, FxHashSet};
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
    /// 3×3 minimum of `depth_m` (0 where any neighbour is invalid), for change detection.
    depth_min3: Vec<f32>,
    /// Per slot: last frame (of `frame_index`) of the change window around a brick that
    /// change detection triggered in, or a neighbour of one.
    change_until: Vec<u32>,
    frame_index: u32,
    /// Bricks that triggered change detection in the pending frame.
    triggered_keys: Vec<BrickKey>,
    /// Visited (slot, key) pairs of the pending frame in slot order, and how many of
    /// them are integrated.
    slots: Vec<(u32, BrickKey)>,
    cursor: usize,
    pending: Option<PendingFrame>,
    row_keys: Vec<Vec<BrickKey>>,
    band: FxHashSet<BrickKey>,
    sorted: Vec<BrickKey>,
    pairs: Vec<(BrickKey, u32)>,
    grouping: Grouping,
}

/// A depth frame allocated but not fully integrated yet.
#[derive(Copy, Clone, Debug)]
struct PendingFrame {
    proj: Projection,
    stats: IntegrateStats,
    dynamic: bool,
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
            depth_min3: Vec::new(),
            change_until: Vec::new(),
            frame_index: 0,
            triggered_keys: Vec::new(),
            slots: Vec::new(),
            cursor: 0,
            pending: None,
            row_keys: Vec::new(),
            band: FxHashSet::default(),
            sorted: Vec::new(),
            pairs: Vec::new(),
            grouping: Grouping::default(),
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

    /// Bricks visited by the last [`Integrator::allocate_depth`] (or `integrate_depth`)
    /// call: the sorted truncation band, then carving-only bricks.
    pub fn visited_keys(&self) -> &[BrickKey] {
        &self.sorted
    }

    /// The last depth frame in metres after masking: 0 = invalid or nearer than
    /// `min_depth_m`, [`FAR_DEPTH`] = a return beyond `max_depth_m` (kernels that only fuse
    /// surfaces skip every value ≤ 0).
    pub fn masked_depth_m(&self) -> &[f32] {
        &self.depth_m
    }

    /// Fuse one depth frame. Input is validated first; on error the map is unchanged.
    pub fn integrate_depth<'f>(
        &mut self,
        map: &mut TsdfMap,
        frame: impl Into<DepthView<'f>>,
    ) -> Result<IntegrateStats> {
        self.begin_depth(map, frame)?;
        Ok(self.fuse_pending(map, usize::MAX).unwrap_or_default())
    }

    /// Start fusing a depth frame in slices (for time-sliced engines): validate and
    /// allocate like [`Integrator::integrate_depth`], then leave the integration of the
    /// visited bricks to [`Integrator::fuse_pending`]. A frame still pending is finished
    /// first, so frames are always applied whole and in order. Each brick is updated by
    /// exactly one slice, so a frame fused in any number of slices gives the same map as
    /// one fused at once. On error the map is unchanged and nothing is pending.
    pub fn begin_depth<'f>(&mut self, map: &mut TsdfMap, frame: impl Into<DepthView<'f>>) -> Result<()> {
        let frame = frame.into();
        if self.pending.is_some() {
            self.fuse_pending(map, usize::MAX);
        }
        let stats = map.allocate_with(|index| self.allocate_depth(index, frame))?;
        let k = frame.intrinsics;
        let cam = frame.world_from_camera.inverse();
        let proj = Projection {
            rot: cam.rotation,
            trans: cam.translation,
            fx: k.fx,
            fy: k.fy,
            cx: k.cx,
            cy: k.cy,
            width: k.width as usize,
            height: k.height as usize,
        };
        // Visit in slot order: slices then split the pool into disjoint bricks cheaply.
        self.slots.clear();
        self.slots.extend(self.sorted.iter().filter_map(|&key| map.slot(key).map(|s| (s, key))));
        self.slots.sort_unstable_by_key(|&(s, _)| s);
        let dynamic = self.config.dynamic.enabled();
        if dynamic {
            self.frame_index = self.frame_index.wrapping_add(1);
            self.triggered_keys.clear();
        }
        self.cursor = 0;
        self.pending = Some(PendingFrame { proj, stats, dynamic });
        Ok(())
    }

    /// Bricks of the pending frame not integrated yet (0 when no frame is pending).
    pub fn pending_bricks(&self) -> usize {
        if self.pending.is_some() {
            self.slots.len() - self.cursor
        } else {
            0
        }
    }

    /// Keys of the bricks the pending frame has still to integrate. They must stay
    /// allocated until it completes: the engine pins their sectors against eviction.
    pub fn pending_keys(&self) -> impl Iterator<Item = BrickKey> + '_ {
        let rest = if self.pending.is_some() { &self.slots[self.cursor..] } else { &[][..] };
        rest.iter().map(|&(_, key)| key)
    }

    /// Integrate up to `max_bricks` (at least one) bricks of the pending frame. Returns
    /// the frame's stats when this slice completed it, `None` while bricks remain or
    /// when nothing was pending. A brick whose slot no longer holds it (freed by the
    /// caller in between, against the contract) is skipped rather than written.
    pub fn fuse_pending(&mut self, map: &mut TsdfMap, max_bricks: usize) -> Option<IntegrateStats> {
        let PendingFrame { proj, dynamic, .. } = *self.pending.as_ref()?;
        let t1 = Instant::now();
        let cfg = self.config;
        let vs = map.voxel_size_m();
        let trunc = cfg.truncation_m(map.config());
        let end = self.cursor.saturating_add(max_bricks.max(1)).min(self.slots.len());
        let slice = &self.slots[self.cursor..end];
        if dynamic {
            self.change_until.resize(map.slot_capacity(), 0);
        }
        let depth = &self.depth_m;
        let (depth_min3, until, frame) = (&self.depth_min3, &self.change_until, self.frame_index);
        let index = map.index();
        let live: Vec<(u32, BrickKey)> =
            slice.iter().copied().filter(|&(s, key)| index.slot_key(s) == Some(key)).collect();
        let slots: Vec<u32> = live.iter().map(|&(s, _)| s).collect();
        let bricks = split_bricks(map.voxels_mut(), &slots);
        // (changed, triggered) per brick, in slot order.
        let results: Vec<(bool, bool)> = bricks
            .into_par_iter()
            .zip(live.par_iter())
            .map(|(vox, &(slot, key))| {
                if dynamic {
                    let u = until[slot as usize];
                    let in_window = u >= frame && u != 0;
                    integrate_brick_dynamic(vox, key, vs, trunc, &proj, depth, depth_min3, in_window, &cfg)
                } else {
                    (integrate_brick(vox, key, vs, trunc, &proj, depth, &cfg), false)
                }
            })
            .collect();
        let mut changed = 0;
        for (&(_, key), &(c, t)) in live.iter().zip(&results) {
            if c {
                changed += 1;
                map.mark_changed(key);
            }
            if t {
                self.triggered_keys.push(key);
            }
        }
        self.cursor = end;
        let pending = self.pending.as_mut()?;
        pending.stats.bricks_changed += changed;
        pending.stats.integrate_ms += t1.elapsed().as_secs_f64() * 1e3;
        if self.cursor < self.slots.len() {
            return None;
        }
        let stats = pending.stats;
        self.pending = None;
        if dynamic {
            // A change window around each triggered brick: contradicted voxels there are
            // reset for a while, so remnants seen later (past a depth edge) clear too.
            // Applied once the whole frame is in, exactly as an unsliced frame.
            let until = frame.wrapping_add(cfg.dynamic.change_window_frames);
            self.change_until.resize(map.slot_capacity(), 0);
            for &key in &self.triggered_keys {
                for dz in -1..=1 {
                    for dy in -1..=1 {
                        for dx in -1..=1 {
                            if let Some(s) = map.slot(BrickKey(key.0 + IVec3::new(dx, dy, dz))) {
                                self.change_until[s as usize] = until;
                            }
                        }
                    }
                }
            }
        }
        Some(stats)
    }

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
struct Grouping {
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

/// Disjoint mutable bricks of the pool for strictly ascending `slots`, in that order:
/// O(slots), not O(pool).
fn split_bricks<'a>(voxels: &'a mut [u32], slots: &[u32]) -> Vec<&'a mut [u32]> {
    let mut out = Vec::with_capacity(slots.len());
    let mut rest = voxels;
    let mut base = 0usize;
    for &s in slots {
        let off = s as usize * BRICK_VOXELS - base;
        let (_, tail) = std::mem::take(&mut rest).split_at_mut(off);
        let (brick, tail) = tail.split_at_mut(BRICK_VOXELS);
        out.push(brick);
        rest = tail;
        base = (s as usize + 1) * BRICK_VOXELS;
    }
    out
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
    let (width, min_depth) = (p.width as i32, cfg.min_depth_m);
    let max_w = cfg.max_weight;
    let mut changed = false;
    let mut zs = [0.0f32; 8];
    let mut ds = [0.0f32; 8];
    let mut pix = [0usize; 8];
    let mut seen = [false; 8];
    for z in 0..8 {
        for y in 0..8 {
            let h = h0 + hz * z as f32 + hy * y as f32;
            // Project the row of 8 voxels lane by lane in straight-line code (non-short-
            // circuit tests, casts that need no saturation), so the compiler keeps it in
            // SIMD registers; only the depth loads stay scalar.
            for i in 0..8 {
                let c = h + hx * i as f32;
                zs[i] = c.z;
                let inv = 1.0 / c.z;
                let (u, v) = (c.x * inv, c.y * inv);
                seen[i] = (c.z > min_depth) & (u >= -0.5) & (v >= -0.5) & (u < wmax) & (v < hmax);
                // Only read where `seen`: then u + 0.5 and v + 0.5 lie in [0, size).
                pix[i] = trunc_small(v + 0.5).wrapping_mul(width).wrapping_add(trunc_small(u + 0.5)) as usize;
            }
            for i in 0..8 {
                ds[i] = if seen[i] { depth[pix[i]] } else { 0.0 };
            }
            let row = &mut vox[8 * y + 64 * z..][..8];
            if carve {
                changed |= fuse_row_carving(row, &ds, &zs, trunc, cfg);
                continue;
            }
            // Branch-free update: every voxel computes its fused value and keeps it only
            // when it saw valid depth within the band (mispredicted branches on the
            // band test used to cost more than the arithmetic).
            let mut diff = false;
            for i in 0..8 {
                let (d, old) = (ds[i], row[i]);
                let sdf = d - zs[i];
                let w = if constant_weight { 1.0 } else { observation_weight(d, cfg.weighting) };
                let fused = fuse_word(old, (sdf * inv_trunc).min(1.0), w, max_w);
                let keep = (d > 0.0) & (sdf >= -trunc);
                let new = if keep { fused } else { old };
                diff |= new != old;
                row[i] = new;
            }
            changed |= diff;
        }
    }
    changed
}

/// `x as i32` for |x| < 2²² (and NaN → 0): truncation by float adds and a bit
/// reinterpretation, which vectorise on baseline x86-64, where the saturating `as`
/// cast does not.
#[inline(always)]
fn trunc_small(x: f32) -> i32 {
    const ROUND: f32 = 8_388_608.0; // 2²³: adding it rounds [0, 2²³) to an integer
    const BIAS: f32 = 12_582_912.0; // 1.5·2²³: an integer plus it has the integer in its low bits
    let a = x.abs();
    let r = (a + ROUND) - ROUND;
    let f = r - if r > a { 1.0 } else { 0.0 };
    let i = ((f + BIAS).to_bits() as i32).wrapping_sub(BIAS.to_bits() as i32);
    let i = if x < 0.0 { i.wrapping_neg() } else { i };
    if x.is_nan() {
        0
    } else {
        i
    }
}

/// [`voxel::fuse`] with its rounding done by [`trunc_small`] (its operands are at most
/// 2¹⁶ in magnitude): the same arithmetic, the same bits (tested), but vectorisable.
#[inline(always)]
fn fuse_word(v: u32, obs_tsdf: f32, obs_weight: f32, max_weight: f32) -> u32 {
    let round = |x: f32| trunc_small(x + 0.5f32.copysign(x));
    let w0 = (v >> 16) as f32;
    let t0 = (v as u16 as i16) as f32;
    let wo = obs_weight * voxel::WEIGHT_SCALE;
    let w1 = w0 + wo;
    let t1 = t0 + (obs_tsdf * voxel::TSDF_SCALE - t0) * (wo / w1);
    let t = round(t1.clamp(-voxel::TSDF_SCALE, voxel::TSDF_SCALE)) as u32 & 0xffff;
    let w = round(w1.min(max_weight * voxel::WEIGHT_SCALE)) as u32;
    t | (w << 16)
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

/// Masked depth value of a return beyond `max_depth_m`: no surface, free space up to range.
pub const FAR_DEPTH: f32 = -1.0;

/// 3×3 minimum filter (beyond-range returns count as `far_m`); a pixel with any invalid
/// (0) neighbour, or on the image border, gets 0 so that depth edges and holes never
/// count as confident free space.
fn min_filter_3x3(depth: &[f32], w: usize, h: usize, far_m: f32, out: &mut Vec<f32>) {
    out.clear();
    out.resize(w * h, 0.0);
    if w < 3 || h < 3 {
        return;
    }
    out.par_chunks_mut(w).enumerate().skip(1).take(h - 2).for_each(|(v, row)| {
        for u in 1..w - 1 {
            let mut m = f32::INFINITY;
            for dv in 0..3 {
                for &d in &depth[(v + dv - 1) * w + u - 1..][..3] {
                    m = m.min(if d == FAR_DEPTH { far_m } else { d });
                }
            }
            row[u] = m.max(0.0);
        }
    });
}

/// Projective update with the moving-object mechanisms of [`crate::config::DynamicConfig`]:
/// change detection (contradicted inside voxels of a brick are reset when enough of them
/// agree) and decay (in-view voxels without a depth return lose weight). Kept apart from
/// [`integrate_brick`] so the static hot path stays branch-free.
#[allow(clippy::too_many_arguments)]
fn integrate_brick_dynamic(
    vox: &mut [u32],
    key: BrickKey,
    vs: f32,
    trunc: f32,
    p: &Projection,
    depth: &[f32],
    depth_min3: &[f32],
    in_change_window: bool,
    cfg: &FusionConfig,
) -> (bool, bool) {
    let dy = cfg.dynamic;
    let origin = key.origin_voxel().0.as_vec3() * vs;
    let pc0 = p.rot * origin + p.trans;
    let (ax, ay, az) = (p.rot.x_axis * vs, p.rot.y_axis * vs, p.rot.z_axis * vs);
    let (wmax, hmax) = (p.width as f32 - 0.5, p.height as f32 - 0.5);
    let confident = trunc + dy.confident_margin_voxels * vs;
    let carve = cfg.carve_weight > 0.0;
    let detect = dy.change_min_voxels > 0 && !depth_min3.is_empty();
    let mut changed = false;
    // (voxel index, value if the brick is judged changed)
    let mut contradicted: Vec<(u16, u32)> = Vec::new();
    let mut confident_count = 0u32;
    // Contradicted and deep in free space at its own pixel, though maybe at a depth edge.
    let mut clear_count = 0u32;
    for z in 0..8usize {
        for y in 0..8usize {
            for x in 0..8usize {
                let i = x + 8 * (y + 8 * z);
                let q = pc0 + ax * x as f32 + ay * y as f32 + az * z as f32;
                if q.z <= cfg.min_depth_m {
                    continue;
                }
                let u = p.fx * q.x / q.z + p.cx;
                let v = p.fy * q.y / q.z + p.cy;
                if !(u >= -0.5 && v >= -0.5 && u < wmax && v < hmax) {
                    continue;
                }
                let pix = (v + 0.5) as usize * p.width + (u + 0.5) as usize;
                let far = depth[pix] == FAR_DEPTH;
                let d = if far { cfg.max_depth_m } else { depth[pix] };
                let old = vox[i];
                if d <= 0.0 {
                    if dy.decay_weight > 0.0 && old != 0 {
                        let new = voxel::carve(old, dy.decay_weight);
                        changed |= new != old;
                        vox[i] = new;
                    }
                    continue;
                }
                let sdf = d - q.z;
                // Beyond range says nothing about surfaces, only free space in front of it.
                if sdf < -trunc || (far && sdf <= trunc) {
                    continue;
                }
                let w = observation_weight(d, cfg.weighting);
                let new = if sdf > trunc && carve {
                    if old == 0 {
                        continue;
                    }
                    voxel::carve(old, cfg.carve_weight * w)
                } else {
                    voxel::fuse(old, (sdf / trunc).min(1.0), w, cfg.max_weight)
                };
                // Seen in front of the measured surface while the map holds it as inside:
                // a contradiction. Only confident ones (deep in free space, away from depth
                // edges) count towards judging the brick changed, but once it is, every
                // contradicted voxel is reset, including those near the new surface.
                if detect && sdf > 0.0 && old >> 16 != 0 && voxel::tsdf(old) < 0.0 {
                    let reset = voxel::pack(voxel::tsdf(old), voxel::weight(old).min(dy.reset_weight));
                    contradicted.push((i as u16, voxel::fuse(reset, (sdf / trunc).min(1.0), w, cfg.max_weight)));
                    confident_count += (sdf > confident && depth_min3[pix] - q.z > confident) as u32;
                    clear_count += (sdf > confident) as u32;
                }
                changed |= new != old;
                vox[i] = new;
            }
        }
    }
    // Judged changed on its own confident evidence, or inside a window a neighbour opened:
    // reset the contradicted voxels. The window spreads on (to this brick's neighbours)
    // while clearly-free contradictions keep turning up, so a vacated region clears as
    // its parts come out from behind depth edges; only confident evidence starts one.
    let triggered = detect
        && (confident_count >= dy.change_min_voxels || (in_change_window && clear_count >= dy.change_min_voxels));
    if (triggered || in_change_window) && !contradicted.is_empty() {
        for (i, v) in contradicted {
            vox[i as usize] = v;
        }
        changed = true;
    }
    (changed, triggered)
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

/// Reject a frame whose camera, plus the depth range and truncation band, reaches past
/// the map's addressable extent (see [`MapConfig::extent_m`]).
pub fn check_frame_extent<'f>(
    map: &crate::config::MapConfig,
    cfg: &FusionConfig,
    frame: impl Into<DepthView<'f>>,
) -> Result<()> {
    let frame = frame.into();
    let reach = cfg.max_depth_m + cfg.truncation_m(map) + map.brick_size_m();
    let t = frame.world_from_camera.translation;
    if map.within_extent(t, reach) {
        Ok(())
    } else {
        Err(crate::error::Error::InvalidPose(format!(
            "camera at {t} m (plus {reach} m of depth range) lies outside the map extent of ±{} m",
            map.extent_m()
        )))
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
    use crate::config::DynamicConfig;
    use crate::types::{DepthData, DepthFrame};

    #[test]
    fn vectorisable_rounding_gives_the_casts_bits() {
        // trunc_small == `as i32` on |x| < 2²² (checked exhaustively once over every such
        // f32; here a stride over them and the neighbourhood of every half-integer).
        let check = |x: f32| assert_eq!(trunc_small(x), x as i32, "{x} ({:#x})", x.to_bits());
        for bits in (0..0x4A80_0000u32).step_by(997) {
            check(f32::from_bits(bits));
            check(-f32::from_bits(bits));
        }
        for k in -70_000..70_000 {
            let h = k as f32 + 0.5;
            for b in [h.to_bits() - 1, h.to_bits(), h.to_bits() + 1] {
                check(f32::from_bits(b));
            }
        }
        assert_eq!(trunc_small(f32::NAN), 0);
        // fuse_word == voxel::fuse over the word and observation ranges the kernel sees.
        for t0 in (i16::MIN..=i16::MAX).step_by(7) {
            for w0 in [0u32, 1, 255, 256, 3000, 16_383, 16_384, 65_535] {
                let v = (t0 as u16 as u32) | (w0 << 16);
                for obs in [-1.0f32, -0.37, -1e-4, 0.0, 0.001, 0.5, 0.99997, 1.0] {
                    for (ow, max_w) in [(1.0f32, 64.0f32), (0.05, 255.0), (4.0, 1.0), (0.3, 64.0), (1.0, 255.99)] {
                        assert_eq!(fuse_word(v, obs, ow, max_w), voxel::fuse(v, obs, ow, max_w), "{v:#x} {obs} {ow}");
                    }
                }
            }
        }
    }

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

    /// A 64×48 view of a wall at 2 m with a box at 1.2 m in the middle (or not).
    fn frame(with_box: bool, x: f32) -> DepthFrame {
        use crate::types::{Intrinsics, Pose};
        let (w, h) = (64u32, 48u32);
        let k = Intrinsics { width: w, height: h, fx: 50.0, fy: 50.0, cx: 31.5, cy: 23.5 };
        let depth = (0..w * h)
            .map(|i| {
                let (u, v) = (i % w, i / w);
                if with_box && (20..44).contains(&u) && (14..34).contains(&v) {
                    1.2
                } else {
                    2.0
                }
            })
            .collect();
        let pose = Pose::look_at(Vec3::new(x, 0.0, 0.0), Vec3::new(x, 0.0, 2.0), Vec3::Y);
        DepthFrame {
            intrinsics: k,
            depth: DepthData::F32(depth),
            world_from_camera: pose,
            timestamp_s: 0.0,
            camera_id: 0,
        }
    }

    fn run(cfg: FusionConfig, slice: usize) -> (u64, usize) {
        let mut map = TsdfMap::new(crate::config::MapConfig { voxel_size_m: 0.02, ..Default::default() }).unwrap();
        let mut f = Integrator::new(cfg).unwrap();
        let mut changed = 0;
        // The box is seen, then gone: the dynamic path clears it across frames.
        for (i, with_box) in [true, true, true, false, false, false].into_iter().enumerate() {
            f.begin_depth(&mut map, &frame(with_box, 0.01 * i as f32)).unwrap();
            let mut slices = 0;
            let stats = loop {
                slices += 1;
                if let Some(s) = f.fuse_pending(&mut map, slice) {
                    break s;
                }
                assert!(f.pending_bricks() > 0 && f.pending_keys().count() == f.pending_bricks());
            };
            assert_eq!(f.pending_bricks(), 0);
            assert!(slice == usize::MAX || slices > 1, "slices of {slice} bricks should take several calls");
            changed += stats.bricks_changed;
        }
        assert!(f.fuse_pending(&mut map, 1).is_none(), "nothing pending");
        (map.content_digest(), changed)
    }

    #[test]
    fn sliced_frames_equal_whole_frames() {
        for dynamic in [DynamicConfig::default(), DynamicConfig::on()] {
            let cfg = FusionConfig { dynamic, ..Default::default() };
            let whole = run(cfg, usize::MAX);
            for slice in [1, 7, 64] {
                assert_eq!(run(cfg, slice), whole, "slice {slice}, dynamic {}", dynamic.enabled());
            }
            assert!(whole.1 > 0);
        }
    }

    #[test]
    fn begin_finishes_the_pending_frame_first() {
        let cfg = FusionConfig::default();
        let mut map = TsdfMap::new(crate::config::MapConfig { voxel_size_m: 0.02, ..Default::default() }).unwrap();
        let mut f = Integrator::new(cfg).unwrap();
        f.begin_depth(&mut map, &frame(true, 0.0)).unwrap();
        f.fuse_pending(&mut map, 3);
        f.begin_depth(&mut map, &frame(true, 0.01)).unwrap();
        while f.fuse_pending(&mut map, 5).is_none() {}
        let mut whole = TsdfMap::new(*map.config()).unwrap();
        let mut g = Integrator::new(cfg).unwrap();
        g.integrate_depth(&mut whole, &frame(true, 0.0)).unwrap();
        g.integrate_depth(&mut whole, &frame(true, 0.01)).unwrap();
        assert_eq!(map.content_digest(), whole.content_digest());
    }
}

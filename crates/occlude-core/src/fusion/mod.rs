//! CPU TSDF fusion (rayon over bricks): allocation of the truncation band from subsampled
//! depth, projective integration of depth frames, ray integration of point clouds, and
//! optional space carving. Every voxel is written by exactly one task, so the result is
//! identical for any thread count.
//!
//! Split by concern: band allocation (`band.rs`), the projective kernel (`depth.rs`),
//! point clouds (`points.rs`), the moving-object mechanisms and their change windows
//! (`windows.rs`); here the integrator's state, slicing and the shared helpers.

mod band;
mod depth;
mod points;
mod windows;

pub use points::{check_cloud_extent, cloud_brick_pairs, traverse_grid};

use crate::config::{FusionConfig, Weighting};
use crate::error::Result;
use crate::keys::{BrickKey, BRICK_VOXELS};
use crate::map::TsdfMap;
use crate::types::DepthView;
use glam::{Mat3, Vec3};
use points::Grouping;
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

    /// Bricks visited by the last [`Integrator::allocate_depth`] (or `integrate_depth`)
    /// call: the sorted truncation band, then carving-only bricks.
    pub fn visited_keys(&self) -> &[BrickKey] {
        &self.sorted
    }

    /// The last depth frame in metres after masking: 0 = invalid or nearer than
    /// `min_depth_m`, [`FAR_DEPTH`] = a return beyond `max_depth_m` (kernels that only fuse
    /// surfaces skip every value ≤ 0). With [`FusionConfig::normal_band`] the per-pixel
    /// band scale (cosine between ray and normal) follows as a second image of the same
    /// size: the kernels multiply the projective distance by it.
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
                    windows::integrate_brick_dynamic(vox, key, vs, trunc, &proj, depth, depth_min3, in_window, &cfg)
                } else {
                    (depth::integrate_brick(vox, key, vs, trunc, &proj, depth, &cfg), false)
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
            self.open_change_windows(map, frame);
        }
        Some(stats)
    }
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

#[inline]
fn observation_weight(z: f32, weighting: Weighting) -> f32 {
    match weighting {
        Weighting::Constant => 1.0,
        Weighting::InverseDepthSquared => (1.0 / (z * z)).clamp(0.05, 4.0),
    }
}

/// Masked depth value of a return beyond `max_depth_m`: no surface, free space up to range.
pub const FAR_DEPTH: f32 = -1.0;

/// Reject a frame whose camera, plus the depth range and truncation band, reaches past
/// the map's addressable extent (see [`MapConfig::extent_m`]).
pub fn check_frame_extent<'f>(
    map: &crate::config::MapConfig,
    cfg: &FusionConfig,
    frame: impl Into<DepthView<'f>>,
) -> Result<()> {
    let frame = frame.into();
    let reach = cfg.max_depth_m + cfg.max_band_m(map) + map.brick_size_m();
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

#[cfg(test)]
mod tests {
    use super::*;
    use crate::config::DynamicConfig;
    use crate::types::{DepthData, DepthFrame};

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

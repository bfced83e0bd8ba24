//! The input side of the engine: the bounded input queue (back-pressure, cameras taking
//! turns) and the fusion pacer (learned frame and per-brick costs that size each tick's
//! fusion work, and the frame being fused in slices).

use crate::config::BackPressure;
use occlude_core::keys::SectorKey;
use occlude_core::{DepthFrame, PointCloud};
use rustc_hash::FxHashSet;
use std::collections::{BTreeMap, VecDeque};

/// One queued input.
#[derive(Clone, Debug)]
pub(crate) enum Input {
    Depth(DepthFrame),
    Points { cloud: PointCloud, camera_id: u32 },
}

impl Input {
    pub(crate) fn camera_id(&self) -> u32 {
        match self {
            Input::Depth(f) => f.camera_id,
            Input::Points { camera_id, .. } => *camera_id,
        }
    }
    fn bytes(&self) -> usize {
        match self {
            Input::Depth(f) => f.depth.len() * 4,
            Input::Points { cloud, .. } => cloud.points.len() * 12,
        }
    }
}

/// Frames waiting for fusion, bounded by the back-pressure policy.
#[derive(Debug, Default)]
pub(crate) struct InputQueue {
    items: VecDeque<Input>,
    bytes: usize,
    dropped_since_tick: usize,
    /// Tick each camera last had a frame taken for fusion.
    last_fused: BTreeMap<u32, u64>,
}

impl InputQueue {
    /// Queue an input under `policy`; returns how many queued frames it displaced.
    pub(crate) fn push(&mut self, input: Input, policy: BackPressure) -> usize {
        let mut dropped = 0;
        match policy {
            BackPressure::CoalescePerCamera { per_camera } => {
                let id = input.camera_id();
                let count = self.items.iter().filter(|q| q.camera_id() == id).count();
                if count >= per_camera {
                    if let Some(pos) = self.items.iter().position(|q| q.camera_id() == id) {
                        if let Some(old) = self.items.remove(pos) {
                            self.bytes -= old.bytes();
                        }
                        dropped += 1;
                    }
                }
            }
            BackPressure::DropOldest { capacity } => {
                while self.items.len() >= capacity.max(1) {
                    if let Some(old) = self.items.pop_front() {
                        self.bytes -= old.bytes();
                    }
                    dropped += 1;
                }
            }
        }
        self.bytes += input.bytes();
        self.items.push_back(input);
        self.dropped_since_tick += dropped;
        dropped
    }

    /// Frames dropped since the last call.
    pub(crate) fn take_dropped(&mut self) -> usize {
        std::mem::take(&mut self.dropped_since_tick)
    }

    /// The next input to fuse: the camera fused least recently goes first (then queue
    /// order), so cameras take turns.
    pub(crate) fn pop_next(&mut self, tick: u64) -> Option<Input> {
        let pick = (0..self.items.len())
            .min_by_key(|&i| (self.last_fused.get(&self.items[i].camera_id()).copied().unwrap_or(0), i))?;
        let input = self.items.remove(pick)?;
        self.bytes -= input.bytes();
        self.last_fused.insert(input.camera_id(), tick);
        Some(input)
    }

    pub(crate) fn len(&self) -> usize {
        self.items.len()
    }
    pub(crate) fn is_empty(&self) -> bool {
        self.items.is_empty()
    }
    /// Bytes of the queued samples.
    pub(crate) fn bytes(&self) -> usize {
        self.bytes
    }
}

/// Starting guess of the sliced-fusion cost, ms per brick (learned from then on).
const INITIAL_FUSE_MS_PER_BRICK: f64 = 0.004;
/// Smallest slice: every tick makes progress on a pending frame.
pub(crate) const MIN_FUSE_SLICE_BRICKS: usize = 32;

/// Asymmetric EWMA tracking the upper envelope of a cost: it rises with twice the
/// smoothing factor and falls with half of it (an underestimate overruns the budget, an
/// overestimate only leaves work for the next tick).
fn envelope(current: f64, observed: f64, alpha: f64) -> f64 {
    let a = if observed > current { (2.0 * alpha).min(1.0) } else { 0.5 * alpha };
    current + a * (observed - current)
}

/// A depth frame fused over several ticks.
#[derive(Debug)]
pub(crate) struct Fusing {
    pub(crate) camera_id: u32,
    /// Sectors its remaining bricks write: never evicted until it completes.
    pub(crate) pinned: FxHashSet<SectorKey>,
    /// Time spent on it so far, ms.
    pub(crate) spent_ms: f64,
}

/// Learned fusion costs and the frame in progress.
#[derive(Debug)]
pub(crate) struct FusionPacer {
    alpha: f64,
    /// Whole (unsliced) frame, ms.
    ms_per_frame: f64,
    /// Integrating one brick of a sliced frame, ms (wall, all threads).
    ms_per_brick: f64,
    /// Starting a sliced frame (validation, band walk, allocation), ms.
    begin_ms: f64,
    /// The frame being fused in slices, if any.
    pub(crate) fusing: Option<Fusing>,
}

impl FusionPacer {
    pub(crate) fn new(alpha: f64) -> Self {
        FusionPacer { alpha, ms_per_frame: 0.0, ms_per_brick: INITIAL_FUSE_MS_PER_BRICK, begin_ms: 0.0, fusing: None }
    }

    /// Predicted cost of starting the next frame, ms.
    pub(crate) fn next_frame_ms(&self, slicing: bool) -> f64 {
        if slicing {
            self.begin_ms + MIN_FUSE_SLICE_BRICKS as f64 * self.ms_per_brick
        } else {
            self.ms_per_frame
        }
    }

    /// Bricks of the slice to integrate with `left_ms` to spare, sized for 90 % of it
    /// (per-brick cost varies with how much of a brick is in view); `None` when a slice
    /// was already integrated this tick and not even the smallest one fits.
    pub(crate) fn slice_bricks(&self, left_ms: f64, fused_this_tick: bool) -> Option<usize> {
        if left_ms.is_infinite() {
            return Some(usize::MAX);
        }
        if fused_this_tick && left_ms < MIN_FUSE_SLICE_BRICKS as f64 * self.ms_per_brick {
            return None;
        }
        Some(((0.9 * left_ms / self.ms_per_brick).floor().max(0.0) as usize).max(MIN_FUSE_SLICE_BRICKS))
    }

    /// A frame completed in `ms` in all.
    pub(crate) fn observe_frame(&mut self, ms: f64) {
        self.ms_per_frame += self.alpha * (ms - self.ms_per_frame);
    }
    /// Starting a sliced frame took `ms`.
    pub(crate) fn observe_begin(&mut self, ms: f64) {
        self.begin_ms = envelope(self.begin_ms, ms, self.alpha);
    }
    /// A slice integrated `bricks` in `ms` (too small a slice says little: ignored).
    pub(crate) fn observe_slice(&mut self, ms: f64, bricks: usize) {
        if bricks >= MIN_FUSE_SLICE_BRICKS {
            self.ms_per_brick = envelope(self.ms_per_brick, ms / bricks as f64, self.alpha);
        }
    }

    /// Whether the frame in progress still writes `key`.
    pub(crate) fn pins(&self, key: SectorKey) -> bool {
        self.fusing.as_ref().is_some_and(|f| f.pinned.contains(&key))
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use glam::Vec3;

    fn cloud(camera_id: u32, n: usize) -> Input {
        Input::Points {
            cloud: PointCloud { origin: Vec3::ZERO, points: vec![Vec3::ONE; n], timestamp_s: 0.0 },
            camera_id,
        }
    }
    fn sizes(q: &InputQueue) -> Vec<(u32, usize)> {
        q.items
            .iter()
            .map(|i| match i {
                Input::Points { cloud, camera_id } => (*camera_id, cloud.points.len()),
                Input::Depth(f) => (f.camera_id, f.depth.len()),
            })
            .collect()
    }

    #[test]
    fn coalescing_keeps_the_newest_frames_of_each_camera_only() {
        let mut q = InputQueue::default();
        let policy = BackPressure::CoalescePerCamera { per_camera: 2 };
        for n in 1..=4 {
            q.push(cloud(7, n), policy);
        }
        q.push(cloud(9, 10), policy);
        // Camera 7's two oldest frames went; camera 9's frame is untouched.
        assert_eq!(sizes(&q), vec![(7, 3), (7, 4), (9, 10)]);
        assert_eq!(q.take_dropped(), 2);
        assert_eq!(q.take_dropped(), 0);
        assert_eq!(q.bytes(), (3 + 4 + 10) * 12);
    }

    #[test]
    fn drop_oldest_bounds_the_whole_queue() {
        let mut q = InputQueue::default();
        let policy = BackPressure::DropOldest { capacity: 2 };
        assert_eq!(q.push(cloud(1, 1), policy), 0);
        assert_eq!(q.push(cloud(2, 2), policy), 0);
        assert_eq!(q.push(cloud(1, 3), policy), 1);
        assert_eq!(sizes(&q), vec![(2, 2), (1, 3)]);
        assert_eq!(q.bytes(), 5 * 12);
    }

    #[test]
    fn cameras_take_turns() {
        let mut q = InputQueue::default();
        let policy = BackPressure::CoalescePerCamera { per_camera: 8 };
        for n in 1..=3 {
            q.push(cloud(1, n), policy);
        }
        q.push(cloud(2, 10), policy);
        let order: Vec<u32> = (1..=4).filter_map(|t| q.pop_next(t)).map(|i| i.camera_id()).collect();
        assert_eq!(order, vec![1, 2, 1, 1]);
        assert!(q.is_empty());
        assert_eq!(q.bytes(), 0);
    }

    #[test]
    fn the_pacer_rises_fast_falls_slowly_and_always_progresses() {
        let mut p = FusionPacer::new(0.2);
        let c0 = p.ms_per_brick;
        p.observe_slice(100.0 * c0 * 2.0, 100);
        let up = p.ms_per_brick - c0;
        p.observe_slice(100.0 * c0, 100);
        let down = p.ms_per_brick - (c0 + up);
        assert!(up > 0.0 && down < 0.0 && up > -down * 2.0, "up {up} down {down}");
        // A slice of too few bricks is noise: ignored.
        let before = p.ms_per_brick;
        p.observe_slice(1e6, MIN_FUSE_SLICE_BRICKS - 1);
        assert_eq!(p.ms_per_brick, before);
        // The first slice of a tick always runs; later ones only when they fit.
        assert_eq!(p.slice_bricks(0.0, false), Some(MIN_FUSE_SLICE_BRICKS));
        assert_eq!(p.slice_bricks(0.0, true), None);
        let n = p.slice_bricks(10.0, true).unwrap_or(0);
        assert!(n as f64 * p.ms_per_brick <= 9.0 + 1e-9 && n > MIN_FUSE_SLICE_BRICKS, "{n}");
        assert_eq!(p.slice_bricks(f64::INFINITY, true), Some(usize::MAX));
    }
}

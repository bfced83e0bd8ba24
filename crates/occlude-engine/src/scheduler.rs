//! Scheduling policy: the priority order of dirty sectors and the learned meshing cost
//! model.
//!
//! Priority (highest first): class 0 = in some camera's frustum and within
//! `near_range_m`; class 1 = in some frustum; class 2 = within the active range;
//! class 3 = the rest. Inside a class, the sector that has waited longest goes first
//! (FIFO on the tick it became dirty), then the nearer one, then key order, so the
//! order is total and deterministic.
//!
//! Cost model: meshing cost is linear in bricks, `c` ms per brick on one thread. A
//! batch of sectors meshed in parallel on `T` threads is predicted to take
//! `c · max(Σ bricks / T, max bricks)` (work-bound or bound by its largest sector) plus
//! a fixed `BATCH_OVERHEAD_MS`. After each batch, `c` is updated from the measured wall
//! time (meshing, post-mesh passes and publishing) with an asymmetric exponentially
//! weighted moving average: twice the smoothing factor upwards, half of it downwards.

use occlude_core::keys::SectorKey;

/// Fixed cost of dispatching one meshing batch, ms.
pub const BATCH_OVERHEAD_MS: f64 = 0.02;

/// Scheduling key of a dirty sector; `Ord` gives the meshing order.
#[derive(Copy, Clone, Debug, PartialEq)]
pub struct Priority {
    /// 0 visible and near, 1 visible, 2 in range, 3 out of range.
    pub class: u8,
    /// Tick the sector became dirty (smaller waited longer).
    pub since_tick: u64,
    /// Distance to the nearest camera, metres.
    pub distance_m: f32,
    /// The sector.
    pub key: SectorKey,
}

impl Eq for Priority {}
impl Ord for Priority {
    fn cmp(&self, o: &Self) -> std::cmp::Ordering {
        self.class
            .cmp(&o.class)
            .then(self.since_tick.cmp(&o.since_tick))
            .then(self.distance_m.total_cmp(&o.distance_m))
            .then(self.key.cmp(&o.key))
    }
}
impl PartialOrd for Priority {
    fn partial_cmp(&self, o: &Self) -> Option<std::cmp::Ordering> {
        Some(self.cmp(o))
    }
}

/// EWMA meshing cost model.
#[derive(Copy, Clone, Debug, PartialEq)]
pub struct CostModel {
    ms_per_brick: f64,
    alpha: f64,
    learning: bool,
    samples: u64,
}

impl CostModel {
    /// Start from a guess of `ms_per_brick` (one thread) with smoothing `alpha`.
    pub fn new(ms_per_brick: f64, alpha: f64) -> Self {
        CostModel { ms_per_brick, alpha, learning: true, samples: 0 }
    }
    /// A model that never changes (deterministic tests).
    pub fn fixed(ms_per_brick: f64) -> Self {
        CostModel { ms_per_brick, alpha: 0.0, learning: false, samples: 0 }
    }
    /// Current estimate, ms per brick on one thread.
    pub fn ms_per_brick(&self) -> f64 {
        self.ms_per_brick
    }
    /// Batches observed.
    pub fn samples(&self) -> u64 {
        self.samples
    }
    /// Predicted wall time of a batch, ms.
    pub fn predict_batch(&self, bricks_sum: usize, bricks_max: usize, threads: usize) -> f64 {
        let work = bricks_sum as f64 / threads.max(1) as f64;
        BATCH_OVERHEAD_MS + self.ms_per_brick * work.max(bricks_max as f64)
    }
    /// Learn from a measured batch.
    pub fn observe(&mut self, wall_ms: f64, bricks_sum: usize, bricks_max: usize, threads: usize) {
        self.samples += 1;
        if !self.learning || bricks_sum == 0 || !wall_ms.is_finite() {
            return;
        }
        let units = (bricks_sum as f64 / threads.max(1) as f64).max(bricks_max as f64);
        let obs = ((wall_ms - BATCH_OVERHEAD_MS).max(0.0) / units).max(1e-6);
        // Warm up fast: the first observations replace the guess. Afterwards the model
        // rises fast and falls slowly, so it tracks the upper envelope of the per-brick
        // cost (which varies with how much surface a brick holds): an underestimate
        // overruns the frame budget, an overestimate only defers a sector one tick.
        let a = if self.samples <= 3 {
            0.5_f64.max(self.alpha)
        } else if obs > self.ms_per_brick {
            (2.0 * self.alpha).min(1.0)
        } else {
            0.5 * self.alpha
        };
        self.ms_per_brick += a * (obs - self.ms_per_brick);
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use glam::IVec3;

    #[test]
    fn priority_order() {
        let k = |x| SectorKey(IVec3::new(x, 0, 0));
        let mut v = [
            Priority { class: 1, since_tick: 1, distance_m: 1.0, key: k(0) },
            Priority { class: 0, since_tick: 5, distance_m: 2.0, key: k(1) },
            Priority { class: 0, since_tick: 2, distance_m: 9.0, key: k(2) },
            Priority { class: 0, since_tick: 2, distance_m: 1.0, key: k(3) },
        ];
        v.sort();
        let keys: Vec<i32> = v.iter().map(|p| p.key.0.x).collect();
        assert_eq!(keys, vec![3, 2, 1, 0]);
    }

    #[test]
    fn cost_model_converges() {
        let mut c = CostModel::new(1.0, 0.25);
        for _ in 0..50 {
            // True cost 0.01 ms per brick, 100 bricks on 2 threads.
            c.observe(BATCH_OVERHEAD_MS + 0.01 * 50.0, 100, 10, 2);
        }
        assert!((c.ms_per_brick() - 0.01).abs() < 1e-3);
        let f = CostModel::fixed(2.0);
        assert_eq!(f.predict_batch(10, 5, 2), BATCH_OVERHEAD_MS + 10.0);
    }
}

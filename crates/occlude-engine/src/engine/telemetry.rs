//! Tick telemetry with a bounded history: the durations of the last
//! [`TICK_HISTORY`] ticks in a ring, so a long-running engine's memory stays flat.

use occlude_core::stats::{percentiles, Percentiles};

/// Ticks whose durations are kept for [`Telemetry::tick_percentiles`].
pub const TICK_HISTORY: usize = 4096;

/// Recent tick durations, ms.
#[derive(Clone, Debug)]
pub(crate) struct Telemetry {
    /// Up to `capacity` samples; once full, `next` is the oldest one (overwritten next).
    tick_ms: Vec<f64>,
    next: usize,
    capacity: usize,
}

impl Default for Telemetry {
    fn default() -> Self {
        Self::with_capacity(TICK_HISTORY)
    }
}

impl Telemetry {
    pub(crate) fn with_capacity(capacity: usize) -> Self {
        let capacity = capacity.max(1);
        Telemetry { tick_ms: Vec::with_capacity(capacity), next: 0, capacity }
    }

    /// Record one tick's duration, replacing the oldest once the ring is full.
    pub(crate) fn record_tick(&mut self, ms: f64) {
        if self.tick_ms.len() < self.capacity {
            self.tick_ms.push(ms);
        } else {
            self.tick_ms[self.next] = ms;
            self.next = (self.next + 1) % self.capacity;
        }
    }

    /// Percentiles of the recorded durations (`count` is how many are kept).
    pub(crate) fn tick_percentiles(&self) -> Percentiles {
        percentiles(&self.tick_ms)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn the_ring_stays_bounded_and_keeps_the_newest_ticks() {
        let mut t = Telemetry::with_capacity(8);
        for i in 0..100 {
            t.record_tick(i as f64);
        }
        assert_eq!(t.tick_ms.len(), 8);
        assert_eq!(t.tick_ms.capacity(), 8);
        let p = t.tick_percentiles();
        assert_eq!(p.count, 8);
        // The window holds ticks 92..=99; the older ones are gone.
        assert_eq!(p.max, 99.0);
        assert_eq!(p.p50, 95.0);
        let mut kept = t.tick_ms.clone();
        kept.sort_by(f64::total_cmp);
        assert_eq!(kept, (92..100).map(|i| i as f64).collect::<Vec<_>>());
    }

    #[test]
    fn an_empty_history_is_all_zero() {
        let p = Telemetry::default().tick_percentiles();
        assert_eq!((p.count, p.max), (0, 0.0));
    }
}

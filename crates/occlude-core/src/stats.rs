//! Timing statistics (p50/p95/p99/max) for per-stage reports.

/// Percentile summary of a series of durations in milliseconds.
#[derive(Copy, Clone, Debug, Default, PartialEq, serde::Serialize)]
pub struct Percentiles {
    /// Median.
    pub p50: f64,
    /// 95th percentile.
    pub p95: f64,
    /// 99th percentile.
    pub p99: f64,
    /// Maximum.
    pub max: f64,
    /// Number of samples.
    pub count: usize,
}

/// Nearest-rank percentiles; all zero for an empty series.
pub fn percentiles(samples: &[f64]) -> Percentiles {
    if samples.is_empty() {
        return Percentiles::default();
    }
    let mut v = samples.to_vec();
    v.sort_by(|a, b| a.total_cmp(b));
    let at = |q: f64| v[((q * v.len() as f64).ceil() as usize).clamp(1, v.len()) - 1];
    Percentiles { p50: at(0.5), p95: at(0.95), p99: at(0.99), max: v[v.len() - 1], count: v.len() }
}

/// Named stage timers collected over a run.
#[derive(Clone, Debug, Default)]
pub struct StageTimes {
    stages: Vec<(String, Vec<f64>)>,
}

impl StageTimes {
    /// Record one sample for a stage.
    pub fn record(&mut self, stage: &str, ms: f64) {
        match self.stages.iter_mut().find(|(s, _)| s == stage) {
            Some((_, v)) => v.push(ms),
            None => self.stages.push((stage.to_string(), vec![ms])),
        }
    }
    /// Summaries in first-recorded order.
    pub fn summary(&self) -> Vec<(String, Percentiles)> {
        self.stages.iter().map(|(s, v)| (s.clone(), percentiles(v))).collect()
    }
    /// Raw samples of a stage.
    pub fn samples(&self, stage: &str) -> &[f64] {
        self.stages.iter().find(|(s, _)| s == stage).map_or(&[], |(_, v)| v)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn nearest_rank() {
        let v: Vec<f64> = (1..=100).map(|i| i as f64).collect();
        let p = percentiles(&v);
        assert_eq!((p.p50, p.p95, p.p99, p.max), (50.0, 95.0, 99.0, 100.0));
        assert_eq!(percentiles(&[]).count, 0);
    }
}

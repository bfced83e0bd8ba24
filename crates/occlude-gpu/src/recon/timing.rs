//! GPU timestamp queries (where the adapter has them) and the fusion stage timings.

use super::GpuReconstruction;
use crate::buffers::{make, read_mapped};
use crate::device::GpuContext;
use crate::GpuError;
use occlude_core::IntegrateStats;

/// Timestamp query indices: fusion begin/end, mesh count+scan begin/end, emit begin/end.
pub(super) const QUERIES: u32 = 6;
const TS_STRIDE: u64 = wgpu::QUERY_RESOLVE_BUFFER_ALIGNMENT;
const TS_BYTES: u64 = TS_STRIDE * (QUERIES as u64 / 2);

#[derive(Debug)]
pub(super) struct Timestamps {
    pub(super) set: wgpu::QuerySet,
    pub(super) resolve: wgpu::Buffer,
    pub(super) read: wgpu::Buffer,
    pub(super) period_ns: f32,
}

impl Timestamps {
    /// The query set and its resolve/readback buffers, where the adapter supports timestamps.
    pub(super) fn new(ctx: &GpuContext) -> Option<Self> {
        let d = ctx;
        ctx.caps.timestamps().then(|| Timestamps {
            set: d.device.create_query_set(&wgpu::QuerySetDescriptor {
                label: Some("occlude timestamps"),
                ty: wgpu::QueryType::Timestamp,
                count: QUERIES,
            }),
            resolve: make(
                d,
                "occlude timestamp resolve",
                TS_BYTES,
                wgpu::BufferUsages::QUERY_RESOLVE | wgpu::BufferUsages::COPY_SRC,
            ),
            read: make(
                d,
                "occlude timestamp readback",
                TS_BYTES,
                wgpu::BufferUsages::MAP_READ | wgpu::BufferUsages::COPY_DST,
            ),
            period_ns: ctx.queue.get_timestamp_period(),
        })
    }
}

impl GpuReconstruction {
    pub(super) fn ts_writes(&self, begin: u32) -> Option<wgpu::ComputePassTimestampWrites<'_>> {
        self.ts.as_ref().map(|t| wgpu::ComputePassTimestampWrites {
            query_set: &t.set,
            beginning_of_pass_write_index: Some(begin),
            end_of_pass_write_index: Some(begin + 1),
        })
    }

    /// Resolve timestamp pairs; each pair lands at its own 256-byte aligned offset
    /// (QUERY_RESOLVE_BUFFER_ALIGNMENT).
    pub(super) fn resolve_ts(&self, enc: &mut wgpu::CommandEncoder, range: std::ops::Range<u32>) {
        if let Some(t) = &self.ts {
            for b in range.step_by(2) {
                let off = (b / 2) as u64 * TS_STRIDE;
                enc.resolve_query_set(&t.set, b..b + 2, &t.resolve, off);
                enc.copy_buffer_to_buffer(&t.resolve, off, &t.read, off, 16);
            }
        }
    }

    /// Resolve the timestamp pairs starting at `pairs` and copy them, 16 bytes each in
    /// order, into `dst` at `at`, so that they come back with another readback (one wait).
    pub(super) fn copy_ts_to(&self, enc: &mut wgpu::CommandEncoder, pairs: &[u32], dst: &wgpu::Buffer, at: u64) {
        if let Some(t) = &self.ts {
            for (k, &b) in pairs.iter().enumerate() {
                let off = (b / 2) as u64 * TS_STRIDE;
                enc.resolve_query_set(&t.set, b..b + 2, &t.resolve, off);
                enc.copy_buffer_to_buffer(&t.resolve, off, dst, at + 16 * k as u64, 16);
            }
        }
    }

    /// GPU milliseconds of (begin, end) tick pairs.
    pub(super) fn ts_ms(&self, ticks: &[u64]) -> Vec<f64> {
        let Some(t) = &self.ts else { return Vec::new() };
        ticks.chunks_exact(2).map(|p| p[1].saturating_sub(p[0]) as f64 * t.period_ns as f64 * 1e-6).collect()
    }

    /// GPU milliseconds of timestamp pairs starting at `pairs` (after the submission).
    pub(super) fn read_ts(&mut self, pairs: &[u32]) -> Result<Vec<f64>, GpuError> {
        let Some(t) = &self.ts else { return Ok(Vec::new()) };
        read_mapped(&self.ctx, &t.read, TS_BYTES, &mut self.scratch.bytes)?;
        let ticks: &[u64] = bytemuck::cast_slice(&self.scratch.bytes);
        Ok(pairs
            .iter()
            .map(|&b| {
                let i = (b / 2) as usize * (TS_STRIDE as usize / 8);
                ticks[i + 1].saturating_sub(ticks[i]) as f64 * t.period_ns as f64 * 1e-6
            })
            .collect())
    }

    pub(super) fn record(&mut self, s: &IntegrateStats, gpu_ms: Option<f64>) {
        self.times.record("fusion", s.allocate_ms + s.integrate_ms);
        self.times.record("fusion.allocate", s.allocate_ms);
        self.times.record("fusion.integrate", s.integrate_ms);
        if let Some(g) = gpu_ms {
            self.times.record("fusion.gpu", g);
        }
        self.frames += 1;
        self.invalid_samples += s.invalid;
    }
}

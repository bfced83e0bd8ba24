//! Counters of the device work a reconstruction issues: submissions, blocking waits,
//! buffers created, bytes uploaded and read back, dispatches. Every such call of the
//! GPU backend goes through the helpers here (on [`GpuContext`]) or in `buffers.rs`, so no
//! call site can be missed; `tests::no_direct_device_calls` checks the sources for
//! calls that bypass them.

use crate::device::GpuContext;
use std::sync::atomic::{AtomicU64, Ordering};

/// What the GPU backend asked of the device, cumulative since the context was opened (or
/// a delta, see [`crate::GpuReconstruction::take_counters`]).
#[derive(Copy, Clone, Debug, Default, PartialEq, Eq)]
pub struct GpuCounters {
    /// `Queue::submit` calls.
    pub submissions: u64,
    /// Blocking waits for the device (`Device::poll` with wait, incl. each mapped readback).
    pub blocking_waits: u64,
    /// GPU buffers created (wgpu's internal staging buffers are counted as uploads below).
    pub buffers_created: u64,
    /// `Queue::write_buffer` calls (wgpu 30 stages each in a buffer of its own).
    pub uploads: u64,
    /// Bytes written through `Queue::write_buffer`.
    pub bytes_uploaded: u64,
    /// Bytes copied out of mapped readback buffers.
    pub bytes_read_back: u64,
    /// Compute dispatches.
    pub dispatches: u64,
}

impl GpuCounters {
    /// `self − earlier`, field by field (saturating).
    pub fn since(&self, earlier: &GpuCounters) -> GpuCounters {
        GpuCounters {
            submissions: self.submissions.saturating_sub(earlier.submissions),
            blocking_waits: self.blocking_waits.saturating_sub(earlier.blocking_waits),
            buffers_created: self.buffers_created.saturating_sub(earlier.buffers_created),
            uploads: self.uploads.saturating_sub(earlier.uploads),
            bytes_uploaded: self.bytes_uploaded.saturating_sub(earlier.bytes_uploaded),
            bytes_read_back: self.bytes_read_back.saturating_sub(earlier.bytes_read_back),
            dispatches: self.dispatches.saturating_sub(earlier.dispatches),
        }
    }
}

impl std::ops::Add for GpuCounters {
    type Output = GpuCounters;
    fn add(self, b: GpuCounters) -> GpuCounters {
        GpuCounters {
            submissions: self.submissions + b.submissions,
            blocking_waits: self.blocking_waits + b.blocking_waits,
            buffers_created: self.buffers_created + b.buffers_created,
            uploads: self.uploads + b.uploads,
            bytes_uploaded: self.bytes_uploaded + b.bytes_uploaded,
            bytes_read_back: self.bytes_read_back + b.bytes_read_back,
            dispatches: self.dispatches + b.dispatches,
        }
    }
}

impl std::fmt::Display for GpuCounters {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        write!(
            f,
            "submissions {}, blocking waits {}, buffers created {}, uploads {} ({} B), read back {} B, dispatches {}",
            self.submissions,
            self.blocking_waits,
            self.buffers_created,
            self.uploads,
            self.bytes_uploaded,
            self.bytes_read_back,
            self.dispatches
        )
    }
}

/// The live counters, shared by everything that holds the context (atomics: the context is
/// `Sync`).
#[derive(Debug, Default)]
pub(crate) struct Tally {
    submissions: AtomicU64,
    blocking_waits: AtomicU64,
    buffers_created: AtomicU64,
    uploads: AtomicU64,
    bytes_uploaded: AtomicU64,
    bytes_read_back: AtomicU64,
    dispatches: AtomicU64,
}

fn add(c: &AtomicU64, n: u64) {
    c.fetch_add(n, Ordering::Relaxed);
}

impl Tally {
    pub fn snapshot(&self) -> GpuCounters {
        let g = |c: &AtomicU64| c.load(Ordering::Relaxed);
        GpuCounters {
            submissions: g(&self.submissions),
            blocking_waits: g(&self.blocking_waits),
            buffers_created: g(&self.buffers_created),
            uploads: g(&self.uploads),
            bytes_uploaded: g(&self.bytes_uploaded),
            bytes_read_back: g(&self.bytes_read_back),
            dispatches: g(&self.dispatches),
        }
    }
    pub fn buffer_created(&self) {
        add(&self.buffers_created, 1);
    }
    pub fn waited(&self) {
        add(&self.blocking_waits, 1);
    }
    pub fn read_back(&self, bytes: u64) {
        add(&self.bytes_read_back, bytes);
    }
}

impl GpuContext {
    /// What this context's users asked of the device so far (cumulative).
    pub fn counters(&self) -> GpuCounters {
        self.tally.snapshot()
    }
    /// Submit one command buffer (counted).
    pub(crate) fn submit(&self, enc: wgpu::CommandEncoder) {
        add(&self.tally.submissions, 1);
        self.queue.submit([enc.finish()]);
    }
    /// `Queue::write_buffer` (counted: one upload, its bytes).
    pub(crate) fn write(&self, buf: &wgpu::Buffer, offset: u64, data: &[u8]) {
        add(&self.tally.uploads, 1);
        add(&self.tally.bytes_uploaded, data.len() as u64);
        self.queue.write_buffer(buf, offset, data);
    }
    /// One compute dispatch of `x × y` workgroups (counted).
    pub(crate) fn dispatch(&self, pass: &mut wgpu::ComputePass<'_>, x: u32, y: u32) {
        add(&self.tally.dispatches, 1);
        pass.dispatch_workgroups(x, y, 1);
    }
}

#[cfg(test)]
mod tests {
    /// The backend's sources call the device only through the counting helpers.
    #[test]
    fn no_direct_device_calls() {
        let sources = [
            ("recon.rs", include_str!("recon.rs")),
            ("recon/resources.rs", include_str!("recon/resources.rs")),
            ("recon/fusion.rs", include_str!("recon/fusion.rs")),
            ("recon/meshing.rs", include_str!("recon/meshing.rs")),
            ("recon/residency.rs", include_str!("recon/residency.rs")),
            ("recon/timing.rs", include_str!("recon/timing.rs")),
            ("pool.rs", include_str!("pool.rs")),
        ];
        for (name, src) in sources {
            for call in [
                "queue.submit(",
                "write_buffer(",
                "create_buffer(",
                "create_buffer_init(",
                ".poll(",
                "dispatch_workgroups(",
            ] {
                assert!(!src.contains(call), "{name} calls `{call}` directly; use the counting helpers");
            }
        }
    }
}

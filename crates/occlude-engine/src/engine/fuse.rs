//! The fusion stage of a tick: take queued frames in turn and fuse them through the
//! backend, whole or in slices sized by the pacer, restoring the cold sectors a frame
//! touches first.
//!
//! Without slicing: at least one whole frame per tick, more while the predicted frame
//! cost fits. With slicing: a frame in progress continues, new frames start while time
//! is left, and each slice is sized by the learned cost per brick to end inside the
//! budget (at least a small slice per tick, so fusion always progresses).

use super::queue::{Fusing, Input};
use super::{ms_since, Engine, TickError, TickReport};
use crate::error::{EngineError, Result};
use std::sync::Arc;
use std::time::Instant;

/// What the fusion loop does after a step.
enum Step {
    /// Start the next frame.
    Next,
    /// Integrate a slice of the frame in progress.
    Slice,
    /// Done for this tick.
    Stop,
}

impl Engine {
    /// Fuse queued frames within the budget; returns the time spent restoring cold
    /// sectors for them, ms (counted as residency, not fusion).
    pub(super) fn fuse_queued(&mut self, t0: &Instant, usable: f64, r: &mut TickReport) -> f64 {
        let slicing = self.config.slice_fusion;
        // Sectors wait to be meshed: leave meshing its share of the budget.
        let fuse_usable =
            if slicing && self.meshes.pending_len() > 0 { usable * self.config.fusion_share } else { usable };
        let mut residency_ms = 0.0;
        loop {
            if self.pacer.fusing.is_none() {
                match self.start_frame(t0, fuse_usable, slicing, r, &mut residency_ms) {
                    Step::Next => continue,
                    Step::Stop => break,
                    Step::Slice => {}
                }
            }
            if !self.fuse_slice(t0, fuse_usable, r) {
                break;
            }
        }
        residency_ms
    }

    fn fuse_input(&mut self, input: &Input, slicing: bool) -> Result<Option<occlude_core::IntegrateStats>> {
        match input {
            Input::Depth(f) if slicing => Ok(self.backend.begin_depth(f.view())?),
            Input::Depth(f) => Ok(Some(self.backend.integrate_depth(f.view())?)),
            Input::Points { cloud, .. } => Ok(Some(self.backend.integrate_points(cloud)?)),
        }
    }

    fn frame_error(&self, camera_id: u32, e: impl Into<EngineError>) -> TickError {
        let e = e.into();
        TickError::Frame { camera_id, device_fault: e.is_device_fault(), error: Arc::new(e) }
    }

    /// Take the next queued frame (the camera fused least recently first) and fuse it
    /// whole, or begin it when slicing.
    fn start_frame(
        &mut self,
        t0: &Instant,
        fuse_usable: f64,
        slicing: bool,
        r: &mut TickReport,
        residency_ms: &mut f64,
    ) -> Step {
        if self.queue.is_empty() {
            return Step::Stop;
        }
        let progressed = r.frames_fused + r.frames_failed + r.bricks_fused > 0;
        if progressed && ms_since(t0) + self.pacer.next_frame_ms(slicing) > fuse_usable {
            return Step::Stop;
        }
        let Some(input) = self.queue.pop_next(self.tick) else { return Step::Stop };
        let camera_id = input.camera_id();
        let t_frame = Instant::now();
        let restored_all = self.restore_for_input(&input, r);
        *residency_ms += ms_since(&t_frame);
        if !restored_all {
            // Fusing now would allocate fresh bricks beside a sector's cold copy and
            // fork it: skip the frame instead (the map stays consistent).
            r.frames_failed += 1;
            r.errors.push(TickError::FrameSkipped { camera_id });
            return Step::Next;
        }
        let res = match self.fuse_input(&input, slicing) {
            Err(e) if self.should_fail_over(&e) => {
                // Move to the CPU and fuse the same frame there: nothing is dropped.
                let reason = e.to_string();
                r.errors.push(self.frame_error(camera_id, e));
                self.fail_over(&reason, r);
                self.fuse_input(&input, slicing)
            }
            res => res,
        };
        let frame_ms = ms_since(&t_frame);
        match res {
            Ok(Some(_)) => {
                self.pacer.observe_frame(frame_ms);
                r.frames_fused += 1;
                self.totals.frames_fused += 1;
                Step::Next
            }
            Ok(None) => {
                self.pacer.observe_begin(frame_ms);
                let pinned = self.backend.pending_sectors().into_iter().collect();
                self.pacer.fusing = Some(Fusing { camera_id, pinned, spent_ms: frame_ms });
                Step::Slice
            }
            Err(EngineError::Core(occlude_core::Error::NoValidDepth { .. })) => {
                r.frames_failed += 1;
                Step::Next
            }
            Err(e) => {
                r.frames_failed += 1;
                r.errors.push(self.frame_error(camera_id, e));
                Step::Next
            }
        }
    }

    /// Integrate the slice of the frame in progress that fits the time left; false when
    /// the rest waits for the next tick.
    fn fuse_slice(&mut self, t0: &Instant, fuse_usable: f64, r: &mut TickReport) -> bool {
        let Some(want) = self.pacer.slice_bricks(fuse_usable - ms_since(t0), r.bricks_fused > 0) else {
            return false;
        };
        let before = self.backend.pending_bricks();
        let ts = Instant::now();
        let res = self.backend.fuse_pending(want);
        let slice_ms = ms_since(&ts);
        let done_bricks = before - self.backend.pending_bricks().min(before);
        r.bricks_fused += done_bricks;
        self.pacer.observe_slice(slice_ms, done_bricks);
        let Some(fz) = self.pacer.fusing.as_mut() else { return false };
        fz.spent_ms += slice_ms;
        let (camera_id, spent) = (fz.camera_id, fz.spent_ms);
        match res {
            Ok(Some(_)) => {
                self.pacer.fusing = None;
                self.pacer.observe_frame(spent);
                r.frames_fused += 1;
                self.totals.frames_fused += 1;
            }
            // Out of time: the rest of the frame waits for the next tick.
            Ok(None) if self.backend.pending_bricks() > 0 => return false,
            Ok(None) => self.pacer.fusing = None,
            Err(e) => {
                r.frames_failed += 1;
                r.errors.push(self.frame_error(camera_id, e));
                self.pacer.fusing = None;
            }
        }
        true
    }

    /// Finish a frame being fused in slices, outside any budget (before saving, tools).
    /// Returns whether one was pending. Its dirty sectors are meshed by the next tick.
    pub fn finish_fusion(&mut self) -> bool {
        let Some(fz) = self.pacer.fusing.take() else { return false };
        match self.backend.fuse_pending(usize::MAX) {
            Ok(_) => self.totals.frames_fused += 1,
            Err(e) => {
                let err = self.frame_error(fz.camera_id, e);
                self.deferred_errors.push(err);
            }
        }
        self.mark_backend_dirty();
        true
    }

    /// Whether a frame is partly fused (time-sliced) and continues next tick.
    pub fn frame_in_progress(&self) -> bool {
        self.pacer.fusing.is_some()
    }
}

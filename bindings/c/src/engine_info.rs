//! Read-only queries and settings of an engine handle: memory, totals, timings,
//! counters, digest, backend and fallback reason, effective configuration, and the
//! fault-injection hook for testing fail-over.

use crate::engine::{with_engine, OccludeEngine};
use crate::engine_types::{
    OccludeBackend, OccludeEngineConfig, OccludeEngineMemory, OccludeEngineTotals, OccludeFault,
};
use crate::ffi::{put, put_required, write_sized, OccludeTiming};
use crate::status::{copy_string_out, invalid, OccludeStatus};
use occlude_engine::InjectedFault;
use std::ffi::c_char;

/// Bytes by kind and sectors per tier. Set `out->struct_size` first.
///
/// # Safety
/// `out` valid for its `struct_size`.
#[no_mangle]
pub unsafe extern "C" fn occlude_engine_memory(
    handle: *mut OccludeEngine,
    out: *mut OccludeEngineMemory,
) -> OccludeStatus {
    // SAFETY: caller's contract.
    unsafe { with_engine(handle, |st| write_sized(out, st.engine.memory().into(), "out")) }
}

/// Totals over the engine's life. Set `out->struct_size` first.
///
/// # Safety
/// `out` valid for its `struct_size`.
#[no_mangle]
pub unsafe extern "C" fn occlude_engine_totals(
    handle: *mut OccludeEngine,
    out: *mut OccludeEngineTotals,
) -> OccludeStatus {
    // SAFETY: caller's contract.
    unsafe { with_engine(handle, |st| write_sized(out, st.engine.totals().into(), "out")) }
}

/// Percentiles of the last 4096 tick durations, ms (`count`: how many ticks they cover).
///
/// # Safety
/// `out` writable.
#[no_mangle]
pub unsafe extern "C" fn occlude_engine_tick_timing(
    handle: *mut OccludeEngine,
    out: *mut OccludeTiming,
) -> OccludeStatus {
    // SAFETY: caller's contract.
    unsafe { with_engine(handle, |st| put_required(out, st.engine.tick_percentiles().into(), "out")) }
}

/// Ticks run so far and inputs waiting for the next tick (either pointer may be NULL).
///
/// # Safety
/// Out pointers null or writable.
#[no_mangle]
pub unsafe extern "C" fn occlude_engine_counters(
    handle: *mut OccludeEngine,
    ticks_out: *mut u64,
    queued_out: *mut usize,
) -> OccludeStatus {
    // SAFETY: caller's contract.
    unsafe {
        with_engine(handle, |st| {
            put(ticks_out, st.engine.ticks());
            put(queued_out, st.engine.queued());
            Ok(())
        })
    }
}

/// Order-independent digest of the whole map (all tiers): equal digests mean
/// bit-identical maps (e.g. before a save and after the load).
///
/// # Safety
/// `out` writable.
#[no_mangle]
pub unsafe extern "C" fn occlude_engine_content_digest(handle: *mut OccludeEngine, out: *mut u64) -> OccludeStatus {
    // SAFETY: caller's contract.
    unsafe {
        with_engine(handle, |st| {
            let d = st.engine.content_digest()?;
            put_required(out, d, "out")
        })
    }
}

/// The effective configuration (what the engine runs with; `backend`, `adapter` and
/// `forbid_cpu_adapter` as asked for, see `occlude_engine_backend` for what runs). Its
/// `store_path` / `adapter` strings are owned by the engine, valid until it is
/// destroyed. Set `config->struct_size` first.
///
/// # Safety
/// `config` valid for its `struct_size`.
#[no_mangle]
pub unsafe extern "C" fn occlude_engine_config(
    handle: *mut OccludeEngine,
    config: *mut OccludeEngineConfig,
) -> OccludeStatus {
    // SAFETY: caller's contract.
    unsafe {
        with_engine(handle, |st| {
            let mut c = OccludeEngineConfig::of(st.engine.config());
            c.backend = st.requested.backend;
            c.forbid_cpu_adapter = st.requested.forbid_cpu_adapter;
            c.store_path = st.store_path.as_ref().map_or(std::ptr::null(), |s| s.as_ptr());
            c.adapter = st.adapter.as_ref().map_or(std::ptr::null(), |s| s.as_ptr());
            write_sized(config, c, "config")
        })
    }
}

/// The backend that runs now (after a GPU fallback or a fail-over: `CPU`).
///
/// # Safety
/// `out` writable.
#[no_mangle]
pub unsafe extern "C" fn occlude_engine_backend(handle: *mut OccludeEngine, out: *mut OccludeBackend) -> OccludeStatus {
    // SAFETY: caller's contract.
    unsafe {
        with_engine(handle, |st| {
            let b = if st.engine.backend().name() == "cpu" { OccludeBackend::Cpu } else { OccludeBackend::Gpu };
            put_required(out, b, "out")
        })
    }
}

/// Why an engine asked to run on the GPU runs on the CPU (no adapter, or a fail-over
/// after a device fault); an empty string when it does not. Copied as
/// `occlude_last_error` copies.
///
/// # Safety
/// `buffer` null or valid for `capacity` bytes; `length_out` null or writable.
#[no_mangle]
pub unsafe extern "C" fn occlude_engine_fallback_reason(
    handle: *mut OccludeEngine,
    buffer: *mut c_char,
    capacity: usize,
    length_out: *mut usize,
) -> OccludeStatus {
    // SAFETY: caller's contract.
    unsafe {
        with_engine(handle, |st| {
            let reason = st.engine.fallback_reason().or(st.load_fallback.as_deref()).unwrap_or("").to_string();
            copy_string_out(&reason, buffer, capacity, length_out)
        })
    }
}

/// Testing hook for fail-over handling: make the backend simulate a device fault (an
/// `OccludeFault`); the next tick that touches the device fails over to the CPU (with
/// `fail_over_to_cpu`). `*injected_out` is 0 where the backend has no such hook (CPU).
///
/// # Safety
/// `injected_out` null or writable.
#[no_mangle]
pub unsafe extern "C" fn occlude_engine_inject_fault(
    handle: *mut OccludeEngine,
    fault: u32,
    injected_out: *mut u32,
) -> OccludeStatus {
    // SAFETY: caller's contract.
    unsafe {
        with_engine(handle, |st| {
            let f = match fault {
                x if x == OccludeFault::DeviceLost as u32 => InjectedFault::DeviceLost,
                x if x == OccludeFault::OutOfMemory as u32 => InjectedFault::OutOfMemory,
                x => return Err(invalid(format!("fault must be an OccludeFault value, got {x}"))),
            };
            put(injected_out, u32::from(st.engine.inject_fault(f)));
            Ok(())
        })
    }
}

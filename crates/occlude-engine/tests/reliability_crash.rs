//! Crash safety (issue 9, part 4), as a test: the harness of
//! `examples/crash_harness.rs` kills a child process with SIGKILL at random points while
//! it saves the map or spills evicted sectors to the disk store, and checks after every
//! kill that the previous map loads with its recorded digest and that every evicted
//! sector committed to disk is intact. The child is this test binary itself, re-run with
//! `OCCLUDE_CRASH_CHILD` set (see `crash_child`). CI also runs the example for longer.

#![allow(clippy::unwrap_used)]

// The example allows dead_code itself (its `main` is unused here).
#[path = "../examples/crash_harness.rs"]
mod harness;

use std::path::Path;
use std::process::Command;

const CHILD_ENV: &str = "OCCLUDE_CRASH_CHILD";

/// Entry point of the child process; a no-op in a normal test run.
#[test]
fn crash_child() {
    let Ok(spec) = std::env::var(CHILD_ENV) else { return };
    let mut parts = spec.splitn(3, '|');
    let mode = harness::Mode::parse(parts.next().unwrap()).unwrap();
    let seed: u64 = parts.next().unwrap().parse().unwrap();
    let dir = parts.next().unwrap();
    harness::run_child(mode, Path::new(dir), seed);
}

#[test]
fn kill_during_save_and_eviction_never_loses_committed_data() {
    if std::env::var(CHILD_ENV).is_ok() {
        return;
    }
    let exe = std::env::current_exe().unwrap();
    let spawn = |mode: harness::Mode, dir: &Path, seed: u64| {
        let mut c = Command::new(&exe);
        c.args(["crash_child", "--exact", "--nocapture", "--test-threads", "1"]);
        c.env(CHILD_ENV, format!("{}|{seed}|{}", mode.name(), dir.display()));
        c
    };
    let root = tempfile::tempdir().unwrap();
    let seed = std::env::var("OCCLUDE_CRASH_SEED").ok().and_then(|s| s.parse().ok()).unwrap_or(11);
    let s = harness::drive(&spawn, root.path(), 12.0, 14, seed);
    harness::print_summary(&s);
    assert!(s.failures.is_empty(), "{:#?}", s.failures);
    assert!(s.kills[0] >= 2 && s.kills[1] >= 2, "both modes were exercised");
    assert!(s.verified_commits.iter().sum::<usize>() >= 2, "some kills came after a committed save or spill");
}

//! C ABI for Occlude: two opaque handles, `OccludeReconstruction` (the synchronous
//! pipeline: fuse, re-mesh on demand, copy meshes out) and `OccludeEngine` (the real-time
//! engine: queued input from many cameras, `tick(budget)`, mesh events, memory tiers,
//! save/load, GPU or CPU backend), with hit tests and distances on a reconstruction
//! (`query.rs`). The header `include/occlude.h` is generated from
//! these modules by cbindgen (`build.rs`) and checked against the committed copy by a
//! test.
//!
//! Rules every export follows:
//! - it returns an `OccludeStatus`; `OCCLUDE_STATUS_OK` is 0; codes are append-only;
//! - on failure the message is kept per thread and read with `occlude_last_error`;
//! - no panic crosses the boundary: each body runs under `catch_unwind`, a panic becomes
//!   `OCCLUDE_STATUS_PANIC`, and the handle it happened on refuses further use
//!   (everything but destroy returns `OCCLUDE_STATUS_PANIC`);
//! - null pointers and inconsistent sizes are rejected with
//!   `OCCLUDE_STATUS_INVALID_ARGUMENT` / `BUFFER_SIZE`; invalid input never touches the map;
//! - structs that may grow start with `uint32_t struct_size` (set it to `sizeof` before
//!   every call); too small a size is `OCCLUDE_STATUS_STRUCT_SIZE`, never a stray read.
//!
//! Frames: poses are `world_from_camera`, row-major 4×4, metres; the camera frame is
//! OpenCV's (x right, y down, z forward); depth is z-depth. See `README.md` for Unity.

mod engine;
mod engine_info;
mod engine_types;
mod ffi;
mod query;
mod reconstruction;
mod status;

pub use engine::*;
pub use engine_info::*;
pub use engine_types::*;
pub use ffi::{OccludeIntrinsics, OccludeMeshView, OccludeSectorKey, OccludeTiming, OccludeVec3};
pub use query::*;
pub use reconstruction::*;
pub use status::{occlude_last_error, occlude_status_string, occlude_version, OccludeStatus};

//! Occlude simulation and evaluation: ground-truth worlds (analytic solids and triangle
//! meshes), simulated depth cameras, stereo rigs and ray sensors, trajectories, readers
//! for public RGB-D dataset layouts, accuracy/completeness metrics, and the built-in
//! scenarios with the driver that walks a rig through them (`scenario`).

pub mod building;
pub mod bvh;
pub mod datasets;
pub mod dynamic;
pub mod eval;
pub mod mesh_io;
pub mod rng;
pub mod scenario;
pub mod scene;
pub mod sensor;
pub mod trajectory;

//! Replaceable stages: the example post-mesh pass and a user mesher plug in without
//! forking.

#![allow(clippy::unwrap_used)]

mod common;

use occlude_core::keys::SectorKey;
use occlude_core::{Mesh, TsdfMap};
use occlude_engine::{CpuBackend, CpuSectorMesher, Engine, PassContext, PostMeshPass, QuantizeSimplify};
use std::sync::atomic::{AtomicUsize, Ordering};
use std::sync::Arc;

fn meshed(e: &mut Engine) -> Mesh {
    for f in common::frames(3, 0) {
        e.submit(f).unwrap();
        e.tick(f64::INFINITY);
    }
    e.merged_mesh()
}

#[test]
fn quantize_simplify_pass_reduces_and_keeps_seams() {
    let cell = 2.0 * common::config().map.voxel_size_m;
    let plain = meshed(&mut common::engine());
    let mut e = common::engine();
    e.add_pass(Box::new(QuantizeSimplify { cell_m: cell }));
    let simple = meshed(&mut e);
    assert!(simple.triangle_count() > 100);
    assert!(
        simple.triangle_count() * 2 < plain.triangle_count(),
        "{} vs {}",
        simple.triangle_count(),
        plain.triangle_count()
    );
    // Every vertex is a cell centre.
    for p in &simple.positions {
        let q = *p / cell - 0.5;
        assert!((q - q.round()).abs().max_element() < 1e-3);
    }
    // Events carry the simplified meshes.
    let ev = e.drain_events();
    assert!(ev.iter().filter_map(|x| x.mesh.as_ref()).all(|m| m.positions.iter().all(|p| {
        let q = *p / cell - 0.5;
        (q - q.round()).abs().max_element() < 1e-3
    })));
}

/// A user pass that only observes (e.g. a collider exporter).
#[derive(Debug, Default)]
struct CountingPass(Arc<AtomicUsize>);
impl PostMeshPass for CountingPass {
    fn name(&self) -> &str {
        "count"
    }
    fn apply(&self, ctx: &PassContext, mesh: Mesh) -> Mesh {
        assert!(ctx.voxel_size_m > 0.0);
        self.0.fetch_add(mesh.triangle_count(), Ordering::Relaxed);
        mesh
    }
}

/// A user meshing stage: the built-in one, but drops every other sector.
#[derive(Debug)]
struct Checkerboard;
impl CpuSectorMesher for Checkerboard {
    fn mesh_sector(&self, map: &TsdfMap, key: SectorKey, _lod: u8, min_weight: f32) -> Mesh {
        if (key.0.x + key.0.y + key.0.z).rem_euclid(2) == 0 {
            occlude_core::mesh::mesh_sector(map, key, min_weight)
        } else {
            Mesh::default()
        }
    }
}

#[test]
fn user_pass_and_user_mesher_plug_in() {
    let counter = Arc::new(AtomicUsize::new(0));
    let cfg = common::config();
    let backend = CpuBackend::new(cfg.map, cfg.fusion).unwrap().with_mesher(Box::new(Checkerboard));
    let mut e = Engine::new(cfg, Box::new(backend)).unwrap();
    e.add_pass(Box::new(CountingPass(counter.clone())));
    let m = meshed(&mut e);
    // Sectors are re-meshed as frames arrive: the pass saw at least the final meshes.
    assert!(m.triangle_count() > 0 && counter.load(Ordering::Relaxed) >= m.triangle_count());
    assert!(e.meshed_sectors().iter().all(|k| (k.0.x + k.0.y + k.0.z).rem_euclid(2) == 0));
}

//! Colliders: every published sector mesh comes with a simplified collider that is much
//! smaller, stays within the error bound of the render mesh, and opens no crack between
//! sectors (locked borders).

#![allow(clippy::unwrap_used)]

mod common;

use occlude_core::{MapConfig, Mesh};
use occlude_engine::colliders::deviation_m;
use occlude_engine::{ColliderConfig, Engine, EngineConfig, MeshEventKind};
use occlude_sim::scene::ShapeScene;
use occlude_sim::sensor::DepthCamera;
use rustc_hash::FxHashMap;

/// Open edges of a mesh after welding vertices at bit-identical positions, as position
/// pairs (smaller first).
fn open_edges(m: &Mesh) -> Vec<([u32; 3], [u32; 3])> {
    let key = |i: u32| m.positions[i as usize].to_array().map(f32::to_bits);
    let mut count: FxHashMap<([u32; 3], [u32; 3]), i32> = FxHashMap::default();
    for t in m.indices.chunks_exact(3) {
        for k in 0..3 {
            let (a, b) = (key(t[k]), key(t[(k + 1) % 3]));
            *count.entry(if a < b { (a, b) } else { (b, a) }).or_default() += 1;
        }
    }
    let mut open: Vec<_> = count.into_iter().filter(|&(_, n)| n == 1).map(|(e, _)| e).collect();
    open.sort_unstable();
    open
}

#[test]
fn colliders_are_small_close_and_crack_free() {
    let config = EngineConfig {
        map: MapConfig { voxel_size_m: 0.02, sector_bricks: 8 },
        colliders: Some(ColliderConfig::default()),
        ..common::config()
    };
    let vs = config.map.voxel_size_m;
    let mut e = Engine::cpu(config).unwrap();
    // Full-resolution frames: a coarse camera leaves pinholes whose borders (locked)
    // would dominate the collider.
    let (scene, cam) = (ShapeScene::room(), DepthCamera::kinect());
    let frames: Vec<_> = common::poses(4)
        .into_iter()
        .enumerate()
        .map(|(i, p)| cam.capture(&scene, p, i as f64 / 30.0, 0, i as u64).0)
        .collect();
    for f in frames {
        e.submit(f).unwrap();
        e.tick(f64::INFINITY);
    }
    // The latest mesh and collider of every sector, from the events alone.
    let mut latest: FxHashMap<_, (u64, Option<(Mesh, Mesh)>)> = FxHashMap::default();
    for ev in e.drain_events() {
        let entry = match ev.kind {
            MeshEventKind::Removed => {
                assert!(ev.collider.is_none(), "a removed sector has no collider");
                None
            }
            _ => {
                let (m, c) = (ev.mesh.as_deref().unwrap(), ev.collider.as_deref().expect("collider with the mesh"));
                assert!(c.triangle_count() > 0 && c.triangle_count() <= m.triangle_count());
                Some((m.clone(), c.clone()))
            }
        };
        let slot = latest.entry(ev.key).or_insert((0, None));
        assert!(ev.version > slot.0, "versions increase");
        *slot = (ev.version, entry);
    }
    let (mut render, mut collider) = (Mesh::default(), Mesh::default());
    for (m, c) in latest.values().filter_map(|(_, x)| x.as_ref()) {
        render.append(m);
        collider.append(c);
    }
    let (rt, ct) = (render.triangle_count(), collider.triangle_count());
    // The target is 15 % on a whole room; four frames leave holes and many
    // sector borders (locked), so this bound only catches a collider that does not
    // simplify. The figure on a full scan is measured by `occlude bench`-style runs.
    assert!(ct * 100 <= 20 * rt, "collider {ct} of {rt} triangles");
    // The collider stays within 2 voxels of the render mesh (the bound; the
    // simplifier is asked for 1). The other way round, hole borders inside a sector may
    // recede a little as they simplify, but every part of the render mesh stays covered.
    let there = deviation_m(&collider, &render, 8.0 * vs);
    let back = deviation_m(&render, &collider, 8.0 * vs);
    assert!(there <= 2.0 * vs, "collider {there} m off the render mesh");
    assert!(back <= 4.0 * vs, "render mesh {back} m from the collider");
    // No crack: along the sector faces the union of colliders is open only where the
    // render mesh is open (holes of unobserved space reaching a face). Inside a sector
    // hole borders may simplify.
    let side = 64.0 * vs;
    let on_face =
        |v: [u32; 3]| v.iter().any(|&b| ((f32::from_bits(b) / side) - (f32::from_bits(b) / side).round()).abs() < 1e-4);
    let open_r = open_edges(&render);
    let open_c = open_edges(&collider);
    let on_faces = open_c.iter().filter(|(a, b)| on_face(*a) && on_face(*b)).count();
    let extra: Vec<_> =
        open_c.iter().filter(|(a, b)| on_face(*a) && on_face(*b) && open_r.binary_search(&(*a, *b)).is_err()).collect();
    assert!(extra.is_empty(), "{} open collider edges on sector faces the render mesh does not have", extra.len());
    eprintln!(
        "{} open collider edges, {on_faces} of them on sector faces (all open in the render mesh too)",
        open_c.len()
    );
    eprintln!(
        "colliders: {ct} of {rt} triangles ({:.1} %), {:.2} voxels off the render mesh, render {:.2} voxels from them",
        100.0 * ct as f64 / rt as f64,
        there / vs,
        back / vs
    );
}

#[test]
fn colliders_are_off_unless_asked_for_and_bad_configs_are_refused() {
    let mut e = common::engine();
    for f in common::frames(2, 0) {
        e.submit(f).unwrap();
        e.tick(f64::INFINITY);
    }
    let ev = e.drain_events();
    assert!(!ev.is_empty() && ev.iter().all(|x| x.collider.is_none()));
    let bad = EngineConfig {
        colliders: Some(ColliderConfig { target_ratio: 2.0, ..Default::default() }),
        ..common::config()
    };
    assert!(Engine::cpu(bad).is_err());
}

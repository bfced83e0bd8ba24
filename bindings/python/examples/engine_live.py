"""A live loop over occlude.Engine: a camera walks past a synthetic wall, floor and ball
(rendered in numpy), every frame is submitted, the engine ticks under a frame budget and
a renderer-side dict of sector meshes follows the mesh events.

    python3 bindings/python/examples/engine_live.py [out.ply] [--backend gpu]
"""

import argparse

import numpy as np

import occlude

W, H = 320, 240
K = (240.0, 240.0, (W - 1) / 2, (H - 1) / 2)
u, v = np.meshgrid(np.arange(W), np.arange(H))
RAYS = np.stack([(u - K[2]) / K[0], (v - K[3]) / K[1], np.ones((H, W))], axis=-1)  # z = 1


def look_at(eye, target):
    z = target - eye
    z /= np.linalg.norm(z)
    x = np.cross(z, (0.0, 1.0, 0.0))
    x /= np.linalg.norm(x)
    m = np.eye(4)
    m[:3, 0], m[:3, 1], m[:3, 2], m[:3, 3] = x, np.cross(z, x), z, eye
    return m


def render(pose):
    """z-depth (metres, 0 = no hit) of the wall z = 3, the floor y = 1 (y down) and a ball."""
    r, o = RAYS @ pose[:3, :3].T, pose[:3, 3]
    hits = []
    for n, d in (((0, 0, 1), 3.0), ((0, 1, 0), 1.0)):
        n = np.asarray(n, float)
        with np.errstate(divide="ignore", invalid="ignore"):
            hits.append((d - n @ o) / (r @ n))
    c, rad = np.array([0.3, 0.6, 2.2]), 0.4
    oc = o - c
    a, b, cc = np.einsum("ijk,ijk->ij", r, r), 2 * (r @ oc), oc @ oc - rad * rad
    disc = b * b - 4 * a * cc
    hits.append(np.where(disc > 0, (-b - np.sqrt(np.maximum(disc, 0))) / (2 * a), np.inf))
    t = np.stack([np.where((h > 0) & np.isfinite(h), h, np.inf) for h in hits]).min(axis=0)
    return np.where(np.isfinite(t), t, 0.0).astype(np.float32)  # z-depth: rays have z = 1


def main():
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("out", nargs="?", help="write the final mesh here (.ply, .obj, .glb)")
    p.add_argument("--backend", choices=["cpu", "gpu"], default="cpu")
    args = p.parse_args()
    engine = occlude.Engine(voxel_size=0.02, backend=args.backend)
    if engine.fallback_reason:
        print("GPU fallback:", engine.fallback_reason)
    scene = {}  # sector key -> (vertices, faces, normals), as a renderer would hold it
    for i in range(60):
        eye = np.array([-0.6 + 0.02 * i, 0.0, 0.0])
        pose = look_at(eye, eye + (0.3, 0.25, 2.0))
        engine.submit_depth(render(pose), intrinsics=K, world_from_camera=pose)
        report = engine.tick(8.0)  # ms
        for ev in engine.drain_events():
            if ev.kind == "removed":
                scene.pop(ev.key, None)
            else:
                scene[ev.key] = ev.mesh
        if i % 15 == 0:
            print(f"tick {report['tick']:3d}: fuse {report['fuse_ms']:5.1f} ms, mesh {report['mesh_ms']:5.1f} ms, "
                  f"{report['sectors_meshed']} sectors meshed, {report['sectors_deferred']} deferred")
    engine.tick()  # finish the deferred meshing
    for ev in engine.drain_events():
        if ev.kind == "removed":
            scene.pop(ev.key, None)
        else:
            scene[ev.key] = ev.mesh
    triangles = sum(len(m[1]) for m in scene.values())
    mem = engine.memory()
    t = engine.tick_timings()
    print(f"{len(scene)} sectors, {triangles} triangles; tick p50 {t['p50']:.1f} ms, max {t['max']:.1f} ms; "
          f"{mem['accounted_ram_bytes'] / 2**20:.1f} MiB accounted RAM ({engine.backend} backend)")
    assert triangles == len(engine.merged_mesh()[1])
    if args.out:
        engine.export(args.out)
        print("wrote", args.out)


if __name__ == "__main__":
    main()

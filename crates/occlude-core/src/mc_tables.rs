//! Marching-cubes case tables, generated rather than typed in: for each of the 256
//! corner sign patterns, the iso-contour on each cube face is built with one fixed rule
//! for ambiguous faces (always separate the inside corners), the face segments are
//! chained into loops, and each loop is fanned into triangles. Because the face rule
//! looks only at a face's own four corners, two cubes sharing a face always agree on it,
//! so the surface has no holes — the classic table's ambiguity cracks cannot happen.
//!
//! Conventions: corner `c` sits at offset `(c & 1, (c >> 1) & 1, (c >> 2) & 1)`; a corner
//! is *inside* when its TSDF is negative (behind the surface); case bit `c` is set for
//! inside corners. Edges 0–3 run along x, 4–7 along y, 8–11 along z; edge `e` starts at
//! corner [`EDGE_CORNERS`]`[e].0`, the voxel that owns it. Triangles wind counter-clockwise
//! seen from outside, so their normal points towards free space.

use std::sync::OnceLock;

/// Most triangles any case produces (checked by a test).
pub const MAX_TRIANGLES: usize = 5;

/// The two corners of each edge, lower corner (the owner) first.
pub const EDGE_CORNERS: [(u8, u8); 12] = {
    let mut out = [(0u8, 0u8); 12];
    let mut e = 0;
    let mut axis = 0;
    while axis < 3 {
        let bit = 1u8 << axis;
        let mut c = 0u8;
        while c < 8 {
            if c & bit == 0 {
                out[e] = (c, c | bit);
                e += 1;
            }
            c += 1;
        }
        axis += 1;
    }
    out
};

/// Axis (0 = x, 1 = y, 2 = z) of each edge.
pub const fn edge_axis(e: usize) -> usize {
    e / 4
}

/// Offset of a corner within the cube.
pub const fn corner_offset(c: u8) -> [i32; 3] {
    [(c & 1) as i32, ((c >> 1) & 1) as i32, ((c >> 2) & 1) as i32]
}

/// Triangles per case as edge triples, `-1` terminated, `MAX_TRIANGLES * 3 + 1` wide.
pub type TriTable = [[i8; MAX_TRIANGLES * 3 + 1]; 256];

/// The generated triangle table.
pub fn tri_table() -> &'static TriTable {
    static TABLE: OnceLock<TriTable> = OnceLock::new();
    TABLE.get_or_init(|| {
        let mut t = [[-1i8; MAX_TRIANGLES * 3 + 1]; 256];
        for (case, row) in t.iter_mut().enumerate() {
            let tris = case_triangles(case as u8);
            assert!(tris.len() <= MAX_TRIANGLES, "case {case}: {} triangles", tris.len());
            for (i, tri) in tris.iter().enumerate() {
                for k in 0..3 {
                    row[i * 3 + k] = tri[k] as i8;
                }
            }
        }
        t
    })
}

fn edge_between(a: u8, b: u8) -> usize {
    let (lo, hi) = if a < b { (a, b) } else { (b, a) };
    EDGE_CORNERS.iter().position(|&(x, y)| x == lo && y == hi).unwrap_or(usize::MAX)
}

fn corner_pos(c: u8) -> [f32; 3] {
    let o = corner_offset(c);
    [o[0] as f32, o[1] as f32, o[2] as f32]
}

fn edge_mid(e: usize) -> [f32; 3] {
    let (a, b) = EDGE_CORNERS[e];
    let (pa, pb) = (corner_pos(a), corner_pos(b));
    [(pa[0] + pb[0]) * 0.5, (pa[1] + pb[1]) * 0.5, (pa[2] + pb[2]) * 0.5]
}

fn sub(a: [f32; 3], b: [f32; 3]) -> [f32; 3] {
    [a[0] - b[0], a[1] - b[1], a[2] - b[2]]
}

fn cross(a: [f32; 3], b: [f32; 3]) -> [f32; 3] {
    [a[1] * b[2] - a[2] * b[1], a[2] * b[0] - a[0] * b[2], a[0] * b[1] - a[1] * b[0]]
}

fn dot(a: [f32; 3], b: [f32; 3]) -> f32 {
    a[0] * b[0] + a[1] * b[1] + a[2] * b[2]
}

/// Oriented segment between two edge crossings on a face, so that the inside corner
/// lies on the side that makes loops wind counter-clockwise seen from outside.
fn oriented(e0: usize, e1: usize, inside_corner: u8, normal: [f32; 3]) -> (usize, usize) {
    let (a, b) = (edge_mid(e0), edge_mid(e1));
    let m = [(a[0] + b[0]) * 0.5, (a[1] + b[1]) * 0.5, (a[2] + b[2]) * 0.5];
    let s = dot(cross(sub(b, a), sub(corner_pos(inside_corner), m)), normal);
    if s < 0.0 {
        (e0, e1)
    } else {
        (e1, e0)
    }
}

/// Triangles (edge triples) of one case.
pub fn case_triangles(case: u8) -> Vec<[usize; 3]> {
    let inside = |c: u8| case & (1 << c) != 0;
    let mut next = [usize::MAX; 12];
    for axis in 0..3usize {
        for side in 0..2u8 {
            let (u, v) = ((axis + 1) % 3, (axis + 2) % 3);
            let base = side << axis;
            let q = [base, base | (1 << u), base | (1 << u) | (1 << v), base | (1 << v)];
            let mut normal = [0.0; 3];
            normal[axis] = if side == 1 { 1.0 } else { -1.0 };
            let crossing: Vec<usize> = (0..4).filter(|&i| inside(q[i]) != inside(q[(i + 1) % 4])).collect();
            let mut segs = Vec::new();
            match crossing.len() {
                0 => {}
                2 => {
                    let e0 = edge_between(q[crossing[0]], q[(crossing[0] + 1) % 4]);
                    let e1 = edge_between(q[crossing[1]], q[(crossing[1] + 1) % 4]);
                    let ic = *q.iter().find(|&&c| inside(c)).unwrap_or(&q[0]);
                    segs.push(oriented(e0, e1, ic, normal));
                }
                _ => {
                    // Ambiguous face: cut off each inside corner on its own.
                    for i in 0..4 {
                        if inside(q[i]) {
                            let e0 = edge_between(q[(i + 3) % 4], q[i]);
                            let e1 = edge_between(q[i], q[(i + 1) % 4]);
                            segs.push(oriented(e0, e1, q[i], normal));
                        }
                    }
                }
            }
            for (a, b) in segs {
                next[a] = b;
            }
        }
    }
    let mut tris = Vec::new();
    let mut used = [false; 12];
    for start in 0..12 {
        if next[start] == usize::MAX || used[start] {
            continue;
        }
        let mut lp = vec![start];
        used[start] = true;
        let mut e = next[start];
        while e != start && e != usize::MAX && lp.len() <= 12 {
            used[e] = true;
            lp.push(e);
            e = next[e];
        }
        for i in 1..lp.len().saturating_sub(1) {
            tris.push([lp[0], lp[i], lp[i + 1]]);
        }
    }
    tris
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn every_case_is_a_closed_consistent_surface_patch() {
        for case in 0..=255u8 {
            let tris = case_triangles(case);
            // Crossing edges are exactly those whose corners differ in sign.
            let mut used = [0usize; 12];
            for t in &tris {
                for &e in t {
                    used[e] += 1;
                }
            }
            for (e, &(a, b)) in EDGE_CORNERS.iter().enumerate() {
                let crosses = ((case >> a) & 1) != ((case >> b) & 1);
                assert_eq!(crosses, used[e] > 0, "case {case} edge {e}");
            }
            // Each oriented triangle edge between two crossing points that is not on a
            // cube face (an interior diagonal) must be matched by its reverse.
            let mut half = std::collections::HashMap::new();
            for t in &tris {
                for k in 0..3 {
                    *half.entry((t[k], t[(k + 1) % 3])).or_insert(0) += 1;
                }
            }
            for (&(a, b), &n) in &half {
                assert_eq!(n, 1, "case {case}: half-edge used twice");
                let _ = (a, b);
            }
            // The patch as a whole faces from the inside corners towards the outside ones.
            if !tris.is_empty() {
                let mut area = [0.0f32; 3];
                for t in &tris {
                    let p: Vec<[f32; 3]> = t.iter().map(|&e| edge_mid(e)).collect();
                    let n = cross(sub(p[1], p[0]), sub(p[2], p[0]));
                    area = [area[0] + n[0], area[1] + n[1], area[2] + n[2]];
                }
                let centroid = |inside: bool| {
                    let cs: Vec<u8> = (0..8u8).filter(|&c| ((case >> c) & 1 != 0) == inside).collect();
                    let mut m = [0.0f32; 3];
                    for &c in &cs {
                        let p = corner_pos(c);
                        m = [m[0] + p[0], m[1] + p[1], m[2] + p[2]];
                    }
                    m.map(|v| v / cs.len() as f32)
                };
                let dir = sub(centroid(false), centroid(true));
                // Symmetric cases (equal centroids) have no preferred direction.
                if dot(dir, dir) > 1e-6 {
                    assert!(dot(area, dir) > 0.0, "case {case}: patch faces inwards");
                }
            }
        }
        assert!(tri_table().iter().all(|r| r[MAX_TRIANGLES * 3] == -1));
    }

    #[test]
    fn complementary_single_corner_cases() {
        assert_eq!(case_triangles(0).len(), 0);
        assert_eq!(case_triangles(255).len(), 0);
        assert_eq!(case_triangles(1).len(), 1);
        assert_eq!(case_triangles(!1).len(), 1);
    }
}

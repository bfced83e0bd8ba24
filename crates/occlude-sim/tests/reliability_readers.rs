//! Readers under bad input (issue 9, parts 1–2), on stable Rust:
//!
//! - proptest: arbitrary and mutated bytes into the depth PNG, PLY and OBJ readers and the
//!   dataset text parsers give a value or an error, never a panic; depth PNGs round-trip;
//! - the committed fuzz corpus (`fuzz/corpus/*`, grown by `cargo +nightly fuzz`) is
//!   replayed through the same readers, so every input the fuzzer ever kept stays a
//!   regression test without nightly;
//! - `OCCLUDE_WRITE_FUZZ_CORPUS=1 cargo test -p occlude-sim --test reliability_readers`
//!   rewrites the small seed files of those corpora.

#![allow(clippy::unwrap_used)]

use occlude_sim::datasets::{read_depth_png, read_depth_png_bytes, write_depth_png, Dataset, DatasetFormat};
use occlude_sim::mesh_io::TriMesh;
use proptest::prelude::*;
use std::path::{Path, PathBuf};

fn corpus_dir(target: &str) -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR")).join("../../fuzz/corpus").join(target)
}

fn png_bytes(w: u32, h: u32, data: &[u16]) -> Vec<u8> {
    // Tests run in parallel threads of one process: every call gets its own file.
    static NEXT: std::sync::atomic::AtomicU64 = std::sync::atomic::AtomicU64::new(0);
    let n = NEXT.fetch_add(1, std::sync::atomic::Ordering::Relaxed);
    let dir = tempfile_dir();
    let p = dir.join(format!("p{w}x{h}-{n}.png"));
    write_depth_png(&p, w, h, data).unwrap();
    let b = std::fs::read(&p).unwrap();
    let _ = std::fs::remove_file(&p);
    b
}

fn tempfile_dir() -> PathBuf {
    let d = std::env::temp_dir().join(format!("occlude-reliability-{}", std::process::id()));
    std::fs::create_dir_all(&d).unwrap();
    d
}

const PLY_ASCII: &str =
    "ply\nformat ascii 1.0\nelement vertex 4\nproperty float x\nproperty float y\nproperty float z\n\
element face 2\nproperty list uchar int vertex_indices\nend_header\n0 0 0\n1 0 0\n1 1 0\n0 1 0\n3 0 1 2\n3 0 2 3\n";

fn ply_binary() -> Vec<u8> {
    let mut b = b"ply\nformat binary_little_endian 1.0\nelement vertex 3\nproperty float x\nproperty float y\n\
property float z\nelement face 1\nproperty list uchar uint vertex_indices\nend_header\n"
        .to_vec();
    for p in [[0.0f32, 0.0, 0.0], [1.0, 0.0, 0.0], [0.0, 1.0, 0.0]] {
        for c in p {
            b.extend_from_slice(&c.to_le_bytes());
        }
    }
    b.push(3);
    for i in [0u32, 1, 2] {
        b.extend_from_slice(&i.to_le_bytes());
    }
    b
}

const OBJ: &str = "# square\nv 0 0 0\nv 1 0 0\nv 1 1 0\nv 0 1 0\nvn 0 0 1\nf 1//1 2//1 3//1 4//1\nf -4 -3 -2\n";

/// Run one input through a reader the way its fuzz target does.
fn exercise(target: &str, data: &[u8]) {
    match target {
        "depth_png" => {
            if let Ok((w, h, s)) = read_depth_png_bytes(data, Path::new("x.png")) {
                assert_eq!(s.len(), w as usize * h as usize);
            }
        }
        "ply" => {
            if let Ok(m) = TriMesh::from_ply_bytes(data, Path::new("x.ply")) {
                assert!(m.validate().is_ok() || m.positions.iter().any(|p| !p.is_finite()));
            }
        }
        "obj" => {
            let _ = TriMesh::from_obj_str(&String::from_utf8_lossy(data), Path::new("x.obj"));
        }
        "dataset" => exercise_dataset(data),
        _ => unreachable!(),
    }
}

/// The dataset fuzz target's input format: first byte picks the layout, the rest is split
/// on 0xFF into that layout's files (empty = absent). Kept in step with
/// `fuzz/fuzz_targets/dataset.rs`.
const LAYOUTS: [(DatasetFormat, &[&str]); 4] = [
    (
        DatasetFormat::SevenScenes,
        &[
            "camera-intrinsics.txt",
            "frame-000000.pose.txt",
            "frame-000000.depth.png",
            "frame-000001.pose.txt",
            "frame-000001.depth.png",
        ],
    ),
    (
        DatasetFormat::Replica,
        &["cam_params.json", "office0/traj.txt", "office0/results/depth000000.png", "office0/results/depth000001.png"],
    ),
    (DatasetFormat::Icl, &["camera_primesense.json", "trajectory.log", "depth/00000.png", "depth/00001.png"]),
    (DatasetFormat::Tum, &["depth.txt", "groundtruth.txt", "camera.json", "depth/0.png", "associations.txt"]),
];

fn exercise_dataset(data: &[u8]) {
    let Some((&sel, rest)) = data.split_first() else { return };
    let (format, names) = LAYOUTS[sel as usize % 4];
    let dir = tempfile_dir().join(format!("ds-{:?}", std::thread::current().id())).join(format.name());
    let _ = std::fs::remove_dir_all(&dir);
    let parts: Vec<&[u8]> = rest.split(|&b| b == 0xFF).collect();
    for (i, name) in names.iter().enumerate() {
        if let Some(b) = parts.get(i).filter(|b| !b.is_empty()) {
            let p = dir.join(name);
            std::fs::create_dir_all(p.parent().unwrap()).unwrap();
            std::fs::write(&p, b).unwrap();
        }
    }
    for sub in ["depth", "office0/results"] {
        let _ = std::fs::create_dir_all(dir.join(sub));
    }
    if let Ok(ds) = Dataset::open(format, &dir) {
        // List files may only name files inside the folder, so frame 0 is always decoded.
        for f in &ds.frames {
            assert!(f.depth_path.starts_with(&dir), "{} escapes", f.depth_path.display());
            assert!(!f.depth_path.components().any(|c| c == std::path::Component::ParentDir));
        }
        if let Ok(f) = ds.load_frame(0) {
            assert!(f.validate().is_ok());
        }
    }
}

fn pose_text() -> &'static str {
    "1 0 0 0.5\n0 1 0 1.0\n0 0 1 -0.25\n0 0 0 1\n"
}

/// The seed inputs of every reader corpus: small, valid files of each layout.
fn seeds() -> Vec<(&'static str, String, Vec<u8>)> {
    let png = png_bytes(4, 3, &[0, 1000, 2000, 3000, 65535, 1, 2, 3, 4, 5, 6, 7]);
    let png_tum = png_bytes(4, 3, &[5000; 12]);
    let join = |sel: u8, parts: &[&[u8]]| {
        let mut v = vec![sel];
        for (i, p) in parts.iter().enumerate() {
            if i > 0 {
                v.push(0xFF);
            }
            v.extend_from_slice(p);
        }
        v
    };
    let k7 = b"585 0 320\n0 585 240\n0 0 1\n".as_slice();
    let replica_cam = br#"{"camera": {"w": 4, "h": 3, "fx": 3.0, "fy": 3.0, "cx": 1.5, "cy": 1.0, "scale": 1000.0}}"#;
    let traj = "1 0 0 0 0 1 0 0 0 0 1 0 0 0 0 1\n1 0 0 0.1 0 1 0 0 0 0 1 0 0 0 0 1\n";
    let icl_cam = br#"{"width": 4, "height": 3, "intrinsic_matrix": [3, 0, 0, 0, 3, 0, 1.5, 1, 1]}"#;
    let log = "0 0 1\n1 0 0 0\n0 1 0 0\n0 0 1 0\n0 0 0 1\n1 1 2\n1 0 0 0.1\n0 1 0 0\n0 0 1 0\n0 0 0 1\n";
    let tum_cam = br#"{"fx": 3.0, "fy": 3.0, "cx": 1.5, "cy": 1.0, "width": 4, "height": 3}"#;
    vec![
        ("depth_png", "seed-4x3.png".into(), png.clone()),
        ("depth_png", "seed-1x1.png".into(), png_bytes(1, 1, &[42])),
        ("ply", "seed-ascii.ply".into(), PLY_ASCII.as_bytes().to_vec()),
        ("ply", "seed-binary.ply".into(), ply_binary()),
        ("obj", "seed.obj".into(), OBJ.as_bytes().to_vec()),
        ("dataset", "seed-7scenes".into(), {
            // 7-Scenes images are 640×480: this PNG is the wrong size (an error path).
            join(0, &[k7, pose_text().as_bytes(), &png, pose_text().as_bytes(), &png])
        }),
        ("dataset", "seed-replica".into(), join(1, &[replica_cam, traj.as_bytes(), &png, &png])),
        ("dataset", "seed-icl".into(), join(2, &[icl_cam, log.as_bytes(), &png])),
        (
            "dataset",
            "seed-tum".into(),
            join(3, &[b"# depth\n1.0 depth/0.png\n", b"# gt\n1.005 0 0 0 0 0 0 1\n", tum_cam, &png_tum]),
        ),
        (
            "dataset",
            "seed-tum-assoc".into(),
            join(3, &[b"", b"1.0 0 0 0 0 0 0 1\n", b"", &png_tum, b"1.0 rgb/0.png 1.0 depth/0.png\n"]),
        ),
        // List names leaving the folder: refused at open, with file and line.
        (
            "dataset",
            "seed-tum-absolute".into(),
            join(3, &[b"1.0 /dev/zero\n", b"1.0 0 0 0 0 0 0 1\n", tum_cam, &png_tum]),
        ),
        (
            "dataset",
            "seed-tum-dotdot".into(),
            join(3, &[b"", b"1.0 0 0 0 0 0 0 1\n", b"", &png_tum, b"1.0 rgb/0.png 1.0 depth/../../x.png\n"]),
        ),
    ]
}

#[test]
fn seeds_are_valid_and_corpus_replays_cleanly() {
    // The seeds parse (except the deliberately mis-sized 7-Scenes one).
    let s = seeds();
    assert!(read_depth_png_bytes(&s[0].2, Path::new("s.png")).is_ok());
    assert!(TriMesh::from_ply_bytes(&s[2].2, Path::new("s.ply")).is_ok());
    assert!(TriMesh::from_ply_bytes(&s[3].2, Path::new("s.ply")).is_ok());
    assert_eq!(TriMesh::from_obj_str(OBJ, Path::new("s.obj")).unwrap().triangles.len(), 3);
    if std::env::var_os("OCCLUDE_WRITE_FUZZ_CORPUS").is_some() {
        for (target, name, bytes) in &s {
            let d = corpus_dir(target);
            std::fs::create_dir_all(&d).unwrap();
            std::fs::write(d.join(name), bytes).unwrap();
        }
    }
    let mut replayed = 0;
    for target in ["depth_png", "ply", "obj", "dataset"] {
        let Ok(entries) = std::fs::read_dir(corpus_dir(target)) else {
            println!("skipping corpus replay of {target}: fuzz/corpus/{target} missing");
            continue;
        };
        // Inputs that once crashed a fuzzer live beside the corpus, in fuzz/regressions.
        let regressions = std::fs::read_dir(corpus_dir(target).join("../../regressions").join(target));
        for e in entries.chain(regressions.into_iter().flatten()) {
            let p = e.unwrap().path();
            if std::env::var_os("OCCLUDE_REPLAY_VERBOSE").is_some() {
                println!("replaying {}", p.display());
            }
            let t = std::time::Instant::now();
            exercise(target, &std::fs::read(&p).unwrap());
            if t.elapsed().as_secs_f64() > 0.5 {
                println!("slow corpus input: {} took {:.1} s", p.display(), t.elapsed().as_secs_f64());
            }
            replayed += 1;
        }
    }
    // A PLY element with no properties and a count of 2.6·10¹⁷ used to loop that many
    // times over nothing (a hang in unoptimised builds); now it is skipped at once and
    // the file is rejected for what it lacks. A regression hangs this test.
    let ply = b"ply\nformat ascii 1.0\nelement ex 255632532464584477\nend_header\n03\n";
    let e = TriMesh::from_ply_bytes(ply, Path::new("x.ply")).unwrap_err().to_string();
    assert!(e.contains("no vertex element"), "{e}");
    let huge = corpus_dir("depth_png").join("../../regressions/depth_png/huge-dimensions.png");
    if let Ok(b) = std::fs::read(&huge) {
        let e = read_depth_png_bytes(&b, &huge).unwrap_err().to_string();
        assert!(e.contains("more than"), "{e}");
    }
    for (target, _, bytes) in &s {
        exercise(target, bytes);
    }
    println!("replayed {replayed} corpus files");
}

#[test]
fn depth_png_file_and_bytes_readers_agree() {
    let d = tempfile_dir();
    let p = d.join("agree.png");
    let data: Vec<u16> = (0..20).map(|i| i * 3000).collect();
    write_depth_png(&p, 5, 4, &data).unwrap();
    let a = read_depth_png(&p).unwrap();
    let b = read_depth_png_bytes(&std::fs::read(&p).unwrap(), &p).unwrap();
    assert_eq!(a, b);
    assert_eq!(a, (5, 4, data));
    // Errors name the file.
    let e = read_depth_png_bytes(b"not a png", Path::new("named.png")).unwrap_err().to_string();
    assert!(e.contains("named.png"), "{e}");
}

fn mutated(base: Vec<u8>) -> impl Strategy<Value = Vec<u8>> {
    let n = base.len();
    (proptest::collection::vec((0..n.max(1), any::<u8>()), 0..8), 0..=n, proptest::collection::vec(any::<u8>(), 0..8))
        .prop_map(move |(flips, cut, tail)| {
            let mut b = base.clone();
            for (i, x) in flips {
                if i < b.len() {
                    b[i] = x;
                }
            }
            b.truncate(cut.max(1));
            b.extend(tail);
            b
        })
}

proptest! {
    #![proptest_config(ProptestConfig { cases: 256, ..ProptestConfig::default() })]

    #[test]
    fn depth_png_roundtrips(w in 1u32..24, h in 1u32..24, seed in any::<u64>()) {
        let data: Vec<u16> = (0..w * h).map(|i| (seed.wrapping_mul(i as u64 + 1) >> 17) as u16).collect();
        let b = png_bytes(w, h, &data);
        prop_assert_eq!(read_depth_png_bytes(&b, Path::new("r.png")).unwrap(), (w, h, data));
    }

    #[test]
    fn readers_never_panic_on_arbitrary_bytes(data in proptest::collection::vec(any::<u8>(), 0..512)) {
        for t in ["depth_png", "ply", "obj", "dataset"] {
            exercise(t, &data);
        }
    }

    #[test]
    fn depth_png_never_panics_when_mutated(b in mutated(png_bytes(6, 5, &[1234; 30]))) {
        exercise("depth_png", &b);
    }

    #[test]
    fn ply_never_panics_when_mutated(b in prop_oneof![mutated(PLY_ASCII.as_bytes().to_vec()), mutated(ply_binary())]) {
        exercise("ply", &b);
    }

    #[test]
    fn obj_never_panics_when_mutated(b in mutated(OBJ.as_bytes().to_vec())) {
        exercise("obj", &b);
    }

    #[test]
    fn dataset_files_never_panic_when_mutated(i in 5usize..10, flips in proptest::collection::vec((any::<usize>(), any::<u8>()), 1..6)) {
        let mut b = seeds()[i].2.clone();
        let n = b.len();
        for (at, x) in flips {
            b[1 + at % (n - 1)] = x;
        }
        exercise("dataset", &b);
    }
}

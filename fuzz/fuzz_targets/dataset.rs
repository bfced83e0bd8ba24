//! Dataset layouts (`Dataset::open` + the first frame): the input is split on 0xFF bytes
//! into the text and image files of one layout (the first byte picks 7-Scenes, Replica,
//! ICL-NUIM or TUM), written to a private folder and opened. Any content gives a dataset
//! or an error naming the file, never a panic.
#![no_main]
use libfuzzer_sys::fuzz_target;
use occlude_sim::datasets::{Dataset, DatasetFormat};
use std::path::{Path, PathBuf};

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

fn root() -> PathBuf {
    thread_local! {
        static ROOT: PathBuf = {
            let base = if Path::new("/dev/shm").is_dir() { PathBuf::from("/dev/shm") } else { std::env::temp_dir() };
            base.join(format!("occlude-fuzz-ds-{}", std::process::id()))
        };
    }
    ROOT.with(|r| r.clone())
}

fuzz_target!(|data: &[u8]| {
    let Some((&sel, rest)) = data.split_first() else { return };
    let (format, names) = LAYOUTS[sel as usize % 4];
    let dir = root().join(format.name());
    let parts: Vec<&[u8]> = rest.split(|&b| b == 0xFF).collect();
    for (i, name) in names.iter().enumerate() {
        let p = dir.join(name);
        match parts.get(i) {
            // An empty part means "file absent".
            Some(b) if !b.is_empty() => {
                std::fs::create_dir_all(p.parent().unwrap()).unwrap();
                std::fs::write(&p, b).unwrap();
            }
            _ => {
                let _ = std::fs::remove_file(&p);
            }
        }
    }
    if format == DatasetFormat::Tum || format == DatasetFormat::Icl {
        let _ = std::fs::create_dir_all(dir.join("depth"));
    }
    if format == DatasetFormat::Replica {
        let _ = std::fs::create_dir_all(dir.join("office0/results"));
    }
    if let Ok(ds) = Dataset::open(format, &dir) {
        assert!(!ds.is_empty());
        // List files may only name files inside the folder (absolute names and `..` are
        // refused at open), so the first frame is decoded whatever the lists say.
        for f in &ds.frames {
            assert!(f.depth_path.starts_with(&dir), "{} escapes", f.depth_path.display());
            assert!(!f.depth_path.components().any(|c| c == std::path::Component::ParentDir));
        }
        if let Ok(f) = ds.load_frame(0) {
            assert!(f.validate().is_ok());
        }
    }
});

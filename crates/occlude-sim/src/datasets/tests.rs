use super::*;
use glam::Vec3;

fn data_dir() -> Option<PathBuf> {
    let d = PathBuf::from(concat!(env!("CARGO_MANIFEST_DIR"), "/../../../shared/data"));
    if d.is_dir() {
        Some(d)
    } else {
        println!("skipping: ../shared/data missing");
        None
    }
}

/// A fresh, empty temporary directory.
fn temp_dir(tag: &str) -> PathBuf {
    let p = std::env::temp_dir().join(format!("occlude-ds-{tag}-{}", std::process::id()));
    let _ = std::fs::remove_dir_all(&p);
    std::fs::create_dir_all(&p).expect("create temp dir");
    p
}

fn write(path: &Path, text: &str) {
    if let Some(parent) = path.parent() {
        std::fs::create_dir_all(parent).expect("mkdir");
    }
    std::fs::write(path, text).expect("write");
}

fn write_png16(path: &Path, w: u32, h: u32, value: u16, color: png::ColorType, depth: png::BitDepth) {
    if let Some(parent) = path.parent() {
        std::fs::create_dir_all(parent).expect("mkdir");
    }
    let file = std::fs::File::create(path).expect("create png");
    let mut enc = png::Encoder::new(std::io::BufWriter::new(file), w, h);
    enc.set_color(color);
    enc.set_depth(depth);
    let mut writer = enc.write_header().expect("png header");
    let bpp = match (color, depth) {
        (png::ColorType::Grayscale, png::BitDepth::Sixteen) => 2,
        (png::ColorType::Grayscale, png::BitDepth::Eight) => 1,
        (png::ColorType::Rgb, png::BitDepth::Eight) => 3,
        _ => unreachable!(),
    };
    let mut data = Vec::with_capacity((w * h) as usize * bpp);
    for i in 0..w * h {
        if bpp == 2 {
            data.extend_from_slice(&(value + (i % 7) as u16).to_be_bytes());
        } else {
            data.extend_from_slice(&vec![1u8; bpp]);
        }
    }
    writer.write_image_data(&data).expect("png data");
}

const IDENTITY_ROWS: &str = "1 0 0 0\n0 1 0 0\n0 0 1 0\n0 0 0 1\n";

#[test]
fn format_names() {
    for (f, n) in DatasetFormat::ALL.iter().zip(DatasetFormat::NAMES) {
        assert_eq!(n.parse::<DatasetFormat>().expect("name"), *f);
        assert_eq!(f.to_string(), n);
    }
    assert_eq!("TUM".parse::<DatasetFormat>().expect("case"), DatasetFormat::Tum);
    let e = "scannet".parse::<DatasetFormat>().expect_err("unknown").to_string();
    assert!(e.contains("scannet") && e.contains("7scenes"), "{e}");
}

#[test]
fn real_7scenes() {
    let Some(d) = data_dir() else { return };
    let ds = Dataset::open(DatasetFormat::SevenScenes, &d.join("7scenes-redkitchen")).expect("7scenes");
    assert_eq!(ds.len(), 300);
    // Integer pixel centres, as published.
    assert_eq!((ds.intrinsics.fx, ds.intrinsics.cx, ds.intrinsics.cy), (585.0, 320.0, 240.0));
    assert_eq!(ds.frames[10].index, 10);
    assert!((ds.frames[30].timestamp_s - 1.0).abs() < 1e-12);
    assert!(ds.frames[0].color_path.as_ref().is_some_and(|p| p.is_file()));
    let t = ds.frames[0].world_from_camera.translation;
    assert!((t - Vec3::new(-0.340_456_34, 0.016_469_818, 0.296_569_17)).length() < 1e-6, "{t}");
    let f = ds.load_frame(0).expect("frame 0");
    f.validate().expect("valid frame");
    let DepthData::U16 { data, scale_m } = &f.depth else { panic!("expected u16 depth") };
    assert_eq!(*scale_m, 0.001);
    let valid: Vec<f32> = data.iter().filter(|&&v| v > 0).map(|&v| v as f32 * scale_m).collect();
    assert!(valid.len() > data.len() / 2);
    let mean = valid.iter().sum::<f32>() / valid.len() as f32;
    assert!(mean > 0.5 && mean < 4.0, "mean depth {mean}");
    assert!(matches!(ds.load_frame(300), Err(DatasetError::FrameOutOfRange { index: 300, count: 300 })));
}

#[test]
fn real_replica() {
    let Some(d) = data_dir() else { return };
    let dir = d.join("replica-office0");
    let ds = Dataset::open(DatasetFormat::Replica, &dir).expect("replica");
    assert_eq!(ds.len(), 4);
    assert_eq!((ds.intrinsics.width, ds.intrinsics.height, ds.intrinsics.fx), (1200, 680, 600.0));
    // cam_params.json says (599.5, 339.5) with pixel i centred at i + 0.5.
    assert_eq!((ds.intrinsics.cx, ds.intrinsics.cy), (599.0, 339.0));
    assert!((ds.depth_scale_m - 1.0 / 6553.5).abs() < 1e-9);
    let (k, poses) = replica_poses(&dir).expect("poses");
    assert_eq!(poses.len(), 2000);
    assert_eq!(k, ds.intrinsics);
    assert_eq!(poses[3], ds.frames[3].world_from_camera);
    let f = ds.load_frame(3).expect("frame");
    f.validate().expect("valid");
    let valid = (0..f.depth.len()).filter(|&i| f.depth.metres(i) > 0.0).count();
    assert!(valid > f.depth.len() * 9 / 10);
    // The scene folder itself works too.
    let ds2 = Dataset::open(DatasetFormat::Replica, &dir.join("office0")).expect("scene dir");
    assert_eq!(ds2.frames, ds.frames);
}

#[test]
fn real_colour_images_decode_registered_to_depth() {
    let Some(d) = data_dir() else { return };
    for (format, dir, size) in [
        (DatasetFormat::SevenScenes, "7scenes-redkitchen", (640, 480)),
        (DatasetFormat::Replica, "replica-office0", (1200, 680)),
        (DatasetFormat::Icl, "icl-nuim-livingroom1", (640, 480)),
    ] {
        let ds = Dataset::open(format, &d.join(dir)).expect("dataset");
        let img = ds.load_colour(0).expect("decodes").expect("has colour");
        assert_eq!((img.width, img.height), size, "{format}");
        assert_eq!(img.rgb.len(), size.0 as usize * size.1 as usize * 3);
        // Real photographs/renders: the channels differ somewhere and are not flat.
        let mean =
            |c: usize| img.rgb.iter().skip(c).step_by(3).map(|&v| v as f64).sum::<f64>() / img.rgb.len() as f64 * 3.0;
        let (r, g, b) = (mean(0), mean(1), mean(2));
        assert!(r > 10.0 && r < 245.0 && (r - b).abs() + (r - g).abs() > 1.0, "{format}: {r} {g} {b}");
    }
    let ds = Dataset::open(DatasetFormat::SevenScenes, &d.join("7scenes-redkitchen")).expect("7scenes");
    assert!(matches!(ds.load_colour(300), Err(DatasetError::FrameOutOfRange { .. })));
}

fn png_bytes(
    w: u32,
    h: u32,
    color: png::ColorType,
    depth: png::BitDepth,
    data: &[u8],
    palette: Option<&[u8]>,
) -> Vec<u8> {
    let mut out = Vec::new();
    let mut enc = png::Encoder::new(&mut out, w, h);
    enc.set_color(color);
    enc.set_depth(depth);
    if let Some(p) = palette {
        enc.set_palette(p.to_vec());
    }
    enc.write_header().expect("header").write_image_data(data).expect("data");
    out
}

#[test]
fn colour_pngs_of_every_layout_become_rgb() {
    use png::{BitDepth, ColorType};
    let p = Path::new("c.png");
    let rgb = png_bytes(2, 1, ColorType::Rgb, BitDepth::Eight, &[1, 2, 3, 4, 5, 6], None);
    assert_eq!(read_colour_image_bytes(&rgb, p).expect("rgb").rgb, [1, 2, 3, 4, 5, 6]);
    let rgba = png_bytes(2, 1, ColorType::Rgba, BitDepth::Eight, &[1, 2, 3, 9, 4, 5, 6, 9], None);
    assert_eq!(read_colour_image_bytes(&rgba, p).expect("rgba").rgb, [1, 2, 3, 4, 5, 6]);
    let grey16 = png_bytes(2, 1, ColorType::Grayscale, BitDepth::Sixteen, &[0x12, 0x34, 0xfe, 0x00], None);
    assert_eq!(read_colour_image_bytes(&grey16, p).expect("grey").rgb, [0x12, 0x12, 0x12, 0xfe, 0xfe, 0xfe]);
    let indexed = png_bytes(2, 1, ColorType::Indexed, BitDepth::Eight, &[1, 0], Some(&[7, 8, 9, 10, 11, 12]));
    assert_eq!(read_colour_image_bytes(&indexed, p).expect("palette").rgb, [10, 11, 12, 7, 8, 9]);
    let img = read_colour_image_bytes(&rgb, p).expect("rgb");
    assert_eq!((img.width, img.height, img.pixel(1, 0)), (2, 1, Some([4, 5, 6])));
}

#[test]
fn bad_colour_files_are_typed_errors() {
    let p = Path::new("bad.jpg");
    let invalid = |bytes: &[u8]| matches!(read_colour_image_bytes(bytes, p), Err(DatasetError::Invalid { .. }));
    assert!(invalid(b"GIF89a...."), "unknown signature");
    assert!(invalid(&[0xff, 0xd8, 0xff, 0xd9]), "a JPEG with no frame");
    assert!(invalid(&[0xff, 0xd8, 0x00, 0x01, 0x02, 0x03, 0x04]), "garbage after SOI");
    // A baseline JPEG header claiming 65535 × 65535 pixels is refused before decoding.
    let huge = [
        0xff, 0xd8, 0xff, 0xc0, 0x00, 0x11, 0x08, 0xff, 0xff, 0xff, 0xff, 0x03, 0x01, 0x11, 0x00, 0x02, 0x11, 0x00,
        0x03, 0x11, 0x00, 0xff, 0xd9,
    ];
    assert!(invalid(&huge), "oversized JPEG");
    // A PNG header claiming 2^15 × 2^15 pixels (more than MAX_COLOUR_PIXELS).
    let mut big = png_bytes(1, 1, png::ColorType::Rgb, png::BitDepth::Eight, &[0, 0, 0], None);
    big[16..20].copy_from_slice(&(1u32 << 15).to_be_bytes());
    big[20..24].copy_from_slice(&(1u32 << 15).to_be_bytes());
    assert!(read_colour_image_bytes(&big, Path::new("big.png")).is_err(), "oversized PNG");
    // Truncated real data never panics: an error, or a full-size image.
    if let Some(d) = data_dir() {
        let bytes = std::fs::read(d.join("7scenes-redkitchen/frame-000000.color.jpg")).expect("jpg");
        for cut in [3, 100, bytes.len() / 2, bytes.len() - 2] {
            match read_colour_image_bytes(&bytes[..cut], p) {
                Ok(img) => assert_eq!(img.rgb.len(), 640 * 480 * 3, "cut at {cut}"),
                Err(e) => assert!(matches!(e, DatasetError::Invalid { .. }), "cut at {cut}: {e}"),
            }
        }
    }
    // A colour image of another size than the depth is an error for a dataset.
    let dir = temp_dir("colour-size");
    write(&dir.join("camera-intrinsics.txt"), "585 0 320\n0 585 240\n0 0 1\n");
    write_png16(&dir.join("frame-000000.depth.png"), 640, 480, 1000, png::ColorType::Grayscale, png::BitDepth::Sixteen);
    write(&dir.join("frame-000000.pose.txt"), IDENTITY_ROWS);
    write_png16(&dir.join("frame-000000.color.png"), 8, 8, 0, png::ColorType::Rgb, png::BitDepth::Eight);
    let ds = Dataset::open(DatasetFormat::SevenScenes, &dir).expect("open");
    let e = ds.load_colour(0).expect_err("wrong size");
    assert!(e.to_string().contains("registered"), "{e}");
    std::fs::remove_dir_all(&dir).ok();
}

#[test]
fn real_icl() {
    let Some(d) = data_dir() else { return };
    let ds = Dataset::open(DatasetFormat::Icl, &d.join("icl-nuim-livingroom1")).expect("icl");
    assert_eq!(ds.len(), 5);
    // Integer pixel centres, as published: the middle of 640×480 is (319.5, 239.5).
    assert_eq!((ds.intrinsics.fx, ds.intrinsics.fy, ds.intrinsics.cx, ds.intrinsics.cy), (525.0, 525.0, 319.5, 239.5));
    let t = ds.frames[1].world_from_camera.translation;
    assert!((t - Vec3::new(-0.310_358_72, 0.596_309_4, 2.126_036_1)).length() < 1e-5, "{t}");
    for i in 0..ds.len() {
        ds.load_frame(i).expect("icl frame").validate().expect("valid");
    }
}

#[test]
fn tum_synthetic_layout() {
    let dir = temp_dir("tum");
    write(&dir.join("depth.txt"), "# depth maps\n# file\n# timestamp filename\n1.000 depth/1.000.png\n1.100 depth/1.100.png\n2.000 depth/2.000.png\n");
    // Rotation of 90° about z: q = (0, 0, sin45, cos45).
    let s = std::f64::consts::FRAC_1_SQRT_2;
    write(
        &dir.join("groundtruth.txt"),
        &format!("# ground truth\n# timestamp tx ty tz qx qy qz qw\n0.99 1 2 3 0 0 {s} {s}\n1.105 4 5 6 0 0 0 1\n1.5 0 0 0 0 0 0 1\n"),
    );
    for name in ["1.000", "1.100", "2.000"] {
        write_png16(
            &dir.join(format!("depth/{name}.png")),
            640,
            480,
            5000,
            png::ColorType::Grayscale,
            png::BitDepth::Sixteen,
        );
    }
    let ds = Dataset::open(DatasetFormat::Tum, &dir).expect("tum");
    assert_eq!(ds.intrinsics, TUM_DEFAULT_INTRINSICS);
    assert_eq!(ds.len(), 2, "frame at t=2.0 has no pose within 0.02 s");
    assert_eq!(ds.frames[0].timestamp_s, 1.0);
    let p = ds.frames[0].world_from_camera;
    assert!((p.translation - Vec3::new(1.0, 2.0, 3.0)).length() < 1e-6);
    assert!((p.rotation * Vec3::X - Vec3::Y).length() < 1e-5, "90° about z");
    assert_eq!(ds.frames[1].world_from_camera.translation, Vec3::new(4.0, 5.0, 6.0));
    let f = ds.load_frame(0).expect("frame");
    assert!((f.depth.metres(0) - 1.0).abs() < 1e-6);

    // associations.txt takes precedence; camera.json overrides the intrinsics.
    write(&dir.join("associations.txt"), "1.09 rgb/a.png 1.100 depth/1.100.png\n");
    write(&dir.join("camera.json"), r#"{"fx": 500, "fy": 501, "cx": 320, "cy": 240, "width": 640, "height": 480}"#);
    let ds = Dataset::open(DatasetFormat::Tum, &dir).expect("tum assoc");
    assert_eq!(ds.len(), 1);
    assert_eq!(ds.intrinsics.fy, 501.0);
    assert_eq!(ds.frames[0].color_path, Some(dir.join("rgb/a.png")));
    assert_eq!(ds.frames[0].depth_path, dir.join("depth/1.100.png"));

    // Malformed lines name file and line.
    write(&dir.join("groundtruth.txt"), "# c\n1.0 0 0 0 0 0 0 1\n1.1 0 0 0 0 0 1\n");
    let e = Dataset::open(DatasetFormat::Tum, &dir).expect_err("short gt line").to_string();
    assert!(e.contains("groundtruth.txt line 3") && e.contains("expected 8 numbers, found 7"), "{e}");
    write(&dir.join("groundtruth.txt"), "1.0 0 0 0 0 0 0 2\n");
    let e = Dataset::open(DatasetFormat::Tum, &dir).expect_err("bad quaternion").to_string();
    assert!(e.contains("groundtruth.txt line 1") && e.contains("quaternion"), "{e}");
    write(&dir.join("associations.txt"), "1.09 rgb/a.png 1.100\n");
    let e = Dataset::open(DatasetFormat::Tum, &dir).expect_err("assoc").to_string();
    assert!(e.contains("associations.txt line 1"), "{e}");
    let _ = std::fs::remove_dir_all(&dir);
}

#[test]
fn replica_cam_params_round_trip_through_the_convention() {
    let dir = temp_dir("replica-cam");
    write(&dir.join("scene/traj.txt"), "1 0 0 0 0 1 0 0 0 0 1 0 0 0 0 1\n");
    let k = Intrinsics { width: 300, height: 170, fx: 150.0, fy: 151.0, cx: 149.5, cy: 84.5 };
    let path = dir.join("cam_params.json");
    write_replica_cam_params(&path, &k, 6553.5).expect("write");
    let text = std::fs::read_to_string(&path).expect("read");
    assert!(text.contains("\"cx\": 150,") && text.contains("\"cy\": 85,"), "Replica convention in the file: {text}");
    let (back, _) = replica_poses(&dir).expect("poses");
    assert_eq!(back, k);
    let _ = std::fs::remove_dir_all(&dir);
}

#[test]
fn replica_errors() {
    let dir = temp_dir("replica");
    let e = Dataset::open(DatasetFormat::Replica, &dir).expect_err("empty").to_string();
    assert!(e.contains("traj.txt"), "{e}");
    let scene = dir.join("room0");
    let good = "1 0 0 0 0 1 0 0 0 0 1 0 0 0 0 1\n";
    write(&scene.join("traj.txt"), &format!("{}1 0 0 0 0 1 0 0 0 0 1 0 0 0 0\n", good.repeat(6)));
    let e = Dataset::open(DatasetFormat::Replica, &dir).expect_err("no cam").to_string();
    assert!(e.contains("not found") && e.contains("cam_params.json"), "{e}");
    write(
        &dir.join("cam_params.json"),
        "{\"camera\": {\"w\": 8, \"h\": 6, \"fx\": 5, \"fy\": 5,\n \"cx\": 3.5, \"cy\": 2.5}}",
    );
    let e = Dataset::open(DatasetFormat::Replica, &dir).expect_err("no scale").to_string();
    assert!(e.contains("cam_params.json") && e.contains("scale"), "{e}");
    write(
        &dir.join("cam_params.json"),
        "{\"camera\": {\"w\": 8, \"h\": 6, \"fx\": 5, \"fy\": 5,\n \"cx\": 3.5, \"cy\": 2.5, }}",
    );
    let e = Dataset::open(DatasetFormat::Replica, &dir).expect_err("bad json").to_string();
    assert!(e.contains("cam_params.json line 2"), "{e}");
    write(
        &dir.join("cam_params.json"),
        r#"{"camera": {"w": 8, "h": 6, "fx": 5, "fy": 5, "cx": 3.5, "cy": 2.5, "scale": 1000}}"#,
    );
    let e = Dataset::open(DatasetFormat::Replica, &dir).expect_err("short line").to_string();
    assert!(e.contains("traj.txt line 7: expected 16 numbers, found 15"), "{e}");
    write(&scene.join("traj.txt"), &format!("{good}2 0 0 0 0 1 0 0 0 0 1 0 0 0 0 1\n{}", good.repeat(4)));
    let e = Dataset::open(DatasetFormat::Replica, &dir).expect_err("non-rigid").to_string();
    assert!(e.contains("traj.txt line 2") && e.contains("orthonormal"), "{e}");
    write(&scene.join("traj.txt"), &good.repeat(6));
    let e = Dataset::open(DatasetFormat::Replica, &dir).expect_err("no results").to_string();
    assert!(e.contains("results"), "{e}");
    std::fs::create_dir_all(scene.join("results")).expect("mkdir");
    let e = Dataset::open(DatasetFormat::Replica, &dir).expect_err("no frames").to_string();
    assert!(e.contains("no usable replica frames"), "{e}");
    let (_, poses) = replica_poses(&dir).expect("poses without renders");
    assert_eq!(poses.len(), 6);

    // PNG checks: wrong size, wrong bit depth, wrong channels, garbage.
    let png = scene.join("results/depth000002.png");
    write_png16(&png, 8, 6, 1000, png::ColorType::Grayscale, png::BitDepth::Sixteen);
    let ds = Dataset::open(DatasetFormat::Replica, &dir).expect("one frame");
    assert_eq!(ds.frames.len(), 1);
    assert_eq!(ds.frames[0].index, 2);
    let f = ds.load_frame(0).expect("load");
    let DepthData::U16 { data, .. } = &f.depth else { panic!("u16") };
    assert_eq!(&data[..3], &[1000, 1001, 1002], "big-endian samples decoded");
    write_png16(&png, 9, 6, 1000, png::ColorType::Grayscale, png::BitDepth::Sixteen);
    let e = ds.load_frame(0).expect_err("size").to_string();
    assert!(e.contains("depth000002.png") && e.contains("9x6") && e.contains("8x6"), "{e}");
    write_png16(&png, 8, 6, 0, png::ColorType::Grayscale, png::BitDepth::Eight);
    let e = ds.load_frame(0).expect_err("8-bit").to_string();
    assert!(e.contains("depth000002.png") && e.contains("16-bit"), "{e}");
    write_png16(&png, 8, 6, 0, png::ColorType::Rgb, png::BitDepth::Eight);
    let e = ds.load_frame(0).expect_err("rgb").to_string();
    assert!(e.contains("depth000002.png") && e.contains("Rgb"), "{e}");
    write(&png, "not a png");
    let e = ds.load_frame(0).expect_err("garbage").to_string();
    assert!(e.contains("depth000002.png"), "{e}");
    std::fs::remove_file(&png).expect("rm");
    let e = ds.load_frame(0).expect_err("missing").to_string();
    assert!(e.contains("not found") && e.contains("depth000002.png"), "{e}");
    let _ = std::fs::remove_dir_all(&dir);
}

#[test]
fn seven_scenes_and_icl_errors() {
    let dir = temp_dir("7s");
    let e = Dataset::open(DatasetFormat::SevenScenes, &dir.join("nope")).expect_err("no dir").to_string();
    assert!(e.contains("dataset directory not found") && e.contains("nope"), "{e}");
    let e = Dataset::open(DatasetFormat::SevenScenes, &dir).expect_err("no K").to_string();
    assert!(e.contains("camera-intrinsics.txt"), "{e}");
    write(&dir.join("camera-intrinsics.txt"), "585 0 320\n0 585 240\n0 0\n");
    let e = Dataset::open(DatasetFormat::SevenScenes, &dir).expect_err("short K").to_string();
    assert!(e.contains("camera-intrinsics.txt line 3: expected 9 numbers, found 8"), "{e}");
    write(&dir.join("camera-intrinsics.txt"), "585 0 320\n0 585 240\n0 0 1\n");
    let e = Dataset::open(DatasetFormat::SevenScenes, &dir).expect_err("no frames").to_string();
    assert!(e.contains("no usable 7scenes frames"), "{e}");
    write_png16(&dir.join("frame-000000.depth.png"), 4, 4, 1, png::ColorType::Grayscale, png::BitDepth::Sixteen);
    let e = Dataset::open(DatasetFormat::SevenScenes, &dir).expect_err("no pose").to_string();
    assert!(e.contains("pose file not found") && e.contains("frame-000000.pose.txt"), "{e}");
    write(&dir.join("frame-000000.pose.txt"), "1 0 0 0\n0 1 0 0\n0 0 1 zero\n0 0 0 1\n");
    let e = Dataset::open(DatasetFormat::SevenScenes, &dir).expect_err("bad token").to_string();
    assert!(e.contains("frame-000000.pose.txt line 3") && e.contains("\"zero\""), "{e}");
    write(&dir.join("frame-000000.pose.txt"), IDENTITY_ROWS);
    let ds = Dataset::open(DatasetFormat::SevenScenes, &dir).expect("opens");
    let e = ds.load_frame(0).expect_err("4x4 png vs 640x480").to_string();
    assert!(e.contains("4x4") && e.contains("640x480"), "{e}");
    // Issue 17 item 9: a skew or a bottom row other than 0 0 1 was silently ignored.
    for k in ["585 2 320\n0 585 240\n0 0 1\n", "585 0 320\n0 585 240\n0 0 2\n", "585 0 320\n0 585 240\n1 0 1\n"] {
        write(&dir.join("camera-intrinsics.txt"), k);
        let e = Dataset::open(DatasetFormat::SevenScenes, &dir).expect_err("not a pinhole K").to_string();
        assert!(e.contains("camera-intrinsics.txt line 1") && e.contains("zero skew, bottom row 0 0 1"), "{e}");
    }
    // Issue 17 item 9: focal lengths and principal points far outside any camera.
    for k in ["1e-30 0 320\n0 585 240\n0 0 1\n", "585 0 320\n0 1e30 240\n0 0 1\n", "585 0 1e9\n0 585 240\n0 0 1\n"] {
        write(&dir.join("camera-intrinsics.txt"), k);
        let e = Dataset::open(DatasetFormat::SevenScenes, &dir).expect_err("implausible K").to_string();
        assert!(e.contains("camera-intrinsics.txt") && e.contains("expected"), "{e}");
    }
    write(&dir.join("camera-intrinsics.txt"), "585 0 320\n0 585 240\n0 0 1\n");
    // Issue 17 item 9: `frame-1` and `frame-000001` were both loaded as frame 1.
    write_png16(&dir.join("frame-000001.depth.png"), 4, 4, 1, png::ColorType::Grayscale, png::BitDepth::Sixteen);
    write(&dir.join("frame-000001.pose.txt"), IDENTITY_ROWS);
    assert_eq!(Dataset::open(DatasetFormat::SevenScenes, &dir).expect("opens").frames.len(), 2);
    write_png16(&dir.join("frame-1.depth.png"), 4, 4, 1, png::ColorType::Grayscale, png::BitDepth::Sixteen);
    write(&dir.join("frame-1.pose.txt"), IDENTITY_ROWS);
    let e = Dataset::open(DatasetFormat::SevenScenes, &dir).expect_err("duplicate frame").to_string();
    assert!(e.contains("are both frame 1") && e.contains("frame-000001.depth.png"), "{e}");
    let _ = std::fs::remove_dir_all(&dir);

    let dir = temp_dir("icl");
    write(
        &dir.join("camera_primesense.json"),
        r#"{"width": 640, "height": 480, "intrinsic_matrix": [525, 0, 0, 0, 525, 0, 319.5, 239.5, 1]}"#,
    );
    write(&dir.join("trajectory.log"), &format!("0 0 1\n{IDENTITY_ROWS}1 1 2\n1 0 0 0\n0 1 0 0\n"));
    let e = Dataset::open(DatasetFormat::Icl, &dir).expect_err("truncated log").to_string();
    assert!(e.contains("trajectory.log line 6") && e.contains("2 of 4"), "{e}");
    write(&dir.join("trajectory.log"), &format!("0 0 1\n{IDENTITY_ROWS}1 1\n{IDENTITY_ROWS}"));
    let e = Dataset::open(DatasetFormat::Icl, &dir).expect_err("bad header").to_string();
    assert!(e.contains("trajectory.log line 6"), "{e}");
    write(&dir.join("trajectory.log"), &format!("0 0 1\n{IDENTITY_ROWS}"));
    let e = Dataset::open(DatasetFormat::Icl, &dir).expect_err("no depth dir").to_string();
    assert!(e.contains("depth folder not found"), "{e}");
    write_png16(&dir.join("depth/00000.png"), 640, 480, 1500, png::ColorType::Grayscale, png::BitDepth::Sixteen);
    let ds = Dataset::open(DatasetFormat::Icl, &dir).expect("icl opens");
    assert!((ds.load_frame(0).expect("frame").depth.metres(0) - 1.5).abs() < 1e-6);
    write(&dir.join("camera_primesense.json"), r#"{"width": 640, "height": 480, "intrinsic_matrix": [525, 0, 0]}"#);
    let e = Dataset::open(DatasetFormat::Icl, &dir).expect_err("short K").to_string();
    assert!(e.contains("camera_primesense.json") && e.contains("9 numbers"), "{e}");
    let _ = std::fs::remove_dir_all(&dir);
}

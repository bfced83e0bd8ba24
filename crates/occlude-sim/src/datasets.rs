//! Readers for public RGB-D datasets, yielding [`DepthFrame`]s with their reference poses.
//!
//! [`Dataset::open`] only parses the small text files (intrinsics, poses, file lists) and
//! checks that they are well formed; depth images are decoded one at a time by
//! [`Dataset::load_frame`]. Layouts:
//!
//! - **7scenes** (`"7scenes"`): `frame-NNNNNN.depth.png` (16-bit, millimetres),
//!   `frame-NNNNNN.pose.txt` (4×4 row-major `world_from_camera`), `camera-intrinsics.txt`
//!   (3×3 K), optional `frame-NNNNNN.color.{png,jpg}`. Images are 640×480; timestamps are
//!   frame index / 30 s.
//! - **replica** (`"replica"`, NICE-SLAM layout): `cam_params.json`
//!   (`{"camera": {w, h, fx, fy, cx, cy, scale}}`) and one scene subfolder with `traj.txt`
//!   (one 4×4 row-major `world_from_camera` per line) and `results/depthNNNNNN.png`
//!   (metres = value / scale) plus optional `results/frameNNNNNN.jpg`. Frame index = pose
//!   line index; poses without a depth image are skipped (see [`replica_poses`] for all of
//!   them). `dir` may also be the scene folder itself, with `cam_params.json` in it or in
//!   its parent. Timestamps are frame index / 30 s.
//! - **icl** (`"icl"`, augmented ICL-NUIM / Redwood layout): `trajectory.log` (blocks of a
//!   line `i j k` and 4 lines of a 4×4 `world_from_camera`), `camera_primesense.json`
//!   (`width`, `height`, `intrinsic_matrix`: 9 numbers, column-major), `depth/NNNNN.png`
//!   (millimetres) and optional `color/NNNNN.{jpg,png}`. Frame i is the i-th block;
//!   blocks without a depth image are skipped. Timestamps are frame index / 30 s.
//! - **tum** (`"tum"`, TUM RGB-D layout): `associations.txt` if present (lines
//!   `t_rgb rgb/x.png t_depth depth/x.png`; the reverse order `t_depth depth/.. t_rgb rgb/..`
//!   is recognised by the folder names), else `depth.txt` (`timestamp filename`);
//!   `groundtruth.txt` (`timestamp tx ty tz qx qy qz qw`). Each depth frame takes the
//!   ground-truth pose with the nearest timestamp; frames with none within
//!   [`TUM_MAX_POSE_GAP_S`] are skipped. Depth is 1/5000 m per unit. Intrinsics are the
//!   freiburg1 defaults ([`TUM_DEFAULT_INTRINSICS`]: fx 517.3, fy 516.5, cx 318.6,
//!   cy 255.3, 640×480) unless the folder holds a `camera.json` with
//!   `{"fx", "fy", "cx", "cy", "width", "height"}`, which then takes precedence. Lines
//!   starting with `#` are comments in all TUM text files.
//!
//! **Colour.** [`Dataset::load_colour`] decodes a frame's colour image (JPEG or PNG, see
//! [`read_colour_image`]) as 8-bit RGB registered to its depth image; depth-only users never
//! open it.
//!
//! Every malformed file gives a [`DatasetError`] naming the file, and the 1-based line for
//! text files; a dataset with no usable frame is an error too.
//!
//! **Pixel centres.** [`Dataset::intrinsics`] (and [`replica_poses`]) are always in the
//! core's convention, [`PixelCentre::Integer`]: each reader restates its dataset's published
//! principal point from the convention [`DatasetFormat::pixel_centre`] gives for it. Those
//! conventions, and the evidence for them:
//!
//! - **replica**: [`PixelCentre::HalfInteger`] (pixel i centred at i + 0.5), so `cx`, `cy`
//!   read 0.5 px lower than `cam_params.json` says (599.5 → 599.0 for office0). Measured on
//!   the shipped renders of office0: the ground-truth mesh raycast through i + 0.5 matches
//!   them to a median of ~0.1 mm, through i to ~1.4 mm, and fusing them with the file's
//!   values as integer centres costs 1.8 mm instead of 0.7 mm of accuracy (tests
//!   `mesh_renderer_matches_the_shipped_replica_renders` and
//!   `shipped_replica_renders_fuse_to_the_ground_truth` in `tests/reconstruction.rs`).
//! - **7scenes**: [`PixelCentre::Integer`] (as published). `camera-intrinsics.txt` holds the
//!   dataset's nominal Kinect values (585, 320, 240), not a calibration; the pipeline that
//!   ships these frames (andyzeng/tsdf-fusion) projects with `round(fx·x/z + cx)`, i.e. integer
//!   centres. Half a pixel is well inside the error of a nominal principal point, and the
//!   shipped data (real sensor, no ground-truth mesh, poses from KinectFusion) cannot resolve
//!   it: fusing every 3rd frame and comparing held-out frames with the mesh seen through the
//!   same intrinsics, the residual falls steadily (≈0.4 % per pixel) as cx, cy move from
//!   +0.5 to −3 px, with no step at either convention.
//! - **icl**: [`PixelCentre::Integer`] (as published). The published principal point
//!   (319.5, 239.5) is the exact middle of a 640×480 image in integer-centre coordinates
//!   ((640 − 1)/2), as a synthetic render's symmetric frustum has it; read as half-integer
//!   it would sit half a pixel off the middle. The same values are Open3D's PrimeSense
//!   default, used by its legacy TSDF integration (the one this copy was shipped for), which
//!   rounds projections: integer centres. The five shipped frames (simulated noise, 2.5 cm of motion between
//!   frames, no ground-truth mesh) cannot resolve it: the same held-out check moves by less
//!   than its noise between −1 and +1 px.
//! - **tum**: [`PixelCentre::Integer`] (as published). The freiburg intrinsics come from an
//!   OpenCV/ROS calibration, and TUM's own `generate_pointcloud.py` back-projects pixel
//!   `(u, v)` as `(u − cx)·Z/fx` with integer `u`. A `camera.json` is read in the same
//!   convention. No TUM data is shipped for a test.
//!
//! **Confinement.** A dataset is read from inside its folder only. File names taken from a
//! list file (TUM `associations.txt`, `depth.txt`) must be relative and free of `..`;
//! every file a reader opens (metadata, lists, poses, depth images) and every colour path
//! it reports must resolve, symbolic links followed, inside the dataset folder (the folder
//! itself may be a link; link the whole folder rather than parts of it). Violations are
//! [`DatasetError::OutsideDataset`] naming the list file and line, or the file. Only
//! regular files are read, text files up to [`MAX_TEXT_FILE_BYTES`], depth images up to
//! [`MAX_DEPTH_PNG_FILE_BYTES`] and colour images up to [`MAX_COLOUR_FILE_BYTES`], so no name can make a reader consume a device such as
//! `/dev/zero`, block on a FIFO or exhaust memory. The one designed exception: a Replica
//! scene folder opened directly may take `cam_params.json` from its parent.

use occlude_core::{ColourImage, DepthData, DepthFrame, Intrinsics, PixelCentre, Pose};
use std::fmt;
use std::path::{Path, PathBuf};
use std::str::FromStr;

/// Largest allowed gap between a TUM depth timestamp and its ground-truth pose, seconds.
pub const TUM_MAX_POSE_GAP_S: f64 = 0.02;

/// TUM RGB-D freiburg1 intrinsics, used when a TUM folder has no `camera.json`.
pub const TUM_DEFAULT_INTRINSICS: Intrinsics =
    Intrinsics { width: 640, height: 480, fx: 517.3, fy: 516.5, cx: 318.6, cy: 255.3 };

/// Largest depth image [`read_depth_png`] decodes, pixels (8192 × 8192).
pub const MAX_DEPTH_PNG_PIXELS: u64 = 1 << 26;

/// Largest depth PNG file [`read_depth_png`] reads, bytes (twice the raw size of the
/// largest image it decodes).
pub const MAX_DEPTH_PNG_FILE_BYTES: u64 = 4 * MAX_DEPTH_PNG_PIXELS;

/// Largest colour image [`read_colour_image`] decodes, pixels (8192 × 8192).
pub const MAX_COLOUR_PIXELS: u64 = 1 << 26;

/// Largest colour image file [`read_colour_image`] reads, bytes (a little more than the raw
/// RGB of the largest image it decodes, which no JPEG or PNG of it exceeds).
pub const MAX_COLOUR_FILE_BYTES: u64 = 4 * MAX_COLOUR_PIXELS;

/// Largest text or JSON file (intrinsics, poses, trajectories, file lists) a reader reads,
/// bytes.
pub const MAX_TEXT_FILE_BYTES: u64 = 256 << 20;

/// Frame rate assumed for datasets without timestamps (7-Scenes, Replica, ICL-NUIM).
const NOMINAL_FPS: f64 = 30.0;

/// Errors from opening a dataset or loading one of its frames.
#[derive(Debug, thiserror::Error)]
pub enum DatasetError {
    /// A required file or directory does not exist.
    #[error("{what} not found: {}", path.display())]
    NotFound {
        /// What was expected there ("dataset directory", "pose file", ...).
        what: &'static str,
        /// Path looked at.
        path: PathBuf,
    },
    /// Reading a file or directory failed.
    #[error("cannot read {}: {source}", path.display())]
    Io {
        /// Path involved.
        path: PathBuf,
        /// OS error.
        source: std::io::Error,
    },
    /// A malformed line of a text file.
    #[error("{} line {line}: {message}", path.display())]
    Parse {
        /// File involved.
        path: PathBuf,
        /// 1-based line number.
        line: usize,
        /// What was wrong.
        message: String,
    },
    /// A file name in a list file, or a file the dataset refers to, that leads outside the
    /// dataset folder (absolute, `..`, or a symbolic link pointing out).
    #[error("{}{}: {message}", path.display(), line.map(|l| format!(" line {l}")).unwrap_or_default())]
    OutsideDataset {
        /// The list file naming it, or the file itself.
        path: PathBuf,
        /// 1-based line of the list file, when the name came from one.
        line: Option<usize>,
        /// What leads out, and where to.
        message: String,
    },
    /// A file that is malformed as a whole (JSON, PNG, wrong image size, ...).
    #[error("{}: {message}", path.display())]
    Invalid {
        /// File involved.
        path: PathBuf,
        /// What was wrong.
        message: String,
    },
    /// The dataset has no frame that can be used.
    #[error("{}: {message}", path.display())]
    NoFrames {
        /// Dataset directory.
        path: PathBuf,
        /// Why.
        message: String,
    },
    /// [`Dataset::load_frame`] was asked for a frame that does not exist.
    #[error("frame index {index} out of range (dataset has {count} frames)")]
    FrameOutOfRange {
        /// Requested index.
        index: usize,
        /// Number of frames.
        count: usize,
    },
    /// An unknown name was given to [`DatasetFormat::from_str`].
    #[error("unknown dataset format {0:?} (expected one of: 7scenes, replica, icl, tum)")]
    UnknownFormat(String),
}

/// Result alias for this module.
pub type Result<T, E = DatasetError> = std::result::Result<T, E>;

/// Supported dataset layouts.
#[derive(Copy, Clone, Debug, PartialEq, Eq, Hash)]
pub enum DatasetFormat {
    /// Microsoft 7-Scenes.
    SevenScenes,
    /// Replica renders in the NICE-SLAM layout.
    Replica,
    /// Augmented ICL-NUIM (Redwood `.log` trajectory).
    Icl,
    /// TUM RGB-D.
    Tum,
}

impl DatasetFormat {
    /// All formats, in the order of their names in [`DatasetFormat::NAMES`].
    pub const ALL: [DatasetFormat; 4] =
        [DatasetFormat::SevenScenes, DatasetFormat::Replica, DatasetFormat::Icl, DatasetFormat::Tum];
    /// Accepted names.
    pub const NAMES: [&'static str; 4] = ["7scenes", "replica", "icl", "tum"];

    /// The pixel-centre convention of the intrinsics this format's files publish (evidence
    /// in the module docs). Readers convert from it, so [`Dataset::intrinsics`] is always
    /// [`PixelCentre::Integer`], like every [`Intrinsics`].
    pub fn pixel_centre(self) -> PixelCentre {
        match self {
            DatasetFormat::Replica => PixelCentre::HalfInteger,
            DatasetFormat::SevenScenes | DatasetFormat::Icl | DatasetFormat::Tum => PixelCentre::Integer,
        }
    }

    /// Canonical name (as accepted by `FromStr`).
    pub fn name(self) -> &'static str {
        match self {
            DatasetFormat::SevenScenes => "7scenes",
            DatasetFormat::Replica => "replica",
            DatasetFormat::Icl => "icl",
            DatasetFormat::Tum => "tum",
        }
    }
}

impl fmt::Display for DatasetFormat {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        f.write_str(self.name())
    }
}

impl FromStr for DatasetFormat {
    type Err = DatasetError;
    /// Case-insensitive: "7scenes", "replica", "icl", "tum".
    fn from_str(s: &str) -> Result<Self> {
        let lower = s.trim().to_ascii_lowercase();
        Self::ALL.into_iter().find(|f| f.name() == lower).ok_or_else(|| DatasetError::UnknownFormat(s.to_string()))
    }
}

/// One frame of a dataset, not yet loaded.
#[derive(Clone, Debug, PartialEq)]
pub struct FrameRef {
    /// Frame number within the dataset's own numbering (file/pose index).
    pub index: usize,
    /// 16-bit depth PNG.
    pub depth_path: PathBuf,
    /// Colour image, if the dataset has one for this frame.
    pub color_path: Option<PathBuf>,
    /// Reference camera pose.
    pub world_from_camera: Pose,
    /// Capture time, seconds.
    pub timestamp_s: f64,
}

/// An opened dataset: camera, depth scale and the list of frames.
#[derive(Clone, Debug)]
pub struct Dataset {
    /// Layout it was read with.
    pub format: DatasetFormat,
    /// Directory it was opened from.
    pub root: PathBuf,
    /// Depth camera intrinsics (every depth PNG must be `width × height`), in the core's
    /// [`PixelCentre::Integer`] convention whatever the dataset's own (see the module docs).
    pub intrinsics: Intrinsics,
    /// Metres per depth unit.
    pub depth_scale_m: f32,
    /// Frames in capture order.
    pub frames: Vec<FrameRef>,
}

impl Dataset {
    /// Parse a dataset's metadata (see the module docs for the layouts).
    pub fn open(format: DatasetFormat, dir: &Path) -> Result<Dataset> {
        require_dir(dir, "dataset directory")?;
        let root = Root::new(dir)?;
        let ds = match format {
            DatasetFormat::SevenScenes => open_7scenes(&root)?,
            DatasetFormat::Replica => open_replica(&root)?,
            DatasetFormat::Icl => open_icl(&root)?,
            DatasetFormat::Tum => open_tum(&root)?,
        };
        if ds.frames.is_empty() {
            return Err(DatasetError::NoFrames {
                path: dir.to_path_buf(),
                message: format!("no usable {format} frames found"),
            });
        }
        Ok(ds)
    }

    /// Number of frames.
    pub fn len(&self) -> usize {
        self.frames.len()
    }

    /// True when there are no frames.
    pub fn is_empty(&self) -> bool {
        self.frames.is_empty()
    }

    /// Decode frame `i` (position in `frames`) into a depth frame with camera id 0.
    pub fn load_frame(&self, i: usize) -> Result<DepthFrame> {
        let f = self.frames.get(i).ok_or(DatasetError::FrameOutOfRange { index: i, count: self.frames.len() })?;
        // Checked again here: links may have changed since `open`.
        Root::new(&self.root)?.check(&f.depth_path)?;
        let (w, h, data) = read_depth_png(&f.depth_path)?;
        if (w, h) != (self.intrinsics.width, self.intrinsics.height) {
            return Err(DatasetError::Invalid {
                path: f.depth_path.clone(),
                message: format!(
                    "depth image is {w}x{h}, but the camera intrinsics are {}x{}",
                    self.intrinsics.width, self.intrinsics.height
                ),
            });
        }
        Ok(DepthFrame {
            intrinsics: self.intrinsics,
            depth: DepthData::U16 { data, scale_m: self.depth_scale_m },
            world_from_camera: f.world_from_camera,
            timestamp_s: f.timestamp_s,
            camera_id: 0,
        })
    }
}

impl Dataset {
    /// Decode the colour image of frame `i` (position in `frames`), `None` when the frame
    /// has none. The image must have the depth image's size: every supported layout ships
    /// colour registered to depth (same intrinsics), or, for 7-Scenes, colour that its own
    /// fusion pipeline treats as registered although the Kinect's two cameras are a few
    /// centimetres apart (no calibration ships with it), so expect colour to be offset by
    /// up to a few pixels at depth edges there.
    pub fn load_colour(&self, i: usize) -> Result<Option<ColourImage>> {
        let f = self.frames.get(i).ok_or(DatasetError::FrameOutOfRange { index: i, count: self.frames.len() })?;
        let Some(path) = &f.color_path else { return Ok(None) };
        Root::new(&self.root)?.check(path)?;
        let img = read_colour_image(path)?;
        if (img.width, img.height) != (self.intrinsics.width, self.intrinsics.height) {
            return Err(DatasetError::Invalid {
                path: path.clone(),
                message: format!(
                    "colour image is {}x{}, but it must be registered to the {}x{} depth image",
                    img.width, img.height, self.intrinsics.width, self.intrinsics.height
                ),
            });
        }
        Ok(Some(img))
    }
}

/// Read a colour image, JPEG or PNG (told apart by their signatures, not the name), as
/// 8-bit RGB: grey images are widened, alpha dropped, 16-bit PNG samples cut to their high
/// byte. Only a regular file of at most [`MAX_COLOUR_FILE_BYTES`] is read, and images over
/// [`MAX_COLOUR_PIXELS`] are refused before anything is allocated for them.
pub fn read_colour_image(path: &Path) -> Result<ColourImage> {
    let bytes = read_regular_file(path, "colour image", MAX_COLOUR_FILE_BYTES)?;
    read_colour_image_bytes(&bytes, path)
}

/// [`read_colour_image`] on a file held in memory; `path` is only used in error messages.
pub fn read_colour_image_bytes(bytes: &[u8], path: &Path) -> Result<ColourImage> {
    let invalid = |message: String| DatasetError::Invalid { path: path.to_path_buf(), message };
    if bytes.starts_with(b"\x89PNG\r\n\x1a\n") {
        read_colour_png(bytes, path)
    } else if bytes.starts_with(&[0xff, 0xd8]) {
        read_colour_jpeg(bytes, path)
    } else {
        Err(invalid("not a JPEG or PNG colour image (unknown signature)".into()))
    }
}

fn check_colour_size(w: u64, h: u64, path: &Path) -> Result<()> {
    if w == 0 || h == 0 || w * h > MAX_COLOUR_PIXELS {
        return Err(DatasetError::Invalid {
            path: path.to_path_buf(),
            message: format!("image claims {w}x{h} pixels; a colour image may have 1 to {MAX_COLOUR_PIXELS}"),
        });
    }
    Ok(())
}

fn read_colour_jpeg(bytes: &[u8], path: &Path) -> Result<ColourImage> {
    use zune_jpeg::zune_core::{bytestream::ZCursor, colorspace::ColorSpace, options::DecoderOptions};
    let invalid = |message: String| DatasetError::Invalid { path: path.to_path_buf(), message };
    // The decoder's own limits also bound a height the header leaves open (DNL).
    let side = 1usize << 13;
    let options =
        DecoderOptions::default().set_max_width(side).set_max_height(side).jpeg_set_out_colorspace(ColorSpace::RGB);
    let mut decoder = zune_jpeg::JpegDecoder::new_with_options(ZCursor::new(bytes), options);
    decoder.decode_headers().map_err(|e| invalid(format!("not a readable JPEG: {e:?}")))?;
    let info = decoder.info().ok_or_else(|| invalid("JPEG without a frame header".into()))?;
    let (w, h) = (info.width as u64, info.height as u64);
    check_colour_size(w, h, path)?;
    let rgb = decoder.decode().map_err(|e| invalid(format!("corrupt JPEG data: {e:?}")))?;
    // The height may only be known after decoding (DNL): take the decoder's final word.
    let info = decoder.info().ok_or_else(|| invalid("JPEG without a frame header".into()))?;
    let (w, h) = (info.width as u32, info.height as u32);
    if rgb.len() != w as usize * h as usize * 3 {
        return Err(invalid(format!("JPEG decoded to {} bytes, not the {w}x{h} RGB it claims", rgb.len())));
    }
    Ok(ColourImage { width: w, height: h, rgb })
}

fn read_colour_png(bytes: &[u8], path: &Path) -> Result<ColourImage> {
    let invalid = |message: String| DatasetError::Invalid { path: path.to_path_buf(), message };
    let mut decoder = png::Decoder::new(std::io::Cursor::new(bytes));
    decoder.set_transformations(png::Transformations::EXPAND | png::Transformations::STRIP_16);
    let mut reader = decoder.read_info().map_err(|e| invalid(format!("not a readable PNG: {e}")))?;
    let (hw, hh) = reader.info().size();
    check_colour_size(hw as u64, hh as u64, path)?;
    let (color, depth) = reader.output_color_type();
    let channels = match color {
        png::ColorType::Grayscale => 1,
        png::ColorType::GrayscaleAlpha => 2,
        png::ColorType::Rgb => 3,
        png::ColorType::Rgba => 4,
        png::ColorType::Indexed => return Err(invalid("palette PNG was not expanded".into())),
    };
    if depth != png::BitDepth::Eight {
        return Err(invalid(format!("PNG samples are {} bits after expansion, expected 8", depth as u8)));
    }
    let mut buf = vec![0u8; reader.output_buffer_size()];
    let info = reader.next_frame(&mut buf).map_err(|e| invalid(format!("corrupt PNG data: {e}")))?;
    let (w, h) = (info.width as usize, info.height as usize);
    let row_bytes = w * channels;
    if info.line_size < row_bytes || buf.len() < info.line_size * h {
        return Err(invalid("PNG rows are shorter than the image width".into()));
    }
    let mut rgb = Vec::with_capacity(w * h * 3);
    for row in buf.chunks_exact(info.line_size).take(h) {
        for px in row[..row_bytes].chunks_exact(channels) {
            match channels {
                1 | 2 => rgb.extend_from_slice(&[px[0]; 3]),
                _ => rgb.extend_from_slice(&px[..3]),
            }
        }
    }
    Ok(ColourImage { width: info.width, height: info.height, rgb })
}

/// Read a 16-bit single-channel PNG: `(width, height, row-major samples)`. Only a
/// regular file of at most [`MAX_DEPTH_PNG_FILE_BYTES`] is read.
pub fn read_depth_png(path: &Path) -> Result<(u32, u32, Vec<u16>)> {
    let bytes = read_regular_file(path, "depth image", MAX_DEPTH_PNG_FILE_BYTES)?;
    read_depth_png_bytes(&bytes, path)
}

/// [`read_depth_png`] on a PNG held in memory; `path` is only used in error messages.
pub fn read_depth_png_bytes(bytes: &[u8], path: &Path) -> Result<(u32, u32, Vec<u16>)> {
    let invalid = |message: String| DatasetError::Invalid { path: path.to_path_buf(), message };
    let mut decoder = png::Decoder::new(std::io::Cursor::new(bytes));
    decoder.set_transformations(png::Transformations::IDENTITY);
    let mut reader = decoder.read_info().map_err(|e| invalid(format!("not a readable PNG: {e}")))?;
    let (color, depth) = reader.output_color_type();
    if color != png::ColorType::Grayscale || depth != png::BitDepth::Sixteen {
        return Err(invalid(format!(
            "expected a 16-bit single-channel (grayscale) depth PNG, found {color:?} with {} bits per sample",
            depth as u8
        )));
    }
    // The header's size is untrusted: a 50-byte file may claim 7454 × 505 M pixels.
    // Refuse such sizes before allocating the output buffer (allocation failure aborts).
    let (hw, hh) = reader.info().size();
    if hw as u64 * hh as u64 > MAX_DEPTH_PNG_PIXELS {
        return Err(invalid(format!(
            "PNG claims {hw}x{hh} pixels, more than the {MAX_DEPTH_PNG_PIXELS} a depth image may have"
        )));
    }
    let mut buf = vec![0u8; reader.output_buffer_size()];
    let info = reader.next_frame(&mut buf).map_err(|e| invalid(format!("corrupt PNG data: {e}")))?;
    let (w, h) = (info.width, info.height);
    let row_bytes = w as usize * 2;
    if info.line_size < row_bytes || buf.len() < info.line_size * h as usize {
        return Err(invalid("PNG rows are shorter than the image width".into()));
    }
    let mut data = Vec::with_capacity(w as usize * h as usize);
    for row in buf.chunks_exact(info.line_size).take(h as usize) {
        data.extend(row[..row_bytes].chunks_exact(2).map(|b| u16::from_be_bytes([b[0], b[1]])));
    }
    Ok((w, h, data))
}

/// Write a 16-bit single-channel depth PNG (the layout `read_depth_png` reads).
pub fn write_depth_png(path: &Path, width: u32, height: u32, data: &[u16]) -> Result<()> {
    let invalid = |message: String| DatasetError::Invalid { path: path.to_path_buf(), message };
    if data.len() != width as usize * height as usize {
        return Err(invalid(format!("{} samples for a {width}x{height} image", data.len())));
    }
    let file = std::fs::File::create(path).map_err(|e| io_error(path, e, "depth image"))?;
    let mut enc = png::Encoder::new(std::io::BufWriter::new(file), width, height);
    enc.set_color(png::ColorType::Grayscale);
    enc.set_depth(png::BitDepth::Sixteen);
    let bytes: Vec<u8> = data.iter().flat_map(|v| v.to_be_bytes()).collect();
    enc.write_header().and_then(|mut w| w.write_image_data(&bytes)).map_err(|e| invalid(format!("writing PNG: {e}")))
}

/// All poses of a Replica (NICE-SLAM) trajectory, whether or not depth renders exist for
/// them, with the camera intrinsics (in the core's convention, as [`Dataset::intrinsics`]):
/// for rendering synthetic views of the mesh.
pub fn replica_poses(dir: &Path) -> Result<(Intrinsics, Vec<Pose>)> {
    require_dir(dir, "dataset directory")?;
    let root = Root::new(dir)?;
    let (intrinsics, _, scene) = replica_layout(&root)?;
    let poses = read_pose_per_line(&root, &scene.join("traj.txt"))?;
    Ok((intrinsics, poses))
}

/// Write a Replica-layout `cam_params.json` for intrinsics `k` (core convention) and a
/// depth scale in units per metre, stating the principal point in the Replica convention
/// so that the Replica reader (and Open3D, which shares it) reads back exactly `k`.
pub fn write_replica_cam_params(path: &Path, k: &Intrinsics, scale: f32) -> Result<()> {
    let r = k.to_pixel_centre_convention(DatasetFormat::Replica.pixel_centre());
    let json = format!(
        "{{\"camera\": {{\"w\": {}, \"h\": {}, \"fx\": {}, \"fy\": {}, \"cx\": {}, \"cy\": {}, \"scale\": {scale}}}}}\n",
        r.width, r.height, r.fx, r.fy, r.cx, r.cy
    );
    std::fs::write(path, json).map_err(|e| io_error(path, e, "camera parameters file"))
}

// ---------------------------------------------------------------------------------------
// Helpers

fn io_error(path: &Path, e: std::io::Error, what: &'static str) -> DatasetError {
    if e.kind() == std::io::ErrorKind::NotFound {
        DatasetError::NotFound { what, path: path.to_path_buf() }
    } else {
        DatasetError::Io { path: path.to_path_buf(), source: e }
    }
}

fn require_dir(dir: &Path, what: &'static str) -> Result<()> {
    if dir.is_dir() {
        Ok(())
    } else {
        Err(DatasetError::NotFound { what, path: dir.to_path_buf() })
    }
}

/// Read a whole file that must be a regular file (symbolic links followed) of at most
/// `max` bytes: devices, FIFOs and sockets are refused before they are opened.
fn read_regular_file(path: &Path, what: &'static str, max: u64) -> Result<Vec<u8>> {
    use std::io::Read;
    let invalid = |message: String| DatasetError::Invalid { path: path.to_path_buf(), message };
    let meta = std::fs::metadata(path).map_err(|e| io_error(path, e, what))?;
    if !meta.is_file() {
        return Err(invalid(format!("{what} is not a regular file")));
    }
    let file = std::fs::File::open(path).map_err(|e| io_error(path, e, what))?;
    // The file may have been swapped since the check; read at most `max + 1` bytes anyway.
    let mut bytes = Vec::with_capacity(meta.len().min(max) as usize);
    file.take(max + 1).read_to_end(&mut bytes).map_err(|e| io_error(path, e, what))?;
    if bytes.len() as u64 > max {
        return Err(invalid(format!("{what} is larger than {max} bytes")));
    }
    Ok(bytes)
}

/// The dataset folder with every symbolic link resolved: what its files must stay inside.
#[derive(Debug)]
struct Root {
    dir: PathBuf,
    canonical: PathBuf,
}

impl Root {
    fn new(dir: &Path) -> Result<Root> {
        let canonical = dir.canonicalize().map_err(|e| io_error(dir, e, "dataset directory"))?;
        Ok(Root { dir: dir.to_path_buf(), canonical })
    }

    /// `path` (a path under the dataset folder), symbolic links resolved, stays inside the
    /// folder. For a path that does not exist (yet), its deepest existing ancestor must.
    fn check(&self, path: &Path) -> Result<()> {
        self.resolve(path).map_err(|message| DatasetError::OutsideDataset {
            path: path.to_path_buf(),
            line: None,
            message,
        })
    }

    fn resolve(&self, path: &Path) -> std::result::Result<(), String> {
        let mut p = path;
        loop {
            if let Ok(c) = p.canonicalize() {
                return if c.starts_with(&self.canonical) {
                    Ok(())
                } else {
                    Err(format!(
                        "resolves to {} (through a symbolic link), outside the dataset folder {}",
                        c.display(),
                        self.canonical.display()
                    ))
                };
            }
            match p.parent() {
                Some(q) if !q.as_os_str().is_empty() => p = q,
                _ => return Ok(()),
            }
        }
    }

    /// A file name read from line `line` of the list file `list`: relative, without `..`,
    /// and resolving inside the folder. Returns the joined path.
    fn list_entry(&self, list: &Path, line: usize, name: &str) -> Result<PathBuf> {
        use std::path::Component;
        let outside =
            |message: String| DatasetError::OutsideDataset { path: list.to_path_buf(), line: Some(line), message };
        let rel = Path::new(name);
        if rel.has_root() || rel.components().any(|c| matches!(c, Component::Prefix(_) | Component::RootDir)) {
            return Err(outside(format!(
                "file name {name:?} is absolute; list files may only name files inside the dataset folder"
            )));
        }
        if rel.components().any(|c| c == Component::ParentDir) {
            return Err(outside(format!(
                "file name {name:?} contains \"..\"; list files may only name files inside the dataset folder"
            )));
        }
        let path = self.dir.join(rel);
        self.resolve(&path).map_err(|m| outside(format!("file name {name:?} {m}")))?;
        Ok(path)
    }

    /// Read a text file of the dataset (inside the folder, regular, bounded).
    fn read_text(&self, path: &Path, what: &'static str) -> Result<String> {
        self.check(path)?;
        read_text(path, what)
    }
}

fn read_text(path: &Path, what: &'static str) -> Result<String> {
    let bytes = read_regular_file(path, what, MAX_TEXT_FILE_BYTES)?;
    String::from_utf8(bytes)
        .map_err(|_| DatasetError::Invalid { path: path.to_path_buf(), message: "not UTF-8 text".into() })
}

fn read_json(root: &Root, path: &Path, what: &'static str) -> Result<serde_json::Value> {
    let text = root.read_text(path, what)?;
    serde_json::from_str(&text).map_err(|e| DatasetError::Parse {
        path: path.to_path_buf(),
        line: e.line().max(1),
        message: format!("invalid JSON: {e}"),
    })
}

fn parse_err(path: &Path, line: usize, message: impl Into<String>) -> DatasetError {
    DatasetError::Parse { path: path.to_path_buf(), line, message: message.into() }
}

/// Non-empty, non-comment lines as `(1-based line number, trimmed text)`.
fn content_lines(text: &str) -> impl Iterator<Item = (usize, &str)> {
    text.lines().enumerate().map(|(i, l)| (i + 1, l.trim())).filter(|(_, l)| !l.is_empty() && !l.starts_with('#'))
}

fn parse_numbers(path: &Path, line_no: usize, line: &str) -> Result<Vec<f64>> {
    line.split_ascii_whitespace()
        .map(|t| t.parse::<f64>().map_err(|_| parse_err(path, line_no, format!("cannot parse {t:?} as a number"))))
        .collect()
}

fn parse_exact<const N: usize>(path: &Path, line_no: usize, line: &str) -> Result<[f64; N]> {
    let v = parse_numbers(path, line_no, line)?;
    <[f64; N]>::try_from(v.as_slice())
        .map_err(|_| parse_err(path, line_no, format!("expected {N} numbers, found {}", v.len())))
}

fn pose_from_row_major(path: &Path, line_no: usize, m: &[f64; 16]) -> Result<Pose> {
    Pose::from_row_major(m).map_err(|e| parse_err(path, line_no, e.to_string()))
}

/// A whole file holding one 4×4 row-major matrix (whitespace/newline separated).
fn read_matrix_file<const N: usize>(root: &Root, path: &Path, what: &'static str) -> Result<([f64; N], usize)> {
    let text = root.read_text(path, what)?;
    let mut vals = Vec::with_capacity(N);
    let mut first_line = 0;
    let mut last_line = 1;
    for (line_no, line) in content_lines(&text) {
        if first_line == 0 {
            first_line = line_no;
        }
        last_line = line_no;
        for v in parse_numbers(path, line_no, line)? {
            if vals.len() == N {
                return Err(parse_err(path, line_no, format!("expected {N} numbers, found more")));
            }
            vals.push(v);
        }
    }
    let n = vals.len();
    let arr = <[f64; N]>::try_from(vals.as_slice())
        .map_err(|_| parse_err(path, last_line, format!("expected {N} numbers, found {n}")))?;
    Ok((arr, first_line.max(1)))
}

/// Validate intrinsics as published by a `format` file and restate them in the core's
/// pixel-centre convention.
fn intrinsics_checked(path: &Path, format: DatasetFormat, published: Intrinsics) -> Result<Intrinsics> {
    published.validate().map_err(|e| DatasetError::Invalid { path: path.to_path_buf(), message: e.to_string() })?;
    Ok(published.from_pixel_centre_convention(format.pixel_centre()))
}

/// The first candidate that is a file, checked to resolve inside the dataset folder.
fn first_existing(root: &Root, candidates: &[PathBuf]) -> Result<Option<PathBuf>> {
    match candidates.iter().find(|p| p.is_file()) {
        Some(p) => root.check(p).map(|()| Some(p.clone())),
        None => Ok(None),
    }
}

/// One pose per line, 16 numbers row-major (Replica `traj.txt`).
fn read_pose_per_line(root: &Root, path: &Path) -> Result<Vec<Pose>> {
    let text = root.read_text(path, "trajectory file")?;
    content_lines(&text)
        .map(|(line_no, line)| {
            let m = parse_exact::<16>(path, line_no, line)?;
            pose_from_row_major(path, line_no, &m)
        })
        .collect()
}

fn json_number(path: &Path, obj: &serde_json::Value, key: &str) -> Result<f64> {
    obj.get(key).and_then(|v| v.as_f64()).ok_or_else(|| DatasetError::Invalid {
        path: path.to_path_buf(),
        message: format!("missing or non-numeric \"{key}\""),
    })
}

fn json_size(path: &Path, obj: &serde_json::Value, key: &str) -> Result<u32> {
    let v = json_number(path, obj, key)?;
    if v.fract() != 0.0 || !(1.0..=65535.0).contains(&v) {
        return Err(DatasetError::Invalid {
            path: path.to_path_buf(),
            message: format!("\"{key}\" must be a positive integer, got {v}"),
        });
    }
    Ok(v as u32)
}

// ---------------------------------------------------------------------------------------
// 7-Scenes

fn open_7scenes(root: &Root) -> Result<Dataset> {
    let dir = root.dir.as_path();
    let k_path = dir.join("camera-intrinsics.txt");
    let (k, k_line) = read_matrix_file::<9>(root, &k_path, "camera intrinsics file")?;
    // A pinhole K: skew and the bottom row are not free. The reader has no use for a
    // skew, so a non-zero one would be silently ignored; refuse it instead.
    let (skew, bottom) = (k[1], [k[6], k[7], k[8]]);
    if skew.abs() > 1e-9 || k[3].abs() > 1e-9 || bottom != [0.0, 0.0, 1.0] {
        return Err(parse_err(
            &k_path,
            k_line,
            format!(
                "expected a pinhole matrix [fx 0 cx; 0 fy cy; 0 0 1] (zero skew, bottom row 0 0 1), got \
                 [{} {} {}; {} {} {}; {} {} {}]",
                k[0], k[1], k[2], k[3], k[4], k[5], k[6], k[7], k[8]
            ),
        ));
    }
    let intrinsics = intrinsics_checked(
        &k_path,
        DatasetFormat::SevenScenes,
        Intrinsics { width: 640, height: 480, fx: k[0] as f32, fy: k[4] as f32, cx: k[2] as f32, cy: k[5] as f32 },
    )?;

    let entries = std::fs::read_dir(dir).map_err(|e| io_error(dir, e, "dataset directory"))?;
    let mut indices = Vec::new();
    for entry in entries {
        let entry = entry.map_err(|e| io_error(dir, e, "dataset directory"))?;
        let name = entry.file_name();
        let Some(name) = name.to_str() else { continue };
        if let Some(num) = name.strip_prefix("frame-").and_then(|r| r.strip_suffix(".depth.png")) {
            if let Ok(i) = num.parse::<usize>() {
                indices.push((i, num.to_string()));
            }
        }
    }
    indices.sort();
    // `frame-1` and `frame-000001` are the same frame number: fusing both would fuse one
    // view twice (or two different views as one index).
    if let Some(w) = indices.windows(2).find(|w| w[0].0 == w[1].0) {
        return Err(DatasetError::Invalid {
            path: dir.to_path_buf(),
            message: format!(
                "frame-{}.depth.png and frame-{}.depth.png are both frame {}: keep one (7-Scenes names frames \
                 frame-NNNNNN)",
                w[0].1, w[1].1, w[0].0
            ),
        });
    }
    let mut frames = Vec::with_capacity(indices.len());
    for (index, num) in indices {
        let pose_path = dir.join(format!("frame-{num}.pose.txt"));
        let (m, first_line) = read_matrix_file::<16>(root, &pose_path, "pose file")?;
        let world_from_camera = pose_from_row_major(&pose_path, first_line, &m)?;
        let depth_path = dir.join(format!("frame-{num}.depth.png"));
        root.check(&depth_path)?;
        frames.push(FrameRef {
            index,
            depth_path,
            color_path: first_existing(
                root,
                &[dir.join(format!("frame-{num}.color.png")), dir.join(format!("frame-{num}.color.jpg"))],
            )?,
            world_from_camera,
            timestamp_s: index as f64 / NOMINAL_FPS,
        });
    }
    Ok(Dataset {
        format: DatasetFormat::SevenScenes,
        root: dir.to_path_buf(),
        intrinsics,
        depth_scale_m: 0.001,
        frames,
    })
}

// ---------------------------------------------------------------------------------------
// Replica (NICE-SLAM)

/// `(intrinsics, depth scale in metres per unit, scene folder)`.
fn replica_layout(root: &Root) -> Result<(Intrinsics, f32, PathBuf)> {
    let dir = root.dir.as_path();
    let scene = if dir.join("traj.txt").is_file() {
        dir.to_path_buf()
    } else {
        let entries = std::fs::read_dir(dir).map_err(|e| io_error(dir, e, "dataset directory"))?;
        let mut scenes = Vec::new();
        for entry in entries {
            let p = entry.map_err(|e| io_error(dir, e, "dataset directory"))?.path();
            if p.is_dir() && p.join("traj.txt").is_file() {
                scenes.push(p);
            }
        }
        scenes.sort();
        match scenes.len() {
            0 => {
                return Err(DatasetError::NotFound {
                    what: "scene subfolder with traj.txt",
                    path: dir.join("*/traj.txt"),
                })
            }
            1 => scenes.remove(0),
            _ => {
                let names: Vec<String> = scenes.iter().map(|s| s.display().to_string()).collect();
                return Err(DatasetError::Invalid {
                    path: dir.to_path_buf(),
                    message: format!(
                        "several scene subfolders with traj.txt ({}); open one of them directly",
                        names.join(", ")
                    ),
                });
            }
        }
    };
    root.check(&scene)?;
    let parent = dir.parent().filter(|p| !p.as_os_str().is_empty()).unwrap_or(Path::new("."));
    let (cam_path, cam_root) = if scene.as_path() != dir || dir.join("cam_params.json").is_file() {
        (dir.join("cam_params.json"), None)
    } else {
        // A scene folder opened directly: the camera file may sit in its parent (by design).
        (parent.join("cam_params.json"), Some(Root::new(parent)?))
    };
    let json = read_json(cam_root.as_ref().unwrap_or(root), &cam_path, "camera parameters file")?;
    let cam = json
        .get("camera")
        .ok_or_else(|| DatasetError::Invalid { path: cam_path.clone(), message: "missing \"camera\" object".into() })?;
    let intrinsics = intrinsics_checked(
        &cam_path,
        DatasetFormat::Replica,
        Intrinsics {
            width: json_size(&cam_path, cam, "w")?,
            height: json_size(&cam_path, cam, "h")?,
            fx: json_number(&cam_path, cam, "fx")? as f32,
            fy: json_number(&cam_path, cam, "fy")? as f32,
            cx: json_number(&cam_path, cam, "cx")? as f32,
            cy: json_number(&cam_path, cam, "cy")? as f32,
        },
    )?;
    let scale = json_number(&cam_path, cam, "scale")?;
    if !(scale.is_finite() && scale > 0.0) {
        return Err(DatasetError::Invalid { path: cam_path, message: format!("\"scale\" must be > 0, got {scale}") });
    }
    Ok((intrinsics, (1.0 / scale) as f32, scene))
}

fn open_replica(root: &Root) -> Result<Dataset> {
    let (intrinsics, depth_scale_m, scene) = replica_layout(root)?;
    let poses = read_pose_per_line(root, &scene.join("traj.txt"))?;
    let results = scene.join("results");
    require_dir(&results, "Replica results folder")?;
    root.check(&results)?;
    let mut frames = Vec::new();
    for (index, pose) in poses.into_iter().enumerate() {
        let depth_path = results.join(format!("depth{index:06}.png"));
        if !depth_path.is_file() {
            continue;
        }
        root.check(&depth_path)?;
        frames.push(FrameRef {
            index,
            color_path: first_existing(
                root,
                &[results.join(format!("frame{index:06}.jpg")), results.join(format!("frame{index:06}.png"))],
            )?,
            depth_path,
            world_from_camera: pose,
            timestamp_s: index as f64 / NOMINAL_FPS,
        });
    }
    Ok(Dataset { format: DatasetFormat::Replica, root: root.dir.clone(), intrinsics, depth_scale_m, frames })
}

// ---------------------------------------------------------------------------------------
// ICL-NUIM (Redwood .log)

/// Parse a Redwood/ICL `.log` trajectory: blocks of `i j k` then four matrix rows.
fn read_redwood_log(root: &Root, path: &Path) -> Result<Vec<Pose>> {
    let text = root.read_text(path, "trajectory file")?;
    let mut lines = content_lines(&text);
    let mut poses = Vec::new();
    while let Some((header_line, header)) = lines.next() {
        let ids = parse_numbers(path, header_line, header)?;
        if ids.len() != 3 {
            return Err(parse_err(
                path,
                header_line,
                format!("expected a block header \"i j k\" (3 numbers), found {} numbers", ids.len()),
            ));
        }
        let mut m = [0.0f64; 16];
        for r in 0..4 {
            let (line_no, line) = lines.next().ok_or_else(|| {
                parse_err(path, header_line, format!("block starting here ends after {r} of 4 matrix rows"))
            })?;
            let row = parse_exact::<4>(path, line_no, line)?;
            m[4 * r..4 * r + 4].copy_from_slice(&row);
        }
        poses.push(pose_from_row_major(path, header_line + 1, &m)?);
    }
    Ok(poses)
}

fn open_icl(root: &Root) -> Result<Dataset> {
    let dir = root.dir.as_path();
    let cam_path = dir.join("camera_primesense.json");
    let json = read_json(root, &cam_path, "camera intrinsics file")?;
    let k: Vec<f64> = json
        .get("intrinsic_matrix")
        .and_then(|v| v.as_array())
        .map(|a| a.iter().filter_map(|x| x.as_f64()).collect())
        .unwrap_or_default();
    if k.len() != 9 {
        return Err(DatasetError::Invalid {
            path: cam_path,
            message: format!("\"intrinsic_matrix\" must be an array of 9 numbers, found {}", k.len()),
        });
    }
    // Column-major: [fx 0 0, 0 fy 0, cx cy 1].
    let intrinsics = intrinsics_checked(
        &cam_path,
        DatasetFormat::Icl,
        Intrinsics {
            width: json_size(&cam_path, &json, "width")?,
            height: json_size(&cam_path, &json, "height")?,
            fx: k[0] as f32,
            fy: k[4] as f32,
            cx: k[6] as f32,
            cy: k[7] as f32,
        },
    )?;
    let poses = read_redwood_log(root, &dir.join("trajectory.log"))?;
    let depth_dir = dir.join("depth");
    require_dir(&depth_dir, "depth folder")?;
    root.check(&depth_dir)?;
    let color_dir = dir.join("color");
    let mut frames = Vec::new();
    for (index, pose) in poses.into_iter().enumerate() {
        let depth_path = depth_dir.join(format!("{index:05}.png"));
        if !depth_path.is_file() {
            continue;
        }
        root.check(&depth_path)?;
        frames.push(FrameRef {
            index,
            color_path: first_existing(
                root,
                &[color_dir.join(format!("{index:05}.jpg")), color_dir.join(format!("{index:05}.png"))],
            )?,
            depth_path,
            world_from_camera: pose,
            timestamp_s: index as f64 / NOMINAL_FPS,
        });
    }
    Ok(Dataset { format: DatasetFormat::Icl, root: dir.to_path_buf(), intrinsics, depth_scale_m: 0.001, frames })
}

// ---------------------------------------------------------------------------------------
// TUM RGB-D

struct TumDepth {
    t: f64,
    depth: PathBuf,
    rgb: Option<PathBuf>,
}

fn parse_timestamp(path: &Path, line_no: usize, tok: &str) -> Result<f64> {
    tok.parse::<f64>()
        .ok()
        .filter(|t| t.is_finite())
        .ok_or_else(|| parse_err(path, line_no, format!("cannot parse timestamp {tok:?}")))
}

fn read_tum_depth_list(root: &Root) -> Result<Vec<TumDepth>> {
    let dir = root.dir.as_path();
    let assoc = dir.join("associations.txt");
    let mut out = Vec::new();
    if assoc.is_file() {
        let text = root.read_text(&assoc, "associations file")?;
        for (line_no, line) in content_lines(&text) {
            let toks: Vec<&str> = line.split_ascii_whitespace().collect();
            if toks.len() != 4 {
                return Err(parse_err(
                    &assoc,
                    line_no,
                    format!("expected \"t_rgb rgb_file t_depth depth_file\" (4 fields), found {}", toks.len()),
                ));
            }
            // associate.py writes the first file given first; accept either order.
            let depth_first = toks[1].starts_with("depth") || toks[3].starts_with("rgb");
            let (td, d, r) = if depth_first { (toks[0], toks[1], toks[3]) } else { (toks[2], toks[3], toks[1]) };
            out.push(TumDepth {
                t: parse_timestamp(&assoc, line_no, td)?,
                depth: root.list_entry(&assoc, line_no, d)?,
                rgb: Some(root.list_entry(&assoc, line_no, r)?),
            });
        }
    } else {
        let list = dir.join("depth.txt");
        let text = root.read_text(&list, "depth list (depth.txt or associations.txt)")?;
        for (line_no, line) in content_lines(&text) {
            let toks: Vec<&str> = line.split_ascii_whitespace().collect();
            if toks.len() != 2 {
                return Err(parse_err(
                    &list,
                    line_no,
                    format!("expected \"timestamp filename\" (2 fields), found {}", toks.len()),
                ));
            }
            out.push(TumDepth {
                t: parse_timestamp(&list, line_no, toks[0])?,
                depth: root.list_entry(&list, line_no, toks[1])?,
                rgb: None,
            });
        }
    }
    Ok(out)
}

fn read_tum_groundtruth(root: &Root, path: &Path) -> Result<Vec<(f64, Pose)>> {
    let text = root.read_text(path, "ground-truth trajectory")?;
    let mut out: Vec<(f64, Pose)> = Vec::new();
    for (line_no, line) in content_lines(&text) {
        let [t, tx, ty, tz, qx, qy, qz, qw] = parse_exact::<8>(path, line_no, line)?;
        if !t.is_finite() {
            return Err(parse_err(path, line_no, "timestamp is not finite"));
        }
        let n = (qx * qx + qy * qy + qz * qz + qw * qw).sqrt();
        if !(n.is_finite() && (n - 1.0).abs() < 0.01) {
            return Err(parse_err(path, line_no, format!("quaternion is not unit length (|q| = {n})")));
        }
        let (x, y, z, w) = (qx / n, qy / n, qz / n, qw / n);
        let m = [
            1.0 - 2.0 * (y * y + z * z),
            2.0 * (x * y - z * w),
            2.0 * (x * z + y * w),
            tx,
            2.0 * (x * y + z * w),
            1.0 - 2.0 * (x * x + z * z),
            2.0 * (y * z - x * w),
            ty,
            2.0 * (x * z - y * w),
            2.0 * (y * z + x * w),
            1.0 - 2.0 * (x * x + y * y),
            tz,
            0.0,
            0.0,
            0.0,
            1.0,
        ];
        out.push((t, pose_from_row_major(path, line_no, &m)?));
    }
    out.sort_by(|a, b| a.0.total_cmp(&b.0));
    Ok(out)
}

fn nearest_pose(gt: &[(f64, Pose)], t: f64) -> Option<(f64, Pose)> {
    let i = gt.partition_point(|(tg, _)| *tg < t);
    [i.checked_sub(1), Some(i)]
        .into_iter()
        .flatten()
        .filter_map(|j| gt.get(j))
        .map(|(tg, p)| ((tg - t).abs(), *p))
        .min_by(|a, b| a.0.total_cmp(&b.0))
}

fn open_tum(root: &Root) -> Result<Dataset> {
    let dir = root.dir.as_path();
    let cam_path = dir.join("camera.json");
    let intrinsics = if cam_path.is_file() {
        let json = read_json(root, &cam_path, "camera intrinsics file")?;
        intrinsics_checked(
            &cam_path,
            DatasetFormat::Tum,
            Intrinsics {
                width: json_size(&cam_path, &json, "width")?,
                height: json_size(&cam_path, &json, "height")?,
                fx: json_number(&cam_path, &json, "fx")? as f32,
                fy: json_number(&cam_path, &json, "fy")? as f32,
                cx: json_number(&cam_path, &json, "cx")? as f32,
                cy: json_number(&cam_path, &json, "cy")? as f32,
            },
        )?
    } else {
        TUM_DEFAULT_INTRINSICS.from_pixel_centre_convention(DatasetFormat::Tum.pixel_centre())
    };
    let depth_list = read_tum_depth_list(root)?;
    let gt = read_tum_groundtruth(root, &dir.join("groundtruth.txt"))?;
    let mut frames = Vec::with_capacity(depth_list.len());
    for (index, d) in depth_list.into_iter().enumerate() {
        let Some((gap, pose)) = nearest_pose(&gt, d.t) else {
            continue;
        };
        if gap > TUM_MAX_POSE_GAP_S {
            continue;
        }
        frames.push(FrameRef {
            index,
            depth_path: d.depth,
            color_path: d.rgb,
            world_from_camera: pose,
            timestamp_s: d.t,
        });
    }
    if frames.is_empty() {
        return Err(DatasetError::NoFrames {
            path: dir.to_path_buf(),
            message: format!("no depth frame has a ground-truth pose within {TUM_MAX_POSE_GAP_S} s"),
        });
    }
    Ok(Dataset { format: DatasetFormat::Tum, root: dir.to_path_buf(), intrinsics, depth_scale_m: 1.0 / 5000.0, frames })
}

#[cfg(test)]
mod tests {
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
            let mean = |c: usize| {
                img.rgb.iter().skip(c).step_by(3).map(|&v| v as f64).sum::<f64>() / img.rgb.len() as f64 * 3.0
            };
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
        write_png16(
            &dir.join("frame-000000.depth.png"),
            640,
            480,
            1000,
            png::ColorType::Grayscale,
            png::BitDepth::Sixteen,
        );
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
        assert_eq!(
            (ds.intrinsics.fx, ds.intrinsics.fy, ds.intrinsics.cx, ds.intrinsics.cy),
            (525.0, 525.0, 319.5, 239.5)
        );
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
        assert!(
            text.contains("\"cx\": 150,") && text.contains("\"cy\": 85,"),
            "Replica convention in the file: {text}"
        );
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
        for k in ["1e-30 0 320\n0 585 240\n0 0 1\n", "585 0 320\n0 1e30 240\n0 0 1\n", "585 0 1e9\n0 585 240\n0 0 1\n"]
        {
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
}

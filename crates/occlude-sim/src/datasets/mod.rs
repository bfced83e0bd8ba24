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

mod files;
mod formats;
mod images;
#[cfg(test)]
mod tests;

use files::*;
use formats::*;
pub use formats::{replica_poses, write_replica_cam_params};
pub use images::{read_colour_image, read_colour_image_bytes, read_depth_png, read_depth_png_bytes, write_depth_png};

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

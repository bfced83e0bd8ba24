//! Sensor input types: intrinsics, rigid poses, depth frames and point clouds. Each
//! validates itself once at the edge (`validate`), before anything touches the map.

use crate::error::{Error, Result};
use glam::{Mat3, Mat4, Vec3};

/// Where a camera model puts the centre of pixel `i` (column or row index) in continuous
/// image coordinates, the coordinates `u = fx·x/z + cx` in which `cx`, `cy` are stated.
/// The same image has principal points half a pixel apart in the two conventions, and
/// a mix-up costs a half-pixel bias in every back-projected ray.
#[derive(Copy, Clone, Debug, PartialEq, Eq, Hash)]
pub enum PixelCentre {
    /// Pixel `i` is centred at `i`; the image spans `[-0.5, width - 0.5]` (OpenCV, ROS,
    /// and **this crate**: [`Intrinsics`] always use it).
    Integer,
    /// Pixel `i` is centred at `i + 0.5`; the image spans `[0, width]` (rasterisers and
    /// ray tracers that sample pixel centres, Open3D's TSDF integration, the Replica
    /// renders).
    HalfInteger,
}

impl PixelCentre {
    /// What to add to a coordinate stated in this convention to state it in
    /// [`PixelCentre::Integer`], the convention of [`Intrinsics`].
    pub fn offset_to_integer(self) -> f32 {
        match self {
            PixelCentre::Integer => 0.0,
            PixelCentre::HalfInteger => -0.5,
        }
    }
}

/// Pinhole intrinsics in pixels, in the [`PixelCentre::Integer`] convention (OpenCV's):
/// pixel `(u, v)` (column, row) is centred at `(u, v)`, so its ray is
/// [`Intrinsics::unproject`]`(u, v)`, and a point projecting to `(x, y)` lands in pixel
/// `(round(x), round(y))`. Fusion, rendering, meshing and the dataset readers all use this
/// one convention; intrinsics published in another one come in through
/// [`Intrinsics::from_pixel_centre_convention`] and go out (to another library) through
/// [`Intrinsics::to_pixel_centre_convention`].
#[derive(Copy, Clone, Debug, PartialEq, serde::Serialize, serde::Deserialize)]
pub struct Intrinsics {
    /// Image width in pixels.
    pub width: u32,
    /// Image height in pixels.
    pub height: u32,
    /// Focal length along x, pixels.
    pub fx: f32,
    /// Focal length along y, pixels.
    pub fy: f32,
    /// Principal point x, pixels.
    pub cx: f32,
    /// Principal point y, pixels.
    pub cy: f32,
}

/// Smallest focal length [`Intrinsics::validate`] accepts, in image sizes (about 175°).
pub const MIN_FOCAL_PER_SIZE: f32 = 0.02;
/// Largest focal length [`Intrinsics::validate`] accepts, in image sizes (about 0.06°).
pub const MAX_FOCAL_PER_SIZE: f32 = 1000.0;

impl Intrinsics {
    /// Check focal lengths and size are usable.
    pub fn validate(&self) -> Result<()> {
        let finite = [self.fx, self.fy, self.cx, self.cy].iter().all(|v| v.is_finite());
        if !finite || self.fx <= 0.0 || self.fy <= 0.0 {
            return Err(Error::InvalidIntrinsics(format!(
                "focal lengths must be finite and > 0 (fx={}, fy={}, cx={}, cy={})",
                self.fx, self.fy, self.cx, self.cy
            )));
        }
        if self.width == 0 || self.height == 0 {
            return Err(Error::InvalidIntrinsics(format!(
                "image size must be non-zero ({}x{})",
                self.width, self.height
            )));
        }
        // Plausible pinhole cameras only: a field of view between about 0.1° and 175°
        // (focal length 0.02 to 1000 image sizes), and a principal point no further than
        // one image size outside the image (crops can move it off the image, not by 1e9).
        let (w, h) = (self.width as f32, self.height as f32);
        for (name, f, size, dim) in [("fx", self.fx, w, "width"), ("fy", self.fy, h, "height")] {
            if !(MIN_FOCAL_PER_SIZE * size..=MAX_FOCAL_PER_SIZE * size).contains(&f) {
                return Err(Error::InvalidIntrinsics(format!(
                    "{name} = {f} px is implausible for a {size}-px {dim}: expected {} to {} px \
                     ({MIN_FOCAL_PER_SIZE} to {MAX_FOCAL_PER_SIZE} × {dim})",
                    MIN_FOCAL_PER_SIZE * size,
                    MAX_FOCAL_PER_SIZE * size
                )));
            }
        }
        for (name, c, size, dim) in [("cx", self.cx, w, "width"), ("cy", self.cy, h, "height")] {
            if !(-size..=2.0 * size).contains(&c) {
                return Err(Error::InvalidIntrinsics(format!(
                    "{name} = {c} px lies far outside the {size}-px {dim}: expected {} to {} px",
                    -size,
                    2.0 * size
                )));
            }
        }
        Ok(())
    }
    /// Intrinsics whose principal point was stated in `convention`, restated in this
    /// crate's ([`PixelCentre::Integer`]); focal lengths and size are unchanged.
    pub fn from_pixel_centre_convention(self, convention: PixelCentre) -> Intrinsics {
        let d = convention.offset_to_integer();
        Intrinsics { cx: self.cx + d, cy: self.cy + d, ..self }
    }
    /// These intrinsics with the principal point stated in `convention` (for a system
    /// that uses that convention); the inverse of
    /// [`Intrinsics::from_pixel_centre_convention`].
    pub fn to_pixel_centre_convention(self, convention: PixelCentre) -> Intrinsics {
        let d = convention.offset_to_integer();
        Intrinsics { cx: self.cx - d, cy: self.cy - d, ..self }
    }
    /// Number of pixels.
    pub fn pixels(&self) -> usize {
        self.width as usize * self.height as usize
    }
    /// Same camera at an integer downscale factor (for reduced-resolution renders). Pixel
    /// edges scale, centres do not: with integer centres the image spans
    /// `[-0.5, width - 0.5]`, hence the ±0.5 around the division.
    pub fn downscaled(&self, factor: u32) -> Intrinsics {
        let f = factor.max(1) as f32;
        Intrinsics {
            width: self.width / factor.max(1),
            height: self.height / factor.max(1),
            fx: self.fx / f,
            fy: self.fy / f,
            cx: (self.cx + 0.5) / f - 0.5,
            cy: (self.cy + 0.5) / f - 0.5,
        }
    }
    /// Ray direction (camera frame, z = 1) through image point (u, v); for integer `u`,
    /// `v` that is the centre of pixel (u, v).
    #[inline]
    pub fn unproject(&self, u: f32, v: f32) -> Vec3 {
        Vec3::new((u - self.cx) / self.fx, (v - self.cy) / self.fy, 1.0)
    }
}

/// A rigid transform `world_from_camera` (rotation + translation, metres).
#[derive(Copy, Clone, Debug, PartialEq)]
pub struct Pose {
    /// Rotation; orthonormal with determinant +1 after validation.
    pub rotation: Mat3,
    /// Translation in metres.
    pub translation: Vec3,
}

/// Tolerance on |RᵀR − I| (max abs entry) for a rotation to count as rigid. Dataset
/// poses are printed with limited precision; anything within this is re-orthonormalised.
pub const ROTATION_TOLERANCE: f32 = 2e-3;

impl Pose {
    /// Identity pose.
    pub const IDENTITY: Pose = Pose { rotation: Mat3::IDENTITY, translation: Vec3::ZERO };

    /// Build from a row-major 4×4 matrix (as in dataset pose files), validating rigidity.
    pub fn from_row_major(m: &[f64; 16]) -> Result<Pose> {
        if m.iter().any(|v| !v.is_finite()) {
            return Err(Error::InvalidPose("matrix contains NaN or infinite values".into()));
        }
        let bottom = [m[12], m[13], m[14], m[15]];
        if (bottom[0].abs() + bottom[1].abs() + bottom[2].abs()) > 1e-6 || (bottom[3] - 1.0).abs() > 1e-6 {
            return Err(Error::InvalidPose(format!("bottom row must be [0 0 0 1], got {bottom:?}")));
        }
        let r = Mat3::from_cols(
            Vec3::new(m[0] as f32, m[4] as f32, m[8] as f32),
            Vec3::new(m[1] as f32, m[5] as f32, m[9] as f32),
            Vec3::new(m[2] as f32, m[6] as f32, m[10] as f32),
        );
        Pose::new(r, Vec3::new(m[3] as f32, m[7] as f32, m[11] as f32))
    }

    /// Build from rotation and translation, validating that the rotation is rigid.
    /// Small deviations (≤ [`ROTATION_TOLERANCE`]) are removed by re-orthonormalising.
    pub fn new(rotation: Mat3, translation: Vec3) -> Result<Pose> {
        let p = Pose { rotation, translation };
        p.validate()?;
        Ok(Pose { rotation: orthonormalize(rotation), translation })
    }

    /// Check finiteness, orthonormality and handedness.
    pub fn validate(&self) -> Result<()> {
        let r = self.rotation;
        if !r.is_finite() || !self.translation.is_finite() {
            return Err(Error::InvalidPose("pose contains NaN or infinite values".into()));
        }
        let e = r.transpose() * r - Mat3::IDENTITY;
        let dev = e.to_cols_array().iter().fold(0.0f32, |a, v| a.max(v.abs()));
        if dev > ROTATION_TOLERANCE {
            return Err(Error::InvalidPose(format!(
                "rotation is not orthonormal (max |RᵀR−I| = {dev:.2e} > {ROTATION_TOLERANCE:.0e})"
            )));
        }
        if r.determinant() < 0.0 {
            return Err(Error::InvalidPose("rotation is a reflection (determinant < 0)".into()));
        }
        Ok(())
    }

    /// Inverse transform (`camera_from_world` for a `world_from_camera` pose).
    #[inline]
    pub fn inverse(&self) -> Pose {
        let rt = self.rotation.transpose();
        Pose { rotation: rt, translation: -(rt * self.translation) }
    }
    /// Apply to a point.
    #[inline]
    pub fn transform_point(&self, p: Vec3) -> Vec3 {
        self.rotation * p + self.translation
    }
    /// Compose: `self * other`.
    pub fn mul(&self, other: &Pose) -> Pose {
        Pose {
            rotation: self.rotation * other.rotation,
            translation: self.rotation * other.translation + self.translation,
        }
    }
    /// As a 4×4 matrix.
    pub fn to_mat4(&self) -> Mat4 {
        Mat4::from_cols(
            self.rotation.x_axis.extend(0.0),
            self.rotation.y_axis.extend(0.0),
            self.rotation.z_axis.extend(0.0),
            self.translation.extend(1.0),
        )
    }
    /// Camera looking from `eye` towards `target`, image y pointing roughly along −`up`
    /// (OpenCV optical frame: x right, y down, z forward).
    pub fn look_at(eye: Vec3, target: Vec3, up: Vec3) -> Pose {
        let z = (target - eye).normalize();
        let x = z.cross(up).normalize();
        let y = z.cross(x);
        Pose { rotation: Mat3::from_cols(x, y, z), translation: eye }
    }
}

fn orthonormalize(r: Mat3) -> Mat3 {
    let x = r.x_axis.normalize();
    let y = (r.y_axis - x * x.dot(r.y_axis)).normalize();
    let z = x.cross(y);
    Mat3::from_cols(x, y, z)
}

/// Depth samples of a frame: z-depth (not ray length).
#[derive(Clone, Debug, PartialEq)]
pub enum DepthData {
    /// Raw sensor units; metres = value × `scale_m`. 0 means invalid.
    U16 {
        /// Row-major samples.
        data: Vec<u16>,
        /// Metres per unit (e.g. 0.001 for millimetres).
        scale_m: f32,
    },
    /// Metres; 0, NaN and non-finite mean invalid.
    F32(Vec<f32>),
}

impl DepthData {
    /// Number of samples.
    pub fn len(&self) -> usize {
        match self {
            DepthData::U16 { data, .. } => data.len(),
            DepthData::F32(d) => d.len(),
        }
    }
    /// True when there are no samples.
    pub fn is_empty(&self) -> bool {
        self.len() == 0
    }
    /// Depth in metres at a linear index, 0.0 when invalid.
    #[inline]
    pub fn metres(&self, i: usize) -> f32 {
        match self {
            DepthData::U16 { data, scale_m } => data[i] as f32 * scale_m,
            DepthData::F32(d) => {
                let v = d[i];
                if v.is_finite() && v > 0.0 {
                    v
                } else {
                    0.0
                }
            }
        }
    }
}

/// One depth image with its camera.
#[derive(Clone, Debug, PartialEq)]
pub struct DepthFrame {
    /// Camera intrinsics; the image is `width × height`.
    pub intrinsics: Intrinsics,
    /// Depth samples, row-major.
    pub depth: DepthData,
    /// Camera pose in the world.
    pub world_from_camera: Pose,
    /// Capture time, seconds.
    pub timestamp_s: f64,
    /// Which camera produced it (several cameras may feed one map).
    pub camera_id: u32,
}

impl DepthFrame {
    /// Validate intrinsics, pose and buffer size.
    pub fn validate(&self) -> Result<()> {
        self.view().validate()
    }
    /// The frame as a borrowed view (what fusion reads).
    pub fn view(&self) -> DepthView<'_> {
        DepthView {
            intrinsics: self.intrinsics,
            depth: match &self.depth {
                DepthData::U16 { data, scale_m } => DepthSamples::U16 { data, scale_m: *scale_m },
                DepthData::F32(d) => DepthSamples::F32(d),
            },
            world_from_camera: self.world_from_camera,
            timestamp_s: self.timestamp_s,
            camera_id: self.camera_id,
        }
    }
}

/// Borrowed depth samples, row-major: [`DepthData`] without ownership.
#[derive(Copy, Clone, Debug, PartialEq)]
pub enum DepthSamples<'a> {
    /// Raw sensor units; metres = value × `scale_m`. 0 means invalid.
    U16 {
        /// Row-major samples.
        data: &'a [u16],
        /// Metres per unit.
        scale_m: f32,
    },
    /// Metres; 0, NaN and non-finite mean invalid.
    F32(&'a [f32]),
}

impl DepthSamples<'_> {
    /// Number of samples.
    pub fn len(&self) -> usize {
        match self {
            DepthSamples::U16 { data, .. } => data.len(),
            DepthSamples::F32(d) => d.len(),
        }
    }
    /// True when there are no samples.
    pub fn is_empty(&self) -> bool {
        self.len() == 0
    }
}

/// A depth frame over borrowed samples: fusion reads the caller's buffer in place (a
/// numpy array, a C caller's image, a mapped file) with no copy. Every fusion entry
/// point takes `impl Into<DepthView>`, so `&DepthFrame` works everywhere a view does.
#[derive(Copy, Clone, Debug, PartialEq)]
pub struct DepthView<'a> {
    /// Camera intrinsics; the image is `width × height`.
    pub intrinsics: Intrinsics,
    /// Depth samples, row-major.
    pub depth: DepthSamples<'a>,
    /// Camera pose in the world.
    pub world_from_camera: Pose,
    /// Capture time, seconds.
    pub timestamp_s: f64,
    /// Which camera produced it.
    pub camera_id: u32,
}

impl<'a> From<&'a DepthFrame> for DepthView<'a> {
    fn from(f: &'a DepthFrame) -> Self {
        f.view()
    }
}

impl DepthView<'_> {
    /// Validate intrinsics, pose and buffer size.
    pub fn validate(&self) -> Result<()> {
        self.intrinsics.validate()?;
        self.world_from_camera.validate()?;
        if !self.timestamp_s.is_finite() {
            return Err(Error::InvalidConfig("timestamp_s must be finite".into()));
        }
        if let DepthSamples::U16 { scale_m, .. } = self.depth {
            if !(scale_m.is_finite() && scale_m > 0.0) {
                return Err(Error::InvalidConfig(format!("depth scale_m must be > 0, got {scale_m}")));
            }
        }
        let expected = self.intrinsics.pixels();
        if self.depth.len() != expected {
            return Err(Error::BufferSize { what: "depth image", got: self.depth.len(), expected });
        }
        Ok(())
    }
    /// An owned copy (to queue the frame for later).
    pub fn to_frame(&self) -> DepthFrame {
        DepthFrame {
            intrinsics: self.intrinsics,
            depth: match self.depth {
                DepthSamples::U16 { data, scale_m } => DepthData::U16 { data: data.to_vec(), scale_m },
                DepthSamples::F32(d) => DepthData::F32(d.to_vec()),
            },
            world_from_camera: self.world_from_camera,
            timestamp_s: self.timestamp_s,
            camera_id: self.camera_id,
        }
    }
}

/// Points measured from one sensor origin (e.g. a lidar sweep or the thesis's ray sensor).
#[derive(Clone, Debug, PartialEq, Default)]
pub struct PointCloud {
    /// Hit points in world coordinates, metres.
    pub points: Vec<Vec3>,
    /// Sensor origin in world coordinates; rays run from here to each point.
    pub origin: Vec3,
    /// Capture time, seconds.
    pub timestamp_s: f64,
}

impl PointCloud {
    /// Validate finiteness.
    pub fn validate(&self) -> Result<()> {
        if !self.origin.is_finite() {
            return Err(Error::InvalidPointCloud("origin is not finite".into()));
        }
        if let Some(i) = self.points.iter().position(|p| !p.is_finite()) {
            return Err(Error::InvalidPointCloud(format!("point {i} is not finite")));
        }
        Ok(())
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// Issue 17 item 9: focal lengths of 1e-30 or 1e30 px and a principal point at 1e9 px
    /// were accepted.
    #[test]
    fn intrinsics_reject_implausible_focal_lengths_and_principal_points() {
        let k = Intrinsics { width: 640, height: 480, fx: 585.0, fy: 585.0, cx: 319.5, cy: 239.5 };
        assert!(k.validate().is_ok());
        assert!(k.downscaled(16).validate().is_ok());
        // Wide and long lenses, and an off-centre crop, are fine.
        for ok in [
            Intrinsics { fx: 20.0, fy: 20.0, ..k },
            Intrinsics { fx: 6.0e5, fy: 4.0e5, ..k },
            Intrinsics { cx: -600.0, cy: 900.0, ..k },
        ] {
            assert!(ok.validate().is_ok(), "{ok:?}");
        }
        for (bad, says) in [
            (Intrinsics { fx: 1e-30, ..k }, "fx = "),
            (Intrinsics { fy: 1e30, ..k }, "fy = "),
            (Intrinsics { fx: 1e4, fy: 1.0, ..k }, "fy = "),
            (Intrinsics { cx: 1e9, ..k }, "cx = "),
            (Intrinsics { cy: -1e9, ..k }, "cy = "),
        ] {
            let e = bad.validate().unwrap_err().to_string();
            assert!(e.contains(says) && e.contains("expected"), "{bad:?}: {e}");
        }
    }

    #[test]
    fn pose_rejects_bad_rotations() {
        let mut m = [1.0, 0.0, 0.0, 0.0, 0.0, 1.0, 0.0, 0.0, 0.0, 0.0, 1.0, 0.0, 0.0, 0.0, 0.0, 1.0];
        assert!(Pose::from_row_major(&m).is_ok());
        m[0] = 1.5;
        assert!(matches!(Pose::from_row_major(&m), Err(Error::InvalidPose(_))));
        m[0] = -1.0;
        assert!(matches!(Pose::from_row_major(&m), Err(Error::InvalidPose(_))), "reflection");
        m[0] = f64::NAN;
        assert!(matches!(Pose::from_row_major(&m), Err(Error::InvalidPose(_))));
    }

    #[test]
    fn pose_inverse_roundtrip() {
        let p = Pose::look_at(Vec3::new(1.0, 2.0, 3.0), Vec3::ZERO, Vec3::Y);
        p.validate().unwrap();
        let q = p.mul(&p.inverse());
        assert!((q.rotation - Mat3::IDENTITY).abs_diff_eq(Mat3::ZERO, 1e-5));
        assert!(q.translation.length() < 1e-5);
    }

    #[test]
    fn pixel_centre_conventions_round_trip() {
        let k = Intrinsics { width: 1200, height: 680, fx: 600.0, fy: 600.0, cx: 599.5, cy: 339.5 };
        assert_eq!(k.from_pixel_centre_convention(PixelCentre::Integer), k);
        let core = k.from_pixel_centre_convention(PixelCentre::HalfInteger);
        assert_eq!((core.cx, core.cy, core.fx, core.width), (599.0, 339.0, 600.0, 1200));
        assert_eq!(core.to_pixel_centre_convention(PixelCentre::HalfInteger), k);
        // The same continuous image point, pixel 0's centre, in both conventions: the ray
        // through it does not depend on the convention it was described in.
        let half = Intrinsics { width: 4, height: 2, fx: 2.0, fy: 2.0, cx: 2.0, cy: 1.0 };
        let int = half.from_pixel_centre_convention(PixelCentre::HalfInteger);
        assert_eq!(int.unproject(0.0, 0.0), Vec3::new((0.5 - 2.0) / 2.0, (0.5 - 1.0) / 2.0, 1.0));
        // A symmetric image: the principal point is the middle in either convention.
        assert_eq!((int.cx, int.cy), ((4.0 - 1.0) / 2.0, (2.0 - 1.0) / 2.0));
    }

    #[test]
    fn intrinsics_reject_zero_focal() {
        let k = Intrinsics { width: 4, height: 4, fx: 0.0, fy: 1.0, cx: 2.0, cy: 2.0 };
        assert!(k.validate().is_err());
    }
}

//! Pinhole intrinsics and rigid SE(3) poses in flowdepth's conventions.
//!
//! Camera axes are OpenCV's (x right, y down, z forward), pixel centres sit at integer
//! coordinates (pixel (r, c) is p = [c, r, 1]), and the poses a client sends are
//! camera-to-world (X_world = R X_cam + t) unless it says otherwise.

use nalgebra::{IsometryMatrix3, Matrix3, Matrix4, Rotation3, Translation3, Vector3};
use serde::{Deserialize, Serialize};

use crate::error::{Error, Result};

/// A rigid transform stored as a rotation matrix and a translation.
pub type Pose = IsometryMatrix3<f64>;

/// Largest accepted entry of |R R^T - I| for a rotation a client sends. Real datasets
/// store rotations to a few decimals (7-Scenes: 1.8e-4); they are projected onto SO(3).
pub const ROTATION_TOLERANCE: f64 = 1e-3;

/// The farthest a camera may be from the world origin along each axis, metres (10 million
/// km: ECEF or UTM coordinates are well inside). float64 rounds a position there to about
/// 1e-6 m, a small part of any baseline; at 1e15 m a 0.15 m baseline already came out 17%
/// wrong, and at 1e308 m the baseline overflowed to infinity and the depth to NaN.
pub const MAX_POSITION_M: f64 = 1e10;

/// Narrowest and widest angle of view, in degrees, that a frame's intrinsics may give
/// across its width (from fx) and its height (from fy). Outside them the numbers are not
/// a pinhole camera's in pixels: normalised intrinsics (fx ~ 0.6) or a focal length in
/// millimetres give almost 180 degrees, and the proposals would be empty or wrong.
pub const FIELD_OF_VIEW_DEG: (f64, f64) = (1.0, 170.0);

/// Pinhole intrinsics in pixels.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Intrinsics {
    pub fx: f64,
    pub fy: f64,
    pub cx: f64,
    pub cy: f64,
}

impl Intrinsics {
    pub fn matrix(&self) -> Matrix3<f64> {
        Matrix3::new(self.fx, 0.0, self.cx, 0.0, self.fy, self.cy, 0.0, 0.0, 1.0)
    }

    pub fn inverse_matrix(&self) -> Matrix3<f64> {
        Matrix3::new(
            1.0 / self.fx,
            0.0,
            -self.cx / self.fx,
            0.0,
            1.0 / self.fy,
            -self.cy / self.fy,
            0.0,
            0.0,
            1.0,
        )
    }

    /// Checks finite values and positive focal lengths; `field` names the intrinsics in
    /// the error (e.g. `frames[2].intrinsics`).
    pub fn validate(&self, field: &str) -> Result<()> {
        for (name, v) in [("fx", self.fx), ("fy", self.fy), ("cx", self.cx), ("cy", self.cy)] {
            if !v.is_finite() {
                return Err(Error::invalid(format!("{field}.{name}"), format!("{v} is not a finite number")));
            }
        }
        for (name, v) in [("fx", self.fx), ("fy", self.fy)] {
            if v <= 0.0 {
                return Err(Error::invalid(format!("{field}.{name}"), format!("focal length must be positive, got {v}")));
            }
        }
        Ok(())
    }

    /// Checks valid intrinsics ([`Intrinsics::validate`]) against the `width` x `height`
    /// image they come with: the principal point lies inside it (-0.5 <= c <= size - 0.5,
    /// pixel centres at integers) and the angle of view across each side is within
    /// [`FIELD_OF_VIEW_DEG`].
    pub fn validate_for_image(&self, width: usize, height: usize, field: &str) -> Result<()> {
        self.validate(field)?;
        let inside = |c: f64, n: usize| (-0.5..=n as f64 - 0.5).contains(&c);
        if !inside(self.cx, width) || !inside(self.cy, height) {
            return Err(Error::invalid(
                field,
                format!("principal point ({}, {}) lies outside the {width}x{height} image", self.cx, self.cy),
            ));
        }
        let (narrowest, widest) = FIELD_OF_VIEW_DEG;
        for (name, f, side, n) in [("fx", self.fx, "width", width), ("fy", self.fy, "height", height)] {
            let degrees = (2.0 * (n as f64 / (2.0 * f)).atan()).to_degrees();
            if !(narrowest..=widest).contains(&degrees) {
                return Err(Error::invalid(
                    format!("{field}.{name}"),
                    format!(
                        "{name} = {f} gives a {degrees:.3} degree angle of view across the image {side} of {n} px, \
                         outside {narrowest}-{widest} degrees: intrinsics are in pixels of this image"
                    ),
                ));
            }
        }
        Ok(())
    }
}

/// Which way a pose a client sends maps points.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum PoseConvention {
    /// X_world = T X_cam (KITTI, 7-Scenes, ScanNet, Redwood).
    #[default]
    CameraToWorld,
    /// X_cam = T X_world.
    WorldToCamera,
}

/// Builds a pose from a 4x4 row-major matrix, checking every entry is finite, the last row
/// is [0, 0, 0, 1], the rotation is orthonormal with determinant +1 (within
/// [`ROTATION_TOLERANCE`]) and each coordinate of the translation within
/// [`MAX_POSITION_M`] (in either convention the camera's distance from the origin is the
/// translation's length); `field` names the matrix in errors.
pub fn pose_from_rows(rows: &[[f64; 4]; 4], field: &str) -> Result<Pose> {
    for (r, row) in rows.iter().enumerate() {
        for (c, v) in row.iter().enumerate() {
            if !v.is_finite() {
                return Err(Error::invalid(format!("{field}[{r}][{c}]"), format!("{v} is not a finite number")));
            }
        }
    }
    let last = rows[3];
    if last != [0.0, 0.0, 0.0, 1.0] {
        return Err(Error::invalid(format!("{field}[3]"), format!("last row must be [0, 0, 0, 1], got {last:?}")));
    }
    let m = Matrix3::from_fn(|r, c| rows[r][c]);
    let deviation = (m * m.transpose() - Matrix3::identity()).abs().max();
    if deviation > ROTATION_TOLERANCE {
        return Err(Error::invalid(
            field,
            format!("rotation is not orthonormal (max |R R^T - I| = {deviation:.3e} > {ROTATION_TOLERANCE:e})"),
        ));
    }
    if m.determinant() <= 0.0 {
        return Err(Error::invalid(field, "rotation has determinant -1 (a reflection, not a rotation)"));
    }
    let rotation = if deviation > 1e-12 {
        // The nearest rotation in the Frobenius norm: U V^T of the SVD (polar part).
        let svd = m.svd(true, true);
        let (u, v_t) = (svd.u.expect("computed"), svd.v_t.expect("computed"));
        Rotation3::from_matrix_unchecked(u * v_t)
    } else {
        Rotation3::from_matrix_unchecked(m)
    };
    let t = Translation3::new(rows[0][3], rows[1][3], rows[2][3]);
    let farthest = t.vector.amax();
    if farthest > MAX_POSITION_M {
        return Err(Error::invalid(
            field,
            format!(
                "the camera is {farthest:.3e} m from the world origin along an axis, beyond the {MAX_POSITION_M:e} m flowdepth takes \
                 (float64 would round its position by more than a baseline's precision): give the poses relative to a nearby origin"
            ),
        ));
    }
    Ok(Pose::from_parts(t, rotation))
}

/// The pose as 4 rows of 4 numbers.
pub fn pose_to_rows(pose: &Pose) -> [[f64; 4]; 4] {
    let m: Matrix4<f64> = pose.to_homogeneous();
    std::array::from_fn(|r| std::array::from_fn(|c| m[(r, c)]))
}

/// Camera-to-world pose from a pose in `convention`.
pub fn to_camera_to_world(pose: Pose, convention: PoseConvention) -> Pose {
    match convention {
        PoseConvention::CameraToWorld => pose,
        PoseConvention::WorldToCamera => pose.inverse(),
    }
}

/// T_ts = inv(c2w_s) c2w_t: maps target-camera points to source-camera points.
pub fn relative_pose(c2w_target: &Pose, c2w_source: &Pose) -> Pose {
    c2w_source.inverse() * c2w_target
}

/// Camera centre O = t of a camera-to-world pose.
pub fn centre(c2w: &Pose) -> Vector3<f64> {
    c2w.translation.vector
}

/// Geodesic angle between two rotations, degrees.
pub fn rotation_error_deg(a: &Pose, b: &Pose) -> f64 {
    let r = (a.rotation.inverse() * b.rotation).into_inner();
    // atan2(sin, cos) stays accurate near 0 and pi, unlike acos of the trace alone.
    let sin = 0.5 * Vector3::new(r[(2, 1)] - r[(1, 2)], r[(0, 2)] - r[(2, 0)], r[(1, 0)] - r[(0, 1)]).norm();
    let cos = 0.5 * (r.trace() - 1.0);
    sin.atan2(cos).to_degrees()
}

/// Angle between the translation vectors of two poses, degrees (scale is ignored).
pub fn translation_direction_error_deg(a: &Pose, b: &Pose) -> f64 {
    angle_between_deg(&a.translation.vector, &b.translation.vector)
}

/// Angle between two vectors, degrees; numerically stable for tiny angles.
pub fn angle_between_deg(a: &Vector3<f64>, b: &Vector3<f64>) -> f64 {
    a.cross(b).norm().atan2(a.dot(b)).to_degrees()
}

#[cfg(test)]
mod tests {
    use super::*;

    fn rows(pose: &Pose) -> [[f64; 4]; 4] {
        pose_to_rows(pose)
    }

    #[test]
    fn relative_pose_maps_target_points_to_source_points() {
        let c2w_t = Pose::new(Vector3::new(1.0, 2.0, 3.0), Vector3::new(0.1, -0.2, 0.3));
        let c2w_s = Pose::new(Vector3::new(-1.0, 0.5, 2.0), Vector3::new(-0.3, 0.1, 0.05));
        let x_t = nalgebra::Point3::new(0.3, -0.4, 5.0);
        let world = c2w_t * x_t;
        let x_s = c2w_s.inverse() * world;
        let t_ts = relative_pose(&c2w_t, &c2w_s);
        assert!((t_ts * x_t - x_s).norm() < 1e-12);
    }

    #[test]
    fn rows_round_trip() {
        let p = Pose::new(Vector3::new(1.0, -2.0, 0.5), Vector3::new(0.2, 0.1, -0.4));
        let q = pose_from_rows(&rows(&p), "pose").unwrap();
        assert!((p.to_homogeneous() - q.to_homogeneous()).abs().max() < 1e-15);
    }

    #[test]
    fn validation_names_the_field() {
        let mut r = rows(&Pose::identity());
        r[0][1] = 0.5;
        let e = pose_from_rows(&r, "frames[3].pose").unwrap_err().to_string();
        assert!(e.starts_with("frames[3].pose: rotation is not orthonormal"), "{e}");
        let mut r = rows(&Pose::identity());
        r[1][3] = f64::NAN;
        let e = pose_from_rows(&r, "frames[0].c2w").unwrap_err().to_string();
        assert!(e.starts_with("frames[0].c2w[1][3]: NaN is not a finite number"), "{e}");
        let mut r = rows(&Pose::identity());
        r[2][2] = -1.0;
        assert!(pose_from_rows(&r, "p").unwrap_err().to_string().contains("determinant"));
        let mut r = rows(&Pose::identity());
        r[3][0] = 1.0;
        assert!(pose_from_rows(&r, "p").unwrap_err().to_string().contains("last row"));
        // ECEF-sized positions are taken, and positions up to MAX_POSITION_M; beyond, not.
        let mut r = rows(&Pose::identity());
        r[0][3] = 6.4e6;
        pose_from_rows(&r, "p").unwrap();
        (r[0][3], r[1][3], r[2][3]) = (MAX_POSITION_M, -MAX_POSITION_M, MAX_POSITION_M);
        pose_from_rows(&r, "p").unwrap();
        r[1][3] = -MAX_POSITION_M * (1.0 + 1e-12);
        let e = pose_from_rows(&r, "frames[2].c2w").unwrap_err().to_string();
        assert!(e.starts_with("frames[2].c2w: the camera is 1.000e10 m from the world origin along an axis, beyond the 1e10 m"), "{e}");
        let k = Intrinsics { fx: 0.0, fy: 1.0, cx: 0.0, cy: 0.0 };
        assert_eq!(k.validate("frames[1].intrinsics").unwrap_err().to_string(), "frames[1].intrinsics.fx: focal length must be positive, got 0");
    }

    #[test]
    fn intrinsics_must_fit_their_image() {
        let kitti = Intrinsics { fx: 707.0912, fy: 707.0912, cx: 601.8873, cy: 183.1104 };
        kitti.validate_for_image(1226, 370, "k").unwrap();
        let check = |k: Intrinsics| k.validate_for_image(1226, 370, "frames[2].intrinsics").unwrap_err().to_string();
        // Normalised intrinsics: about 179.9 degrees across the width.
        let e = check(Intrinsics { fx: 707.0912 / 1226.0, fy: 707.0912 / 370.0, cx: 601.8873 / 1226.0, cy: 183.1104 / 370.0 });
        assert!(e.starts_with("frames[2].intrinsics.fx: fx = 0.57"), "{e}");
        assert!(e.contains("angle of view across the image width of 1226 px, outside 1-170 degrees"), "{e}");
        // A focal length far too long for the image: 0.000 degrees across its height.
        let e = check(Intrinsics { fy: 1e9, ..kitti });
        assert!(e.starts_with("frames[2].intrinsics.fy: fy = 1000000000 gives a 0.000 degree angle of view across the image height of 370 px"), "{e}");
        let e = check(Intrinsics { cx: 1226.0, ..kitti });
        assert_eq!(e, "frames[2].intrinsics: principal point (1226, 183.1104) lies outside the 1226x370 image");
        assert!(check(Intrinsics { fx: f64::NAN, ..kitti }).contains("NaN is not a finite number"));
        // The limits themselves are accepted: 170 and 1 degree across the width.
        let at = |deg: f64| 1226.0 / 2.0 / (deg.to_radians() / 2.0).tan();
        Intrinsics { fx: at(170.0) * (1.0 + 1e-12), ..kitti }.validate_for_image(1226, 370, "k").unwrap();
        Intrinsics { fx: at(1.0) * (1.0 - 1e-12), ..kitti }.validate_for_image(1226, 370, "k").unwrap();
    }

    #[test]
    fn slightly_non_orthonormal_rotations_are_projected() {
        let mut r = rows(&Pose::new(Vector3::zeros(), Vector3::new(0.3, 0.2, 0.1)));
        r[0][0] += 1e-4;
        let p = pose_from_rows(&r, "p").unwrap();
        let m = p.rotation.matrix();
        assert!((m * m.transpose() - Matrix3::identity()).abs().max() < 1e-12);
    }

    #[test]
    fn angles() {
        let a = Pose::identity();
        let b = Pose::new(Vector3::new(1.0, 0.0, 0.0), Vector3::new(0.0, 1e-7, 0.0));
        assert!((rotation_error_deg(&a, &b) - 1e-7f64.to_degrees()).abs() < 1e-15);
        let c = Pose::new(Vector3::new(1.0, 1.0, 0.0), Vector3::zeros());
        assert!((translation_direction_error_deg(&b, &c) - 45.0).abs() < 1e-12);
        let w2c = to_camera_to_world(b, PoseConvention::WorldToCamera);
        assert!((w2c * b).to_homogeneous().relative_eq(&Matrix4::identity(), 1e-12, 1e-12));
    }

    #[test]
    fn inverse_matrix_is_the_inverse() {
        let k = Intrinsics { fx: 700.0, fy: 710.0, cx: 600.5, cy: 180.2 };
        assert!((k.matrix() * k.inverse_matrix() - Matrix3::identity()).abs().max() < 1e-15);
    }
}

//! Rigid transforms and the Kabsch/Umeyama fit used to stabilise heads.

use nalgebra::{Matrix3, Vector3};

/// A rigid transform `p -> r p + t`.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Rigid {
    /// Rotation.
    pub r: Matrix3<f64>,
    /// Translation, mm.
    pub t: Vector3<f64>,
}

impl Rigid {
    /// The identity.
    pub fn identity() -> Self {
        Rigid {
            r: Matrix3::identity(),
            t: Vector3::zeros(),
        }
    }

    /// Applies the transform.
    #[inline]
    pub fn apply(&self, p: [f32; 3]) -> [f32; 3] {
        let v = self.r * Vector3::new(p[0] as f64, p[1] as f64, p[2] as f64) + self.t;
        [v.x as f32, v.y as f32, v.z as f32]
    }

    /// The inverse transform.
    pub fn inverse(&self) -> Self {
        let rt = self.r.transpose();
        Rigid {
            r: rt,
            t: -(rt * self.t),
        }
    }

    /// Rotation as a unit quaternion `[x, y, z, w]`.
    pub fn quaternion(&self) -> [f64; 4] {
        // `r` is orthonormal (from the SVD): the closed form, not the iterative projection.
        let q = nalgebra::UnitQuaternion::from_rotation_matrix(
            &nalgebra::Rotation3::from_matrix_unchecked(self.r),
        );
        [q.i, q.j, q.k, q.w]
    }
}

/// Best rigid fit (least squares, no scale) taking `from[i]` onto `to[i]`, over the pairs where
/// both are finite and `weights[i] > 0`. `None` with fewer than three usable, non-collinear pairs.
pub fn kabsch(from: &[[f32; 3]], to: &[[f32; 3]], weights: Option<&[f64]>) -> Option<Rigid> {
    let mut sw = 0.0;
    let mut ca = Vector3::zeros();
    let mut cb = Vector3::zeros();
    let ok = |i: usize| {
        from[i].iter().chain(to[i].iter()).all(|v| v.is_finite())
            && weights.is_none_or(|w| w[i] > 0.0)
    };
    let n = from.len().min(to.len());
    let mut count = 0;
    for i in 0..n {
        if !ok(i) {
            continue;
        }
        let w = weights.map_or(1.0, |w| w[i]);
        ca += w * v3(from[i]);
        cb += w * v3(to[i]);
        sw += w;
        count += 1;
    }
    if count < 3 || sw <= 0.0 {
        return None;
    }
    ca /= sw;
    cb /= sw;
    let mut h = Matrix3::zeros();
    for i in 0..n {
        if !ok(i) {
            continue;
        }
        let w = weights.map_or(1.0, |w| w[i]);
        h += w * (v3(from[i]) - ca) * (v3(to[i]) - cb).transpose();
    }
    if !h.iter().all(|v| v.is_finite()) {
        return None;
    }
    let svd = nalgebra::linalg::SVD::try_new(h, true, true, 1e-12, 200)?;
    let (u, vt) = (svd.u?, svd.v_t?);
    // Degenerate (collinear) point sets leave the rotation undetermined.
    let s = svd.singular_values;
    if s[1] <= 1e-9 * s[0].max(1e-300) {
        return None;
    }
    let mut d = Matrix3::identity();
    if (vt.transpose() * u.transpose()).determinant() < 0.0 {
        d[(2, 2)] = -1.0;
    }
    let r = vt.transpose() * d * u.transpose();
    let t = cb - r * ca;
    Some(Rigid { r, t })
}

#[inline]
fn v3(p: [f32; 3]) -> Vector3<f64> {
    Vector3::new(p[0] as f64, p[1] as f64, p[2] as f64)
}

/// Rotation from Euler angles (radians): yaw about y, pitch about x, roll about z (head frame).
pub fn rotation_ypr(yaw: f64, pitch: f64, roll: f64) -> Matrix3<f64> {
    let ry = nalgebra::Rotation3::from_axis_angle(&Vector3::y_axis(), yaw);
    let rx = nalgebra::Rotation3::from_axis_angle(&Vector3::x_axis(), pitch);
    let rz = nalgebra::Rotation3::from_axis_angle(&Vector3::z_axis(), roll);
    (ry * rx * rz).into_inner()
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn kabsch_recovers_a_known_transform() {
        let pts: Vec<[f32; 3]> = (0..10)
            .map(|i| {
                [
                    (i as f32 * 1.7).sin() * 50.0,
                    (i as f32).cos() * 40.0,
                    i as f32 * 3.0,
                ]
            })
            .collect();
        let truth = Rigid {
            r: rotation_ypr(0.3, -0.2, 0.1),
            t: Vector3::new(10.0, -5.0, 1500.0),
        };
        let moved: Vec<[f32; 3]> = pts.iter().map(|&p| truth.apply(p)).collect();
        let fit = kabsch(&pts, &moved, None).unwrap();
        assert!((fit.r - truth.r).norm() < 1e-5);
        assert!((fit.t - truth.t).norm() < 1e-2);
        let back = fit.inverse().apply(moved[3]);
        assert!((back[0] - pts[3][0]).abs() < 1e-3);
    }

    #[test]
    fn kabsch_refuses_degenerate_input() {
        let line: Vec<[f32; 3]> = (0..5).map(|i| [i as f32, 0.0, 0.0]).collect();
        assert!(kabsch(&line, &line, None).is_none());
        let nan = vec![[f32::NAN; 3]; 5];
        assert!(kabsch(&nan, &nan, None).is_none());
    }
}

//! Rigid transforms and the least-squares rigid fit used to stabilise heads.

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
        // `r` is orthonormal (from the fit): the closed form, not the iterative projection.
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
    // Horn's closed form: the rotation is the unit quaternion that is the eigenvector of the
    // largest eigenvalue of this symmetric 4x4 matrix (always a proper rotation, so no
    // reflection case), found by Jacobi rotations: about 4 KB of code and no heap, where a
    // general SVD is an iterative solver several times that size. On the live path a tick
    // often starts with its code out of cache, so the size matters more than the arithmetic.
    let s = |r: usize, c: usize| h[(r, c)];
    let n = [
        [
            s(0, 0) + s(1, 1) + s(2, 2),
            s(1, 2) - s(2, 1),
            s(2, 0) - s(0, 2),
            s(0, 1) - s(1, 0),
        ],
        [
            s(1, 2) - s(2, 1),
            s(0, 0) - s(1, 1) - s(2, 2),
            s(0, 1) + s(1, 0),
            s(2, 0) + s(0, 2),
        ],
        [
            s(2, 0) - s(0, 2),
            s(0, 1) + s(1, 0),
            -s(0, 0) + s(1, 1) - s(2, 2),
            s(1, 2) + s(2, 1),
        ],
        [
            s(0, 1) - s(1, 0),
            s(2, 0) + s(0, 2),
            s(1, 2) + s(2, 1),
            -s(0, 0) - s(1, 1) + s(2, 2),
        ],
    ];
    let (vals, vecs) = symmetric_eigen4(n);
    let mut order = [0usize, 1, 2, 3];
    order.sort_unstable_by(|&a, &b| vals[b].total_cmp(&vals[a]));
    // With singular values s0 >= s1 >= s2 of `h`, the two largest eigenvalues differ by
    // 2 (s1 + s2) (2 (s1 - s2) when det h < 0): when that is nothing beside the largest, the
    // rotation is undetermined (collinear points leave the turn about their line free).
    let (l0, l1) = (vals[order[0]], vals[order[1]]);
    if l0 - l1 <= 2e-9 * l0.abs() {
        return None;
    }
    let k = order[0];
    let q = [vecs[0][k], vecs[1][k], vecs[2][k], vecs[3][k]];
    let norm = q.iter().map(|v| v * v).sum::<f64>().sqrt();
    if norm <= 0.5 {
        return None;
    }
    let [w, x, y, z] = q.map(|v| v / norm);
    let r = Matrix3::new(
        1.0 - 2.0 * (y * y + z * z),
        2.0 * (x * y - w * z),
        2.0 * (x * z + w * y),
        2.0 * (x * y + w * z),
        1.0 - 2.0 * (x * x + z * z),
        2.0 * (y * z - w * x),
        2.0 * (x * z - w * y),
        2.0 * (y * z + w * x),
        1.0 - 2.0 * (x * x + y * y),
    );
    let t = cb - r * ca;
    Some(Rigid { r, t })
}

/// Eigenvalues and eigenvectors (the columns of the second value) of a symmetric 4x4 matrix
/// with finite entries, by cyclic Jacobi rotations. Converges quadratically: a handful of
/// sweeps reach rounding level; the sweep cap only bounds the work.
fn symmetric_eigen4(mut a: [[f64; 4]; 4]) -> ([f64; 4], [[f64; 4]; 4]) {
    let mut v = [[0.0; 4]; 4];
    for (i, row) in v.iter_mut().enumerate() {
        row[i] = 1.0;
    }
    for _ in 0..32 {
        let mut off = 0.0;
        let mut all = 0.0;
        for (p, row) in a.iter().enumerate() {
            for (q, &x) in row.iter().enumerate() {
                all += x * x;
                if p != q {
                    off += x * x;
                }
            }
        }
        if off <= 1e-30 * all {
            break;
        }
        for p in 0..3 {
            for q in p + 1..4 {
                let apq = a[p][q];
                if apq == 0.0 {
                    continue;
                }
                // The rotation in the (p, q) plane that zeroes a[p][q]: t = tan(angle), the
                // smaller root of t^2 + 2 theta t - 1 = 0.
                let theta = (a[q][q] - a[p][p]) / (2.0 * apq);
                let t = if theta.abs() > 1e150 {
                    0.5 / theta
                } else {
                    theta.signum() / (theta.abs() + (theta * theta + 1.0).sqrt())
                };
                let c = 1.0 / (t * t + 1.0).sqrt();
                let s = t * c;
                for row in a.iter_mut() {
                    let (x, y) = (row[p], row[q]);
                    row[p] = c * x - s * y;
                    row[q] = s * x + c * y;
                }
                for k in 0..4 {
                    let (x, y) = (a[p][k], a[q][k]);
                    a[p][k] = c * x - s * y;
                    a[q][k] = s * x + c * y;
                }
                for row in v.iter_mut() {
                    let (x, y) = (row[p], row[q]);
                    row[p] = c * x - s * y;
                    row[q] = s * x + c * y;
                }
            }
        }
    }
    ([a[0][0], a[1][1], a[2][2], a[3][3]], v)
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
        let same = vec![[1.0f32, 2.0, 3.0]; 5];
        assert!(kabsch(&same, &same, None).is_none());
    }

    /// The textbook fit (SVD of the cross-covariance, the reflection case corrected).
    fn kabsch_by_svd(from: &[[f32; 3]], to: &[[f32; 3]]) -> Rigid {
        let n = from.len() as f64;
        let ca = from.iter().map(|&p| v3(p)).sum::<Vector3<f64>>() / n;
        let cb = to.iter().map(|&p| v3(p)).sum::<Vector3<f64>>() / n;
        let mut h = Matrix3::zeros();
        for (a, b) in from.iter().zip(to) {
            h += (v3(*a) - ca) * (v3(*b) - cb).transpose();
        }
        let svd = h.svd(true, true);
        let (u, vt) = (svd.u.unwrap(), svd.v_t.unwrap());
        let mut d = Matrix3::identity();
        if (vt.transpose() * u.transpose()).determinant() < 0.0 {
            d[(2, 2)] = -1.0;
        }
        let r = vt.transpose() * d * u.transpose();
        Rigid { r, t: cb - r * ca }
    }

    #[test]
    fn kabsch_matches_the_svd_solution() {
        // Head-marker-like sets (spread, flat and noisy), rotations up to and past 180 degrees,
        // and pairs no rotation fits well (where the best proper rotation is still wanted).
        let mut rng = crate::performer::rand::Rand::new(11);
        for case in 0..400 {
            let k = 3 + case % 8;
            let flat = case % 3 == 0;
            let pts: Vec<[f32; 3]> = (0..k)
                .map(|_| {
                    let z = if flat { 0.0 } else { rng.f64() * 80.0 - 40.0 };
                    [
                        (rng.f64() * 160.0 - 80.0) as f32,
                        (rng.f64() * 120.0 - 60.0) as f32,
                        z as f32,
                    ]
                })
                .collect();
            let truth = Rigid {
                r: rotation_ypr(
                    rng.f64() * 7.0 - 3.5,
                    rng.f64() * 3.0 - 1.5,
                    rng.f64() * 7.0 - 3.5,
                ),
                t: Vector3::new(rng.f64() * 100.0, -20.0, 1400.0 + rng.f64() * 200.0),
            };
            let noise = if case % 4 == 1 { 30.0 } else { 0.5 };
            let moved: Vec<[f32; 3]> = pts
                .iter()
                .map(|&p| {
                    let q = truth.apply(p);
                    [
                        q[0] + ((rng.f64() - 0.5) * noise) as f32,
                        q[1] + ((rng.f64() - 0.5) * noise) as f32,
                        q[2] + ((rng.f64() - 0.5) * noise) as f32,
                    ]
                })
                .collect();
            let fit = kabsch(&pts, &moved, None).unwrap();
            let want = kabsch_by_svd(&pts, &moved);
            assert!((fit.r.transpose() * fit.r - Matrix3::identity()).norm() < 1e-12);
            assert!((fit.r.determinant() - 1.0).abs() < 1e-12);
            let cost = |t: &Rigid| -> f64 {
                pts.iter()
                    .zip(&moved)
                    .map(|(&a, b)| {
                        let q = t.r * v3(a) + t.t;
                        (q - v3(*b)).norm_squared()
                    })
                    .sum()
            };
            // The same minimum (the rotation itself may differ where the minimum is flat).
            let (c, w) = (cost(&fit), cost(&want));
            assert!(c <= w * (1.0 + 1e-9) + 1e-9, "case {case}: {c} against {w}");
            if noise < 1.0 {
                assert!((fit.r - want.r).norm() < 1e-6, "case {case}");
                assert!((fit.t - want.t).norm() < 1e-3, "case {case}");
            }
        }
    }
}

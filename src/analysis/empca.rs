//! EM-PCA (Roweis, "EM algorithms for PCA and SPCA", NIPS 1997), written over nalgebra.
//!
//! With data `Y` (d x n, centred) and a d x k loading matrix `C`:
//! - E step: `X = (C^T C)^-1 C^T Y` (for a column with missing entries, the same least squares
//!   over its observed rows only; its missing entries are then filled with `C x`);
//! - M step: `C = Y X^T (X X^T)^-1`.
//!
//! The iteration converges to the principal subspace without forming the d x d covariance; its
//! speed depends on the gap between the k-th and (k+1)-th eigenvalues, so it runs with a few more
//! components than asked (`oversample`) and keeps the leading ones, a standard subspace-iteration
//! acceleration. Each step orthonormalises `C` (the E step then needs no inverse) and rotates to
//! eigenvectors by a small k x k eigenproblem (Rayleigh-Ritz); convergence is the largest
//! principal angle between successive leading subspaces. Missing values are excluded from the
//! statistics: they are never zeros, always the model's current estimate (and the mean is
//! re-estimated from the completed data each step).

use nalgebra::{DMatrix, DVector};

/// Settings.
#[derive(Debug, Clone, Copy)]
pub struct Options {
    /// Components to keep.
    pub dims: usize,
    /// Extra components iterated alongside.
    pub oversample: usize,
    /// Stop when the leading subspace moves less than this (radians) in one step.
    pub tol_rad: f64,
    /// Iteration cap.
    pub max_iter: usize,
    /// Seed of the random start.
    pub seed: u64,
}

impl Default for Options {
    fn default() -> Self {
        Options {
            dims: 3,
            oversample: 4,
            tol_rad: 1e-10,
            max_iter: 1000,
            seed: 1,
        }
    }
}

/// What EM-PCA found.
#[derive(Debug, Clone)]
pub struct Pca {
    /// Data mean per dimension (over observed values).
    pub mean: DVector<f64>,
    /// Orthonormal basis, d x dims, columns by eigenvalue descending, signs fixed.
    pub basis: DMatrix<f64>,
    /// Variance along each basis vector.
    pub eigenvalues: Vec<f64>,
    /// Total variance (trace of the covariance of the completed data).
    pub total_variance: f64,
    /// Coordinates of every column, dims x n.
    pub coords: DMatrix<f64>,
    /// Iterations run.
    pub iterations: usize,
    /// Whether the tolerance was reached before the cap.
    pub converged: bool,
    /// Last step's subspace change, radians.
    pub last_change_rad: f64,
}

/// Why EM-PCA could not run.
#[derive(Debug, Clone, PartialEq, Eq, thiserror::Error)]
pub enum PcaError {
    /// Fewer columns or dimensions than components.
    #[error("{0}")]
    TooLittleData(String),
    /// A value is infinite.
    #[error("the data holds an infinite value")]
    NotFinite,
}

/// Runs EM-PCA on `y` (d x n, NaN = missing). `progress(iteration, change_rad)` is called per step.
pub fn em_pca(
    mut y: DMatrix<f64>,
    opts: Options,
    mut progress: impl FnMut(usize, f64),
) -> Result<Pca, PcaError> {
    let (d, n) = y.shape();
    if y.iter().any(|v| v.is_infinite()) {
        return Err(PcaError::NotFinite);
    }
    let dims = opts.dims;
    if dims == 0 || dims > d || n < dims + 1 {
        return Err(PcaError::TooLittleData(format!(
            "{dims} components need at least {} dimensions and {} frames; the data has {d} and {n}",
            dims,
            dims + 1
        )));
    }
    let k = (dims + opts.oversample).min(d).min(n - 1);

    // Centre on the observed mean; remember where values are missing.
    let mut mean = DVector::zeros(d);
    for i in 0..d {
        let (mut s, mut c) = (0.0, 0usize);
        for j in 0..n {
            let v = y[(i, j)];
            if v.is_finite() {
                s += v;
                c += 1;
            }
        }
        mean[i] = if c > 0 { s / c as f64 } else { 0.0 };
    }
    let mut missing: Vec<(usize, Vec<usize>)> = Vec::new();
    for j in 0..n {
        let mut miss = Vec::new();
        for i in 0..d {
            let v = y[(i, j)];
            if v.is_finite() {
                y[(i, j)] = v - mean[i];
            } else {
                miss.push(i);
                y[(i, j)] = 0.0;
            }
        }
        if !miss.is_empty() {
            missing.push((j, miss));
        }
    }

    // Random orthonormal start (seeded, so analysis is reproducible).
    let mut s = opts.seed ^ 0x2545_F491_4F6C_DD1D;
    let mut next = || {
        s ^= s << 13;
        s ^= s >> 7;
        s ^= s << 17;
        (s >> 11) as f64 / (1u64 << 53) as f64 - 0.5
    };
    let mut c = orthonormal(DMatrix::from_fn(d, k, |_, _| next()));
    let mut prev_top: Option<DMatrix<f64>> = None;
    let mut iterations = 0;
    let mut converged = false;
    let mut change = f64::INFINITY;
    let mut x: DMatrix<f64>;
    let mut top: DMatrix<f64>;
    loop {
        iterations += 1;
        // E step (C orthonormal: C^T C = I).
        x = c.transpose() * &y;
        // Leading subspace by Rayleigh-Ritz on the current estimate.
        top = leading(&c, &x, dims).0;
        // Missing values are estimated from the leading `dims` components only: the extra,
        // accelerating components would otherwise learn to fit the holes they fill.
        if !missing.is_empty() {
            let xt = top.transpose() * &y;
            for (j, miss) in &missing {
                let all = xt.column(*j).into_owned();
                let xj = observed_solve(&top, &y, *j, miss, &all).unwrap_or(all);
                let filled = &top * &xj;
                for &i in miss {
                    y[(i, *j)] = filled[i];
                }
            }
            // The observed mean is biased where values are missing; re-centre on the completed data.
            let shift = y.column_mean();
            for mut col in y.column_iter_mut() {
                col -= &shift;
            }
            mean += shift;
            x = c.transpose() * &y;
        }
        if let Some(p) = &prev_top {
            change = max_principal_angle(p, &top);
            progress(iterations, change);
            if change < opts.tol_rad {
                converged = true;
                break;
            }
        }
        prev_top = Some(top);
        if iterations >= opts.max_iter {
            break;
        }
        // M step.
        let xxt = &x * x.transpose();
        let Some(inv) = xxt.try_inverse() else { break };
        c = orthonormal(&y * x.transpose() * inv);
    }
    // Rotate to eigenvectors of the completed data, eigenvalue descending.
    let (mut basis, mut eigenvalues) = leading(&c, &x, dims);
    for (i, ev) in eigenvalues.iter_mut().enumerate() {
        *ev /= n as f64;
        let col = basis.column(i);
        let (imax, _) = col.iter().enumerate().fold((0, 0.0f64), |acc, (r, v)| {
            if v.abs() > acc.1 {
                (r, v.abs())
            } else {
                acc
            }
        });
        if col[imax] < 0.0 {
            basis.column_mut(i).neg_mut();
        }
    }
    let coords = basis.transpose() * &y;
    let total_variance = y.iter().map(|v| v * v).sum::<f64>() / n as f64;
    Ok(Pca {
        mean,
        basis,
        eigenvalues,
        total_variance,
        coords,
        iterations,
        converged,
        last_change_rad: change,
    })
}

/// Least squares for one column using only its observed rows. `c` is orthonormal and `x_all`
/// is `c^T y_j` over all rows, so the observed-rows normal equations are `I - sum c_i c_i^T` and
/// `x_all - sum c_i y_ij` over the missing rows `i` only: O(missing) rather than O(d).
fn observed_solve(
    c: &DMatrix<f64>,
    y: &DMatrix<f64>,
    j: usize,
    miss: &[usize],
    x_all: &DVector<f64>,
) -> Option<DVector<f64>> {
    let (d, k) = c.shape();
    if d - miss.len() < k {
        return None;
    }
    let mut g = DMatrix::<f64>::identity(k, k);
    let mut b = x_all.clone();
    for &i in miss {
        let yi = y[(i, j)];
        for a in 0..k {
            let ca = c[(i, a)];
            b[a] -= ca * yi;
            for bb in 0..k {
                g[(a, bb)] -= ca * c[(i, bb)];
            }
        }
    }
    g.cholesky().map(|ch| ch.solve(&b))
}

/// Columns of `c` rotated to the leading `dims` eigenvectors of the projected scatter, with
/// the scatter's eigenvalues (not yet divided by n), descending.
fn leading(c: &DMatrix<f64>, x: &DMatrix<f64>, dims: usize) -> (DMatrix<f64>, Vec<f64>) {
    let s = x * x.transpose();
    let k = s.nrows();
    let eig = nalgebra::SymmetricEigen::try_new(s, 1e-15, 10_000)
        .unwrap_or_else(|| nalgebra::SymmetricEigen::new(DMatrix::identity(k, k)));
    let mut order: Vec<usize> = (0..k).collect();
    order.sort_by(|&a, &b| eig.eigenvalues[b].total_cmp(&eig.eigenvalues[a]));
    let v = DMatrix::from_fn(k, dims, |r, col| eig.eigenvectors[(r, order[col])]);
    let vals = order[..dims]
        .iter()
        .map(|&i| eig.eigenvalues[i].max(0.0))
        .collect();
    (c * v, vals)
}

/// Orthonormal columns spanning the same space (modified Gram-Schmidt, twice for stability).
pub fn orthonormal(mut m: DMatrix<f64>) -> DMatrix<f64> {
    for _ in 0..2 {
        for j in 0..m.ncols() {
            for p in 0..j {
                let proj = m.column(p).dot(&m.column(j));
                let pc = m.column(p).into_owned();
                m.column_mut(j).axpy(-proj, &pc, 1.0);
            }
            let norm = m.column(j).norm();
            if norm > 0.0 {
                m.column_mut(j).scale_mut(1.0 / norm);
            }
        }
    }
    m
}

/// Largest principal angle (radians) between the spans of two orthonormal bases of equal size:
/// the arcsine of the largest singular value of `b - a a^T b` (accurate for tiny angles, unlike
/// the arccosine of the smallest singular value of `a^T b`).
pub fn max_principal_angle(a: &DMatrix<f64>, b: &DMatrix<f64>) -> f64 {
    let resid = b - a * (a.transpose() * b);
    match nalgebra::SVD::try_new(resid, false, false, 1e-18, 10_000) {
        Some(s) => s
            .singular_values
            .iter()
            .cloned()
            .fold(0.0, f64::max)
            .min(1.0)
            .asin(),
        None => std::f64::consts::FRAC_PI_2,
    }
}

/// The reference answer: the leading eigenvectors and eigenvalues of the full covariance of
/// complete data `y` (d x n), by nalgebra's symmetric eigendecomposition.
pub fn full_eigen(y: &DMatrix<f64>, dims: usize) -> Option<(DMatrix<f64>, Vec<f64>)> {
    let n = y.ncols() as f64;
    let mean = y.column_mean();
    let mut yc = y.clone();
    for mut col in yc.column_iter_mut() {
        col -= &mean;
    }
    let cov = &yc * yc.transpose() / n;
    let eig = nalgebra::SymmetricEigen::try_new(cov, 1e-15, 100_000)?;
    let mut order: Vec<usize> = (0..eig.eigenvalues.len()).collect();
    order.sort_by(|&a, &b| eig.eigenvalues[b].total_cmp(&eig.eigenvalues[a]));
    let vecs = DMatrix::from_fn(y.nrows(), dims, |r, c| eig.eigenvectors[(r, order[c])]);
    Some((
        vecs,
        order[..dims].iter().map(|&i| eig.eigenvalues[i]).collect(),
    ))
}

#[cfg(test)]
mod tests {
    use super::*;

    fn data(d: usize, n: usize, seed: u64) -> DMatrix<f64> {
        let mut s = seed;
        let mut r = || {
            s = s
                .wrapping_mul(6364136223846793005)
                .wrapping_add(1442695040888963407);
            (s >> 11) as f64 / (1u64 << 53) as f64 - 0.5
        };
        let scales: Vec<f64> = (0..d).map(|i| 10.0 / (1.0 + i as f64)).collect();
        let mix = orthonormal(DMatrix::from_fn(d, d, |_, _| r()));
        let z = DMatrix::from_fn(d, n, |i, _| r() * scales[i]);
        mix * z + DMatrix::from_element(d, n, 3.0)
    }

    #[test]
    fn agrees_with_full_eigendecomposition_on_random_data() {
        for seed in [1, 2, 3] {
            let y = data(40, 2000, seed);
            let pca = em_pca(y.clone(), Options::default(), |_, _| {}).unwrap();
            let (v, ev) = full_eigen(&y, 3).unwrap();
            let angle = max_principal_angle(&pca.basis, &v).to_degrees();
            assert!(pca.converged);
            assert!(angle < 0.1, "principal angle {angle} degrees");
            for (a, b) in pca.eigenvalues.iter().zip(&ev) {
                assert!(((a - b) / b).abs() < 1e-6, "eigenvalue {a} vs {b}");
            }
            // Descending, orthonormal.
            assert!(pca.eigenvalues.windows(2).all(|w| w[0] >= w[1]));
            let g = pca.basis.transpose() * &pca.basis;
            assert!((g - DMatrix::identity(3, 3)).norm() < 1e-9);
        }
    }

    #[test]
    fn missing_values_are_not_zeros() {
        // A rank-1 signal far from the origin: if hidden entries counted as zeros (or the mean
        // came from the observed entries only), the subspace and mean would be pulled away.
        let (d, n) = (12, 800);
        let dir = DVector::from_fn(d, |i, _| ((i + 1) as f64).sqrt()).normalize();
        let mut y = DMatrix::from_fn(d, n, |i, j| {
            dir[i] * ((j as f64) * 0.07).sin() * 5.0 + 100.0
        });
        let mut s = 7u64;
        for j in 0..n {
            for i in 0..d {
                s = s
                    .wrapping_mul(6364136223846793005)
                    .wrapping_add(1442695040888963407);
                if (s >> 60) < 3 {
                    y[(i, j)] = f64::NAN;
                }
            }
        }
        let pca = em_pca(
            y,
            Options {
                dims: 1,
                oversample: 1,
                ..Options::default()
            },
            |_, _| {},
        )
        .unwrap();
        let b = pca.basis.column(0);
        assert!(
            (b.dot(&dir).abs() - 1.0).abs() < 1e-8,
            "{b} after {} iterations, converged {}, mean {}",
            pca.iterations,
            pca.converged,
            pca.mean
        );
        for i in 0..d {
            assert!((pca.mean[i] - 100.0).abs() < 0.2, "mean {}", pca.mean[i]);
        }
    }

    #[test]
    fn refuses_too_little_data() {
        assert!(em_pca(DMatrix::zeros(2, 2), Options::default(), |_, _| {}).is_err());
        let mut y = DMatrix::zeros(5, 10);
        y[(0, 0)] = f64::INFINITY;
        assert_eq!(
            em_pca(
                y,
                Options {
                    dims: 1,
                    ..Options::default()
                },
                |_, _| {}
            )
            .unwrap_err(),
            PcaError::NotFinite
        );
    }
}

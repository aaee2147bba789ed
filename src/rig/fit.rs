//! Fitting a rig to an actor (`expressd rig fit`): the basis by least squares from takes
//! recorded together with known weights (for example markers captured while an ARKit face
//! capture recorded the weights), in the spirit of Joshi et al. (2003), who learn blend-shape
//! controls from data.
//!
//! Every take is stabilised onto the first take's head (stable markers given, or found by
//! label); then, per marker coordinate, `x = neutral + sum_k w_k b_k` is fitted over the frames
//! where the marker is visible.

use super::{Rig, FORMAT};
use crate::error::{Error, Result};
use crate::formats::Take;
use crate::stabilise::{stabilise_take, Stabiliser};
use nalgebra::{DMatrix, DVector};

/// A take with the weights recorded alongside it.
#[derive(Debug, Clone)]
pub struct TrainingTake {
    /// The markers.
    pub take: Take,
    /// Shape names of the weight columns.
    pub shapes: Vec<String>,
    /// Weights per frame (same count as the take's frames).
    pub weights: Vec<Vec<f64>>,
}

/// The fitted rig and how well it fits.
#[derive(Debug, Clone)]
pub struct FitReport {
    /// The rig.
    pub rig: Rig,
    /// RMS residual over every visible marker coordinate, mm.
    pub rms_mm: f64,
    /// Largest per-marker RMS residual, mm, and that marker.
    pub worst_marker: (String, f64),
    /// Frames used.
    pub frames: usize,
    /// What the fit chose for the user (stable markers found by rigidity, ...).
    pub notes: Vec<String>,
}

/// Reads a weights CSV (`frame,time_s,<shape>...`).
pub fn read_weights_csv(
    text: &str,
) -> std::result::Result<(Vec<String>, Vec<Vec<f64>>), crate::error::ParseError> {
    use crate::error::ParseError;
    let mut lines = text
        .lines()
        .enumerate()
        .filter(|(_, l)| !l.trim().is_empty());
    let (_, head) = lines
        .next()
        .ok_or_else(|| ParseError::new("line 1", "empty file"))?;
    let cols: Vec<&str> = head.split(',').map(|s| s.trim()).collect();
    if cols.len() < 3 || cols[0] != "frame" || cols[1] != "time_s" {
        return Err(ParseError::new(
            "line 1",
            format!("header must be frame,time_s,<shape>...; found {head:?}"),
        ));
    }
    let shapes: Vec<String> = cols[2..].iter().map(|s| s.to_string()).collect();
    let mut rows = Vec::new();
    for (i, l) in lines {
        let v: Vec<&str> = l.split(',').collect();
        if v.len() != cols.len() {
            return Err(ParseError::new(
                format!("line {}", i + 1),
                format!("{} fields, the header has {}", v.len(), cols.len()),
            ));
        }
        let mut row = Vec::with_capacity(shapes.len());
        for (k, x) in v[2..].iter().enumerate() {
            let w: f64 = x
                .trim()
                .parse()
                .ok()
                .filter(|w: &f64| w.is_finite())
                .ok_or_else(|| {
                    ParseError::new(
                        format!("line {}", i + 1),
                        format!("{} value {x:?} is not a number", shapes[k]),
                    )
                })?;
            row.push(w);
        }
        rows.push(row);
    }
    Ok((shapes, rows))
}

/// Fits a rig. `stable`: stable marker labels, or `None` to find them by label.
pub fn fit_rig(takes: &[TrainingTake], stable: Option<&[String]>) -> Result<FitReport> {
    let first = takes
        .first()
        .ok_or_else(|| Error::Usage("rig fit needs at least one take".into()))?;
    let labels = first.take.labels.clone();
    let shapes = first.shapes.clone();
    for t in takes {
        if t.take.labels != labels {
            return Err(Error::Usage(
                "every take must have the same markers in the same order".into(),
            ));
        }
        if t.shapes != shapes {
            return Err(Error::Usage(
                "every weights file must have the same shape columns".into(),
            ));
        }
        if t.weights.len() != t.take.frames() {
            return Err(Error::Usage(format!(
                "a weights file has {} rows for a take of {} frames",
                t.weights.len(),
                t.take.frames()
            )));
        }
    }
    let mut notes = Vec::new();
    let all: Vec<&crate::formats::Take> = takes.iter().map(|t| &t.take).collect();
    let (stable, st_idx) =
        crate::stabilise::pick_stable(stable, &labels, &all, &mut notes).map_err(Error::Usage)?;
    let reference = (0..first.take.frames())
        .find_map(|f| {
            st_idx
                .iter()
                .map(|&m| first.take.point(f, m))
                .collect::<Option<Vec<_>>>()
        })
        .ok_or_else(|| {
            Error::Usage("no frame of the first take shows every stable marker".into())
        })?;
    let m = labels.len();
    let n = shapes.len();
    let p = n + 1;
    // Shared normal equations over all frames, corrected per marker for the frames it misses.
    let mut a_all = DMatrix::<f64>::zeros(p, p);
    let mut a_miss: Vec<DMatrix<f64>> = vec![DMatrix::zeros(0, 0); m];
    let mut rhs: Vec<DMatrix<f64>> = vec![DMatrix::zeros(p, 3); m];
    let mut frames = 0;
    let mut stab_takes = Vec::with_capacity(takes.len());
    for t in takes {
        let mut tk = t.take.clone();
        let mut st = Stabiliser::new(st_idx.clone(), reference.clone());
        let poses = stabilise_take(&mut tk, &mut st);
        let mut x = DVector::<f64>::zeros(p);
        for (f, pose) in poses.iter().enumerate() {
            if pose.is_none() {
                continue;
            }
            frames += 1;
            x[0] = 1.0;
            for k in 0..n {
                x[k + 1] = t.weights[f][k];
            }
            let outer = &x * x.transpose();
            a_all += &outer;
            for mk in 0..m {
                match tk.point(f, mk) {
                    Some(q) => {
                        for a in 0..3 {
                            let mut col = rhs[mk].column_mut(a);
                            col.axpy(q[a] as f64, &x, 1.0);
                        }
                    }
                    None => {
                        if a_miss[mk].nrows() == 0 {
                            a_miss[mk] = DMatrix::zeros(p, p);
                        }
                        a_miss[mk] += &outer;
                    }
                }
            }
        }
        stab_takes.push(tk);
    }
    if frames <= p {
        return Err(Error::Usage(format!(
            "{frames} usable frames is too few to fit {n} shapes"
        )));
    }
    let mut neutral = vec![0.0; 3 * m];
    let mut basis = vec![vec![0.0; 3 * m]; n];
    let ridge = 1e-8 * (a_all.trace() / p as f64).max(1e-12);
    for mk in 0..m {
        let mut a = a_all.clone();
        if a_miss[mk].nrows() > 0 {
            a -= &a_miss[mk];
        }
        for i in 1..p {
            a[(i, i)] += ridge;
        }
        let Some(ch) = a.clone().cholesky() else {
            return Err(Error::Usage(format!(
                "marker {} is visible in too few frames to fit",
                labels[mk]
            )));
        };
        let sol = ch.solve(&rhs[mk]);
        for ax in 0..3 {
            neutral[3 * mk + ax] = sol[(0, ax)];
            for k in 0..n {
                basis[k][3 * mk + ax] = sol[(k + 1, ax)];
            }
        }
    }
    // Residuals.
    let (mut ss, mut cnt) = (0.0, 0usize);
    let mut per = vec![(0.0, 0usize); m];
    for (t, tk) in takes.iter().zip(&stab_takes) {
        for f in 0..tk.frames() {
            for (mk, pm) in per.iter_mut().enumerate() {
                if let Some(q) = tk.point(f, mk) {
                    for ax in 0..3 {
                        let mut pred = neutral[3 * mk + ax];
                        for k in 0..n {
                            pred += t.weights[f][k] * basis[k][3 * mk + ax];
                        }
                        let e = q[ax] as f64 - pred;
                        ss += e * e;
                        cnt += 1;
                        pm.0 += e * e;
                        pm.1 += 1;
                    }
                }
            }
        }
    }
    let worst = per
        .iter()
        .enumerate()
        .map(|(k, &(s, c))| {
            (
                labels[k].clone(),
                if c > 0 { (s / c as f64).sqrt() } else { 0.0 },
            )
        })
        .fold(
            (String::new(), 0.0),
            |acc, x| if x.1 > acc.1 { x } else { acc },
        );
    let rig = Rig {
        format: FORMAT.into(),
        version: 1,
        units: "mm".into(),
        markers: labels,
        neutral,
        shapes,
        basis,
        stable_markers: stable
            .into_iter()
            .filter(|l| first.take.labels.contains(l))
            .collect(),
    };
    rig.validate()
        .map_err(|e| Error::Other(format!("the fitted rig is invalid: {e}")))?;
    Ok(FitReport {
        rig,
        rms_mm: (ss / cnt.max(1) as f64).sqrt(),
        worst_marker: worst,
        frames,
        notes,
    })
}

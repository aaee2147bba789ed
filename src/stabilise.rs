//! Head stabilisation and take clean-up: a rigid fit of each frame's stable markers onto a
//! reference, so that what remains is facial motion; plus spike removal and short-gap filling.
//!
//! [`Stabiliser::fit`] allocates nothing: it gathers the stable markers into buffers sized at
//! construction, so the live synthesis thread can call it every frame.

use crate::filter::Biquad;
use crate::formats::Take;
use crate::geometry::{kabsch, Rigid};

/// Labels that usually sit on rigid parts of the head (temples, ears, nose bridge, head bands).
pub fn default_stable_labels(labels: &[String]) -> Vec<String> {
    let keys = [
        "TEMPLE", "TRAGUS", "BRIDGE", "NASION", "NOSETOP", "HEAD_", "EAR", "FH_U",
    ];
    labels
        .iter()
        .filter(|l| {
            let u = l.to_ascii_uppercase();
            // "NoseHead_L" is the nose's tip, not a head marker.
            keys.iter().any(|k| u.contains(k))
                && !(u.contains("NOSEHEAD") || u.contains("NOSE_HEAD"))
        })
        .cloned()
        .collect()
}

/// Fits frames onto reference positions of the stable markers.
#[derive(Debug, Clone)]
pub struct Stabiliser {
    /// Indices of the stable markers in the take's marker order.
    pub indices: Vec<usize>,
    reference: Vec<[f32; 3]>,
    from: Vec<[f32; 3]>,
    to: Vec<[f32; 3]>,
}

impl Stabiliser {
    /// A stabiliser for stable markers at `indices`, with their reference positions.
    pub fn new(indices: Vec<usize>, reference: Vec<[f32; 3]>) -> Self {
        let n = indices.len();
        Stabiliser {
            indices,
            reference,
            from: vec![[0.0; 3]; n],
            to: vec![[0.0; 3]; n],
        }
    }

    /// Reference positions of the stable markers.
    pub fn reference(&self) -> &[[f32; 3]] {
        &self.reference
    }

    /// The rigid transform taking this frame's head onto the reference (world -> face frame),
    /// `None` when fewer than three stable markers are visible. Allocates nothing.
    pub fn fit(&mut self, frame: &[f32]) -> Option<Rigid> {
        for (k, &m) in self.indices.iter().enumerate() {
            self.from[k] = [frame[3 * m], frame[3 * m + 1], frame[3 * m + 2]];
            self.to[k] = self.reference[k];
        }
        kabsch(&self.from, &self.to, None)
    }
}

/// Applies `t` to every visible marker of a frame in place.
pub fn apply(t: &Rigid, frame: &mut [f32]) {
    for p in frame.chunks_exact_mut(3) {
        if p[0].is_finite() {
            let q = t.apply([p[0], p[1], p[2]]);
            p.copy_from_slice(&q);
        }
    }
}

/// Stabilises a whole take in place; returns each frame's head pose (face frame -> world), or
/// `None` for frames whose head could not be fitted (those frames become all-NaN).
pub fn stabilise_take(take: &mut Take, st: &mut Stabiliser) -> Vec<Option<Rigid>> {
    let mut poses = Vec::with_capacity(take.frames());
    for f in 0..take.frames() {
        let frame = take.frame_mut(f);
        match st.fit(frame) {
            Some(t) => {
                apply(&t, frame);
                poses.push(Some(t.inverse()));
            }
            None => {
                frame.fill(f32::NAN);
                poses.push(None);
            }
        }
    }
    poses
}

/// Removes single-frame spikes: a sample that jumps more than `threshold_mm` away from the mean
/// of its neighbours while the neighbours agree with each other becomes missing. Returns how many.
pub fn remove_spikes(take: &mut Take, threshold_mm: f32) -> usize {
    let (frames, markers) = (take.frames(), take.markers());
    let mut removed = 0;
    for m in 0..markers {
        for f in 1..frames.saturating_sub(1) {
            let (Some(a), Some(p), Some(b)) =
                (take.point(f - 1, m), take.point(f, m), take.point(f + 1, m))
            else {
                continue;
            };
            let mid = [
                (a[0] + b[0]) / 2.0,
                (a[1] + b[1]) / 2.0,
                (a[2] + b[2]) / 2.0,
            ];
            let e = dist(p, mid);
            if e > threshold_mm && dist(a, b) < e {
                let i = (f * markers + m) * 3;
                take.data[i..i + 3].fill(f32::NAN);
                removed += 1;
            }
        }
    }
    removed
}

/// Fills gaps of at most `max_gap` frames by linear interpolation between the samples either
/// side; longer gaps (and gaps at the ends of the take) stay missing. Returns samples filled.
pub fn fill_gaps(take: &mut Take, max_gap: usize) -> usize {
    let (frames, markers) = (take.frames(), take.markers());
    let mut filled = 0;
    for m in 0..markers {
        let mut last: Option<usize> = None;
        let mut f = 0;
        while f < frames {
            if take.point(f, m).is_some() {
                if let Some(l) = last {
                    let gap = f - l - 1;
                    if gap > 0 && gap <= max_gap {
                        let (a, b) = (
                            take.point(l, m).unwrap_or_default(),
                            take.point(f, m).unwrap_or_default(),
                        );
                        for g in l + 1..f {
                            let u = (g - l) as f32 / (f - l) as f32;
                            let i = (g * markers + m) * 3;
                            for k in 0..3 {
                                take.data[i + k] = a[k] + u * (b[k] - a[k]);
                            }
                            filled += 1;
                        }
                    }
                }
                last = Some(f);
            }
            f += 1;
        }
    }
    filled
}

/// Zero-phase low-pass filtering (2nd-order Butterworth run forwards and backwards, as motion
/// capture suites filter marker data) of every marker over each run of visible samples.
/// Runs shorter than a dozen frames are left as they are. `cutoff_hz` at or above Nyquist does nothing.
pub fn smooth_take(take: &mut Take, cutoff_hz: f64) {
    let rate = take.rate_hz;
    if !(cutoff_hz > 0.0 && cutoff_hz < 0.5 * rate) {
        return;
    }
    let bq = Biquad::lowpass(cutoff_hz, rate);
    let (frames, markers) = (take.frames(), take.markers());
    let mut run: Vec<f64> = Vec::with_capacity(frames);
    for m in 0..markers {
        for ax in 0..3 {
            let at = |f: usize| (f * markers + m) * 3 + ax;
            let mut f = 0;
            while f < frames {
                if !take.data[at(f)].is_finite() {
                    f += 1;
                    continue;
                }
                let start = f;
                while f < frames && take.data[at(f)].is_finite() {
                    f += 1;
                }
                if f - start < 12 {
                    continue;
                }
                run.clear();
                run.extend((start..f).map(|g| take.data[at(g)] as f64));
                bq.filtfilt(&mut run);
                for (k, g) in (start..f).enumerate() {
                    take.data[at(g)] = run[k] as f32;
                }
            }
        }
    }
}

fn dist(a: [f32; 3], b: [f32; 3]) -> f32 {
    ((a[0] - b[0]).powi(2) + (a[1] - b[1]).powi(2) + (a[2] - b[2]).powi(2)).sqrt()
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn smoothing_keeps_slow_motion_and_removes_noise() {
        let mut t = Take::new(vec!["A".into()], 120.0, 600);
        let mut s = 1u64;
        for f in 0..600 {
            s = s.wrapping_mul(6364136223846793005).wrapping_add(1);
            let noise = ((s >> 40) as f32 / 16_777_216.0 - 0.5) * 0.7;
            let v = (f as f32 / 120.0 * std::f32::consts::TAU * 2.0).sin() * 5.0;
            t.data[3 * f..3 * f + 3].copy_from_slice(&[v + noise, 0.0, 0.0]);
        }
        smooth_take(&mut t, 15.0);
        let err: f32 = (20..580)
            .map(|f| {
                (t.data[3 * f] - (f as f32 / 120.0 * std::f32::consts::TAU * 2.0).sin() * 5.0)
                    .powi(2)
            })
            .sum::<f32>()
            / 560.0;
        assert!(err.sqrt() < 0.12, "rms error {}", err.sqrt());
    }

    #[test]
    fn gaps_and_spikes() {
        let mut t = Take::new(vec!["A".into()], 120.0, 10);
        for f in 0..10 {
            t.data[3 * f..3 * f + 3].copy_from_slice(&[f as f32, 0.0, 0.0]);
        }
        t.data[3 * 4] += 20.0;
        assert_eq!(remove_spikes(&mut t, 3.0), 1);
        t.data[3 * 6..3 * 6 + 3].fill(f32::NAN);
        assert_eq!(fill_gaps(&mut t, 3), 2);
        assert_eq!(t.point(4, 0), Some([4.0, 0.0, 0.0]));
        assert_eq!(t.point(6, 0), Some([6.0, 0.0, 0.0]));
    }
}

/// Expands `--stable` arguments into labels: each may be a comma list, and each item a label
/// or a glob (`*` any run, `?` one character) matched against `labels`. An item that matches
/// nothing is an error naming it.
pub fn expand_stable(args: &[String], labels: &[String]) -> Result<Vec<String>, String> {
    let mut out: Vec<String> = Vec::new();
    for item in args.iter().flat_map(|a| a.split(',')).map(str::trim) {
        if item.is_empty() {
            continue;
        }
        let hits: Vec<&String> = if item.contains(['*', '?']) {
            labels.iter().filter(|l| glob(item, l)).collect()
        } else {
            labels.iter().filter(|l| *l == item).collect()
        };
        if hits.is_empty() {
            return Err(format!(
                "--stable {item:?} matches no marker of the takes (they have {})",
                labels
                    .iter()
                    .take(12)
                    .cloned()
                    .collect::<Vec<_>>()
                    .join(", ")
                    + if labels.len() > 12 { ", ..." } else { "" }
            ));
        }
        for h in hits {
            if !out.contains(h) {
                out.push(h.clone());
            }
        }
    }
    Ok(out)
}

/// Whether `name` matches the glob `pat` (`*` any run, `?` one character; case-sensitive).
fn glob(pat: &str, name: &str) -> bool {
    let (p, n): (Vec<char>, Vec<char>) = (pat.chars().collect(), name.chars().collect());
    let (mut pi, mut ni, mut star, mut mark) = (0, 0, None, 0);
    while ni < n.len() {
        if pi < p.len() && (p[pi] == '?' || p[pi] == n[ni]) {
            pi += 1;
            ni += 1;
        } else if pi < p.len() && p[pi] == '*' {
            star = Some(pi);
            mark = ni;
            pi += 1;
        } else if let Some(s) = star {
            pi = s + 1;
            mark += 1;
            ni = mark;
        } else {
            return false;
        }
    }
    p[pi..].iter().all(|&c| c == '*')
}

/// Frames sampled across the takes to judge rigidity.
pub const FRAMES: usize = 1500;

/// The markers that stay most rigid with each other across `takes` (all with the same
/// markers): the spread of each pair's distance over up to [`FRAMES`] frames (its 2-98%
/// range, so capture spikes do not count but blinks do); pairs closer than 20 mm do not count
/// (a fit on a tight cluster is unstable).
/// Returns the indices and the worst spread in mm; `None` when no 3 markers qualify.
pub fn rigid_markers(takes: &[&crate::formats::Take], want: usize) -> Option<(Vec<usize>, f64)> {
    let m = takes.first()?.markers();
    let total: usize = takes.iter().map(|t| t.frames()).sum();
    let step = total.div_ceil(FRAMES).max(1);
    // Per pair, its distance in each sampled frame (NaN where either marker is hidden).
    let pairs = m * (m.saturating_sub(1)) / 2;
    let idx = |i: usize, j: usize| i * m - i * (i + 1) / 2 + (j - i - 1);
    let mut dist: Vec<Vec<f32>> = vec![Vec::new(); pairs];
    let mut k = 0usize;
    for t in takes {
        for f in 0..t.frames() {
            k += 1;
            if k % step != 0 {
                continue;
            }
            let fr = t.frame(f);
            for i in 0..m {
                let a = &fr[3 * i..3 * i + 3];
                for j in i + 1..m {
                    let b = &fr[3 * j..3 * j + 3];
                    let d = ((a[0] - b[0]).powi(2) + (a[1] - b[1]).powi(2) + (a[2] - b[2]).powi(2))
                        .sqrt();
                    if d.is_finite() {
                        dist[idx(i, j)].push(d);
                    }
                }
            }
        }
    }
    // Spread per pair, robust to single-frame capture spikes but not to motion that comes and
    // goes (a blink): the 2-98% range, as a standard deviation. Pairs seen in too few frames, or too close, do not qualify.
    let seen_min = (dist.iter().map(|d| d.len()).max().unwrap_or(0) / 2).max(2);
    let spreads: Vec<f64> = dist
        .iter_mut()
        .map(|d| {
            if d.len() < seen_min {
                return f64::INFINITY;
            }
            d.sort_by(f32::total_cmp);
            let q = |p: f64| d[((d.len() - 1) as f64 * p).round() as usize] as f64;
            if q(0.5) < 20.0 {
                return f64::INFINITY;
            }
            (q(0.98) - q(0.02)) / 4.108
        })
        .collect();
    let spread = |i: usize, j: usize| -> f64 {
        let (a, b) = if i < j { (i, j) } else { (j, i) };
        spreads[idx(a, b)]
    };
    // A group of markers that moves together (a brow, a lip) is rigid within itself; the skull's
    // markers are rigid with many others. So each marker is scored by its `want`-th smallest
    // spread to the others, and the best-scored are chosen.
    let k = want.max(3);
    let mut scored: Vec<(usize, f64)> = (0..m)
        .map(|i| {
            let mut sp: Vec<f64> = (0..m).filter(|&j| j != i).map(|j| spread(i, j)).collect();
            sp.sort_by(f64::total_cmp);
            (i, sp.get(k - 1).copied().unwrap_or(f64::INFINITY))
        })
        .filter(|(_, s)| s.is_finite())
        .collect();
    scored.sort_by(|a, b| a.1.total_cmp(&b.1));
    // From the best-scored marker, add the one whose worst spread to those chosen is least.
    let mut chosen: Vec<usize> = vec![scored.first()?.0];
    let mut worst = 0.0f64;
    while chosen.len() < k {
        let next = scored
            .iter()
            .map(|&(c, _)| c)
            .filter(|c| !chosen.contains(c))
            .map(|c| (c, chosen.iter().map(|&x| spread(x, c)).fold(0.0, f64::max)))
            .filter(|(_, s)| s.is_finite())
            .min_by(|a, b| a.1.total_cmp(&b.1));
        match next {
            Some((c, s)) => {
                chosen.push(c);
                worst = worst.max(s);
            }
            None => break,
        }
    }
    (chosen.len() >= 3).then(|| {
        chosen.sort_unstable();
        (chosen, worst)
    })
}

#[cfg(test)]
mod rigid_tests {
    use super::*;

    #[test]
    fn globs_and_comma_lists_expand_to_labels() {
        let labels: Vec<String> = ["FOR1", "FOR2", "FOR3", "JAW", "CHIN"]
            .iter()
            .map(|s| s.to_string())
            .collect();
        assert_eq!(
            expand_stable(&["FOR*".into()], &labels).unwrap(),
            ["FOR1", "FOR2", "FOR3"]
        );
        assert_eq!(
            expand_stable(&["JAW,FOR?".into(), "CHIN".into()], &labels).unwrap(),
            ["JAW", "FOR1", "FOR2", "FOR3", "CHIN"]
        );
        assert!(expand_stable(&["NOSE*".into()], &labels)
            .unwrap_err()
            .contains("NOSE*"));
        assert!(glob("*", "") && glob("a*c", "abbc") && !glob("a?c", "abbc"));
    }
}

/// The stable markers of takes with `labels`, and their indices: those `named` (labels, comma
/// lists or globs), else [`choose_stable`]'s (its note pushed onto `notes`). An error (for the
/// user) when fewer than three are found.
pub fn pick_stable(
    named: Option<&[String]>,
    labels: &[String],
    takes: &[&crate::formats::Take],
    notes: &mut Vec<String>,
) -> Result<(Vec<String>, Vec<usize>), String> {
    let stable = match named {
        Some(s) => expand_stable(s, labels)?,
        None => {
            let (chosen, note) = choose_stable(labels, takes);
            notes.extend(note);
            chosen
        }
    };
    let idx: Vec<usize> = stable
        .iter()
        .filter_map(|l| labels.iter().position(|x| x == l))
        .collect();
    if idx.len() < 3 {
        return Err(format!(
            "cannot stabilise heads: {} stable markers found (name them with --stable LABEL ...)",
            idx.len()
        ));
    }
    Ok((stable, idx))
}

/// The stable markers to use when none are named: those whose labels name rigid places, else
/// (when fewer than 3 do) the ones that stay most rigid across `takes`, with a note saying
/// which were chosen and how.
pub fn choose_stable(
    labels: &[String],
    takes: &[&crate::formats::Take],
) -> (Vec<String>, Option<String>) {
    let named = default_stable_labels(labels);
    if named.len() >= 3 {
        return (named, None);
    }
    match rigid_markers(takes, 8) {
        Some((idx, worst)) => {
            let chosen: Vec<String> = idx.iter().map(|&i| labels[i].clone()).collect();
            let note = format!(
                "no marker is labelled as a rigid place (temple, tragus, nose bridge, nasion, ear, upper forehead), so the stable markers are the {} that stay most rigid with each other: {} (their distances vary by at most {worst:.2} mm); name others with --stable",
                chosen.len(),
                chosen.join(", ")
            );
            (chosen, Some(note))
        }
        None => (named, None),
    }
}

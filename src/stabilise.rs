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
        "TEMPLE", "TRAGUS", "BRIDGE", "NASION", "HEAD_", "EAR", "FH_U",
    ];
    labels
        .iter()
        .filter(|l| {
            let u = l.to_ascii_uppercase();
            keys.iter().any(|k| u.contains(k))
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

    /// Asks the processor to keep the fit's markers in cache (a hint: no effect on results).
    pub fn keep_warm(&self) {
        crate::prefetch::prefetch_slice(&self.indices);
        crate::prefetch::prefetch_slice(&self.reference);
        crate::prefetch::prefetch_slice(&self.from);
        crate::prefetch::prefetch_slice(&self.to);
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

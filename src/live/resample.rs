//! The resampler: marker frames at any rate (60, 100, 120, 240 Hz, jittery, reordered,
//! duplicated, with gaps) onto an exact output grid on capture time, behind a fixed delay.
//!
//! A marker missing in one frame is bridged by interpolation between its nearest visible
//! samples when they are at most `max_gap_s` apart, or held from the last one for up to
//! `max_gap_s`; beyond that it is missing. When the stream stalls the last frame is held;
//! the caller eases to neutral (see [`Sample::Stalled`]).
//!
//! Fixed memory: [`Resampler::new`] allocates the history; `push` and `sample` allocate nothing.

/// Frames of history kept (enough for 240 Hz input behind 100 ms of delay and jitter).
pub const HISTORY: usize = 48;

/// What the output frame is.
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum Sample {
    /// Interpolated from frames either side.
    Live,
    /// Past the newest frame by this many seconds: the newest frame held.
    Stalled(f64),
    /// Nothing received yet.
    Empty,
}

/// Resampler settings.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct ResampleParams {
    /// Longest marker gap bridged or held, seconds.
    pub max_gap_s: f64,
}

impl Default for ResampleParams {
    fn default() -> Self {
        ResampleParams { max_gap_s: 0.1 }
    }
}

/// Fixed-memory resampler for one stream.
#[derive(Debug, Clone)]
pub struct Resampler {
    m3: usize,
    p: ResampleParams,
    times: Vec<f64>,
    data: Vec<f32>,
    /// Index of the oldest frame and the number held.
    head: usize,
    len: usize,
}

impl Resampler {
    /// A resampler for frames of `markers` markers.
    pub fn new(markers: usize, p: ResampleParams) -> Self {
        Resampler {
            m3: markers * 3,
            p,
            times: vec![0.0; HISTORY],
            data: vec![f32::NAN; HISTORY * markers * 3],
            head: 0,
            len: 0,
        }
    }

    /// Time of the newest frame held.
    pub fn newest(&self) -> Option<f64> {
        (self.len > 0).then(|| self.times[self.slot(self.len - 1)])
    }

    fn slot(&self, k: usize) -> usize {
        (self.head + k) % HISTORY
    }

    /// Adds a frame captured at `t` seconds. Frames not newer than the newest are ignored
    /// (returns false): duplicates and late arrivals.
    pub fn push(&mut self, t: f64, xyz: &[f32]) -> bool {
        if !t.is_finite() || self.newest().is_some_and(|n| t <= n) {
            return false;
        }
        if self.len == HISTORY {
            self.head = (self.head + 1) % HISTORY;
            self.len -= 1;
        }
        let s = self.slot(self.len);
        self.times[s] = t;
        let m3 = self.m3;
        let n = xyz.len().min(m3);
        self.data[s * m3..s * m3 + n].copy_from_slice(&xyz[..n]);
        self.data[s * m3 + n..(s + 1) * m3].fill(f32::NAN);
        self.len += 1;
        true
    }

    /// The frame at time `t` into `out` (`markers * 3`).
    pub fn sample(&self, t: f64, out: &mut [f32]) -> Sample {
        if self.len == 0 {
            out[..self.m3].fill(f32::NAN);
            return Sample::Empty;
        }
        let newest = self.times[self.slot(self.len - 1)];
        let state = if t > newest {
            Sample::Stalled(t - newest)
        } else {
            Sample::Live
        };
        // k: first held frame later than t (len if none).
        let mut k = self.len;
        for i in 0..self.len {
            if self.times[self.slot(i)] > t {
                k = i;
                break;
            }
        }
        let m3 = self.m3;
        for m in 0..m3 / 3 {
            // Nearest visible sample at or before t, and after t.
            let mut before = None;
            for i in (0..k).rev() {
                let s = self.slot(i);
                if self.data[s * m3 + 3 * m].is_finite() {
                    before = Some(s);
                    break;
                }
            }
            let mut after = None;
            for i in k..self.len {
                let s = self.slot(i);
                if self.data[s * m3 + 3 * m].is_finite() {
                    after = Some(s);
                    break;
                }
            }
            let o = &mut out[3 * m..3 * m + 3];
            match (before, after) {
                (Some(a), Some(b))
                    if self.times[b] - self.times[a] <= self.p.max_gap_s.max(1e-9)
                        || self.times[a] == t =>
                {
                    let (ta, tb) = (self.times[a], self.times[b]);
                    let u = if tb > ta {
                        ((t - ta) / (tb - ta)) as f32
                    } else {
                        0.0
                    };
                    for ax in 0..3 {
                        let (x, y) = (
                            self.data[a * m3 + 3 * m + ax],
                            self.data[b * m3 + 3 * m + ax],
                        );
                        o[ax] = if u == 0.0 { x } else { x + u * (y - x) };
                    }
                }
                (Some(a), _)
                    if t - self.times[a] <= self.p.max_gap_s
                        || matches!(state, Sample::Stalled(_)) && self.times[a] == newest =>
                {
                    o.copy_from_slice(&self.data[a * m3 + 3 * m..a * m3 + 3 * m + 3]);
                }
                (None, Some(b)) if self.times[b] - t <= self.p.max_gap_s => {
                    o.copy_from_slice(&self.data[b * m3 + 3 * m..b * m3 + 3 * m + 3]);
                }
                _ => o.fill(f32::NAN),
            }
        }
        state
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn interpolates_holds_and_stalls() {
        let mut r = Resampler::new(1, ResampleParams::default());
        let mut out = [0f32; 3];
        assert_eq!(r.sample(0.0, &mut out), Sample::Empty);
        r.push(0.0, &[0.0, 0.0, 0.0]);
        r.push(1.0 / 60.0, &[6.0, 0.0, 0.0]);
        assert_eq!(r.sample(1.0 / 120.0, &mut out), Sample::Live);
        assert!((out[0] - 3.0).abs() < 1e-5);
        assert!(
            !r.push(1.0 / 60.0, &[9.0, 0.0, 0.0]),
            "duplicates are ignored"
        );
        r.push(2.0 / 60.0, &[f32::NAN; 3]);
        r.push(3.0 / 60.0, &[18.0, 0.0, 0.0]);
        r.sample(2.0 / 60.0, &mut out);
        assert!(
            (out[0] - 12.0).abs() < 1e-4,
            "a one-frame gap is bridged: {}",
            out[0]
        );
        assert!(matches!(r.sample(1.0, &mut out), Sample::Stalled(_)));
        assert_eq!(out[0], 18.0);
    }
}

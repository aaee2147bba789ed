//! Digital filters for marker and coordinate tracks.

/// A second-order IIR section.
#[derive(Debug, Clone, Copy)]
pub struct Biquad {
    b: [f64; 3],
    a: [f64; 2],
}

impl Biquad {
    /// Butterworth low-pass by the bilinear transform (cut-off `fc`, sample rate `fs`).
    pub fn lowpass(fc: f64, fs: f64) -> Self {
        let k = (std::f64::consts::PI * fc / fs).tan();
        let q = std::f64::consts::FRAC_1_SQRT_2;
        let norm = 1.0 / (1.0 + k / q + k * k);
        let b0 = k * k * norm;
        Biquad {
            b: [b0, 2.0 * b0, b0],
            a: [2.0 * (k * k - 1.0) * norm, (1.0 - k / q + k * k) * norm],
        }
    }

    /// One causal pass in place.
    pub fn pass(&self, x: &mut [f64]) {
        if x.is_empty() {
            return;
        }
        // Start from the steady state of the first sample, so the ends do not ring.
        let x0 = x[0];
        let (mut x1, mut x2, mut y1, mut y2) = (x0, x0, x0, x0);
        for v in x.iter_mut() {
            let y =
                self.b[0] * *v + self.b[1] * x1 + self.b[2] * x2 - self.a[0] * y1 - self.a[1] * y2;
            x2 = x1;
            x1 = *v;
            y2 = y1;
            y1 = y;
            *v = y;
        }
    }

    /// Forwards then backwards: zero phase, the magnitude response squared.
    pub fn filtfilt(&self, x: &mut [f64]) {
        // Odd reflection at both ends keeps the ends' slope.
        let n = x.len();
        if n < 2 {
            return;
        }
        let pad = 12.min(n - 1);
        let (first, last) = (x[0], x[n - 1]);
        let mut ext: Vec<f64> = (1..=pad).rev().map(|i| 2.0 * first - x[i]).collect();
        ext.extend_from_slice(x);
        ext.extend((1..=pad).map(|i| 2.0 * last - x[n - 1 - i]));
        self.pass(&mut ext);
        ext.reverse();
        self.pass(&mut ext);
        ext.reverse();
        x.copy_from_slice(&ext[pad..pad + n]);
    }
}

/// Zero-phase low-pass of a whole track in place (no-op when the cut-off is at or past Nyquist
/// or the track is too short to filter).
pub fn lowpass_track(x: &mut [f64], cutoff_hz: f64, rate_hz: f64) {
    if x.len() >= 4 && cutoff_hz > 0.0 && cutoff_hz < 0.5 * rate_hz {
        Biquad::lowpass(cutoff_hz, rate_hz).filtfilt(x);
    }
}

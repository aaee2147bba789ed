//! The in-memory marker take: what every reader produces and every stage consumes.

/// A recorded (or synthesized) marker take.
///
/// Positions are millimetres, frame-major: `data[(frame * markers + marker) * 3 + axis]`.
/// An occluded marker is `NaN` on all three axes.
#[derive(Debug, Clone, PartialEq)]
pub struct Take {
    /// Marker labels, in storage order.
    pub labels: Vec<String>,
    /// Frames per second.
    pub rate_hz: f64,
    /// Number of the first frame (C3D frames start at 1).
    pub first_frame: u32,
    /// Positions in mm; `NaN` = occluded.
    pub data: Vec<f32>,
}

impl Take {
    /// An all-occluded take of `frames` frames.
    pub fn new(labels: Vec<String>, rate_hz: f64, frames: usize) -> Self {
        let n = frames * labels.len() * 3;
        Take {
            labels,
            rate_hz,
            first_frame: 1,
            data: vec![f32::NAN; n],
        }
    }

    /// Number of markers.
    pub fn markers(&self) -> usize {
        self.labels.len()
    }

    /// Number of frames.
    pub fn frames(&self) -> usize {
        self.data
            .len()
            .checked_div(self.labels.len() * 3)
            .unwrap_or(0)
    }

    /// Duration in seconds (frames / rate).
    pub fn duration_s(&self) -> f64 {
        if self.rate_hz > 0.0 {
            self.frames() as f64 / self.rate_hz
        } else {
            0.0
        }
    }

    /// One frame: `markers * 3` values.
    pub fn frame(&self, f: usize) -> &[f32] {
        let m = self.labels.len() * 3;
        &self.data[f * m..(f + 1) * m]
    }

    /// One frame, mutable.
    pub fn frame_mut(&mut self, f: usize) -> &mut [f32] {
        let m = self.labels.len() * 3;
        &mut self.data[f * m..(f + 1) * m]
    }

    /// One marker's position in one frame, `None` when occluded.
    pub fn point(&self, f: usize, m: usize) -> Option<[f32; 3]> {
        let i = (f * self.labels.len() + m) * 3;
        let p = [self.data[i], self.data[i + 1], self.data[i + 2]];
        if p.iter().all(|v| v.is_finite()) {
            Some(p)
        } else {
            None
        }
    }

    /// Index of the marker with this label.
    pub fn marker_index(&self, label: &str) -> Option<usize> {
        self.labels.iter().position(|l| l == label)
    }

    /// Fraction of marker samples that are occluded.
    pub fn occluded_fraction(&self) -> f64 {
        if self.data.is_empty() {
            return 0.0;
        }
        let n = self
            .data
            .chunks_exact(3)
            .filter(|p| !p[0].is_finite())
            .count();
        n as f64 / (self.data.len() / 3) as f64
    }
}

/// Millimetres per one of the named unit (C3D POINT:UNITS), `None` for an unknown unit.
pub fn mm_per_unit(units: &str) -> Option<f64> {
    match units.trim().to_ascii_lowercase().as_str() {
        "mm" | "" => Some(1.0),
        "cm" => Some(10.0),
        "dm" => Some(100.0),
        "m" => Some(1000.0),
        "in" | "inch" | "inches" => Some(25.4),
        "ft" => Some(304.8),
        _ => None,
    }
}

/// Where each of `wanted` stands in `labels`; the labels of `wanted` that are missing otherwise.
pub fn index_labels(wanted: &[String], labels: &[String]) -> Result<Vec<usize>, Vec<String>> {
    let mut idx = Vec::with_capacity(wanted.len());
    let mut missing = Vec::new();
    for l in wanted {
        match labels.iter().position(|x| x == l) {
            Some(i) => idx.push(i),
            None => missing.push(l.clone()),
        }
    }
    if missing.is_empty() {
        Ok(idx)
    } else {
        Err(missing)
    }
}

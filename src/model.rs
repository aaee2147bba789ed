//! The model file (SPEC section 4): the PIEES basis and each emotion's trajectories per take.

use crate::error::{ParseError, Result};
use serde::{Deserialize, Serialize};
use std::collections::BTreeMap;
use std::path::Path;

/// `format` of a model file.
pub const FORMAT: &str = "expressd-piees";

/// One take's trajectory in the eigen-space (kept per take so synthesis never samples across a seam).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct TakeCoords {
    /// Utterance name.
    pub utterance: String,
    /// Coordinates per frame (`dims` each), at the model's rate.
    pub coords: Vec<Vec<f64>>,
}

/// An emotion's takes.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct EmotionTakes {
    /// Trajectories, one per take.
    pub takes: Vec<TakeCoords>,
}

/// `space` of a marker-space model (vectors of 3 per marker, mm).
pub const MARKERS: &str = "markers";
/// `space` of a weight-space model (vectors of one blend-shape weight per shape; SPEC section 11).
pub const WEIGHTS: &str = "weights";

fn markers_space() -> String {
    MARKERS.into()
}

/// A phoneme-independent expression eigen-space.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Model {
    /// Always [`FORMAT`].
    pub format: String,
    /// Format version (1).
    pub version: u32,
    /// [`MARKERS`] (the default) or [`WEIGHTS`].
    #[serde(default = "markers_space")]
    pub space: String,
    /// Shape names in the order of the vectors (weight space only).
    #[serde(default, skip_serializing_if = "Vec::is_empty")]
    pub shapes: Vec<String>,
    /// Frames per second of the trajectories.
    pub rate_hz: f64,
    /// Length unit ("mm").
    pub units: String,
    /// Markers in the order of the 3M vectors (x, y, z per marker); empty in weight space.
    #[serde(default)]
    pub markers: Vec<String>,
    /// Markers (or, in weight space, shapes) left out (eyelids, blinks and gaze, never seen).
    pub ignored_markers: Vec<String>,
    /// Eigen-space dimensions.
    pub dims: usize,
    /// Mean PIEMS, 3M.
    pub mean: Vec<f64>,
    /// Orthonormal rows, eigenvalue descending, `dims x 3M`.
    pub basis: Vec<Vec<f64>>,
    /// Variance along each basis row (mm^2).
    pub eigenvalues: Vec<f64>,
    /// Total PIEMS variance (mm^2).
    pub total_variance: f64,
    /// Fraction of the total held by the basis.
    pub variance_explained: f64,
    /// Mean neutral pose in the stabilised face frame, 3M (weight space: mean neutral weights).
    pub neutral_pose: Vec<f64>,
    /// Markers used for head stabilisation.
    #[serde(default)]
    pub stable_markers: Vec<String>,
    /// Per-emotion trajectories.
    pub emotions: BTreeMap<String, EmotionTakes>,
}

impl Model {
    /// Checks shapes and values; the error names the field at fault.
    pub fn validate(&self) -> std::result::Result<(), ParseError> {
        let bad = |place: &str, what: String| Err(ParseError::new(place, what));
        if self.format != FORMAT {
            return bad("format", format!("{:?} is not {FORMAT:?}", self.format));
        }
        if self.version != 1 {
            return bad(
                "version",
                format!("version {} is not supported (1 is)", self.version),
            );
        }
        if !(self.rate_hz.is_finite() && self.rate_hz > 0.0) {
            return bad(
                "rate_hz",
                format!("{} is not a positive rate", self.rate_hz),
            );
        }
        let n3 = match self.space.as_str() {
            MARKERS => {
                if self.markers.is_empty() {
                    return bad("markers", "no markers".into());
                }
                self.markers.len() * 3
            }
            WEIGHTS => {
                if self.shapes.is_empty() {
                    return bad(
                        "shapes",
                        "no shapes (a weight-space model lists them)".into(),
                    );
                }
                if !self.markers.is_empty() {
                    return bad(
                        "markers",
                        "a weight-space model lists shapes, not markers".into(),
                    );
                }
                self.shapes.len()
            }
            other => {
                return bad(
                    "space",
                    format!("{other:?} is not {MARKERS:?} or {WEIGHTS:?}"),
                )
            }
        };
        if self.dims == 0 || self.basis.len() != self.dims || self.eigenvalues.len() != self.dims {
            return bad(
                "basis",
                format!(
                    "dims {} but {} basis rows and {} eigenvalues",
                    self.dims,
                    self.basis.len(),
                    self.eigenvalues.len()
                ),
            );
        }
        for (name, v) in [("mean", &self.mean), ("neutral_pose", &self.neutral_pose)] {
            if v.len() != n3 {
                return bad(name, format!("{} values (want {n3})", v.len()));
            }
            if v.iter().any(|x| !x.is_finite()) {
                return bad(name, "holds a non-finite value".into());
            }
        }
        for (i, row) in self.basis.iter().enumerate() {
            if row.len() != n3 || row.iter().any(|x| !x.is_finite()) {
                return bad(
                    &format!("basis[{i}]"),
                    format!("{} values (want {n3}, all finite)", row.len()),
                );
            }
        }
        if self.eigenvalues.iter().any(|x| !x.is_finite() || *x < 0.0) {
            return bad("eigenvalues", "must be finite and non-negative".into());
        }
        for (e, t) in &self.emotions {
            for (k, take) in t.takes.iter().enumerate() {
                for (f, c) in take.coords.iter().enumerate() {
                    if c.len() != self.dims || c.iter().any(|x| !x.is_finite()) {
                        return bad(
                            &format!("emotions.{e}.takes[{k}].coords[{f}]"),
                            format!("want {} finite coordinates", self.dims),
                        );
                    }
                }
            }
        }
        Ok(())
    }

    /// Whether the model is in weight space.
    pub fn is_weights(&self) -> bool {
        self.space == WEIGHTS
    }

    /// Values per vector (3 per marker, or one per shape).
    pub fn width(&self) -> usize {
        self.mean.len()
    }

    /// Frames of trajectory for an emotion.
    pub fn frames(&self, emotion: &str) -> usize {
        self.emotions
            .get(emotion)
            .map_or(0, |e| e.takes.iter().map(|t| t.coords.len()).sum())
    }

    /// Reads and validates a model file.
    pub fn load(path: &Path) -> Result<Model> {
        Self::from_slice(&crate::error::read_file(path)?).map_err(|e| e.in_file(path))
    }

    /// Parses and validates model JSON.
    pub fn from_slice(bytes: &[u8]) -> std::result::Result<Model, ParseError> {
        crate::error::expect_kind(bytes, FORMAT, "an expression model (from expressd analyze)")?;
        let m: Model = crate::error::parse_json(bytes)?;
        m.validate()?;
        Ok(m)
    }

    /// Writes the model as JSON.
    pub fn save(&self, path: &Path) -> Result<()> {
        crate::error::write_json(path, self)
    }

    /// A few lines for `expressd inspect`.
    pub fn summary(&self) -> String {
        let (over, unit) = if self.is_weights() {
            (format!("{} shapes (weight space)", self.shapes.len()), "")
        } else {
            (format!("{} markers", self.markers.len()), " mm^2")
        };
        let mut s = format!(
            "PIEES model: {} dims over {over} ({} ignored), {} Hz\n  variance explained {:.1}% (eigenvalues {}{unit} of {:.3} total)",
            self.dims,
            self.ignored_markers.len(),
            self.rate_hz,
            100.0 * self.variance_explained,
            self.eigenvalues.iter().map(|v| format!("{v:.3}")).collect::<Vec<_>>().join(", "),
            self.total_variance,
        );
        for (e, t) in &self.emotions {
            let frames = self.frames(e);
            s.push_str(&format!(
                "\n  {e}: {} takes, {frames} frames ({:.1} s)",
                t.takes.len(),
                frames as f64 / self.rate_hz
            ));
        }
        s
    }
}

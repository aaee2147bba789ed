//! The rig: from marker displacement to blend-shape weights (SPEC section 5), the way Joshi et
//! al. (2003) map markers to blend shapes, with ARKit's 52 shapes as the vocabulary.
//!
//! - [`Rig`]: the rig file (`expressd-rig`), loaded and validated;
//! - [`naming`]: output names (`arkit`, `unreal`, `raw`, and a user rename table);
//! - [`solve`]: the bounded, regularised, warm-started per-frame solver;
//! - [`fit`]: learning a rig from takes recorded with known weights;
//! - [`rom`]: learning a rig from a range-of-motion take and its cue sheet.

pub mod fit;
pub mod naming;
pub mod rom;
pub mod solve;

use crate::error::{ParseError, Result};
use serde::{Deserialize, Serialize};
use std::path::Path;

/// `format` of a rig file.
pub const FORMAT: &str = "expressd-rig";

/// A linear blend-shape rig over markers.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Rig {
    /// Always [`FORMAT`].
    pub format: String,
    /// Format version (1).
    pub version: u32,
    /// Length unit ("mm").
    pub units: String,
    /// Marker labels, the order of the 3M vectors.
    pub markers: Vec<String>,
    /// Neutral marker positions in the rig's face frame, 3M.
    pub neutral: Vec<f64>,
    /// Shape names (ARKit's).
    pub shapes: Vec<String>,
    /// Per shape, the marker displacement at weight 1 (3M each).
    pub basis: Vec<Vec<f64>>,
    /// Markers rigid with the skull, for head stabilisation.
    pub stable_markers: Vec<String>,
}

impl Rig {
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
        let n3 = self.markers.len() * 3;
        if self.markers.is_empty() {
            return bad("markers", "no markers".into());
        }
        let mut sorted = self.markers.clone();
        sorted.sort();
        if let Some(w) = sorted.windows(2).find(|w| w[0] == w[1]) {
            return bad("markers", format!("{:?} appears twice", w[0]));
        }
        if self.neutral.len() != n3 || self.neutral.iter().any(|v| !v.is_finite()) {
            return bad(
                "neutral",
                format!("{} values (want {n3}, all finite)", self.neutral.len()),
            );
        }
        if self.shapes.len() > u16::MAX as usize {
            return bad(
                "shapes",
                format!("{} shapes (at most 65,535)", self.shapes.len()),
            );
        }
        if self.shapes.is_empty() || self.shapes.len() != self.basis.len() {
            return bad(
                "basis",
                format!(
                    "{} shapes but {} basis rows",
                    self.shapes.len(),
                    self.basis.len()
                ),
            );
        }
        for (k, b) in self.basis.iter().enumerate() {
            if b.len() != n3 {
                return bad(
                    &format!("basis[{k}] ({})", self.shapes[k]),
                    format!("{} values (want {n3})", b.len()),
                );
            }
            if let Some(i) = b.iter().position(|v| !v.is_finite()) {
                return bad(
                    &format!("basis[{k}] ({})", self.shapes[k]),
                    format!("value {i} is not finite"),
                );
            }
        }
        for l in &self.stable_markers {
            if !self.markers.contains(l) {
                return bad(
                    "stable_markers",
                    format!("{l:?} is not one of the rig's markers"),
                );
            }
        }
        if self.stable_markers.len() < 3 {
            return bad(
                "stable_markers",
                format!(
                    "{} listed; head stabilisation needs at least 3",
                    self.stable_markers.len()
                ),
            );
        }
        Ok(())
    }

    /// Reads and validates a rig file.
    pub fn load(path: &Path) -> Result<Rig> {
        Self::from_slice(&crate::error::read_file(path)?).map_err(|e| e.in_file(path))
    }

    /// Parses and validates rig JSON.
    pub fn from_slice(bytes: &[u8]) -> std::result::Result<Rig, ParseError> {
        crate::error::expect_kind(bytes, FORMAT, "a rig (from expressd corpus or rig fit)")?;
        let r: Rig = crate::error::parse_json(bytes)?;
        r.validate()?;
        Ok(r)
    }

    /// Writes the rig as JSON.
    pub fn save(&self, path: &Path) -> Result<()> {
        crate::error::write_json(path, self)
    }

    /// Indices of the rig's markers in a take's labels; the missing ones otherwise.
    pub fn marker_map(&self, labels: &[String]) -> std::result::Result<Vec<usize>, Vec<String>> {
        crate::formats::take::index_labels(&self.markers, labels)
    }

    /// A few lines for `expressd inspect`.
    pub fn summary(&self) -> String {
        let moving = self
            .basis
            .iter()
            .filter(|b| b.iter().any(|v| v.abs() > 1e-6))
            .count();
        let largest = self
            .basis
            .iter()
            .map(|b| {
                b.chunks_exact(3)
                    .map(|p| (p[0] * p[0] + p[1] * p[1] + p[2] * p[2]).sqrt())
                    .fold(0.0, f64::max)
            })
            .zip(&self.shapes)
            .fold(
                (0.0, ""),
                |acc, (v, n)| if v > acc.0 { (v, n.as_str()) } else { acc },
            );
        format!(
            "rig: {} shapes ({} move markers) over {} markers, {} stable markers\n  largest displacement {:.1} mm ({})",
            self.shapes.len(),
            moving,
            self.markers.len(),
            self.stable_markers.len(),
            largest.0,
            largest.1
        )
    }
}

//! expressd: dynamic expression synthesis for speech animation, live and offline.
//!
//! An implementation of Deng, Bulut, Neumann and Narayanan, "Automatic Dynamic Expression
//! Synthesis for Speech Animation" (CASA 2004). The crate is laid out as the pipeline:
//!
//! - [`formats`]: the files users bring (C3D takes, TextGrid and HTK alignments) and the
//!   in-memory [`formats::Take`];
//! - [`performer`]: a synthetic, nonlinear face that speaks and emotes, captured like a studio
//!   actress, with ground truth;
//! - [`analysis`]: the paper's section 4, corpus to PIEES [`model::Model`];
//! - [`plot`]: the eigen-space as the paper's figures 5 and 6 show it;
//! - [`synthesis`]: the paper's sections 5 and 6, patch-based sampling and intensity;
//! - [`rig`]: markers to blend-shape weights (ARKit's 52), the bounded solver and rig fitting;
//! - [`stabilise`], [`geometry`], [`shapes`]: head stabilisation, rigid fits, ARKit names;
//! - [`live`]: the daemon, `replay` and `demo`;
//! - [`inspect`]: what `expressd inspect` prints.
#![deny(missing_docs)]
// Numeric kernels index several arrays in step; index loops read clearer there than zips.
#![allow(clippy::needless_range_loop)]

pub mod analysis;
pub mod error;
pub mod filter;
pub mod formats;
pub mod geometry;
pub mod inspect;
pub mod live;
pub mod model;
pub mod performer;
pub mod plot;
pub mod rig;
pub mod shapes;
pub mod stabilise;
pub mod synthesis;

pub use error::{Error, ParseError, Result};

/// `inspect` for the JSON files expressd writes (model and rig files).
fn extra_inspectors(path: &std::path::Path, bytes: &[u8]) -> Result<Option<inspect::Report>> {
    let head: Vec<u8> = bytes
        .iter()
        .copied()
        .skip_while(|b| b.is_ascii_whitespace())
        .take(1)
        .collect();
    if head != b"{" {
        return Ok(None);
    }
    let v: serde_json::Value = error::parse_json(bytes).map_err(|e| e.in_file(path))?;
    match v.get("format").and_then(|f| f.as_str()) {
        Some(model::FORMAT) => {
            let m = model::Model::from_slice(bytes).map_err(|e| e.in_file(path))?;
            let emotions: serde_json::Map<String, serde_json::Value> = m
                .emotions
                .iter()
                .map(|(e, t)| {
                    (
                        e.clone(),
                        serde_json::json!({"takes": t.takes.len(), "frames": m.frames(e)}),
                    )
                })
                .collect();
            let json = serde_json::json!({
                "kind": "model", "dims": m.dims, "markers": m.markers.len(), "ignored_markers": m.ignored_markers,
                "rate_hz": m.rate_hz, "eigenvalues": m.eigenvalues, "total_variance": m.total_variance,
                "variance_explained": m.variance_explained, "emotions": emotions,
            });
            Ok(Some(inspect::Report {
                json,
                text: m.summary(),
                warnings: Vec::new(),
            }))
        }
        Some(rig::FORMAT) => {
            let r = rig::Rig::from_slice(bytes).map_err(|e| e.in_file(path))?;
            let json = serde_json::json!({
                "kind": "rig", "markers": r.markers.len(), "shapes": r.shapes, "stable_markers": r.stable_markers,
            });
            Ok(Some(inspect::Report {
                json,
                text: r.summary(),
                warnings: Vec::new(),
            }))
        }
        _ => Ok(None),
    }
}

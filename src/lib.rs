//! expressd: dynamic expression synthesis for speech animation, live and offline.
//!
//! An implementation of Deng, Bulut, Neumann and Narayanan, "Automatic Dynamic Expression
//! Synthesis for Speech Animation" (CASA 2004). The crate is laid out as the pipeline:
//!
//! - [`formats`]: the files users bring (C3D takes, TextGrid and HTK alignments) and the
//!   in-memory [`formats::Take`];
//! - [`performer`]: a synthetic, nonlinear face that speaks and emotes, captured like a studio
//!   actress, with ground truth;
//! - [`inspect`]: what `expressd inspect` prints.
#![deny(missing_docs)]

pub mod error;
pub mod formats;
pub mod geometry;
pub mod inspect;
pub mod performer;
pub mod shapes;

pub use error::{Error, ParseError, Result};

/// Hook for file kinds that later stages add to `inspect` (model and rig files).
fn extra_inspectors(_path: &std::path::Path, _bytes: &[u8]) -> Result<Option<inspect::Report>> {
    Ok(None)
}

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
mod interned;
pub mod live;
pub mod model;
pub mod performer;
pub mod plot;
pub mod rig;
pub mod shapes;
pub mod stabilise;
pub mod synthesis;

pub use error::{Error, ParseError, Result};

//! The synthesis stage (the paper's sections 5 and 6): new, moving expression grown in the
//! eigen-space by patch-based sampling, scaled by intensity over time, added to neutral speech.
//!
//! - [`patch`]: the streaming patch sampler (SPEC section 1's rule, exactly);
//! - [`engine`]: samplers per emotion plus reconstruction to marker displacement, allocation-free
//!   per frame (the daemon runs the same engine);
//! - [`intensity`]: constants and monotone-cubic curves (SPEC section 6);
//! - [`offline`]: `expressd synth` on a recorded neutral take.

pub mod engine;
pub mod intensity;
pub mod offline;
pub mod patch;

pub use engine::Engine;
pub use intensity::{Curve, Intensity};
pub use offline::{synthesize, SynthOptions, SynthResult};
pub use patch::{PatchParams, PatchSampler};

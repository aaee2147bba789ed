//! File formats users bring and take away: C3D marker takes, phoneme alignments.

pub mod alignment;
pub mod c3d;
pub mod csv;
pub mod htk;
pub mod take;
pub mod textgrid;

pub use alignment::{Alignment, Segment, Tier, TierKind};
pub use take::Take;

use crate::error::{Error, Result};
use std::path::Path;

/// Reads a C3D file from disk into a take (mm), with its description.
pub fn read_c3d_file(path: &Path) -> Result<c3d::C3d> {
    let bytes = std::fs::read(path).map_err(|e| Error::read(path, e))?;
    c3d::read(&bytes).map_err(|e| e.in_file(path))
}

/// Writes a take as C3D.
pub fn write_c3d_file(path: &Path, take: &Take) -> Result<()> {
    std::fs::write(path, c3d::write(take)).map_err(|e| Error::write(path, e))
}

/// Reads a TextGrid or HTK label file.
pub fn read_alignment_file(path: &Path) -> Result<Alignment> {
    let bytes = std::fs::read(path).map_err(|e| Error::read(path, e))?;
    alignment::parse(&bytes)
        .map(|(_, a)| a)
        .map_err(|e| e.in_file(path))
}

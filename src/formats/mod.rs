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
    parse_alignment(&bytes)
        .map(|(_, a)| a)
        .map_err(|e| e.in_file(path))
}

/// Reads any supported alignment file: a TextGrid or an HTK label file. An MLF yields its first
/// entry; use [`htk::parse_mlf`] for all of them.
pub fn parse_alignment(
    bytes: &[u8],
) -> std::result::Result<(alignment::AlignmentFormat, Alignment), crate::error::ParseError> {
    let text = alignment::decode_text(bytes)?;
    let head = text.trim_start();
    if head.starts_with("File type") {
        textgrid::parse_str(&text)
    } else if head.starts_with("#!MLF!#") {
        let mut all = htk::parse_mlf_str(&text)?;
        if all.is_empty() {
            return Err(crate::error::ParseError::new(
                "",
                "master label file holds no label entries",
            ));
        }
        Ok((alignment::AlignmentFormat::HtkMlf, all.swap_remove(0).1))
    } else if let Some(body) = alignment::xlabel_body(&text) {
        Ok((
            alignment::AlignmentFormat::Xlabel,
            alignment::parse_xlabel(&text, body)?,
        ))
    } else if head.lines().next().is_some_and(|l| l.contains(',')) {
        Err(crate::error::ParseError::new(
            "line 1",
            "comma-separated values (a CSV file, such as an intensity curve), not an alignment",
        ))
    } else {
        Ok((
            alignment::AlignmentFormat::HtkLab,
            htk::parse_lab_str(&text)?,
        ))
    }
}

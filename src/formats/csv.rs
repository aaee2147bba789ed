//! Per-frame CSV tables: `frame,time_s,<columns>`, frames numbered as in the C3D they belong to.

use crate::error::{Error, Result};
use std::fmt::Write as _;
use std::path::Path;

/// Writes `rows` rows; `values(f, row)` appends frame `f`'s values.
pub fn write_frames(
    path: &Path,
    columns: &[String],
    rows: usize,
    rate_hz: f64,
    first_frame: u32,
    mut values: impl FnMut(usize, &mut Vec<f64>),
) -> Result<()> {
    let mut s = String::with_capacity(rows * (columns.len() * 8 + 16));
    s.push_str("frame,time_s");
    for c in columns {
        s.push(',');
        s.push_str(c);
    }
    s.push('\n');
    let mut row = Vec::with_capacity(columns.len());
    for f in 0..rows {
        row.clear();
        values(f, &mut row);
        let _ = write!(
            s,
            "{},{:.6}",
            f as u64 + first_frame as u64,
            f as f64 / rate_hz
        );
        for v in &row {
            let _ = write!(s, ",{v:.4}");
        }
        s.push('\n');
    }
    std::fs::write(path, s).map_err(|e| Error::write(path, e))
}

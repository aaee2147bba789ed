//! `expressd solve`.

use super::{naming, solve_file, write_weights, Report};
use std::path::PathBuf;

#[derive(clap::Args)]
pub struct Args {
    /// Rig file.
    #[arg(long)]
    pub rig: PathBuf,
    /// The take (C3D).
    pub take: PathBuf,
    /// Weights CSV to write.
    #[arg(short, long)]
    pub output: PathBuf,
    /// Naming of the columns: arkit, unreal or raw.
    #[arg(long, default_value = "arkit")]
    pub naming: String,
    /// Rename table: lines `shape,name`.
    #[arg(long)]
    pub rename: Option<PathBuf>,
}

pub fn run(a: Args) -> expressd::Result<Report> {
    let Args {
        rig,
        take,
        output,
        naming: preset,
        rename,
    } = a;
    let mut report = Report::default();
    let t = expressd::formats::read_c3d_file(&take)?.take;
    let (r, w, held) = solve_file(&rig, &take, &t)?;
    let names = naming(&preset, rename.as_ref(), &r.shapes)?;
    write_weights(&output, &names, &w, t.rate_hz, t.first_frame)?;
    if held > 0 {
        report.err.push(format!(
            "warning: {held} frames had too few stable markers; weights held from the frame before"
        ));
    }
    report.out.push(format!(
        "wrote {} ({} frames x {} shapes)",
        output.display(),
        w.len(),
        names.len()
    ));
    Ok(report)
}

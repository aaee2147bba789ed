//! `expressd rig`: `rig fit`.

use super::Report;
use std::path::PathBuf;

#[derive(clap::Subcommand)]
pub enum RigCmd {
    /// Learn a rig from takes recorded with known weights.
    Fit(FitArgs),
}

#[derive(clap::Args)]
pub struct FitArgs {
    /// Pairs TAKE.c3d:WEIGHTS.csv.
    #[arg(required = true)]
    pub pairs: Vec<String>,
    /// Rig file to write.
    #[arg(short, long)]
    pub output: PathBuf,
    /// Markers rigid with the skull: labels, comma lists or globs (default: labels naming
    /// temples, ears, nose bridge, upper forehead, else the markers that stay most rigid).
    #[arg(long, num_args = 1..)]
    pub stable: Option<Vec<String>>,
}

pub fn run(cmd: RigCmd) -> expressd::Result<Report> {
    let RigCmd::Fit(FitArgs {
        pairs,
        output,
        stable,
    }) = cmd;
    let mut report = Report::default();
    use expressd::rig::fit::{fit_rig, read_weights_csv, TrainingTake};
    let mut takes = Vec::new();
    for p in &pairs {
        let (c3d, csv) = p.rsplit_once(':').ok_or_else(|| {
            expressd::Error::Usage(format!("{p:?}: give each take as TAKE.c3d:WEIGHTS.csv"))
        })?;
        let (c3d, csv) = (PathBuf::from(c3d), PathBuf::from(csv));
        let take = expressd::formats::read_c3d_file(&c3d)?.take;
        let text = std::fs::read_to_string(&csv).map_err(|e| expressd::Error::read(&csv, e))?;
        let (shapes, weights) = read_weights_csv(&text).map_err(|e| e.in_file(&csv))?;
        if weights.len() != take.frames() {
            return Err(expressd::Error::input(
                &csv,
                "",
                format!(
                    "{} rows, but {} has {} frames",
                    weights.len(),
                    c3d.display(),
                    take.frames()
                ),
            ));
        }
        takes.push(TrainingTake {
            take,
            shapes,
            weights,
        });
    }
    let rep = fit_rig(&takes, stable.as_deref())?;
    for n in &rep.notes {
        report.err.push(format!("note: {n}"));
    }
    rep.rig.save(&output)?;
    report.out.push(format!(
        "fitted {} shapes over {} markers from {} frames: residual {:.3} mm rms (worst marker {} at {:.3} mm)",
        rep.rig.shapes.len(),
        rep.rig.markers.len(),
        rep.frames,
        rep.rms_mm,
        rep.worst_marker.0,
        rep.worst_marker.1
    ));
    report.out.push(format!("wrote {}", output.display()));
    Ok(report)
}

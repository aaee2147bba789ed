//! `expressd inspect`.

use super::Report;
use std::path::PathBuf;

#[derive(clap::Args)]
pub struct Args {
    /// The file.
    pub file: PathBuf,
    /// Print one JSON object instead of text.
    #[arg(long)]
    pub json: bool,
}

pub fn run(a: Args) -> expressd::Result<Report> {
    let Args { file, json } = a;
    let mut report = Report::default();
    let r = expressd::inspect::inspect(&file)?;
    for w in &r.warnings {
        report.err.push(format!("warning: {}: {w}", file.display()));
    }
    if json {
        report.out.push(
            serde_json::to_string_pretty(&r.json)
                .map_err(|e| expressd::Error::Other(e.to_string()))?,
        );
    } else {
        report.out.push(format!("{}: {}", file.display(), r.text));
    }
    Ok(report)
}

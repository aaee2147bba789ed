//! `expressd plot`.

use super::Report;
use std::path::PathBuf;

#[derive(clap::Args)]
pub struct Args {
    /// Model file.
    pub model: PathBuf,
    /// SVG file to write.
    #[arg(short, long)]
    pub output: PathBuf,
}

pub fn run(a: Args) -> expressd::Result<Report> {
    let Args { model, output } = a;
    let mut report = Report::default();
    let m = expressd::model::Model::load(&model)?;
    expressd::plot::plot_model(&m, &output)?;
    report.out.push(format!("wrote {}", output.display()));
    Ok(report)
}

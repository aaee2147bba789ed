//! `expressd corpus`.

use super::Report;
use std::path::PathBuf;

#[derive(clap::Args)]
pub struct Args {
    /// Output folder.
    #[arg(short, long)]
    pub output: PathBuf,
    /// Number of utterances (each spoken in every emotion; about 2 minutes per emotion at 40).
    #[arg(long, default_value_t = 40)]
    pub utterances: usize,
    /// Seed (the same seed writes the same corpus).
    #[arg(long, default_value_t = 1)]
    pub seed: u64,
    /// Write into a folder that already holds files (a corpus there is overwritten).
    #[arg(long)]
    pub force: bool,
}

pub fn run(a: Args) -> expressd::Result<Report> {
    let Args {
        output,
        utterances,
        seed,
        force,
    } = a;
    let mut report = Report::default();
    if utterances == 0 {
        return Err(expressd::Error::Usage(
            "--utterances must be at least 1".into(),
        ));
    }
    let occupied = std::fs::read_dir(&output).is_ok_and(|mut d| d.next().is_some());
    if occupied && !force {
        return Err(expressd::Error::Usage(format!(
            "{} already holds files: choose an empty or new folder, or --force to write over it",
            output.display()
        )));
    }
    let t = std::time::Instant::now();
    let s = expressd::performer::write_corpus(&output, utterances, seed, true)?;
    let per: Vec<String> = s
        .seconds
        .iter()
        .map(|(e, secs)| format!("{e} {secs:.1} s"))
        .collect();
    report.out.push(format!(
        "wrote {} takes ({} frames at 120 Hz) to {}: {} (in {:.1} s)",
        s.takes,
        s.frames,
        output.display(),
        per.join(", "),
        t.elapsed().as_secs_f64()
    ));
    Ok(report)
}

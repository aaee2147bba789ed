//! `expressd analyze`.

use super::Report;
use std::path::PathBuf;

#[derive(clap::Args)]
pub struct Args {
    /// Corpus folder: neutral/ plus one folder per emotion.
    pub corpus: PathBuf,
    /// Model file to write.
    #[arg(short, long)]
    pub output: PathBuf,
    /// Eigen-space dimensions.
    #[arg(long, default_value_t = 3)]
    pub dims: usize,
    /// TextGrid tier with the phones.
    #[arg(long, default_value = "phones")]
    pub tier: String,
    /// Markers to leave out (default: the eyelid markers, labels containing "LID").
    #[arg(long, num_args = 1..)]
    pub ignore: Option<Vec<String>>,
    /// Markers rigid with the skull, for head stabilisation: labels, comma lists or globs
    /// ('FH_U*'). Default: the corpus rig's, or labels naming temples, ears, nose bridge,
    /// upper forehead, else the markers that stay most rigid with each other.
    #[arg(long, num_args = 1..)]
    pub stable: Option<Vec<String>>,
    /// Leave out damaged takes (truncated files, alignments past their frames) with a
    /// warning, instead of refusing the corpus.
    #[arg(long)]
    pub skip_bad: bool,
    /// markers (3-D marker displacement), or weights: every take solved to blend-shape weights
    /// with the rig first, so the expression transfers to any face whose rig has the shapes.
    #[arg(long, default_value = "markers")]
    pub space: String,
    /// The rig that solves the takes in weight space (default: the corpus's rig.json).
    #[arg(long)]
    pub rig: Option<PathBuf>,
}

pub fn run(a: Args) -> expressd::Result<Report> {
    let Args {
        corpus,
        output,
        dims,
        tier,
        ignore,
        stable,
        skip_bad,
        space,
        rig,
    } = a;
    let mut report = Report::default();
    if dims == 0 {
        return Err(expressd::Error::Usage("--dims must be at least 1".into()));
    }
    let weights = match space.as_str() {
        "markers" if rig.is_some() => {
            return Err(expressd::Error::Usage(
                "--rig solves the takes for --space weights; marker space needs none".into(),
            ))
        }
        "markers" => None,
        "weights" => Some(rig),
        other => {
            return Err(expressd::Error::Usage(format!(
                "--space {other:?}: use markers or weights"
            )))
        }
    };
    let opts = expressd::analysis::Options {
        weights,
        dims,
        tier,
        ignore,
        stable,
        skip_bad,
        progress: true,
        ..Default::default()
    };
    let t = std::time::Instant::now();
    let a = expressd::analysis::analyze(&corpus, &opts)?;
    a.model.save(&output)?;
    let s = &a.summary;
    for w in &s.warnings {
        report.err.push(format!("warning: {w}"));
    }
    let takes: Vec<String> = s.takes.iter().map(|(e, n)| format!("{e} {n}")).collect();
    let frames: Vec<String> = s.frames.iter().map(|(e, n)| format!("{e} {n}")).collect();
    report.out.push(format!("takes: {}", takes.join(", ")));
    report
        .out
        .push(format!("PIEMS frames per emotion: {}", frames.join(", ")));
    let (over, unit) = if a.model.is_weights() {
        (
            format!("{} shapes (weight space)", a.model.shapes.len()),
            "",
        )
    } else {
        (format!("{} markers", a.model.markers.len()), " mm^2")
    };
    report.out.push(format!(
        "PIEES: {} dims over {over} explain {:.1}% of the PIEMS variance (eigenvalues {}{unit})",
        a.model.dims,
        100.0 * a.model.variance_explained,
        a.model
            .eigenvalues
            .iter()
            .map(|v| format!("{v:.3}"))
            .collect::<Vec<_>>()
            .join(", ")
    ));
    report.out.push(format!(
        "EM-PCA: {} iterations{}; {} spikes removed, {} samples filled; {:.1} s (load {:.1}, warp {:.1}, EM-PCA {:.1})",
        s.iterations,
        if s.converged { "" } else { " (not converged)" },
        s.spikes,
        s.filled,
        t.elapsed().as_secs_f64(),
        s.seconds.0,
        s.seconds.1,
        s.seconds.2
    ));
    report.out.push(format!("wrote {}", output.display()));
    Ok(report)
}

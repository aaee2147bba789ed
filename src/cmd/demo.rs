//! `expressd demo`.

use super::Report;

#[derive(clap::Args)]
pub struct Args {
    /// How long to run, seconds (default: until Ctrl-C).
    #[arg(long)]
    pub seconds: Option<f64>,
    /// Emotion to add.
    #[arg(long, default_value = "happy")]
    pub expression: String,
    /// OSC destination.
    #[arg(long, default_value = "127.0.0.1:39539")]
    pub osc: String,
    /// The monitor page's address ("" = off).
    #[arg(long, default_value = "127.0.0.1:39580")]
    pub monitor: String,
}

pub fn run(a: Args) -> expressd::Result<Report> {
    let Args {
        seconds,
        expression,
        osc,
        monitor,
    } = a;
    // Ctrl-C or SIGTERM ends it, with its closing line.
    let s = expressd::live::demo::run(seconds, &expression, &osc, &monitor, super::terminated())?;
    Ok(Report {
        err: vec![format!(
            "expressd demo: {} marker frames in, {} OSC frames out, {} dropped, {} malformed{}",
            s.frames_in, s.frames_out, s.ring_drops, s.bad, s.bad_causes
        )],
        ..Default::default()
    })
}

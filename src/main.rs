//! The `expressd` command line: parse arguments, call the library, map errors to exit codes.

use clap::{Parser, Subcommand};
use std::path::PathBuf;
use std::process::ExitCode;

#[derive(Parser)]
#[command(
    name = "expressd",
    version,
    about = "Dynamic expression synthesis for speech animation"
)]
struct Cli {
    #[command(subcommand)]
    cmd: Cmd,
}

#[derive(Subcommand)]
enum Cmd {
    /// Describe a C3D, TextGrid or HTK label file.
    Inspect {
        /// The file.
        file: PathBuf,
        /// Print one JSON object instead of text.
        #[arg(long)]
        json: bool,
    },
    /// Write a corpus from the synthetic performer: neutral, happy, angry and sad takes with ground truth.
    Corpus {
        /// Output folder.
        #[arg(short, long)]
        output: PathBuf,
        /// Number of utterances (each spoken in every emotion).
        #[arg(long, default_value_t = 20)]
        utterances: usize,
        /// Seed (the same seed writes the same corpus).
        #[arg(long, default_value_t = 1)]
        seed: u64,
    },
    /// The main job on built-in defaults.
    Demo {
        /// How long to run, seconds.
        #[arg(long)]
        seconds: Option<f64>,
        /// Emotion to add.
        #[arg(long, default_value = "happy")]
        expression: String,
        /// OSC destination.
        #[arg(long, default_value = "127.0.0.1:39539")]
        osc: String,
    },
}

fn run(cli: Cli) -> expressd::Result<()> {
    match cli.cmd {
        Cmd::Inspect { file, json } => {
            let r = expressd::inspect::inspect(&file)?;
            for w in &r.warnings {
                eprintln!("warning: {}: {w}", file.display());
            }
            if json {
                println!("{}", serde_json::to_string_pretty(&r.json).map_err(|e| expressd::Error::Other(e.to_string()))?);
            } else {
                println!("{}: {}", file.display(), r.text);
            }
            Ok(())
        }
        Cmd::Corpus { output, utterances, seed } => {
            if utterances == 0 {
                return Err(expressd::Error::Usage("--utterances must be at least 1".into()));
            }
            let t = std::time::Instant::now();
            let s = expressd::performer::write_corpus(&output, utterances, seed, true)?;
            let per: Vec<String> = s.seconds.iter().map(|(e, secs)| format!("{e} {secs:.1} s")).collect();
            println!(
                "wrote {} takes ({} frames at 120 Hz) to {}: {} (in {:.1} s)",
                s.takes,
                s.frames,
                output.display(),
                per.join(", "),
                t.elapsed().as_secs_f64()
            );
            Ok(())
        }
        Cmd::Demo { .. } => Err(expressd::Error::Other(
            "the live demo is not built yet: this version reads and writes C3D, TextGrid and HTK files \
             (`expressd inspect`)"
                .to_string(),
        )),
    }
}

fn main() -> ExitCode {
    let cli = Cli::parse();
    match run(cli) {
        Ok(()) => ExitCode::SUCCESS,
        Err(e) => {
            eprintln!("expressd: {e}");
            ExitCode::from(e.exit_code() as u8)
        }
    }
}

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
        /// Number of utterances (each spoken in every emotion; about 2 minutes per emotion at 40).
        #[arg(long, default_value_t = 40)]
        utterances: usize,
        /// Seed (the same seed writes the same corpus).
        #[arg(long, default_value_t = 1)]
        seed: u64,
    },
    /// Build the phoneme-independent expression eigen-space (PIEES) from a corpus.
    Analyze {
        /// Corpus folder: neutral/ plus one folder per emotion.
        corpus: PathBuf,
        /// Model file to write.
        #[arg(short, long)]
        output: PathBuf,
        /// Eigen-space dimensions.
        #[arg(long, default_value_t = 3)]
        dims: usize,
        /// TextGrid tier with the phones.
        #[arg(long, default_value = "phones")]
        tier: String,
        /// Markers to leave out (default: the eyelid markers, labels containing "LID").
        #[arg(long, num_args = 1..)]
        ignore: Option<Vec<String>>,
        /// Markers rigid with the skull, for head stabilisation (default: the corpus rig's, or
        /// labels naming temples, ears, nose bridge, upper forehead).
        #[arg(long, num_args = 1..)]
        stable: Option<Vec<String>>,
    },
    /// Draw each emotion's trajectories in the eigen-space (SVG).
    Plot {
        /// Model file.
        model: PathBuf,
        /// SVG file to write.
        #[arg(short, long)]
        output: PathBuf,
    },
    /// Add synthesized expression to a neutral take.
    Synth {
        /// Model file (from `expressd analyze`).
        #[arg(long)]
        model: PathBuf,
        /// Neutral take (C3D).
        #[arg(long)]
        neutral: PathBuf,
        /// Emotion to add (also the emotion of a curve file's `intensity` column).
        #[arg(long)]
        expression: String,
        /// Intensity: a number 0..1, or a curve file (CSV, `time_s,intensity` or one column per emotion).
        #[arg(long, default_value = "1")]
        intensity: String,
        /// Seed of the samplers.
        #[arg(long, default_value_t = 1)]
        seed: u64,
        /// Output rate, Hz (default: the take's; lower rates are low-passed, then decimated).
        #[arg(long)]
        rate: Option<f64>,
        /// Output C3D.
        #[arg(short, long)]
        output: PathBuf,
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
        Cmd::Analyze { corpus, output, dims, tier, ignore, stable } => {
            if dims == 0 {
                return Err(expressd::Error::Usage("--dims must be at least 1".into()));
            }
            let opts = expressd::analysis::Options { dims, tier, ignore, stable, progress: true, ..Default::default() };
            let t = std::time::Instant::now();
            let a = expressd::analysis::analyze(&corpus, &opts)?;
            a.model.save(&output)?;
            let s = &a.summary;
            for w in &s.warnings {
                eprintln!("warning: {w}");
            }
            let takes: Vec<String> = s.takes.iter().map(|(e, n)| format!("{e} {n}")).collect();
            let frames: Vec<String> = s.frames.iter().map(|(e, n)| format!("{e} {n}")).collect();
            println!("takes: {}", takes.join(", "));
            println!("PIEMS frames per emotion: {}", frames.join(", "));
            println!(
                "PIEES: {} dims over {} markers explain {:.1}% of the PIEMS variance (eigenvalues {} mm^2)",
                a.model.dims,
                a.model.markers.len(),
                100.0 * a.model.variance_explained,
                a.model.eigenvalues.iter().map(|v| format!("{v:.3}")).collect::<Vec<_>>().join(", ")
            );
            println!(
                "EM-PCA: {} iterations{}; {} spikes removed, {} samples filled; {:.1} s (load {:.1}, warp {:.1}, EM-PCA {:.1})",
                s.iterations,
                if s.converged { "" } else { " (not converged)" },
                s.spikes,
                s.filled,
                t.elapsed().as_secs_f64(),
                s.seconds.0,
                s.seconds.1,
                s.seconds.2
            );
            println!("wrote {}", output.display());
            Ok(())
        }
        Cmd::Plot { model, output } => {
            let m = expressd::model::Model::load(&model)?;
            expressd::plot::plot_model(&m, &output)?;
            println!("wrote {}", output.display());
            Ok(())
        }
        Cmd::Synth { model, neutral, expression, intensity, seed, rate, output } => {
            use expressd::synthesis::{synthesize, Intensity, SynthOptions};
            let m = expressd::model::Model::load(&model)?;
            let take = expressd::formats::read_c3d_file(&neutral)?.take;
            if let Err(missing) = expressd::synthesis::offline::marker_map(&m, &take.labels) {
                return Err(expressd::Error::input(
                    &neutral,
                    "POINT:LABELS",
                    format!("lacks {} of the model's markers: {missing:?}", missing.len()),
                ));
            }
            let curve = match intensity.trim().parse::<f64>() {
                Ok(v) if (0.0..=1.0).contains(&v) => Intensity::constant(&expression, v),
                Ok(v) => return Err(expressd::Error::Usage(format!("--intensity {v} is outside 0..1"))),
                Err(_) => {
                    let p = PathBuf::from(&intensity);
                    let text = std::fs::read_to_string(&p).map_err(|e| expressd::Error::read(&p, e))?;
                    Intensity::parse_csv(&text, &expression).map_err(|e| e.in_file(&p))?
                }
            };
            for (e, _) in &curve.curves {
                if !m.emotions.contains_key(e) {
                    return Err(expressd::Error::Usage(format!(
                        "{} has no emotion {e:?} (it has {:?})",
                        model.display(),
                        m.emotions.keys().collect::<Vec<_>>()
                    )));
                }
            }
            let r = synthesize(&m, &take, &curve, &SynthOptions { seed, rate_hz: rate, ..Default::default() })?;
            expressd::formats::write_c3d_file(&output, &r.take)?;
            for (e, s) in &r.stats {
                println!(
                    "{e}: {} frames, {} patches, no qualified candidate for {} ({:.1}%)",
                    s.frames,
                    s.patches,
                    s.stuck,
                    100.0 * s.stuck as f64 / s.patches.max(1) as f64
                );
            }
            if r.unfitted > 0 {
                eprintln!("warning: {} frames had too few stable markers to place the expression; left neutral", r.unfitted);
            }
            println!("wrote {} ({} frames at {} Hz)", output.display(), r.take.frames(), r.take.rate_hz);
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

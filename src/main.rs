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
    /// Describe a file: a C3D take, a TextGrid, HTK or xlabel alignment, a model or a rig.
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
        /// Write into a folder that already holds files (a corpus there is overwritten).
        #[arg(long)]
        force: bool,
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
        /// Markers rigid with the skull, for head stabilisation: labels, comma lists or globs
        /// ('FH_U*'). Default: the corpus rig's, or labels naming temples, ears, nose bridge,
        /// upper forehead, else the markers that stay most rigid with each other.
        #[arg(long, num_args = 1..)]
        stable: Option<Vec<String>>,
        /// Leave out damaged takes (truncated files, alignments past their frames) with a
        /// warning, instead of refusing the corpus.
        #[arg(long)]
        skip_bad: bool,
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
        #[arg(long, default_value = "1", allow_negative_numbers = true)]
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
        /// Rig for `--weights`.
        #[arg(long, requires = "weights")]
        rig: Option<PathBuf>,
        /// Also write the synthesized take's blend-shape weights (CSV).
        #[arg(long, requires = "rig")]
        weights: Option<PathBuf>,
        /// Naming of the weight columns: arkit, unreal or raw.
        #[arg(long, default_value = "arkit")]
        naming: String,
    },
    /// Markers to blend-shape weights for a whole take.
    Solve {
        /// Rig file.
        #[arg(long)]
        rig: PathBuf,
        /// The take (C3D).
        take: PathBuf,
        /// Weights CSV to write.
        #[arg(short, long)]
        output: PathBuf,
        /// Naming of the columns: arkit, unreal or raw.
        #[arg(long, default_value = "arkit")]
        naming: String,
        /// Rename table: lines `shape,name`.
        #[arg(long)]
        rename: Option<PathBuf>,
    },
    /// Rigs: learn one from takes recorded with known blend-shape weights (`rig fit`).
    Rig {
        #[command(subcommand)]
        cmd: RigCmd,
    },
    /// The live daemon: marker frames in, expression added, blend-shape weights out over OSC.
    Serve {
        /// Configuration file (see config/expressd.toml); defaults when absent.
        #[arg(long)]
        config: Option<PathBuf>,
        /// Validate the configuration and the files it names, then exit.
        #[arg(long)]
        check: bool,
    },
    /// Send a recorded take live at its own rate: as an MKF1 or NatNet stream, or served as a
    /// Vicon DataStream server.
    Replay {
        /// The take (C3D).
        take: PathBuf,
        /// Destination HOST:PORT (with --format vicon, the address the server listens on).
        #[arg(long)]
        to: String,
        /// Playback speed.
        #[arg(long, default_value_t = 1.0)]
        speed: f64,
        /// Start again at the end.
        #[arg(long = "loop")]
        looping: bool,
        /// Stream id.
        #[arg(long, default_value_t = 0)]
        stream_id: u32,
        /// Fraction of frames not sent (for tests).
        #[arg(long, default_value_t = 0.0)]
        loss: f64,
        /// Random extra delay per frame, up to this many ms (for tests).
        #[arg(long, default_value_t = 0.0)]
        jitter_ms: f64,
        /// Wire format: mkf1, natnet (NatNet 3.0 FrameOfData, labeled markers) or vicon (serve
        /// the take as a Vicon DataStream server on --to).
        #[arg(long, default_value = "mkf1")]
        format: String,
        /// Subject name, with --format vicon.
        #[arg(long, default_value = "Face")]
        subject: String,
    },
    /// Record a live MKF1 or NatNet stream to C3D, crash-safe (a kill -9 loses at most the last
    /// second).
    Record {
        /// UDP address to listen on.
        #[arg(long)]
        listen: String,
        /// C3D file to write.
        #[arg(short, long)]
        output: PathBuf,
        /// The stream's frame rate, Hz.
        #[arg(long, default_value_t = 120.0)]
        rate: f64,
        /// Input: mkf1, or natnet (labeled markers, named M<model>_<marker>).
        #[arg(long, default_value = "mkf1")]
        format: String,
        /// NatNet version of the stream.
        #[arg(long, default_value = "3.0")]
        natnet_version: String,
    },
    /// The main job on built-in defaults: replay built-in neutral speech into the daemon, add an
    /// expression at a moving intensity, send VMC OSC.
    Demo {
        /// How long to run, seconds (default: until Ctrl-C).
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

#[derive(Subcommand)]
enum RigCmd {
    /// Learn a rig from takes recorded with known weights.
    Fit {
        /// Pairs TAKE.c3d:WEIGHTS.csv.
        #[arg(required = true)]
        pairs: Vec<String>,
        /// Rig file to write.
        #[arg(short, long)]
        output: PathBuf,
        /// Markers rigid with the skull: labels, comma lists or globs (default: labels naming
        /// temples, ears, nose bridge, upper forehead, else the markers that stay most rigid).
        #[arg(long, num_args = 1..)]
        stable: Option<Vec<String>>,
    },
}

fn naming(
    preset: &str,
    rename: Option<&PathBuf>,
    shapes: &[String],
) -> expressd::Result<Vec<String>> {
    use expressd::rig::naming;
    let p: naming::Preset = preset.parse().map_err(expressd::Error::Usage)?;
    let renames = match rename {
        Some(path) => {
            let text = std::fs::read_to_string(path).map_err(|e| expressd::Error::read(path, e))?;
            naming::parse_renames(&text, shapes).map_err(|e| e.in_file(path))?
        }
        None => Default::default(),
    };
    Ok(naming::output_names(shapes, p, &renames))
}

fn write_weights(
    path: &std::path::Path,
    names: &[String],
    weights: &[Vec<f64>],
    rate: f64,
    first: u32,
) -> expressd::Result<()> {
    expressd::formats::csv::write_frames(path, names, weights.len(), rate, first, |f, row| {
        row.extend_from_slice(&weights[f])
    })
}

fn solve_file(
    rig_path: &std::path::Path,
    take_path: &std::path::Path,
    take: &expressd::formats::Take,
) -> expressd::Result<(expressd::rig::Rig, Vec<Vec<f64>>, usize)> {
    let rig = expressd::rig::Rig::load(rig_path)?;
    let (w, held) =
        expressd::rig::solve::solve_take(&rig, take, Default::default()).map_err(|missing| {
            expressd::Error::input(
                take_path,
                "POINT:LABELS",
                format!("lacks {} of the rig's markers: {missing:?}", missing.len()),
            )
        })?;
    Ok((rig, w, held))
}

fn run(cli: Cli) -> expressd::Result<()> {
    match cli.cmd {
        Cmd::Inspect { file, json } => {
            let r = expressd::inspect::inspect(&file)?;
            for w in &r.warnings {
                eprintln!("warning: {}: {w}", file.display());
            }
            if json {
                println!(
                    "{}",
                    serde_json::to_string_pretty(&r.json)
                        .map_err(|e| expressd::Error::Other(e.to_string()))?
                );
            } else {
                println!("{}: {}", file.display(), r.text);
            }
            Ok(())
        }
        Cmd::Corpus {
            output,
            utterances,
            seed,
            force,
        } => {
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
        Cmd::Analyze {
            corpus,
            output,
            dims,
            tier,
            ignore,
            stable,
            skip_bad,
        } => {
            if dims == 0 {
                return Err(expressd::Error::Usage("--dims must be at least 1".into()));
            }
            let opts = expressd::analysis::Options {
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
        Cmd::Synth {
            model,
            neutral,
            expression,
            intensity,
            seed,
            rate,
            output,
            rig,
            weights,
            naming: preset,
        } => {
            use expressd::synthesis::{synthesize, Intensity, SynthOptions};
            let m = expressd::model::Model::load(&model)?;
            let take = expressd::formats::read_c3d_file(&neutral)?.take;
            if let Err(missing) = expressd::synthesis::offline::marker_map(&m, &take.labels) {
                return Err(expressd::Error::input(
                    &neutral,
                    "POINT:LABELS",
                    format!(
                        "lacks {} of the model's markers: {missing:?}",
                        missing.len()
                    ),
                ));
            }
            let curve = match intensity.trim().parse::<f64>() {
                Ok(v) if (0.0..=1.0).contains(&v) => Intensity::constant(&expression, v),
                Ok(v) => {
                    return Err(expressd::Error::Usage(format!(
                        "--intensity {v} is outside 0..1"
                    )))
                }
                Err(_) => {
                    let p = PathBuf::from(&intensity);
                    let text =
                        std::fs::read_to_string(&p).map_err(|e| expressd::Error::read(&p, e))?;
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
            let r = synthesize(
                &m,
                &take,
                &curve,
                &SynthOptions {
                    seed,
                    rate_hz: rate,
                    ..Default::default()
                },
            )?;
            expressd::formats::write_c3d_file(&output, &r.take)?;
            for (e, s) in &r.stats {
                let stuck = if s.stuck == 0 {
                    "every patch had candidates that joined within the tolerance".to_string()
                } else {
                    format!(
                        "{} of them ({:.1}%) had no candidate that joined within the tolerance and took the nearest one (a larger corpus gives more to choose from)",
                        s.stuck,
                        100.0 * s.stuck as f64 / s.patches.max(1) as f64
                    )
                };
                println!(
                    "{e}: expression grown over the take's {:.2} s in {} patches; {stuck}",
                    (s.frames.max(1) - 1) as f64 / m.rate_hz,
                    s.patches,
                );
            }
            if r.unfitted > 0 {
                eprintln!("warning: {} frames had too few stable markers to place the expression; left neutral", r.unfitted);
            }
            println!(
                "wrote {} ({} frames at {} Hz)",
                output.display(),
                r.take.frames(),
                r.take.rate_hz
            );
            if let (Some(rig_path), Some(wpath)) = (rig, weights) {
                let (rig, w, held) = solve_file(&rig_path, &output, &r.take)?;
                let names = naming(&preset, None, &rig.shapes)?;
                write_weights(&wpath, &names, &w, r.take.rate_hz, r.take.first_frame)?;
                if held > 0 {
                    eprintln!("warning: {held} frames had too few stable markers; weights held from the frame before");
                }
                println!("wrote {} ({} shapes)", wpath.display(), names.len());
            }
            Ok(())
        }
        Cmd::Solve {
            rig,
            take,
            output,
            naming: preset,
            rename,
        } => {
            let t = expressd::formats::read_c3d_file(&take)?.take;
            let (r, w, held) = solve_file(&rig, &take, &t)?;
            let names = naming(&preset, rename.as_ref(), &r.shapes)?;
            write_weights(&output, &names, &w, t.rate_hz, t.first_frame)?;
            if held > 0 {
                eprintln!("warning: {held} frames had too few stable markers; weights held from the frame before");
            }
            println!(
                "wrote {} ({} frames x {} shapes)",
                output.display(),
                w.len(),
                names.len()
            );
            Ok(())
        }
        Cmd::Rig {
            cmd:
                RigCmd::Fit {
                    pairs,
                    output,
                    stable,
                },
        } => {
            use expressd::rig::fit::{fit_rig, read_weights_csv, TrainingTake};
            let mut takes = Vec::new();
            for p in &pairs {
                let (c3d, csv) = p.rsplit_once(':').ok_or_else(|| {
                    expressd::Error::Usage(format!("{p:?}: give each take as TAKE.c3d:WEIGHTS.csv"))
                })?;
                let (c3d, csv) = (PathBuf::from(c3d), PathBuf::from(csv));
                let take = expressd::formats::read_c3d_file(&c3d)?.take;
                let text =
                    std::fs::read_to_string(&csv).map_err(|e| expressd::Error::read(&csv, e))?;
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
                eprintln!("note: {n}");
            }
            rep.rig.save(&output)?;
            println!(
                "fitted {} shapes over {} markers from {} frames: residual {:.3} mm rms (worst marker {} at {:.3} mm)",
                rep.rig.shapes.len(),
                rep.rig.markers.len(),
                rep.frames,
                rep.rms_mm,
                rep.worst_marker.0,
                rep.worst_marker.1
            );
            println!("wrote {}", output.display());
            Ok(())
        }
        Cmd::Record {
            listen,
            output,
            rate,
            format,
            natnet_version,
        } => {
            let fmt = match format.as_str() {
                "mkf1" => expressd::live::record::RecordFormat::Mkf1,
                "natnet" => expressd::live::record::RecordFormat::NatNet(
                    expressd::live::config::parse_version(&natnet_version).ok_or_else(|| {
                        expressd::Error::Usage(format!("--natnet-version {natnet_version:?}"))
                    })?,
                ),
                other => {
                    return Err(expressd::Error::Usage(format!(
                        "--format {other:?}: use mkf1 or natnet"
                    )))
                }
            };
            if !(rate > 0.0 && rate.is_finite()) {
                return Err(expressd::Error::Usage(format!(
                    "--rate {rate} must be positive"
                )));
            }
            let sock = std::net::UdpSocket::bind(&listen)
                .map_err(|e| expressd::Error::Usage(format!("--listen {listen}: {e}")))?;
            let stop = std::sync::Arc::new(std::sync::atomic::AtomicBool::new(false));
            let s2 = stop.clone();
            std::thread::spawn(move || {
                if let Ok(rt) = tokio::runtime::Builder::new_current_thread()
                    .enable_all()
                    .build()
                {
                    rt.block_on(async {
                        let mut term = tokio::signal::unix::signal(tokio::signal::unix::SignalKind::terminate()).ok();
                        tokio::select! {
                            _ = tokio::signal::ctrl_c() => {}
                            _ = async { match term.as_mut() { Some(t) => { t.recv().await; } None => std::future::pending::<()>().await } } => {}
                        }
                    });
                }
                s2.store(true, std::sync::atomic::Ordering::Relaxed);
            });
            eprintln!(
                "expressd: recording {listen} to {} (Ctrl-C stops)",
                output.display()
            );
            let s = expressd::live::record::record_as(&sock, &output, rate, fmt, &stop)?;
            println!(
                "wrote {} frames to {} ({} received, {} gap frames left occluded, {} datagrams rejected)",
                s.frames,
                output.display(),
                s.received,
                s.gap_frames,
                s.bad
            );
            Ok(())
        }
        Cmd::Demo {
            seconds,
            expression,
            osc,
        } => expressd::live::demo::run(seconds, &expression, &osc),
        Cmd::Serve { config, check } => {
            use expressd::live::config::Config;
            let cfg = match &config {
                Some(p) => Config::load(p)?,
                None => Config::default(),
            };
            if check {
                expressd::live::daemon::check(&cfg)?;
                println!(
                    "{}: configuration is valid",
                    config
                        .as_ref()
                        .map_or("defaults".to_string(), |p| p.display().to_string())
                );
                return Ok(());
            }
            let rt = tokio::runtime::Builder::new_current_thread()
                .enable_all()
                .build()
                .map_err(|e| expressd::Error::Other(e.to_string()))?;
            let opts = expressd::live::daemon::ServeOptions {
                config_path: config.clone(),
                signals: true,
                status: true,
                ..Default::default()
            };
            let s = rt.block_on(expressd::live::daemon::serve(
                cfg,
                async {
                    let _ = tokio::signal::ctrl_c().await;
                },
                opts,
            ))?;
            let latency = if s.latency_ms.0.is_finite() {
                format!("p50 {:.2} p99 {:.2} ms", s.latency_ms.0, s.latency_ms.1)
            } else {
                "- (no input frame reached the output)".to_string()
            };
            eprintln!(
                "expressd: stopped: {} frames in, {} out, {} dropped, {} malformed, {} late, {}, {} restarts, {} send errors, {} ticks skipped, {} sent over 2 ms late; synth per tick CPU p50 {:.1} p99 {:.1} us (wall p50 {:.1} p99 {:.1} us); latency beyond delay {latency}",
                s.frames_in, s.frames_out, s.ring_drops, s.bad, s.late, s.ignored, s.restarts, s.send_errors, s.skipped_ticks, s.sent_late, s.synth_cpu_us.0, s.synth_cpu_us.1, s.synth_us.0, s.synth_us.1,
            );
            Ok(())
        }
        Cmd::Replay {
            take,
            to,
            speed,
            looping,
            stream_id,
            loss,
            jitter_ms,
            format,
            subject,
        } => {
            let natnet = match format.as_str() {
                "mkf1" => false,
                "natnet" => true,
                "vicon" => {
                    let t = expressd::formats::read_c3d_file(&take)?.take;
                    let listener = std::net::TcpListener::bind(&to)
                        .map_err(|e| expressd::Error::Usage(format!("--to {to}: {e}")))?;
                    let at = listener
                        .local_addr()
                        .map_err(|e| expressd::Error::Other(e.to_string()))?;
                    eprintln!(
                        "expressd: serving {} as Vicon DataStream subject {subject:?} on {at} (waiting for a client)",
                        take.display()
                    );
                    let opts = expressd::live::vicon_server::ServerOptions {
                        subject,
                        looping,
                        speed,
                        ..Default::default()
                    };
                    let stop = std::sync::atomic::AtomicBool::new(false);
                    let n = expressd::live::vicon_server::serve(listener, &t, &opts, &stop)
                        .map_err(|e| {
                            expressd::Error::Other(format!("Vicon server on {at}: {e}"))
                        })?;
                    println!(
                        "sent {n} frames of {} as a Vicon DataStream server on {at}",
                        take.display()
                    );
                    return Ok(());
                }
                other => {
                    return Err(expressd::Error::Usage(format!(
                        "--format {other:?}: use mkf1, natnet or vicon"
                    )))
                }
            };
            let t = expressd::formats::read_c3d_file(&take)?.take;
            let to = std::net::ToSocketAddrs::to_socket_addrs(&to)
                .ok()
                .and_then(|mut a| a.next())
                .ok_or_else(|| expressd::Error::Usage(format!("--to {to:?} is not HOST:PORT")))?;
            let opts = expressd::live::replay::ReplayOptions {
                to,
                speed,
                looping,
                stream_id,
                loss,
                jitter_ms,
                seed: 1,
                natnet,
            };
            let stop = std::sync::atomic::AtomicBool::new(false);
            let n = expressd::live::replay::replay(&t, &opts, &stop)?;
            println!("sent {n} frames of {} to {to}", take.display());
            Ok(())
        }
    }
}

fn main() -> ExitCode {
    let cli = Cli::parse();
    // A command whose output is piped into `head` ends quietly when the pipe closes, as other
    // Unix tools do, instead of panicking on the failed write. The long-running commands keep
    // SIGPIPE ignored: a peer that goes away is an error they report and survive.
    if !matches!(
        cli.cmd,
        Cmd::Serve { .. } | Cmd::Demo { .. } | Cmd::Replay { .. } | Cmd::Record { .. }
    ) {
        // SAFETY: restores the default disposition of one signal before any thread starts.
        unsafe {
            libc::signal(libc::SIGPIPE, libc::SIG_DFL);
        }
    }
    match run(cli) {
        Ok(()) => ExitCode::SUCCESS,
        Err(e) => {
            eprintln!("expressd: {e}");
            ExitCode::from(e.exit_code() as u8)
        }
    }
}

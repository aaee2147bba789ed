//! The `expressd` command line: parse arguments, call the library, map errors to exit codes.

mod cmd;

use clap::{Parser, Subcommand};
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
    Inspect(cmd::inspect::Args),
    /// Write a corpus from the synthetic performer: neutral, happy, angry and sad takes with ground truth.
    Corpus(cmd::corpus::Args),
    /// Build the phoneme-independent expression eigen-space (PIEES) from a corpus.
    Analyze(cmd::analyze::Args),
    /// Draw each emotion's trajectories in the eigen-space (SVG).
    Plot(cmd::plot::Args),
    /// Add synthesized expression to a neutral take.
    Synth(cmd::synth::Args),
    /// Markers to blend-shape weights for a whole take.
    Solve(cmd::solve::Args),
    /// Rigs: a range-of-motion cue sheet (`rig rom`), and learning a rig from a ROM take or from
    /// takes recorded with known blend-shape weights (`rig fit`).
    Rig {
        #[command(subcommand)]
        cmd: cmd::rig::RigCmd,
    },
    /// The live daemon: marker frames in, expression added, blend-shape weights out over OSC.
    Serve(cmd::serve::Args),
    /// Send a recorded take live at its own rate: as an MKF1 or NatNet stream, or served as a
    /// Vicon DataStream server.
    Replay(cmd::replay::Args),
    /// Record a live MKF1 or NatNet stream to C3D, crash-safe (a kill -9 loses at most the last
    /// second).
    Record(cmd::record::Args),
    /// The main job on built-in defaults: replay built-in neutral speech into the daemon, add an
    /// expression at a moving intensity, send VMC OSC.
    Demo(cmd::demo::Args),
}

fn run(cli: Cli) -> expressd::Result<cmd::Report> {
    match cli.cmd {
        Cmd::Inspect(a) => cmd::inspect::run(a),
        Cmd::Corpus(a) => cmd::corpus::run(a),
        Cmd::Analyze(a) => cmd::analyze::run(a),
        Cmd::Plot(a) => cmd::plot::run(a),
        Cmd::Synth(a) => cmd::synth::run(a),
        Cmd::Solve(a) => cmd::solve::run(a),
        Cmd::Rig { cmd } => cmd::rig::run(cmd),
        Cmd::Serve(a) => cmd::serve::run(a),
        Cmd::Replay(a) => cmd::replay::run(a),
        Cmd::Record(a) => cmd::record::run(a),
        Cmd::Demo(a) => cmd::demo::run(a),
    }
}

/// The library logs through `tracing`; this prints each event to standard error as one line,
/// "expressd: ...", which journald keeps as it is, from a thread of its own ([`cmd::log`]).
fn logging() -> cmd::log::Log {
    use tracing_subscriber::fmt::{format, FmtContext, FormatEvent, FormatFields};
    struct Line;
    impl<S, N> FormatEvent<S, N> for Line
    where
        S: tracing::Subscriber + for<'a> tracing_subscriber::registry::LookupSpan<'a>,
        N: for<'a> FormatFields<'a> + 'static,
    {
        fn format_event(
            &self,
            ctx: &FmtContext<'_, S, N>,
            mut w: format::Writer<'_>,
            event: &tracing::Event<'_>,
        ) -> std::fmt::Result {
            write!(w, "expressd: ")?;
            ctx.field_format().format_fields(w.by_ref(), event)?;
            writeln!(w)
        }
    }
    let log = cmd::log::start();
    tracing_subscriber::fmt()
        .with_writer(log.clone())
        .with_max_level(tracing::Level::INFO)
        .event_format(Line)
        .init();
    log
}

fn main() -> ExitCode {
    let cli = Cli::parse();
    // A command whose output is piped into `head` ends quietly when the pipe closes, as other
    // Unix tools do, instead of panicking on the failed write. The long-running commands keep
    // SIGPIPE ignored: a peer that goes away is an error they report and survive.
    if !matches!(
        cli.cmd,
        Cmd::Serve(_) | Cmd::Demo(_) | Cmd::Replay(_) | Cmd::Record(_)
    ) {
        // SAFETY: restores the default disposition of one signal before any thread starts.
        unsafe {
            libc::signal(libc::SIGPIPE, libc::SIG_DFL);
        }
    }
    let log = logging();
    // The closing lines go the log's way (after its lines, and never holding up the exit for
    // more than a few seconds when standard error takes nothing).
    let within = std::time::Duration::from_secs(3);
    match run(cli) {
        Ok(report) => {
            log.finish(&report.err, within);
            // A stdout closed before the report (`| true`; SIGPIPE ignored by the long-running
            // commands): the work is done, and the rest of the report has nowhere to go.
            use std::io::Write;
            let mut out = std::io::stdout().lock();
            for l in &report.out {
                if writeln!(out, "{l}").is_err() {
                    break;
                }
            }
            let _ = out.flush();
            ExitCode::SUCCESS
        }
        Err(e) => {
            log.finish(&[format!("expressd: {e}")], within);
            ExitCode::from(e.exit_code() as u8)
        }
    }
}

//! One module per subcommand (as mini-redis lays out its commands): each has its clap
//! arguments and a `run` that calls the library and returns what the command has to say.

pub mod analyze;
pub mod corpus;
pub mod demo;
pub mod inspect;
pub mod log;
pub mod plot;
pub mod record;
pub mod replay;
pub mod rig;
pub mod serve;
pub mod solve;
pub mod synth;

use std::path::PathBuf;

/// What a command says when it is done: lines for standard output, and warnings, notes and
/// the daemon's closing line for standard error.
#[derive(Default)]
pub struct Report {
    pub out: Vec<String>,
    pub err: Vec<String>,
}

impl Report {
    pub fn print(&self) {
        for l in &self.err {
            eprintln!("{l}");
        }
        for l in &self.out {
            println!("{l}");
        }
    }
}

/// A future that completes on Ctrl-C (SIGINT) or SIGTERM. Called inside a runtime, it takes
/// both signals over at once (before the daemon says it is listening, so a signal sent as soon
/// as it does is never the default, fatal one); outside, when it is first polled.
pub fn terminated() -> impl std::future::Future<Output = ()> {
    use tokio::signal::unix::{signal, Signal, SignalKind};
    fn both() -> (Option<Signal>, Option<Signal>) {
        (
            signal(SignalKind::interrupt()).ok(),
            signal(SignalKind::terminate()).ok(),
        )
    }
    let now = tokio::runtime::Handle::try_current().ok().map(|h| {
        let _in = h.enter();
        both()
    });
    async move {
        let (mut int, mut term) = now.unwrap_or_else(both);
        async fn recv(s: &mut Option<Signal>) {
            match s {
                Some(s) => {
                    s.recv().await;
                }
                None => std::future::pending::<()>().await,
            }
        }
        tokio::select! {
            _ = recv(&mut int) => {}
            _ = recv(&mut term) => {}
        }
    }
}

/// The output names of a rig's shapes: a preset, then a rename table.
pub fn naming(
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

pub fn write_weights(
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

pub fn solve_file(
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

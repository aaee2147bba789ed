//! `expressd serve`.

use super::Report;
use std::path::PathBuf;

#[derive(clap::Args)]
pub struct Args {
    /// Configuration file (see config/expressd.toml); defaults when absent.
    #[arg(long)]
    pub config: Option<PathBuf>,
    /// Validate the configuration and the files it names, then exit.
    #[arg(long)]
    pub check: bool,
}

pub fn run(a: Args) -> expressd::Result<Report> {
    let Args { config, check } = a;
    let mut report = Report::default();
    use expressd::live::config::Config;
    let cfg = match &config {
        Some(p) => Config::load(p)?,
        None => Config::default(),
    };
    if check {
        let actors = expressd::live::daemon::check(&cfg)?;
        report.out.extend(actors);
        report.out.push(format!(
            "{}: configuration is valid",
            config
                .as_ref()
                .map_or("defaults".to_string(), |p| p.display().to_string())
        ));
        return Ok(report);
    }
    let rt = tokio::runtime::Builder::new_current_thread()
        .enable_all()
        .build()
        .map_err(|e| expressd::Error::Other(e.to_string()))?;
    // The daemon owns no signals: SIGTERM and Ctrl-C stop it, each SIGHUP is a reload.
    let (reload_tx, reloads) = tokio::sync::mpsc::unbounded_channel();
    let opts = expressd::live::daemon::ServeOptions {
        config_path: config.clone(),
        reloads: Some(reloads),
        status: true,
        ..Default::default()
    };
    let s = rt.block_on(async {
        use tokio::signal::unix::{signal, SignalKind};
        let mut hup = signal(SignalKind::hangup()).ok();
        let shutdown = super::terminated();
        // Ends with the runtime, when serve has returned.
        tokio::spawn(async move {
            while let Some(h) = hup.as_mut() {
                if h.recv().await.is_none() || reload_tx.send(()).is_err() {
                    break;
                }
            }
        });
        expressd::live::daemon::serve(cfg, shutdown, opts).await
    })?;
    let latency = if s.latency_ms.0.is_finite() {
        format!("p50 {:.2} p99 {:.2} ms", s.latency_ms.0, s.latency_ms.1)
    } else {
        "- (no input frame reached the output)".to_string()
    };
    let age = if s.capture_ms.0.is_finite() {
        format!("p50 {:.2} p99 {:.2} ms", s.capture_ms.0, s.capture_ms.1)
    } else {
        "- (receive-based only)".to_string()
    };
    let delay = match s.actors.as_slice() {
        [one] => format!("; delay {:.2} ms", one.delay_ms),
        _ => String::new(),
    };
    report.err.push(format!(
        "expressd: stopped: {} frames in, {} out, {} dropped, {} malformed{}, {} late, {} reordered, {} duplicates, {} held, {}, {} restarts, {} clock steps, {} reconnects, {} send errors, {} ticks skipped, {} sent over 2 ms late; synth per tick CPU p50 {:.1} p99 {:.1} us (wall p50 {:.1} p99 {:.1} us); latency beyond delay {latency}; capture to send {age}{delay}",
        s.frames_in, s.frames_out, s.ring_drops, s.bad, s.bad_causes, s.late, s.reordered, s.duplicates, s.held, s.ignored, s.restarts, s.clock_steps, s.reconnects, s.send_errors, s.skipped_ticks, s.sent_late, s.synth_cpu_us.0, s.synth_cpu_us.1, s.synth_us.0, s.synth_us.1,
    ));
    if let Some((n, dropped, errors)) = s.recorded {
        report.err.push(format!(
            "expressd: recorded {n} output frames ({dropped} dropped, {errors} write errors)"
        ));
    }
    if s.actors.len() > 1 {
        for a in &s.actors {
            report.err.push(format!(
                "expressd: actor {}: {} frames in, {} out, {} dropped, {} late, {} held; latency beyond delay p50 {:.2} p99 {:.2} ms; delay {:.2} ms; expression {}",
                a.name, a.frames_in, a.frames_out, a.drops, a.late, a.held, a.latency_ms.0, a.latency_ms.1, a.delay_ms, a.expression
            ));
        }
    }
    Ok(report)
}

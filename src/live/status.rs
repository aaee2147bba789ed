//! What the daemon tells its user while it runs: the start line, and the status line every
//! `log.status_interval_s` (rates, drops and rejects by cause, latency, expression).

use super::config::Config;
use super::daemon::Bound;
use super::stats::{percentile, Stats};
use std::sync::atomic::Ordering;
use std::sync::Arc;
use std::time::Duration;

pub(crate) async fn status_loop(
    stats: Arc<Stats>,
    emotions: Vec<String>,
    every: f64,
    mut stop: tokio::sync::watch::Receiver<bool>,
) {
    let period = Duration::from_secs_f64(every);
    let (mut fin, mut fout) = (0u64, 0u64);
    let (mut lat0, mut syn0) = (stats.latency.snapshot(), stats.synth.snapshot());
    loop {
        tokio::select! {
            _ = tokio::time::sleep(period) => {}
            _ = stop.changed() => break,
        }
        let (a, b) = (
            stats.frames_in.load(Ordering::Relaxed),
            stats.frames_out.load(Ordering::Relaxed),
        );
        let (lat, syn) = (stats.latency.snapshot(), stats.synth.snapshot());
        let dl: [u64; super::stats::BINS] = std::array::from_fn(|i| lat[i] - lat0[i]);
        let ds: [u64; super::stats::BINS] = std::array::from_fn(|i| syn[i] - syn0[i]);
        let ms = |v: Option<f64>| v.map_or("-".to_string(), |x| format!("{:.2}", x / 1e6));
        let us = |v: Option<f64>| v.map_or("-".to_string(), |x| format!("{:.0}", x / 1e3));
        let (e, v) = stats.expression();
        let mut expression = match emotions.get(e) {
            Some(name) => format!("{name} {v:.2}"),
            None => "off".to_string(),
        };
        // The other emotions mixed in (`/expressd/mix`, named faders).
        for (k, name) in emotions.iter().enumerate().take(super::stats::MIX) {
            let m = f32::from_bits(stats.mix[k].load(Ordering::Relaxed));
            if k != e && m > 0.0 {
                expression += &format!(" + {name} {m:.2}");
            }
        }
        tracing::info!(
            "in {:.0}/s out {:.0}/s | drops in-ring {} out-ring {} late {} bad {} | rig markers seen {} | {} | restarts {} | latency beyond delay p50 {} p99 {} ms | synth p99 {} us | send errors {} | ticks skipped {} | sent over 2 ms late {} | expression {}",
            (a - fin) as f64 / every,
            (b - fout) as f64 / every,
            stats.drop_input_ring.load(Ordering::Relaxed),
            stats.drop_output_ring.load(Ordering::Relaxed),
            stats.late.load(Ordering::Relaxed),
            format!("{}{}", stats.bad_total(), stats.bad_causes()),
            if a > fin {
                format!(
                    "{}/{}",
                    stats.markers_seen.load(Ordering::Relaxed),
                    stats.markers_rig.load(Ordering::Relaxed)
                )
            } else {
                "- (no input)".to_string()
            },
            stats.ignored_text(),
            stats.restarts.load(Ordering::Relaxed),
            ms(percentile(&dl, 0.5)),
            ms(percentile(&dl, 0.99)),
            us(percentile(&ds, 0.99)),
            stats.send_errors.load(Ordering::Relaxed),
            stats.overruns.load(Ordering::Relaxed),
            stats.sent_late.load(Ordering::Relaxed),
            expression,
        );
        fin = a;
        fout = b;
        lat0 = lat;
        syn0 = syn;
    }
}

/// The one line that says where the daemon listens, where it sends, and what it runs.
pub(crate) fn start_line(cfg: &Config, bound: &Bound, emotions: &[String]) -> String {
    let what = |p: &Option<std::path::PathBuf>| {
        p.as_ref()
            .map_or("built-in".to_string(), |p| p.display().to_string())
    };
    let input = match (cfg.input.format, &cfg.input.server) {
        (super::config::InputFormat::Vicon, Some(server)) => format!("vicon from server {server}"),
        (format, _) => format!("{format} on {}", bound.input),
    };
    let control = bound.control.map_or("no OSC control".to_string(), |c| {
        format!("OSC control on {c}")
    });
    let expression = if emotions.is_empty() {
        "expression off (no model fits the rig)".to_string()
    } else {
        format!(
            "expression {} {:.2} (of {})",
            cfg.expression.emotion,
            cfg.expression.intensity,
            emotions.join(", ")
        )
    };
    format!(
        "listening for {input}, {control}; sending {} at {} Hz to {}; model {}, rig {}, {expression}",
        cfg.output.profile,
        cfg.output.rate_hz,
        if cfg.output.targets.is_empty() {
            "no target".to_string()
        } else {
            let t: Vec<String> = cfg.output.targets.iter().map(|t| t.to_string()).collect();
            t.join(", ")
        },
        what(&cfg.model.path),
        what(&cfg.rig.path),
    )
}

//! What the daemon tells its user while it runs: the start line, and the status line every
//! `log.status_interval_s` (rates, drops and rejects by cause, latency, expression).

use super::actors::{ActorView, Roster};
use super::config::Config;
use super::daemon::Bound;
use super::stats::{percentile, Stats, BINS};
use std::sync::atomic::Ordering;
use std::sync::Arc;
use std::time::Duration;

/// The expression an actor's counters show: "happy 0.50 + sad 0.20", or "off".
pub(crate) fn expression_text(v: &ActorView) -> String {
    let (e, mix) = v.stats.mix(v.emotions.len());
    let Some(name) = v.emotions.get(e) else {
        return "off".to_string();
    };
    let mut t = format!("{name} {:.2}", mix.get(e).copied().unwrap_or(0.0));
    // The other emotions mixed in (`/expressd/mix`, named faders).
    for (k, other) in v.emotions.iter().enumerate() {
        if k != e && mix.get(k).is_some_and(|m| *m > 0.0) {
            t += &format!(" + {other} {:.2}", mix[k]);
        }
    }
    t
}

/// What names an actor's stream in its status line (with its own port, when it has one).
fn stream_text(v: &ActorView) -> String {
    let claim = claim_text(v);
    match v.cfg.bind {
        None => claim,
        Some(b) => {
            let at = v.input.get().copied().unwrap_or(b);
            if claim == "first stream" {
                format!("port {at}")
            } else {
                format!("port {at}, {claim}")
            }
        }
    }
}

/// Which stream or subject an actor takes.
fn claim_text(v: &ActorView) -> String {
    if let Some(a) = &v.cfg.natnet_asset {
        return format!("asset {a}");
    }
    match (
        &v.cfg.stream_id,
        &v.cfg.vicon_subject,
        &v.cfg.livelink_subject,
    ) {
        (Some(id), _, _) => format!("stream {id}"),
        (None, Some(s), _) | (None, None, Some(s)) => format!("subject {s}"),
        (None, None, None) => "first stream".to_string(),
    }
}

pub(crate) async fn status_loop(
    stats: Arc<Stats>,
    roster: tokio::sync::watch::Receiver<Roster>,
    every: f64,
    mut stop: tokio::sync::watch::Receiver<bool>,
) {
    let period = Duration::from_secs_f64(every);
    let (mut fin, mut fout) = (0u64, 0u64);
    let (mut lat0, mut syn0) = (stats.latency.snapshot(), stats.synth.snapshot());
    let mut age0 = stats.capture_age.snapshot();
    // Each actor's counters at the last line, by slot.
    let mut before: std::collections::HashMap<usize, (u64, u64, [u64; BINS])> = Default::default();
    loop {
        tokio::select! {
            _ = tokio::time::sleep(period) => {}
            _ = stop.changed() => break,
        }
        let roster = roster.borrow().clone();
        let (a, b) = (
            stats.frames_in.load(Ordering::Relaxed),
            stats.frames_out.load(Ordering::Relaxed),
        );
        let (lat, syn, age) = (
            stats.latency.snapshot(),
            stats.synth.snapshot(),
            stats.capture_age.snapshot(),
        );
        let dl: [u64; BINS] = std::array::from_fn(|i| lat[i] - lat0[i]);
        let dg: [u64; BINS] = std::array::from_fn(|i| age[i] - age0[i]);
        let ds: [u64; BINS] = std::array::from_fn(|i| syn[i] - syn0[i]);
        let ms = |v: Option<f64>| v.map_or("-".to_string(), |x| format!("{:.2}", x / 1e6));
        let us = |v: Option<f64>| v.map_or("-".to_string(), |x| format!("{:.0}", x / 1e3));
        let seen = |v: &ActorView, live: bool| {
            if v.markers.is_empty() {
                "- (weights in)".to_string()
            } else if live {
                format!(
                    "{}/{}",
                    v.stats.markers_seen.load(Ordering::Relaxed),
                    v.stats.markers_rig.load(Ordering::Relaxed)
                )
            } else {
                "- (no input)".to_string()
            }
        };
        let delay_text = |v: &ActorView| {
            format!(
                "delay {:.2} ms",
                v.stats.delay_us.load(Ordering::Relaxed) as f64 * 1e-3
            )
        };
        let delay = match roster.as_slice() {
            [one] => format!(" | {}", delay_text(one)),
            _ => String::new(),
        };
        let (markers, expression) = match roster.as_slice() {
            [one] => (
                format!("rig markers seen {}", seen(one, a > fin)),
                format!("expression {}", expression_text(one)),
            ),
            many => (
                format!("actors {}", many.len()),
                "expression per actor below".to_string(),
            ),
        };
        tracing::info!(
            "in {:.0}/s out {:.0}/s | drops in-ring {} out-ring {} late {} reordered {} duplicates {} held {} bad {} | {markers} | {} | restarts {} clock steps {} reconnects {} | latency beyond delay p50 {} p99 {} ms | capture to send p50 {} p99 {} ms{delay} | synth p99 {} us | send errors {} | ticks skipped {} | sent over 2 ms late {} | {expression}",
            (a - fin) as f64 / every,
            (b - fout) as f64 / every,
            stats.drop_input_ring.load(Ordering::Relaxed),
            stats.drop_output_ring.load(Ordering::Relaxed),
            stats.late.load(Ordering::Relaxed),
            stats.reordered.load(Ordering::Relaxed),
            stats.duplicates.load(Ordering::Relaxed),
            stats.held.load(Ordering::Relaxed),
            format!("{}{}", stats.bad_total(), stats.bad_causes()),
            stats.ignored_text(),
            stats.restarts.load(Ordering::Relaxed),
            stats.clock_steps.load(Ordering::Relaxed),
            stats.reconnects.load(Ordering::Relaxed),
            ms(percentile(&dl, 0.5)),
            ms(percentile(&dl, 0.99)),
            ms(percentile(&dg, 0.5)),
            ms(percentile(&dg, 0.99)),
            us(percentile(&ds, 0.99)),
            stats.send_errors.load(Ordering::Relaxed),
            stats.overruns.load(Ordering::Relaxed),
            stats.sent_late.load(Ordering::Relaxed),
        );
        if roster.len() > 1 {
            for v in roster.iter() {
                let st = &v.stats;
                let (i, o, l) = (
                    st.frames_in.load(Ordering::Relaxed),
                    st.frames_out.load(Ordering::Relaxed),
                    st.latency.snapshot(),
                );
                let (i0, o0, l0) = before.get(&v.slot).cloned().unwrap_or((0, 0, [0; BINS]));
                let d: [u64; BINS] = std::array::from_fn(|k| l[k].saturating_sub(l0[k]));
                tracing::info!(
                    "actor {} ({}): in {:.0}/s out {:.0}/s | late {} held {} restarts {} drops {} | rig markers seen {} | latency beyond delay p99 {} ms | {} | expression {}",
                    v.name(),
                    stream_text(v),
                    i.saturating_sub(i0) as f64 / every,
                    o.saturating_sub(o0) as f64 / every,
                    st.late.load(Ordering::Relaxed),
                    st.held.load(Ordering::Relaxed),
                    st.restarts.load(Ordering::Relaxed),
                    st.drop_input_ring.load(Ordering::Relaxed),
                    seen(v, i > i0),
                    ms(percentile(&d, 0.99)),
                    delay_text(v),
                    expression_text(v),
                );
                before.insert(v.slot, (i, o, l));
            }
            before.retain(|slot, _| roster.iter().any(|v| v.slot == *slot));
        }
        fin = a;
        fout = b;
        lat0 = lat;
        age0 = age;
        syn0 = syn;
    }
}

/// The one line that says where the daemon listens, where it sends, and what it runs.
pub(crate) fn start_line(cfg: &Config, bound: &Bound, roster: &[Arc<ActorView>]) -> String {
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
    let targets = |o: &super::config::Output| {
        if o.targets.is_empty() {
            "no target".to_string()
        } else {
            let t: Vec<String> = o.targets.iter().map(|t| t.to_string()).collect();
            t.join(", ")
        }
    };
    if let [one] = roster {
        let input = match one.cfg.bind {
            Some(_) => format!("{input} (actor {}: {})", one.name(), stream_text(one)),
            None => input,
        };
        let expression = if one.emotions.is_empty() {
            one.space.clone()
        } else {
            format!(
                "{}: {} (of {})",
                one.space,
                expression_text(one),
                one.emotions.join(", ")
            )
        };
        return format!(
            "listening for {input}, {control}; sending {} at {} Hz to {}; model {}, rig {}, {expression}",
            cfg.output.profile,
            cfg.output.rate_hz,
            targets(&cfg.output),
            what(&one.cfg.model),
            what(&one.cfg.rig),
        );
    }
    let threads = cfg.realtime.threads.max(1);
    let per: Vec<String> = (0..threads)
        .map(|t| roster.iter().filter(|v| v.thread == t).count().to_string())
        .collect();
    let actors: Vec<String> = roster
        .iter()
        .map(|v| {
            let space = if v.space.starts_with("expression in weight space") {
                " in weight space"
            } else if v.space.starts_with("expression in marker space") {
                " in marker space"
            } else {
                ""
            };
            format!(
                "{} ({}, {}{space}, {})",
                v.name(),
                stream_text(v),
                expression_text(v),
                if v.cfg.output.is_empty() {
                    "shared targets".to_string()
                } else {
                    let t: Vec<String> = v.outputs.iter().map(|o| targets(&o.cfg)).collect();
                    format!("to {}", t.join(", "))
                }
            )
        })
        .collect();
    format!(
        "listening for {input}, {control}; sending {} at {} Hz to {}; {} actors on {threads} synthesis thread{} ({} actors each): {}",
        cfg.output.profile,
        cfg.output.rate_hz,
        targets(&cfg.output),
        roster.len(),
        if threads == 1 { "" } else { "s" },
        per.join(", "),
        actors.join("; ")
    )
}

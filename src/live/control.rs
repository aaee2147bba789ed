//! Live control: OSC control messages (`/expressd/intensity`, `/expressd/expression`,
//! `/expressd/mix`, `/expressd/calibrate`) and configuration reloads, both turned into
//! commands for the synthesis thread on its bounded channel.

use super::config::Config;
use super::daemon::sd_notify;
use super::ingest::next_datagram;
use super::osc::{parse_control, Control};
use super::pipeline::Command;
use super::reject::Once;
use super::stats::Stats;
use std::net::SocketAddr;
use std::path::PathBuf;
use std::sync::atomic::Ordering;
use std::sync::{Arc, Mutex};

/// SIGHUP: re-read the configuration and apply what can change live (expression, intensity,
/// targets: [`super::config::LIVE_KEYS`]); every other key that changed is named in one line
/// as needing a restart (and is named again on the next reload while it differs). A bad file
/// keeps the running configuration. Every SIGHUP does this, and says so.
pub(crate) fn reload(
    path: &Option<PathBuf>,
    running: &mut Config,
    emotions: &[String],
    ctl: &crossbeam_channel::Sender<Command>,
    targets: &Arc<Mutex<Vec<SocketAddr>>>,
) {
    let Some(path) = path else {
        tracing::warn!("SIGHUP: started without a configuration file; nothing to reload");
        return;
    };
    sd_notify("RELOADING=1");
    match Config::load(path) {
        Ok(c) => {
            let mut applied = Vec::new();
            if c.expression.emotion != running.expression.emotion {
                match emotions.iter().position(|e| *e == c.expression.emotion) {
                    Some(i) => {
                        let _ = ctl.try_send(Command::Expression(i));
                        running.expression.emotion = c.expression.emotion.clone();
                        applied.push(format!("expression {}", c.expression.emotion));
                    }
                    None => tracing::warn!(
                        "reload: expression.emotion {:?} is not an emotion of the model ({}); keeping {}",
                        c.expression.emotion,
                        emotions.join(", "),
                        running.expression.emotion
                    ),
                }
            }
            if c.expression.intensity != running.expression.intensity {
                let _ = ctl.try_send(Command::Intensity(c.expression.intensity as f32));
                running.expression.intensity = c.expression.intensity;
                applied.push(format!("intensity {:.2}", c.expression.intensity));
            }
            if c.output.targets != running.output.targets {
                if let Ok(mut g) = targets.lock() {
                    *g = c.output.targets.clone();
                }
                running.output.targets = c.output.targets.clone();
                let list: Vec<String> = c.output.targets.iter().map(|t| t.to_string()).collect();
                applied.push(format!("targets {}", list.join(", ")));
            }
            let restart: Vec<String> = running
                .changed_keys(&c)
                .into_iter()
                .filter(|k| !super::config::LIVE_KEYS.contains(&k.as_str()))
                .collect();
            tracing::info!(
                "reloaded {}: {}",
                path.display(),
                if applied.is_empty() {
                    "nothing that changes live has changed".to_string()
                } else {
                    applied.join(", ")
                }
            );
            if !restart.is_empty() {
                tracing::warn!(
                    "reload: needs a restart: {} (the running values stay until then)",
                    restart.join(", ")
                );
            }
        }
        Err(e) => tracing::warn!("reload refused, keeping the running configuration: {e}"),
    }
    sd_notify("READY=1");
}

pub(crate) async fn control_loop(
    sock: tokio::net::UdpSocket,
    emotions: Vec<String>,
    tx: crossbeam_channel::Sender<Command>,
    stats: Arc<Stats>,
    mut stop: tokio::sync::watch::Receiver<bool>,
) {
    let mut buf = vec![0u8; 4096];
    // What was already named in the log: each unknown address or emotion once (a few dozen at
    // most, so a flood of new names cannot grow this without bound).
    let mut said: Once<String> = Once::new();
    let mut once = |key: String, msg: String| said.say(key, || format!("control: {msg} (counted)"));
    let mut draining = None;
    loop {
        let Some((n, src)) = next_datagram(&sock, &mut buf, &mut stop, &mut draining).await else {
            break;
        };
        match parse_control(&buf[..n]) {
            Ok(list) => {
                for c in list {
                    let name = match &c {
                        Control::Expression(e) | Control::Mix(e, _) => Some(e.clone()),
                        _ => None,
                    };
                    let cmd = match c {
                        Control::Intensity(v) => Some(Command::Intensity(v)),
                        Control::Expression(e) => emotions
                            .iter()
                            .position(|x| *x == e)
                            .map(Command::Expression),
                        Control::Mix(e, v) => emotions
                            .iter()
                            .position(|x| *x == e)
                            .map(|i| Command::Mix(i, v)),
                        Control::Calibrate => Some(Command::Calibrate),
                    };
                    match cmd {
                        Some(c) => {
                            let _ = tx.try_send(c);
                            stats.control_ok.fetch_add(1, Ordering::Relaxed);
                        }
                        None => {
                            stats.control_bad.fetch_add(1, Ordering::Relaxed);
                            let e = name.unwrap_or_default();
                            once(
                                format!("emotion {e}"),
                                format!(
                                    "{src} names emotion {e:?}, which the model does not have (it has {}); ignored",
                                    if emotions.is_empty() { "none: expression is off".to_string() } else { emotions.join(", ") }
                                ),
                            );
                        }
                    }
                }
            }
            Err(e) => {
                stats.control_bad.fetch_add(1, Ordering::Relaxed);
                once(e.clone(), format!("{e} from {src}; ignored"));
            }
        }
    }
}

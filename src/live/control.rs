//! Live control: OSC control messages (`/expressd/intensity`, `/expressd/expression`,
//! `/expressd/mix`, `/expressd/calibrate`, and the same under `/expressd/<actor>/`), the serial
//! fader's readings, and configuration reloads (which also add, remove and change actors), all
//! turned into commands for the synthesis threads on their bounded channels.

use super::actors::{self, ActorView, Assets, Preset, Roster};
use super::config::{ActorCfg, Config};
use super::daemon::sd_notify;
use super::ingest::next_datagram;
use super::osc::{parse_control, Control};
use super::pipeline::{Change, Command};
use super::reject::Once;
use super::stats::Stats;
use std::path::PathBuf;
use std::sync::atomic::Ordering;
use std::sync::Arc;

/// The synthesis threads' control and change channels, one of each per thread.
#[derive(Clone)]
pub(crate) struct Controls {
    pub commands: Vec<crossbeam_channel::Sender<(usize, Command)>>,
    pub changes: Vec<crossbeam_channel::Sender<Change>>,
}

impl Controls {
    /// Sends a command to one actor, without waiting (a full channel drops it: control
    /// messages come again).
    pub fn send(&self, v: &ActorView, c: Command) {
        let _ = self.commands[v.thread % self.commands.len()].try_send((v.slot, c));
    }

    fn change(&self, thread: usize, c: Change) {
        let _ = self.changes[thread % self.changes.len()].send(c);
    }
}

/// Applies one control request to the actor it names (or, with none, to every actor); the
/// number of actors it reached, or what was wrong.
pub(crate) fn apply(
    roster: &[Arc<ActorView>],
    controls: &Controls,
    actor: Option<&str>,
    c: &Control,
) -> Result<usize, String> {
    let targets: Vec<&Arc<ActorView>> = match actor {
        Some(name) => {
            let v = roster.iter().find(|v| v.name() == name).ok_or_else(|| {
                let names: Vec<&str> = roster.iter().map(|v| v.name()).collect();
                format!(
                    "names actor {name:?}, which is not on the stage (it has {})",
                    names.join(", ")
                )
            })?;
            vec![v]
        }
        None => roster.iter().collect(),
    };
    let mut reached = 0;
    for v in &targets {
        let cmd = match c {
            Control::Intensity(x) => Some(Command::Intensity(*x)),
            // Live Link Face weights come calibrated by the app (its Calibrate button).
            Control::Calibrate if v.markers.is_empty() => None,
            Control::Calibrate => Some(Command::Calibrate),
            Control::Expression(e) => v
                .emotions
                .iter()
                .position(|x| x == e)
                .map(Command::Expression),
            Control::Mix(e, x) => v
                .emotions
                .iter()
                .position(|y| y == e)
                .map(|i| Command::Mix(i, *x)),
        };
        if let Some(cmd) = cmd {
            controls.send(v, cmd);
            reached += 1;
        }
    }
    if reached == 0 {
        if let (Control::Calibrate, false) = (c, targets.is_empty()) {
            return Err(
                "calibrate: Live Link Face input takes no calibration here; calibrate in the Live Link Face app, whose weights come already calibrated"
                    .into(),
            );
        }
        if let Control::Expression(e) | Control::Mix(e, _) = c {
            let has: Vec<String> = targets.iter().flat_map(|v| v.emotions.clone()).collect();
            let mut has: Vec<String> = has
                .into_iter()
                .collect::<std::collections::BTreeSet<_>>()
                .into_iter()
                .collect();
            has.dedup();
            return Err(format!(
                "names emotion {e:?}, which {} does not have (it has {})",
                actor.map_or("no actor's model".to_string(), |a| format!(
                    "actor {a}'s model"
                )),
                if has.is_empty() {
                    "none: expression is off".to_string()
                } else {
                    has.join(", ")
                }
            ));
        }
    }
    Ok(reached)
}

pub(crate) async fn control_loop(
    sock: tokio::net::UdpSocket,
    allow: Vec<String>,
    roster: tokio::sync::watch::Receiver<Roster>,
    controls: Controls,
    stats: Arc<Stats>,
    mut stop: tokio::sync::watch::Receiver<bool>,
) {
    let mut buf = vec![0u8; 4096];
    // What was already named in the log: each unknown address, actor or emotion once (a few
    // dozen at most, so a flood of new names cannot grow this without bound).
    let mut said: Once<String> = Once::new();
    let mut draining = None;
    loop {
        let Some((n, src)) = next_datagram(&sock, &mut buf, &mut stop, &mut draining).await else {
            break;
        };
        let any = allow.iter().any(|a| a == "*");
        if !any && !super::ingest::allowed(&allow, src) {
            stats.control_refused.fetch_add(1, Ordering::Relaxed);
            said.say(format!("refused {}", src.ip()), || {
                format!("control: ignoring {src}, which control.allow does not list (counted as control-refused)")
            });
            continue;
        }
        match parse_control(&buf[..n]) {
            Ok(list) => {
                let r = roster.borrow().clone();
                for (actor, c) in list {
                    match apply(&r, &controls, actor.as_deref(), &c) {
                        Ok(_) => {
                            stats.control_ok.fetch_add(1, Ordering::Relaxed);
                        }
                        Err(e) => {
                            stats.control_bad.fetch_add(1, Ordering::Relaxed);
                            said.say(e.clone(), || {
                                format!("control: {src} {e}; ignored (counted)")
                            });
                        }
                    }
                }
            }
            Err(e) => {
                stats.control_bad.fetch_add(1, Ordering::Relaxed);
                said.say(e.clone(), || {
                    format!("control: {e} from {src}; ignored (counted)")
                });
            }
        }
    }
}

/// What a fader reading moves: the actors whose `fader` is its name (`None` = the plain
/// lines, `fader = "intensity"`) get it as their intensity; else a name that is an emotion is
/// that emotion's mix on every actor. The number of actors reached, or what was wrong.
pub(crate) fn fader_reading(
    roster: &[Arc<ActorView>],
    controls: &Controls,
    name: Option<&str>,
    v: f32,
) -> Result<usize, String> {
    let key = name.unwrap_or("intensity");
    let mut reached = 0;
    for a in roster.iter().filter(|a| a.cfg.fader == key) {
        controls.send(a, Command::Intensity(v));
        reached += 1;
    }
    if reached > 0 {
        return Ok(reached);
    }
    match name {
        Some(n) => apply(roster, controls, None, &Control::Mix(n.to_string(), v))
            .map_err(|_| format!("{n:?} is no actor's fader and no emotion of the model")),
        None => Err(
            "no actor takes the plain fader lines (set an actor's fader = \"intensity\")".into(),
        ),
    }
}

/// What a reload works on: the running configuration and actors, and how to reach the
/// synthesis threads and the I/O side.
pub(crate) struct Stage {
    pub running: Config,
    pub roster: tokio::sync::watch::Sender<Roster>,
    pub controls: Controls,
    pub assets: Assets,
    pub preset: Option<Preset>,
    pub writer: actors::StateWriter,
}

/// Which keys of an actor a reload changes without replacing it.
fn same_core(a: &ActorCfg, b: &ActorCfg) -> bool {
    a.stream_id == b.stream_id
        && a.bind == b.bind
        && a.vicon_subject == b.vicon_subject
        && a.livelink_subject == b.livelink_subject
        && a.natnet_asset == b.natnet_asset
        && a.rig == b.rig
        && a.model == b.model
        && a.calibration == b.calibration
}

impl Stage {
    /// Adds an actor (a reload that names a new one); `None` when no slot is free or its files
    /// are bad, which is said.
    fn add(&mut self, cfg: &Config, a: &ActorCfg, roster: &mut Vec<Arc<ActorView>>) -> bool {
        let Some(slot) = actors::free_slot(roster) else {
            tracing::warn!("reload: actor {}: every slot is taken; not added", a.name);
            return false;
        };
        match actors::make(cfg, a, slot, &mut self.assets, self.preset.as_ref()) {
            Ok((actor, view)) => {
                self.controls.change(view.thread, Change::Add(actor));
                roster.push(view);
                roster.sort_by_key(|v| v.slot);
                true
            }
            Err(e) => {
                tracing::warn!("reload: actor {} not added: {e}", a.name);
                false
            }
        }
    }

    /// Removes an actor, writing its state first if it changed since the last write (the
    /// writer waits a second between writes; what changed in it is not lost).
    fn remove(&mut self, v: &Arc<ActorView>) {
        self.writer.write_now(v);
        self.controls.change(v.thread, Change::Remove(v.slot));
    }

    /// SIGHUP: re-read the configuration and apply what can change live (each actor's
    /// expression and intensity, its outputs and the shared `[output]`: targets, profile,
    /// rate, names, response and filters; actors added, removed, or replaced when
    /// their stream, rig, model or calibration file changed); every other key that changed is
    /// named in one line as needing a restart (and is named again on the next reload while it
    /// differs). A bad file keeps the running configuration. Every SIGHUP does this, and says
    /// so.
    pub fn reload(&mut self, path: &Option<PathBuf>) {
        let Some(path) = path else {
            tracing::warn!("SIGHUP: started without a configuration file; nothing to reload");
            return;
        };
        sd_notify("RELOADING=1");
        match Config::load(path) {
            Ok(c) => self.apply_config(path, c),
            Err(e) => tracing::warn!("reload refused, keeping the running configuration: {e}"),
        }
        sd_notify("READY=1");
    }

    fn apply_config(&mut self, path: &std::path::Path, c: Config) {
        let mut applied = Vec::new();
        // Keys read at start stay as they run; the rest of the new file is taken.
        let restart: Vec<String> = self
            .running
            .changed_keys(&c)
            .into_iter()
            .filter(|k| !super::config::live_key(k))
            .collect();
        let mut next = self.running.clone();
        next.expression.emotion = c.expression.emotion.clone();
        next.expression.intensity = c.expression.intensity;
        // The shared output (targets, profile, rate, names, response, filters, ...): each
        // actor's outputs are made again from it below, and the sender takes them.
        next.output = c.output.clone();
        next.rig = c.rig.clone();
        next.model = c.model.clone();
        next.actors = c.actors.clone();
        let old = self.roster.borrow().clone();
        let want = next.actors();
        let mut roster: Vec<Arc<ActorView>> = Vec::new();
        // Removed first: their streams are free for the actors that follow.
        for v in old.iter() {
            if !want.iter().any(|a| a.name == v.name()) {
                self.remove(v);
                applied.push(format!("actor {} removed", v.name()));
            }
        }
        let many = want.len() > 1 || old.len() > 1;
        for a in &want {
            let who = if many {
                format!("actor {} ", a.name)
            } else {
                String::new()
            };
            let Some(v) = old.iter().find(|v| v.name() == a.name) else {
                if self.add(&next, a, &mut roster) {
                    applied.push(format!("actor {} added", a.name));
                }
                continue;
            };
            if !same_core(&v.cfg, a) {
                self.remove(v);
                if self.add(&next, a, &mut roster) {
                    applied.push(format!("actor {} replaced", a.name));
                } else {
                    applied.push(format!("actor {} removed", a.name));
                }
                continue;
            }
            if a.expression != v.cfg.expression {
                match v.emotions.iter().position(|e| *e == a.expression) {
                    Some(i) => {
                        self.controls.send(v, Command::Expression(i));
                        applied.push(format!("{who}expression {}", a.expression));
                    }
                    None => tracing::warn!(
                        "reload: {who}expression {:?} is not an emotion of the model ({}); keeping {}",
                        a.expression,
                        v.emotions.join(", "),
                        v.cfg.expression
                    ),
                }
            }
            if a.intensity != v.cfg.intensity {
                self.controls
                    .send(v, Command::Intensity(a.intensity as f32));
                applied.push(format!("{who}intensity {:.2}", a.intensity));
            }
            let outputs = match actors::outputs(&next, a, &v.shapes) {
                Ok(o) => o,
                Err(e) => {
                    tracing::warn!("reload: {who}outputs kept: {e}");
                    v.outputs.clone()
                }
            };
            if outputs != v.outputs {
                let targets: Vec<String> = outputs
                    .iter()
                    .flat_map(|o| o.cfg.targets.iter().map(|t| t.to_string()))
                    .collect();
                let same_targets = outputs.len() == v.outputs.len()
                    && outputs
                        .iter()
                        .zip(&v.outputs)
                        .all(|(a, b)| a.cfg.targets == b.cfg.targets);
                applied.push(if same_targets {
                    format!("{who}outputs (targets {})", targets.join(", "))
                } else {
                    format!("{who}targets {}", targets.join(", "))
                });
            }
            let mut cfg = a.clone();
            if !v.emotions.contains(&cfg.expression) {
                // Refused above: what runs is still the old one.
                cfg.expression = v.cfg.expression.clone();
            }
            roster.push(Arc::new(ActorView {
                slot: v.slot,
                thread: v.thread,
                cfg,
                markers: v.markers.clone(),
                shapes: v.shapes.clone(),
                emotions: v.emotions.clone(),
                space: v.space.clone(),
                outputs,
                stats: v.stats.clone(),
                input: Default::default(),
            }));
        }
        roster.sort_by_key(|v| v.slot);
        self.roster.send_replace(Arc::new(roster));
        self.running = next;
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
}

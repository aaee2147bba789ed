//! The actors on the stage (SPEC section 9) as the I/O side sees them, and their state files
//! (SPEC section 15).
//!
//! Each actor has a slot: a number below [`MAX_ACTORS`] that tags its frames on the rings and
//! its commands on the control channels, and a synthesis thread (slots are dealt out over
//! `[realtime] threads` in turn). The input, the sender, control and the status line read the
//! [`Roster`]: what each slot's actor is called, which stream is its, its rig's markers, its
//! emotions and outputs. A reload publishes a new roster; nothing on the synthesis thread
//! reads it.

use super::config::{ActorCfg, Config, Output};
use super::pipeline::{Actor, Core, Timing, MAX_ACTORS};
use super::response::{NameMap, Stage};
use super::stats::ActorStats;
use crate::error::{Error, Result};
use crate::model::Model;
use crate::rig::Rig;
use std::path::{Path, PathBuf};
use std::sync::atomic::Ordering;
use std::sync::Arc;

/// One output of an actor: how its frames are encoded and where they go.
#[derive(Debug, Clone, PartialEq)]
pub(crate) struct OutSpec {
    /// The output's settings (`[output]` or the actor's `[[actor.output]]`).
    pub cfg: Output,
    /// The names this output sends, in order.
    pub names: Vec<String>,
    /// What each name is made of (the rig's shapes).
    pub map: super::response::NameMap,
    /// The actor's response rules, then the output's (filters keep their state in the
    /// sender's copy).
    pub stages: Vec<super::response::Stage>,
}

/// One actor, as everything but the synthesis thread sees it.
#[derive(Debug)]
pub(crate) struct ActorView {
    pub slot: usize,
    /// The synthesis thread that ticks it.
    pub thread: usize,
    /// The configuration it was made from (filled from the shared sections).
    pub cfg: ActorCfg,
    /// Its rig's markers, in rig order.
    pub markers: Vec<String>,
    /// Its rig's shapes, in rig order.
    pub shapes: Vec<String>,
    /// Its model's emotions (empty when expression is off).
    pub emotions: Vec<String>,
    /// Where its expression comes from ([`space_of`]).
    pub space: String,
    /// Where its frames go.
    pub outputs: Vec<OutSpec>,
    /// What it counts and publishes.
    pub stats: Arc<ActorStats>,
    /// The address its own input port is bound to (`[[actor]] bind`), once the input has it.
    pub input: std::sync::OnceLock<std::net::SocketAddr>,
}

impl ActorView {
    pub fn name(&self) -> &str {
        &self.cfg.name
    }
}

/// Every actor, by slot order.
pub(crate) type Roster = Arc<Vec<Arc<ActorView>>>;

/// The model and rig an actor uses; the built-in ones are loaded once and shared.
#[derive(Default)]
pub(crate) struct Assets {
    builtin: Option<(Model, Rig)>,
    builtin_weights: Option<Model>,
}

/// Which model an actor's expression comes from, and in which space (for the start line and
/// `serve --check`).
pub(crate) fn space_of(model: Option<&Model>, rig: &Rig) -> String {
    match model {
        None => "no model: weights are the solve of the input alone".into(),
        Some(m) if m.is_weights() => {
            let lacking = m.shapes.iter().filter(|s| !rig.shapes.contains(s)).count();
            if lacking == 0 {
                "expression in weight space".into()
            } else {
                format!("expression in weight space ({lacking} of the model's shapes not in the rig, left out)")
            }
        }
        Some(m) if m.markers.iter().all(|l| rig.markers.contains(l)) => {
            "expression in marker space".into()
        }
        Some(_) => "expression off (the model's markers are not all in the rig)".into(),
    }
}

impl Assets {
    fn builtin(&mut self) -> Result<&(Model, Rig)> {
        if self.builtin.is_none() {
            self.builtin = Some(super::builtin::assets(true)?);
        }
        Ok(self.builtin.as_ref().expect("set above"))
    }

    /// The actor's model and rig (its own files, else built in). The built-in model is the
    /// marker-space one when its markers are all in the rig, else the weight-space one; a
    /// marker-space model of the actor's own whose markers the rig lacks is refused.
    /// With `weights_in` (Live Link Face input: no markers), only a weight-space model fits.
    pub fn load(&mut self, a: &ActorCfg, weights_in: bool) -> Result<(Option<Model>, Rig)> {
        let rig = match &a.rig {
            None => self.builtin()?.1.clone(),
            Some(p) => Rig::load(p)?,
        };
        let fits = |m: &Model| {
            m.is_weights() || (!weights_in && m.markers.iter().all(|l| rig.markers.contains(l)))
        };
        let model = match &a.model {
            None => {
                let m = self.builtin()?.0.clone();
                if fits(&m) {
                    m
                } else {
                    if self.builtin_weights.is_none() {
                        self.builtin_weights = Some(super::builtin::weights_model(true)?);
                    }
                    self.builtin_weights.clone().expect("set above")
                }
            }
            Some(p) => {
                let m = Model::load(p)?;
                if weights_in && !m.is_weights() {
                    return Err(Error::input(
                        p,
                        "space",
                        "a marker-space model, and Live Link Face input carries weights, not markers: use a weight-space model (expressd analyze --space weights)",
                    ));
                }
                if !fits(&m) {
                    let missing: Vec<&String> = m
                        .markers
                        .iter()
                        .filter(|l| !rig.markers.contains(l))
                        .collect();
                    return Err(Error::input(
                        p,
                        "markers",
                        format!(
                            "a marker-space model, but the rig lacks {} of its {} markers ({}{}): use a weight-space model (expressd analyze --space weights), which works with any rig of the same shapes",
                            missing.len(),
                            m.markers.len(),
                            missing.iter().take(6).map(|s| s.as_str()).collect::<Vec<_>>().join(", "),
                            if missing.len() > 6 { ", ..." } else { "" }
                        ),
                    ));
                }
                m
            }
        };
        Ok((Some(model), rig))
    }
}

/// A model and rig handed in by the caller, used for every actor that names none.
pub(crate) struct Preset {
    pub model: Option<Model>,
    pub rig: Rig,
}

/// The output names of a rig's shapes for one output's naming and rename table.
fn output_names(o: &Output, shapes: &[String]) -> Result<Vec<String>> {
    let renames = match &o.rename {
        None => Default::default(),
        Some(p) => {
            let text = std::fs::read_to_string(p).map_err(|e| Error::read(p, e))?;
            crate::rig::naming::parse_renames(&text, shapes).map_err(|e| e.in_file(p))?
        }
    };
    // Live Link Face's shapes are ARKit's, in Apple's order: the rig's shapes are matched to
    // them by their ARKit names (after the renames), whatever `naming` says.
    let naming = match o.profile {
        super::config::Profile::Livelink => crate::rig::naming::Preset::Arkit,
        _ => o.naming,
    };
    Ok(crate::rig::naming::output_names(shapes, naming, &renames))
}

/// The outputs of an actor: its own, else the shared `[output]`.
pub(crate) fn outputs(cfg: &Config, a: &ActorCfg, shapes: &[String]) -> Result<Vec<OutSpec>> {
    let list = if a.output.is_empty() {
        std::slice::from_ref(&cfg.output)
    } else {
        &a.output[..]
    };
    list.iter()
        .enumerate()
        .map(|(j, o)| {
            let named = output_names(o, shapes)?;
            let which = || {
                if a.output.is_empty() {
                    "output".to_string()
                } else {
                    format!("actor {} output {}", a.name, j + 1)
                }
            };
            let in_output = |e: Error| match e {
                Error::Usage(m) => Error::Usage(format!("{}: {m}", which())),
                e => e,
            };
            let map = match (&o.names, o.profile) {
                (None, _) => NameMap::identity(&named),
                (Some(_), super::config::Profile::Livelink) => {
                    return Err(Error::Usage(format!(
                        "{}: Live Link Face sends ARKit's 52 shapes in Apple's order; `names` does not apply",
                        which()
                    )))
                }
                (Some(n), _) => NameMap::new(n, shapes, &named).map_err(in_output)?,
            };
            // An actor's own rules run at its outputs' rates (the same filter, once per output).
            let mut stages = Vec::new();
            let of_actor = |e: Error| match e {
                Error::Usage(m) => Error::Usage(format!("actor {}: {m}", a.name)),
                e => e,
            };
            stages.extend(Stage::new(&a.response, &a.filter, shapes, o.rate_hz).map_err(of_actor)?);
            stages.extend(Stage::new(&o.response, &o.filter, shapes, o.rate_hz).map_err(in_output)?);
            Ok(OutSpec {
                cfg: o.clone(),
                names: map.names.clone(),
                map,
                stages,
            })
        })
        .collect()
}

/// Makes an actor: its core (with its saved state, when kept), its counters, and its view.
/// `preset` stands in for the actor's files when it names none.
pub(crate) fn make(
    cfg: &Config,
    a: &ActorCfg,
    slot: usize,
    assets: &mut Assets,
    preset: Option<&Preset>,
) -> Result<(Box<Actor>, Arc<ActorView>)> {
    let weights_in = cfg.input.format == super::config::InputFormat::Livelink;
    let (model, rig) = match preset {
        Some(p) if a.rig.is_none() && a.model.is_none() && !weights_in => {
            (p.model.clone(), p.rig.clone())
        }
        _ => assets.load(a, weights_in)?,
    };
    let named = |e: Error| match e {
        Error::Usage(m) => Error::Usage(format!("actor {}: {m}", a.name)),
        e => e,
    };
    let new = if weights_in {
        Core::weights_input
    } else {
        Core::new
    };
    let mut core = new(
        &rig,
        model.as_ref(),
        &a.expression,
        a.intensity as f32,
        cfg.expression.seed.wrapping_add(slot as u64),
        Timing::from(&cfg.resample),
    )
    .map_err(named)?;
    if !core.expression_on() && model.is_some() {
        tracing::warn!(
            "actor {}: the model's markers are not all in the rig: expression is off, weights are the solve of the input alone",
            a.name
        );
    }
    if !core.missing_shapes().is_empty() {
        tracing::warn!(
            "actor {}: the rig lacks {} of the weight-space model's shapes ({}): their expression is left out",
            a.name,
            core.missing_shapes().len(),
            core.missing_shapes().join(", ")
        );
    }
    let mut space = space_of(model.as_ref(), &rig);
    // Live Link Face input has no markers: the monitor and status show none, and the rig
    // names the shapes (its markers are not used).
    let markers = if weights_in {
        space += " (Live Link Face weights in)";
        Vec::new()
    } else {
        rig.markers.clone()
    };
    let emotions = core.emotions().to_vec();
    let outputs = outputs(cfg, a, &rig.shapes)?;
    if let Some(dir) = cfg.state.directory() {
        restore(&dir, a, &mut core, &emotions);
    }
    let stats = Arc::new(ActorStats::new(
        markers.len(),
        core.emotion(),
        core.intensities(),
        core.calibration(),
    ));
    let view = Arc::new(ActorView {
        slot,
        thread: slot % cfg.realtime.threads.max(1),
        cfg: a.clone(),
        markers,
        shapes: rig.shapes.clone(),
        emotions,
        space,
        outputs,
        stats: stats.clone(),
        input: Default::default(),
    });
    let mut steps: Vec<u64> = view
        .outputs
        .iter()
        .map(|o| o.cfg.step(cfg.resample.rate_hz))
        .collect();
    steps.sort_unstable();
    steps.dedup();
    Ok((
        Box::new(Actor {
            slot,
            core,
            stats,
            steps,
        }),
        view,
    ))
}

/// The first free slot (none in use by `taken`).
pub(crate) fn free_slot(taken: &[Arc<ActorView>]) -> Option<usize> {
    (0..MAX_ACTORS).find(|s| !taken.iter().any(|v| v.slot == *s))
}

/// What an actor's state file holds (SPEC section 15).
#[derive(Debug, Clone, PartialEq, serde::Serialize, serde::Deserialize)]
#[serde(deny_unknown_fields)]
pub struct SavedState {
    /// The actor's name.
    pub actor: String,
    /// The current emotion.
    pub emotion: String,
    /// Every emotion's intensity.
    pub mix: std::collections::BTreeMap<String, f32>,
    /// The rig's markers the calibration is for, in order.
    pub markers: Vec<String>,
    /// The calibration: mm taken off each coordinate of the stabilised face (3 per marker);
    /// empty when the actor keeps it in its `calibration` file.
    #[serde(default)]
    pub calibration: Vec<f64>,
}

/// A calibration file (an actor's `calibration` key).
#[derive(Debug, Clone, PartialEq, serde::Serialize, serde::Deserialize)]
#[serde(deny_unknown_fields)]
struct CalibrationFile {
    markers: Vec<String>,
    offset_mm: Vec<f64>,
}

/// The state file of an actor.
pub fn state_path(dir: &Path, actor: &str) -> PathBuf {
    dir.join(format!("{actor}.json"))
}

/// Writes `bytes` to `path` atomically: a temporary file beside it, fsync, rename (and the
/// directory synced, so the rename survives a power cut).
pub(crate) fn write_atomic(path: &Path, bytes: &[u8]) -> std::io::Result<()> {
    use std::io::Write;
    let dir = path.parent().unwrap_or(Path::new("."));
    std::fs::create_dir_all(dir)?;
    let tmp = dir.join(format!(
        ".{}.{}.tmp",
        path.file_name()
            .map_or("state".into(), |n| n.to_string_lossy()),
        std::process::id()
    ));
    // A write that fails leaves no temporary file behind.
    let written = std::fs::File::create(&tmp).and_then(|mut f| {
        f.write_all(bytes)?;
        f.sync_all()?;
        drop(f);
        std::fs::rename(&tmp, path)
    });
    if let Err(e) = written {
        let _ = std::fs::remove_file(&tmp);
        return Err(e);
    }
    if let Ok(d) = std::fs::File::open(dir) {
        let _ = d.sync_all();
    }
    Ok(())
}

/// Sets a damaged file aside (renamed with `.corrupt`) and says so.
fn set_aside(path: &Path, what: &str) {
    let aside = path.with_extension("json.corrupt");
    let moved = std::fs::rename(path, &aside).is_ok();
    tracing::warn!(
        "{}: {what}; ignored{}",
        path.display(),
        if moved {
            format!(" and set aside as {}", aside.display())
        } else {
            String::new()
        }
    );
}

/// Restores an actor's saved state into its core (a file that is missing is a first start; a
/// damaged one is named, set aside and ignored).
fn restore(dir: &Path, a: &ActorCfg, core: &mut Core, emotions: &[String]) {
    let path = state_path(dir, &a.name);
    if let Ok(text) = std::fs::read_to_string(&path) {
        match serde_json::from_str::<SavedState>(&text) {
            Err(e) => set_aside(&path, &format!("not a state file ({e})")),
            Ok(s) if s.actor != a.name => set_aside(
                &path,
                &format!("the state of actor {:?}, not {:?}", s.actor, a.name),
            ),
            Ok(s) => {
                if let Some(i) = emotions.iter().position(|e| *e == s.emotion) {
                    core.command(super::pipeline::Command::Expression(i));
                }
                for (k, e) in emotions.iter().enumerate() {
                    if let Some(&v) = s.mix.get(e) {
                        core.command(super::pipeline::Command::Mix(k, v));
                    }
                }
                if a.calibration.is_none() && !s.calibration.is_empty() {
                    restore_calibration(&path, core, &s.markers, &s.calibration);
                }
                tracing::info!(
                    "actor {}: restored {} (emotion {}, intensity {:.2})",
                    a.name,
                    path.display(),
                    emotions.get(core.emotion()).map_or("off", |e| e.as_str()),
                    core.intensities()
                        .get(core.emotion())
                        .copied()
                        .unwrap_or(0.0)
                );
            }
        }
    }
    if let Some(p) = &a.calibration {
        if let Ok(text) = std::fs::read_to_string(p) {
            match serde_json::from_str::<CalibrationFile>(&text) {
                Ok(c) => restore_calibration(p, core, &c.markers, &c.offset_mm),
                Err(e) => set_aside(p, &format!("not a calibration file ({e})")),
            }
        }
    }
}

fn restore_calibration(path: &Path, core: &mut Core, markers: &[String], offset: &[f64]) {
    if markers.len() * 3 != core.calibration().len() || !core.set_calibration(offset) {
        tracing::warn!(
            "{}: its calibration is for {} markers, the rig has {}; ignored",
            path.display(),
            markers.len(),
            core.calibration().len() / 3
        );
    }
}

/// Keeps each actor's state on disk, on a thread of its own: a write syncs the file and its
/// folder, which takes as long as the disk wants (seconds, on a disk busy with other work),
/// and the input, control and status tasks share the daemon's one runtime thread. The
/// thread writes every actor whose state changed, once a second, and once more when the
/// daemon stops.
pub(crate) struct StateWriter {
    now: Option<crossbeam_channel::Sender<WriteNow>>,
    thread: Option<std::thread::JoinHandle<()>>,
}

/// An actor to write at once, and whom to tell when it is written.
type WriteNow = (Arc<ActorView>, crossbeam_channel::Sender<()>);

impl StateWriter {
    pub fn spawn(
        dir: Option<PathBuf>,
        roster: tokio::sync::watch::Receiver<Roster>,
    ) -> std::io::Result<Self> {
        let (now, jobs) = crossbeam_channel::unbounded::<WriteNow>();
        let mut keeper = Keeper {
            dir,
            failing: Vec::new(),
        };
        let thread = std::thread::Builder::new()
            .name("expressd-state".into())
            .spawn(move || {
                let every = std::time::Duration::from_secs(1);
                let mut next = std::time::Instant::now() + every;
                loop {
                    match jobs.recv_deadline(next) {
                        Ok((v, done)) => {
                            keeper.write_changed(std::slice::from_ref(&v));
                            let _ = done.send(());
                        }
                        Err(crossbeam_channel::RecvTimeoutError::Timeout) => {
                            keeper.write_changed(&roster.borrow().clone());
                            next = std::time::Instant::now() + every;
                        }
                        Err(crossbeam_channel::RecvTimeoutError::Disconnected) => {
                            keeper.write_changed(&roster.borrow().clone());
                            break;
                        }
                    }
                }
            })?;
        Ok(StateWriter {
            now: Some(now),
            thread: Some(thread),
        })
    }

    /// Writes an actor's state if it changed since the last write, and waits until it is
    /// written (an actor a reload removes or replaces: the one that follows restores it).
    pub fn write_now(&self, v: &Arc<ActorView>) {
        let (done, wait) = crossbeam_channel::bounded(1);
        if let Some(now) = &self.now {
            if now.send((v.clone(), done)).is_ok() {
                let _ = wait.recv();
            }
        }
    }

    /// Writes what changed since the last write, and ends the thread.
    pub fn finish(&mut self) {
        self.now = None;
        if let Some(t) = self.thread.take() {
            let _ = t.join();
        }
    }
}

impl Drop for StateWriter {
    fn drop(&mut self) {
        self.finish();
    }
}

/// The state writer's thread: where it writes, and the actors whose last write failed.
struct Keeper {
    dir: Option<PathBuf>,
    failing: Vec<String>,
}

impl Keeper {
    /// Writes the state of every actor whose state changed since its last good write. A write
    /// that fails is tried again at the next round (a disk that was full, a folder that was
    /// read-only, may take it then); the failure is said once, and said to be over when a
    /// write works again, so the next failure is said too.
    fn write_changed(&mut self, roster: &[Arc<ActorView>]) {
        for v in roster {
            let g = v.stats.state_gen.load(Ordering::Acquire);
            if g == v.stats.state_written.load(Ordering::Relaxed) {
                continue;
            }
            let name = &v.cfg.name;
            let was = self.failing.iter().position(|n| n == name);
            match (self.write(v), was) {
                (Ok(()), was) => {
                    v.stats.state_written.store(g, Ordering::Relaxed);
                    if let Some(i) = was {
                        self.failing.swap_remove(i);
                        tracing::info!("actor {name}: its state is kept again");
                    }
                }
                (Err(e), None) => {
                    self.failing.push(name.clone());
                    tracing::warn!(
                        "actor {name}: cannot keep its state: {e} (the daemon goes on; tried again each second, and said again once a write works)"
                    );
                }
                // Still failing: said already, and left unwritten to be tried again.
                (Err(_), Some(_)) => {}
            }
        }
    }

    fn write(&self, v: &ActorView) -> std::result::Result<(), String> {
        let (emotion, mix) = v.stats.mix(v.emotions.len());
        let calibration = v.stats.calibration();
        if let Some(p) = &v.cfg.calibration {
            let c = CalibrationFile {
                markers: v.markers.clone(),
                offset_mm: calibration.clone(),
            };
            let text = serde_json::to_vec_pretty(&c).map_err(|e| e.to_string())?;
            write_atomic(p, &text).map_err(|e| format!("{}: {e}", p.display()))?;
        }
        let Some(dir) = &self.dir else {
            return Ok(());
        };
        let s = SavedState {
            actor: v.cfg.name.clone(),
            emotion: v.emotions.get(emotion).cloned().unwrap_or_default(),
            mix: v.emotions.iter().cloned().zip(mix).collect(),
            markers: v.markers.clone(),
            calibration: if v.cfg.calibration.is_some() {
                Vec::new()
            } else {
                calibration
            },
        };
        let text = serde_json::to_vec_pretty(&s).map_err(|e| e.to_string())?;
        let path = state_path(dir, &v.cfg.name);
        write_atomic(&path, &text).map_err(|e| format!("{}: {e}", path.display()))
    }
}

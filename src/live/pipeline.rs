//! The synthesis thread.
//!
//! Contract: after start, a tick allocates nothing, takes no lock and never waits on I/O. Its
//! only system calls are the clocks and one absolute sleep to the next deadline (with
//! `[realtime] wait = "spin"`, an opt-in for an isolated processor, it polls the clock instead
//! while frames arrive). Input frames arrive through a
//! `ringbuf` SPSC ring and control messages through a bounded `crossbeam-channel`, both read
//! with non-blocking `try_` calls; weights leave through a second SPSC ring, and a full ring
//! drops the frame and counts it (it never waits). Tests prove the allocation part with a
//! counting allocator, for a tick and for the whole thread loop (`tests/no_alloc.rs`).
//!
//! Per tick (120 Hz on absolute deadlines, so the grid does not drift): resample the input at
//! `now - delay`, stabilise the head on the rig's stable markers, grow each emotion's expression
//! with the same engine `expressd synth` uses, add it to the face at the current intensities,
//! and solve blend-shape weights with the rig's bounded solver. A stalled stream holds, then
//! eases to neutral; when frames return the face eases back in.

use super::resample::{AutoDelay, Pushed, ResampleParams, Resampler, Sample};
use super::stats::{ActorStats, Stats};
use crate::model::Model;
use crate::rig::solve::{Solver, SolverParams};
use crate::rig::Rig;
use crate::synthesis::{Engine, PatchParams};
use ringbuf::traits::{Consumer, Producer};
use std::sync::atomic::{AtomicBool, AtomicU64, Ordering};
use std::sync::Arc;
use std::time::{Duration, Instant};

/// Most markers a frame may hold.
pub const MAX_MARKERS: usize = 256;
/// Most shapes a rig may have for live output.
pub const MAX_SHAPES: usize = 64;
/// Most actors one daemon holds (each has a slot; a slot's number names it on the rings).
pub const MAX_ACTORS: usize = 1024;

/// A marker frame on its way to the synthesis thread (markers in rig order, mm, NaN = missing).
#[derive(Clone, Copy)]
pub struct InFrame {
    /// The actor (slot) whose markers these are.
    pub actor: u32,
    /// Receive time, seconds since the daemon started.
    pub recv_s: f64,
    /// Sender capture time, microseconds (0 = unknown).
    pub capture_us: u64,
    /// Capture to receive, seconds, when the sender's clock can be compared with ours (NaN
    /// when it cannot).
    pub transit_s: f64,
    /// Sender frame number.
    pub frame_number: u32,
    /// The first frame of a new sequence (the sender started again): its capture clock is
    /// not the last one's.
    pub restart: bool,
    /// The capture's timecode, counted in frames at `timecode_rate` (with the fraction of a
    /// frame); NaN when the input carries none.
    pub timecode: f64,
    /// The timecode's rate (numerator, denominator).
    pub timecode_rate: (i32, i32),
    /// Positions.
    pub xyz: [f32; MAX_MARKERS * 3],
}

/// A capture timecode: frames since midnight at its rate (with the fraction of a frame), and
/// that rate (numerator, denominator).
pub type Timecode = (f64, (i32, i32));

impl InFrame {
    /// An empty frame.
    pub fn empty() -> Self {
        InFrame {
            actor: 0,
            recv_s: 0.0,
            capture_us: 0,
            transit_s: f64::NAN,
            frame_number: 0,
            restart: false,
            timecode: f64::NAN,
            timecode_rate: (0, 0),
            xyz: [f32::NAN; MAX_MARKERS * 3],
        }
    }
}

/// What a tick produced.
#[derive(Clone, Copy, Debug)]
pub struct OutFrame {
    /// The actor (slot) it is for.
    pub actor: u32,
    /// Tick number.
    pub tick: u64,
    /// Tick time, seconds since start.
    pub t_s: f64,
    /// Frame number of the newest input used.
    pub frame_number: u32,
    /// Capture time of the newest input used, microseconds.
    pub capture_us: u64,
    /// Receive time of the input frame that completed this output (seconds since start; NaN
    /// when stalled or empty).
    pub recv_s: f64,
    /// Capture to receive of the stream's earliest-arriving frames, seconds (NaN when the
    /// sender's clock cannot be compared with ours): the capture time of the instant shown is
    /// `t_s - delay_s - transit_s` on our clock.
    pub transit_s: f64,
    /// The resampler's delay for this frame, seconds.
    pub delay_s: f64,
    /// The capture timecode of the instant shown, in frames at `timecode_rate`; NaN when the
    /// input carries none.
    pub timecode: f64,
    /// The timecode's rate (numerator, denominator).
    pub timecode_rate: (i32, i32),
    /// Shapes in `weights`.
    pub n: usize,
    /// Weights, rig order.
    pub weights: [f32; MAX_SHAPES],
    /// Head position (m) and quaternion (x, y, z, w).
    pub head: Option<[f32; 7]>,
    /// The current emotion's intensity.
    pub intensity: f32,
    /// The current emotion (index into the engine's emotions).
    pub emotion: usize,
    /// Whether the input is live, stalled (held or easing), or absent.
    pub state: State,
}

impl OutFrame {
    /// A neutral frame with no weights yet (what the synthesis thread fills in).
    pub fn empty() -> Self {
        OutFrame {
            actor: 0,
            tick: 0,
            t_s: 0.0,
            frame_number: 0,
            capture_us: 0,
            recv_s: f64::NAN,
            transit_s: f64::NAN,
            delay_s: 0.0,
            timecode: f64::NAN,
            timecode_rate: (0, 0),
            n: 0,
            weights: [0.0; MAX_SHAPES],
            head: None,
            intensity: 0.0,
            emotion: 0,
            state: State::Neutral,
        }
    }
}

/// Input state of an output frame.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum State {
    /// Fresh input.
    Live,
    /// Input stalled: held, then eased to neutral.
    Stalled,
    /// Nothing received yet (or eased fully to neutral).
    Neutral,
}

/// Control messages to the synthesis thread.
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum Command {
    /// The current emotion's intensity, 0..1.
    Intensity(f32),
    /// Switch to this emotion (index).
    Expression(usize),
    /// Set one emotion's intensity (index, 0..1).
    Mix(usize, f32),
    /// Take the current pose as neutral.
    Calibrate,
}

/// Timing of stalls (from `[resample]`; the default is config/expressd.toml's).
#[derive(Debug, Clone, Copy)]
pub struct Timing {
    /// Synthesis rate, Hz.
    pub rate_hz: f64,
    /// Delay behind capture, seconds.
    pub delay_s: f64,
    /// Hold a stalled stream this long, seconds.
    pub hold_s: f64,
    /// Then ease to neutral over this long, seconds.
    pub ease_s: f64,
    /// Marker gaps bridged up to this, seconds.
    pub max_gap_s: f64,
    /// `delay = "auto"`: the range the delay keeps to, seconds (`delay_s` unused).
    pub auto: Option<(f64, f64)>,
}

impl From<&super::config::Resample> for Timing {
    fn from(r: &super::config::Resample) -> Self {
        Timing {
            rate_hz: r.rate_hz,
            delay_s: r.delay_ms * 1e-3,
            hold_s: r.hold_ms * 1e-3,
            ease_s: r.ease_ms * 1e-3,
            max_gap_s: r.max_gap_ms * 1e-3,
            auto: (r.delay == super::config::DelayMode::Auto)
                .then_some((r.delay_min_ms * 1e-3, r.delay_max_ms * 1e-3)),
        }
    }
}

impl Default for Timing {
    fn default() -> Self {
        (&super::config::Resample::default()).into()
    }
}

/// Everything one tick needs, preallocated. Deterministic: the same inputs and commands give
/// the same output, which is how the tests drive it without threads.
pub struct Core {
    timing: Timing,
    resampler: Resampler,
    engine: Option<Engine>,
    solver: Solver,
    /// For each model marker, its index in the rig's markers (marker space).
    model_to_rig: Vec<usize>,
    /// (model shape, rig shape) pairs (weight space: the expression is added to the weights).
    shape_map: Vec<(usize, usize)>,
    /// The expression per rig shape this tick (weight space), preallocated.
    expr_w: Vec<f32>,
    /// Weights input: this tick's input weights per rig shape, preallocated.
    input_w: Vec<f32>,
    /// The model's shapes the rig lacks (weight space; their expression is left out).
    missing_shapes: Vec<String>,
    frame: Vec<f32>,
    face: Vec<f64>,
    offset: Vec<f64>,
    intensities: Vec<f32>,
    emotion: usize,
    clock_offset: Option<f64>,
    newest: (u32, u64, f64),
    ease_in: f64,
    last_weights: Vec<f32>,
    /// (mapped capture time, receive time, transit) of recent frames, newest last, fixed size.
    arrivals: [(f64, f64, f64); super::resample::HISTORY],
    n_arrivals: usize,
    /// Index of the oldest of `arrivals` (a ring: no shifting per frame).
    arrivals_head: usize,
    calibrate: bool,
    /// Set when a calibration has changed `offset` (until [`Core::take_calibrated`]).
    calibrated: bool,
    rig_neutral: Vec<f64>,
    n_shapes: usize,
    /// The delay now, seconds, and what moves it when it is automatic.
    delay_s: f64,
    auto: Option<AutoDelay>,
    /// Weights input (Live Link Face): for each rig shape, its index among the input frame's
    /// ARKit shapes; the frame is those 52 weights, then head yaw, pitch and roll. `None` =
    /// markers in.
    weights_in: Option<Vec<Option<usize>>>,
    /// The newest frame's timecode (frames), its rate, and its instant on our clock.
    timecode: (f64, (i32, i32), f64),
}

/// The width of a weights-input frame: the 52 ARKit shapes, head yaw, pitch and roll, and two
/// zeros (the resampler takes values in threes).
pub const WEIGHTS_IN: usize = crate::shapes::COUNT + 5;

impl Core {
    /// A core for a rig (and, when its markers are all in the rig, a model for expression).
    pub fn new(
        rig: &Rig,
        model: Option<&Model>,
        emotion: &str,
        intensity: f32,
        seed: u64,
        timing: Timing,
    ) -> crate::Result<Core> {
        if rig.markers.len() > MAX_MARKERS || rig.shapes.len() > MAX_SHAPES {
            return Err(crate::Error::Usage(format!(
                "the live pipeline holds at most {MAX_MARKERS} markers and {MAX_SHAPES} shapes; the rig has {} and {}",
                rig.markers.len(),
                rig.shapes.len()
            )));
        }
        let solver = Solver::new(rig, &rig.markers, SolverParams::default())
            .map_err(|m| crate::Error::Usage(format!("rig lacks {m:?}")))?;
        let mut engine = None;
        let mut model_to_rig = Vec::new();
        let mut intensities = Vec::new();
        let mut current = 0;
        let mut shape_map = Vec::new();
        let mut missing_shapes = Vec::new();
        if let Some(model) = model {
            let map: Option<Vec<usize>> = if model.is_weights() {
                for (k, s) in model.shapes.iter().enumerate() {
                    match rig.shapes.iter().position(|x| x == s) {
                        Some(r) => shape_map.push((k, r)),
                        None => missing_shapes.push(s.clone()),
                    }
                }
                Some(Vec::new())
            } else {
                model
                    .markers
                    .iter()
                    .map(|l| rig.markers.iter().position(|x| x == l))
                    .collect()
            };
            if let Some(map) = map {
                let emotions: Vec<String> = model.emotions.keys().cloned().collect();
                current = emotions.iter().position(|e| e == emotion).ok_or_else(|| {
                    crate::Error::Usage(format!(
                        "the model has no emotion {emotion:?} (it has {emotions:?})"
                    ))
                })?;
                intensities = vec![0.0; emotions.len()];
                intensities[current] = intensity;
                engine = Some(Engine::new(model, &emotions, PatchParams::default(), seed)?);
                model_to_rig = map;
            }
        }
        let m3 = rig.markers.len() * 3;
        Ok(Core {
            timing,
            resampler: Resampler::new(
                rig.markers.len(),
                ResampleParams {
                    max_gap_s: timing.max_gap_s,
                },
            ),
            engine,
            solver,
            model_to_rig,
            shape_map,
            expr_w: vec![0.0; rig.shapes.len()],
            input_w: vec![0.0; rig.shapes.len()],
            missing_shapes,
            frame: vec![f32::NAN; m3],
            face: vec![0.0; m3],
            offset: vec![0.0; m3],
            intensities,
            emotion: current,
            clock_offset: None,
            newest: (0, 0, f64::NAN),
            ease_in: 1.0,
            last_weights: vec![0.0; rig.shapes.len()],
            arrivals: [(0.0, 0.0, f64::NAN); super::resample::HISTORY],
            n_arrivals: 0,
            arrivals_head: 0,
            calibrate: false,
            calibrated: false,
            rig_neutral: rig.neutral.clone(),
            n_shapes: rig.shapes.len(),
            delay_s: timing.auto.map_or(timing.delay_s, |(_, max)| max),
            auto: timing.auto.map(|(min, max)| AutoDelay::new(min, max)),
            weights_in: None,
            timecode: (f64::NAN, (0, 0), 0.0),
        })
    }

    /// A core whose input is ARKit weights and head angles (Live Link Face), not markers: each
    /// input frame is [`WEIGHTS_IN`] values, resampled as markers are; the rig names the
    /// shapes sent (those not among ARKit's are sent as 0). Expression needs a weight-space
    /// model; a marker-space one is refused.
    pub fn weights_input(
        rig: &Rig,
        model: Option<&Model>,
        emotion: &str,
        intensity: f32,
        seed: u64,
        timing: Timing,
    ) -> crate::Result<Core> {
        if let Some(m) = model.filter(|m| !m.is_weights()) {
            return Err(crate::Error::Usage(format!(
                "Live Link Face input carries weights, not markers: expression needs a weight-space model (expressd analyze --space weights), and this one is in marker space ({} markers)",
                m.markers.len()
            )));
        }
        let mut core = Core::new(rig, model, emotion, intensity, seed, timing)?;
        core.resampler = Resampler::new(
            WEIGHTS_IN / 3,
            ResampleParams {
                max_gap_s: timing.max_gap_s,
            },
        );
        core.frame = vec![f32::NAN; WEIGHTS_IN];
        core.weights_in = Some(
            rig.shapes
                .iter()
                .map(|s| {
                    crate::shapes::ARKIT
                        .iter()
                        .position(|a| a.eq_ignore_ascii_case(s))
                })
                .collect(),
        );
        Ok(core)
    }

    /// Whether the input is weights (Live Link Face) rather than markers.
    pub fn takes_weights(&self) -> bool {
        self.weights_in.is_some()
    }

    /// The model's shapes the rig lacks (weight space; their expression is left out).
    pub fn missing_shapes(&self) -> &[String] {
        &self.missing_shapes
    }

    /// The engine's emotions (empty when expression is off).
    pub fn emotions(&self) -> &[String] {
        self.engine.as_ref().map_or(&[], |e| e.emotions())
    }

    /// Each emotion's intensity, in the order of [`Core::emotions`].
    pub fn intensities(&self) -> &[f32] {
        &self.intensities
    }

    /// The current emotion (index into [`Core::emotions`]).
    pub fn emotion(&self) -> usize {
        self.emotion
    }

    /// The calibration: what is taken off each marker coordinate of the stabilised face
    /// (rig order, mm; zeros until a calibration).
    pub fn calibration(&self) -> &[f64] {
        &self.offset
    }

    /// Sets the calibration (a saved one, restored at start); a length other than the rig's
    /// markers times 3 is refused.
    pub fn set_calibration(&mut self, offset: &[f64]) -> bool {
        if offset.len() != self.offset.len() || offset.iter().any(|v| !v.is_finite()) {
            return false;
        }
        self.offset.copy_from_slice(offset);
        true
    }

    /// Whether a calibration changed the offset since the last call.
    pub fn take_calibrated(&mut self) -> bool {
        std::mem::take(&mut self.calibrated)
    }

    /// The solver (for its counters).
    pub fn solver(&self) -> &Solver {
        &self.solver
    }

    /// Whether expression can be added (a model fits the rig's markers).
    pub fn expression_on(&self) -> bool {
        self.engine.is_some()
    }

    /// The resampler's delay now, seconds.
    pub fn delay(&self) -> f64 {
        self.delay_s
    }

    /// Whether the tick at `t` can be computed now, before its deadline: the frames either side
    /// of its instant are held and no frame can still arrive between them (see
    /// [`Resampler::ready`]; with the automatic delay, also at the instant the delay could
    /// shrink to by then).
    pub fn ready(&self, t: f64) -> bool {
        let ts = t - self.delay_s;
        let shrink = if self.auto.is_some() {
            super::resample::AUTO_SHRINK / self.timing.rate_hz
        } else {
            0.0
        };
        self.resampler.ready(ts, t) && (shrink == 0.0 || self.resampler.ready(ts + shrink, t))
    }

    /// The soonest the stream's next frame can come, seconds since start (see
    /// [`Resampler::next_at`]).
    pub fn next_frame_at(&self) -> f64 {
        self.resampler.next_at()
    }

    /// Takes an input frame (markers already in rig order); false when it came too late
    /// to be used (its instant has been sampled already, or it repeats one held).
    pub fn push(&mut self, f: &InFrame) -> bool {
        // Sender clock -> ours: the smallest observed latency, following slow drift upwards.
        let cap = if f.capture_us == 0 {
            f.recv_s
        } else {
            f.capture_us as f64 * 1e-6
        };
        let d = f.recv_s - cap;
        if f.restart {
            // A sender that started again has a clock of its own.
            self.clock_offset = None;
            if let Some(a) = self.auto.as_mut() {
                a.restart();
            }
        }
        let off = match self.clock_offset {
            None => d,
            Some(o) if d < o => d,
            Some(o) => o + (d - o) * 1e-3,
        };
        self.clock_offset = Some(off);
        let m3 = self.frame.len();
        let pushed = self.resampler.push(cap + off, &f.xyz[..m3]);
        if pushed == Pushed::TooLate {
            return false;
        }
        if pushed == Pushed::Newest {
            self.newest = (f.frame_number, f.capture_us, f.recv_s);
            self.timecode = (f.timecode, f.timecode_rate, cap + off);
        }
        if let Some(a) = self.auto.as_mut() {
            a.arrival(cap + off, f.recv_s, pushed == Pushed::Newest);
        }
        let h = self.arrivals.len();
        if self.n_arrivals == h {
            self.arrivals_head = (self.arrivals_head + 1) % h;
            self.n_arrivals -= 1;
        }
        self.arrivals[(self.arrivals_head + self.n_arrivals) % h] =
            (cap + off, f.recv_s, f.transit_s);
        self.n_arrivals += 1;
        true
    }

    /// Applies a control message.
    pub fn command(&mut self, c: Command) {
        match c {
            Command::Intensity(v) => {
                if let Some(x) = self.intensities.get_mut(self.emotion) {
                    *x = v.clamp(0.0, 1.0);
                }
            }
            Command::Expression(i) if i < self.intensities.len() => {
                let v = self.intensities[self.emotion];
                self.intensities.iter_mut().for_each(|x| *x = 0.0);
                self.emotion = i;
                self.intensities[i] = v;
            }
            Command::Mix(i, v) => {
                if let Some(x) = self.intensities.get_mut(i) {
                    *x = v.clamp(0.0, 1.0);
                }
            }
            Command::Calibrate => self.calibrate = true,
            Command::Expression(_) => {}
        }
    }

    /// One output frame at time `t` (seconds since start). Allocates nothing.
    pub fn tick(&mut self, tick: u64, t: f64, out: &mut OutFrame) {
        if let Some(a) = self.auto.as_mut() {
            self.delay_s = a.step(t, 1.0 / self.timing.rate_hz);
        }
        let state = self.resampler.sample(t - self.delay_s, &mut self.frame);
        let mut fade = 1.0f64;
        let mut st = State::Live;
        match state {
            Sample::Empty => {
                fade = 0.0;
                st = State::Neutral;
            }
            Sample::Stalled(age) if age > self.timing.hold_s => {
                let u = ((age - self.timing.hold_s) / self.timing.ease_s.max(1e-6)).min(1.0);
                fade = 1.0 - u * u * (3.0 - 2.0 * u);
                st = if fade <= 0.0 {
                    State::Neutral
                } else {
                    State::Stalled
                };
                self.ease_in = 0.0;
            }
            Sample::Stalled(_) => st = State::Stalled,
            Sample::Live => {}
        }
        if st == State::Live && self.ease_in < 1.0 {
            // Resuming after a stall: ease back in over the same time it took to ease out.
            self.ease_in = (self.ease_in
                + 1.0 / (self.timing.ease_s.max(1e-6) * self.timing.rate_hz))
                .min(1.0);
            fade = self.ease_in;
        }
        // Expression advances whatever the input does; emotions dialled to zero stand still.
        let disp = self
            .engine
            .as_mut()
            .map(|e| e.step_active(&self.intensities));
        let mut solved = false;
        if let (true, Some(map)) = (fade > 0.0, &self.weights_in) {
            // Weights in: the input's weights stand for the solve, its angles for the pose.
            if self.frame.iter().all(|v| v.is_finite()) {
                for (k, i) in map.iter().enumerate() {
                    self.input_w[k] = i.map_or(0.0, |i| self.frame[i]);
                }
                let c = crate::shapes::COUNT;
                let q = super::livelink::head_rotation([
                    self.frame[c],
                    self.frame[c + 1],
                    self.frame[c + 2],
                ]);
                out.head = Some([0.0, 0.0, 0.0, q[0], q[1], q[2], q[3]]);
                solved = true;
            }
            self.calibrate = false;
        } else if fade > 0.0 {
            if let Some(to_face) = self.solver.fit_head(&self.frame) {
                let pose = to_face.inverse();
                let m = self.frame.len() / 3;
                for k in 0..m {
                    let p = [
                        self.frame[3 * k],
                        self.frame[3 * k + 1],
                        self.frame[3 * k + 2],
                    ];
                    if p[0].is_finite() {
                        let q = to_face.apply(p);
                        for a in 0..3 {
                            self.face[3 * k + a] =
                                q[a] as f64 - self.rig_neutral[3 * k + a] - self.offset[3 * k + a];
                        }
                    } else {
                        self.face[3 * k..3 * k + 3].fill(f64::NAN);
                    }
                }
                if self.calibrate {
                    for i in 0..self.face.len() {
                        if self.face[i].is_finite() {
                            self.offset[i] += self.face[i];
                            self.face[i] = 0.0;
                        }
                    }
                    self.calibrate = false;
                    self.calibrated = true;
                }
                if let Some(d) = disp {
                    for (k, &r) in self.model_to_rig.iter().enumerate() {
                        for a in 0..3 {
                            self.face[3 * r + a] += d[3 * k + a] as f64;
                        }
                    }
                }
                self.solver.solve_face(&self.face);
                let q = pose.quaternion();
                out.head = Some([
                    (pose.t.x * 1e-3) as f32,
                    (pose.t.y * 1e-3) as f32,
                    (pose.t.z * 1e-3) as f32,
                    q[0] as f32,
                    q[1] as f32,
                    q[2] as f32,
                    q[3] as f32,
                ]);
                solved = true;
            }
        }
        // Weight space: the expression is added to the solved weights (clamped to [0, 1]).
        self.expr_w.fill(0.0);
        if let Some(d) = disp {
            for &(k, r) in &self.shape_map {
                self.expr_w[r] = d[k];
            }
        }
        let solve = self.solver.weights();
        for k in 0..self.n_shapes {
            let w = if self.weights_in.is_some() {
                self.input_w[k]
            } else {
                solve[k] as f32
            };
            let v = if solved {
                (w + self.expr_w[k]).clamp(0.0, 1.0)
            } else {
                self.last_weights[k]
            };
            out.weights[k] = v * fade as f32;
            if solved {
                self.last_weights[k] = v;
            }
        }
        if !solved && fade <= 0.0 {
            out.head = None;
        }
        out.n = self.n_shapes;
        out.tick = tick;
        out.t_s = t;
        out.frame_number = self.newest.0;
        out.capture_us = self.newest.1;
        // Latency is measured from the arrival of the frame that completed this output (the
        // first one at or after the sampled instant); stalled frames have none.
        let ts = t - self.delay_s;
        out.recv_s = f64::NAN;
        out.transit_s = f64::NAN;
        out.delay_s = self.delay_s;
        if st == State::Live {
            // The earliest frame at or after the sampled instant (frames out of order make
            // the arrivals' order differ from their instants').
            let h = self.arrivals.len();
            let mut best = f64::INFINITY;
            for k in 0..self.n_arrivals {
                let (m, r, tr) = self.arrivals[(self.arrivals_head + k) % h];
                if m >= ts - 1e-9 && m < best {
                    best = m;
                    out.recv_s = r;
                    // The network's share of the instant shown: that frame's transit less its
                    // lateness (how much later than the stream's earliest frames it came).
                    out.transit_s = tr - (r - m);
                }
            }
        }
        // The timecode of the instant shown: the newest frame's, moved on at its rate.
        let (tc, rate, at) = self.timecode;
        out.timecode = f64::NAN;
        out.timecode_rate = rate;
        if st != State::Neutral && tc.is_finite() && rate.0 > 0 && rate.1 > 0 {
            out.timecode = tc + (ts - at) * rate.0 as f64 / rate.1 as f64;
        }
        out.intensity = self.intensities.get(self.emotion).copied().unwrap_or(0.0);
        out.emotion = self.emotion;
        out.state = st;
    }
}

/// CPU time the calling thread has used, nanoseconds (the clock the cost figures use: time the
/// thread was preempted by other work on the machine is not the synthesis' cost); 0 when the
/// clock cannot be read.
pub fn thread_cpu_ns() -> u64 {
    let mut ts = libc::timespec {
        tv_sec: 0,
        tv_nsec: 0,
    };
    // SAFETY: clock_gettime writes one timespec through a valid pointer to a local.
    let r = unsafe { libc::clock_gettime(libc::CLOCK_THREAD_CPUTIME_ID, &mut ts) };
    if r == 0 {
        ts.tv_sec as u64 * 1_000_000_000 + ts.tv_nsec as u64
    } else {
        0
    }
}

/// How the synthesis thread waits for its next tick (`[realtime] wait`).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, serde::Serialize, serde::Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum Wait {
    /// Sleep to the absolute deadline: the processor idles between ticks (the default).
    #[default]
    Sleep,
    /// While frames arrive, poll the clock until the deadline: the thread's processor never
    /// idles during a performance; costs that processor's whole time while frames flow (for an
    /// isolated processor, `[realtime] synth_cpu`). With no frame for [`SPIN_QUIET`], it
    /// sleeps as [`Wait::Sleep`] does until frames come again.
    Spin,
}

/// How long after the last input frame a [`Wait::Spin`] thread goes on polling the clock
/// before it sleeps between ticks: longer than any gap in a live stream (a 60 Hz source's
/// frames are 17 ms apart), short enough that a stopped performance stops costing a processor.
pub const SPIN_QUIET: Duration = Duration::from_secs(1);

/// Waits for the synthesis thread's deadlines as `[realtime] wait` says. Allocates nothing.
#[derive(Debug, Clone)]
struct Pacer {
    wait: Wait,
    /// When the last input frame came ([`Pacer::input_arrived`]).
    last_input: Option<Instant>,
}

impl Pacer {
    fn new(wait: Wait) -> Self {
        Pacer {
            wait,
            last_input: None,
        }
    }

    /// Input frames came at `at`: with [`Wait::Spin`], the pacer polls the clock between
    /// ticks until [`SPIN_QUIET`] after the last of them.
    fn input_arrived(&mut self, at: Instant) {
        self.last_input = Some(at);
    }

    fn spinning(&self, now: Instant) -> bool {
        self.wait == Wait::Spin
            && self
                .last_input
                .is_some_and(|at| now.saturating_duration_since(at) < SPIN_QUIET)
    }

    /// Returns at `deadline` (at once if it has passed): polling the clock when spinning,
    /// else one absolute sleep (the thread's timer slack is the least there is).
    fn wait_until(&mut self, deadline: Instant) {
        let now = Instant::now();
        if deadline <= now {
            return;
        }
        if self.spinning(now) {
            while Instant::now() < deadline {
                std::hint::spin_loop();
            }
        } else {
            super::realtime::sleep_until(deadline);
        }
    }
}

/// One actor as the synthesis thread holds it: its slot (which names it on the rings and in
/// control), its core, and the counters it publishes for the status line and the state file.
pub struct Actor {
    /// Slot, below [`MAX_ACTORS`].
    pub slot: usize,
    /// The actor's synthesis.
    pub core: Core,
    /// What it publishes.
    pub stats: Arc<ActorStats>,
    /// Its outputs' steps: an output sends every `step`th tick (the synthesis rate over the
    /// output's). The thread wakes for the ticks some output sends and ticks the ones between
    /// with them (empty: every tick).
    pub steps: Vec<u64>,
}

/// The first tick at or after `k` that an output sending every `step`th tick sends (`step - 1`,
/// `2 step - 1`, ...).
pub fn sent_from(k: u64, step: u64) -> u64 {
    let step = step.max(1);
    k + (step - 1 - k % step) % step
}

/// Two ticks' work below this (one wake-up's at the default 60 Hz output) is done at
/// the deadline: it is over before the sender looks for the frames (0.3 ms after the deadline),
/// and waking early would mean a second wake-up for an actor whose frame is not in yet.
pub const EARLY_FROM: Duration = Duration::from_micros(250);

/// Wake-ups in a row whose work says a thread has many actors (or no longer has) before it
/// acts so: a sixth of a second at the default 60 Hz output, a twelfth at 120 Hz.
const MANY_AFTER: u32 = 10;

/// Whether a synthesis thread has many actors, from each wake-up's work per tick (its own
/// time): it turns after [`MANY_AFTER`] wake-ups in a row that say the other.
#[derive(Debug, Default)]
struct Many {
    many: bool,
    streak: u32,
}

impl Many {
    /// One wake-up's work per tick; whether the thread has many actors now.
    fn observe(&mut self, work: Duration) -> bool {
        self.streak = if (work * 2 > EARLY_FROM) != self.many {
            self.streak + 1
        } else {
            0
        };
        if self.streak >= MANY_AFTER {
            (self.many, self.streak) = (!self.many, 0);
        }
        self.many
    }
}

/// How often a thread of many actors looks again whether the sender has taken its frames,
/// before it computes the next tick's ready actors.
const GIVE_WAY_POLL: Duration = Duration::from_micros(100);

/// How long after a frame can first come a thread waiting for it looks (its way from the
/// socket to the thread's ring).
const ARRIVAL_MARGIN: Duration = Duration::from_micros(150);

/// The most ticks one wake-up computes (with an output at 10 Hz, a wake-up every fourth tick
/// rather than every twelfth: the rings hold a batch with room to spare).
pub const MAX_BATCH: u64 = 4;

impl Actor {
    /// Publishes the emotion and every emotion's intensity (after control), and marks the
    /// actor's state changed.
    fn publish_mix(&self) {
        let st = &self.stats;
        st.emotion.store(self.core.emotion(), Ordering::Relaxed);
        for (slot, &v) in st.mix.iter().zip(self.core.intensities()) {
            slot.store(v.to_bits(), Ordering::Relaxed);
        }
        st.state_gen.fetch_add(1, Ordering::Release);
    }

    /// Publishes the calibration after it changed.
    fn publish_calibration(&self) {
        let st = &self.stats;
        for (slot, &v) in st.calibration.iter().zip(self.core.calibration()) {
            slot.store(v.to_bits(), Ordering::Relaxed);
        }
        st.state_gen.fetch_add(1, Ordering::Release);
    }
}

/// A change to a synthesis thread's actors (a reload that adds or removes `[[actor]]`s).
pub enum Change {
    /// Take this actor into its slot.
    Add(Box<Actor>),
    /// Give the actor in this slot back (on the `retired` channel, to be freed off the thread).
    Remove(usize),
}

/// A synthesis thread's connections: its actors' frames in, control and changes in, the
/// actors it lets go, and the weights out.
pub struct Links<I, O> {
    /// Input frames (tagged with their actor's slot).
    pub input: I,
    /// Commands for one actor (its slot).
    pub control: crossbeam_channel::Receiver<(usize, Command)>,
    /// Actors added and removed.
    pub changes: crossbeam_channel::Receiver<Change>,
    /// Removed actors go back here (freeing them is not the synthesis thread's work).
    pub retired: crossbeam_channel::Sender<Box<Actor>>,
    /// Output frames (tagged).
    pub output: O,
    /// How long before a deadline the thread wakes to compute the actors whose frames are in,
    /// nanoseconds (0: at the deadline, as with few actors); its sender wakes as early.
    pub early_ns: Arc<AtomicU64>,
}

/// A synthesis thread's actors, by slot. Every slot exists from the start, so taking an
/// actor in on the thread never allocates.
pub struct Cast {
    table: Vec<Option<Box<Actor>>>,
    /// The slots in use, in order.
    order: Vec<usize>,
    /// By slot, the first tick its actor has not computed.
    done: Vec<u64>,
}

impl Cast {
    /// The actors a thread starts with (made before it starts: this allocates).
    pub fn new(actors: Vec<Box<Actor>>) -> Cast {
        let mut table: Vec<Option<Box<Actor>>> = (0..MAX_ACTORS).map(|_| None).collect();
        let mut order: Vec<usize> = Vec::with_capacity(MAX_ACTORS);
        for a in actors {
            let slot = a.slot;
            if slot < MAX_ACTORS && table[slot].is_none() {
                order.push(slot);
                table[slot] = Some(a);
            }
        }
        order.sort_unstable();
        Cast {
            table,
            order,
            done: vec![0; MAX_ACTORS],
        }
    }

    /// Whether some actor has not computed `tick` yet.
    fn owes(&self, tick: u64) -> bool {
        self.order.iter().any(|&s| self.done[s] <= tick)
    }

    /// Control, changes and input frames that have come, without waiting; `next` is the first
    /// tick not yet computed for every actor (where an actor taken in starts).
    fn intake<I: Consumer<Item = InFrame>, O>(
        &mut self,
        links: &mut Links<I, O>,
        stats: &Stats,
        next: u64,
    ) -> bool {
        let Cast { table, order, done } = self;
        // Control before changes: a command sent before an actor is removed reaches it.
        while let Ok((slot, c)) = links.control.try_recv() {
            if let Some(a) = table.get_mut(slot).and_then(Option::as_mut) {
                a.core.command(c);
                a.publish_mix();
            }
        }
        while let Ok(c) = links.changes.try_recv() {
            match c {
                Change::Add(a) => {
                    let slot = a.slot;
                    if slot < MAX_ACTORS && table[slot].is_none() {
                        let at = order.partition_point(|&s| s < slot);
                        order.insert(at, slot);
                        table[slot] = Some(a);
                        done[slot] = next;
                    } else {
                        let _ = links.retired.try_send(a);
                    }
                }
                Change::Remove(slot) => {
                    if let Some(a) = table.get_mut(slot).and_then(Option::take) {
                        order.retain(|&s| s != slot);
                        let _ = links.retired.try_send(a);
                    }
                }
            }
        }
        // Read the frames in place (a frame is 3 KB: no copies out of the ring).
        let mut n_in = 0;
        for f in links.input.iter() {
            match table.get_mut(f.actor as usize).and_then(Option::as_mut) {
                Some(a) => {
                    if !a.core.push(f) {
                        // Its instant was sampled before it came (or it repeats one held).
                        stats.late.fetch_add(1, Ordering::Relaxed);
                        a.stats.late.fetch_add(1, Ordering::Relaxed);
                    }
                }
                // An actor removed while its frames were on their way.
                None => {
                    stats.unclaimed.fetch_add(1, Ordering::Relaxed);
                }
            }
            n_in += 1;
        }
        links.input.skip(n_in);
        n_in > 0
    }

    /// Computes, oldest first, each actor's ticks up to `last` from the first it has not
    /// computed. Before `last`'s deadline (`early`), an actor whose frames for `last` may still
    /// come leaves that tick for a later look. How many actors computed `last`, how many left
    /// it, the soonest the frames those wait for can all have come (seconds since start), and
    /// the thread time the call's ticks took (ns). `cost` gathers each tick's wall and thread
    /// time, recorded once a tick is done.
    fn compute<I, O: Producer<Item = OutFrame>>(
        &mut self,
        (next, last, rate_hz): (u64, u64, f64),
        early: bool,
        out: &mut OutFrame,
        links: &mut Links<I, O>,
        stats: &Stats,
        cost: &mut (u64, u64),
    ) -> (usize, usize, f64, u64) {
        let Cast { table, order, done } = self;
        let (mut computed, mut left, mut wait_for) = (0, 0, f64::NEG_INFINITY);
        let mut cpu = 0;
        for tick in next..=last {
            let (t0, c0) = (Instant::now(), thread_cpu_ns());
            // Actors that computed this tick in this call.
            let mut now_done = order.is_empty();
            let t = tick as f64 / rate_hz;
            for &slot in order.iter() {
                let Some(a) = table[slot].as_mut() else {
                    continue;
                };
                if done[slot] > tick {
                    continue;
                }
                if early && tick == last && !a.core.ready(t) {
                    left += 1;
                    // (None for an actor with fewer than two frames held, as when its stream
                    // has just joined: it is left for the deadline.)
                    let next = a.core.next_frame_at();
                    if next.is_finite() {
                        wait_for = wait_for.max(next);
                    }
                    continue;
                }
                computed += usize::from(tick == last);
                now_done = true;
                done[slot] = tick + 1;
                a.core.tick(tick, t, out);
                if out.state == State::Stalled {
                    // Sent from the newest frame held: the next one had not come in time.
                    stats.held.fetch_add(1, Ordering::Relaxed);
                    a.stats.held.fetch_add(1, Ordering::Relaxed);
                }
                a.stats
                    .delay_us
                    .store((out.delay_s * 1e6) as u64, Ordering::Relaxed);
                if a.core.take_calibrated() {
                    a.publish_calibration();
                }
                out.actor = slot as u32;
                if links.output.try_push(*out).is_err() {
                    stats.drop_output_ring.fetch_add(1, Ordering::Relaxed);
                }
            }
            // Both clocks are read before either figure is recorded (recording is not the
            // tick's).
            let (t1, c1) = (Instant::now(), thread_cpu_ns());
            cost.0 += (t1 - t0).as_nanos() as u64;
            cost.1 += c1.saturating_sub(c0);
            cpu += c1.saturating_sub(c0);
            // A tick is recorded once, by the call that completes it (a tick whose actors were
            // computed over several wake-ups is recorded as their sum).
            if now_done && (tick < last || left == 0) {
                stats.record_synth(cost.0);
                stats.synth_cpu.record(cost.1);
                stats.ticks.fetch_add(1, Ordering::Relaxed);
                *cost = (0, 0);
            }
        }
        (computed, left, wait_for, cpu)
    }
}

/// Runs a synthesis thread until `stop` is set: ticks every actor, in slot order, on absolute
/// deadlines of one grid at `rate_hz`, reading input and control without waiting and writing
/// output without waiting.
///
/// It wakes only for the ticks an output sends (with the default 60 Hz output at 120 Hz
/// synthesis, every second tick) and computes the ticks since its last wake-up then, oldest
/// first: the sender reads them together anyway (it averages them into the frame it sends),
/// so what is sent and when are the same, for half the wake-ups (on the machines in
/// BENCHMARKS.md a wake-up cost as much again as a tick). A frame that arrives between two
/// ticks of a batch is in time for both.
///
/// A thread of many actors wakes for every tick (the batch above would be a pass twice as
/// long, all of it when every actor's frames arrive) and early: as long before the deadline as
/// a tick's recent work took (its largest, fading by 1% a wake-up, and a quarter more, at most
/// half a period), and computes each actor whose frames for the deadline's instant are all in
/// ([`Core::ready`]), the others at the deadline. The sender wakes as early and sends each
/// frame as it comes, so a stage's actors go out from the deadline's instant, less the lead,
/// rather than its last actors a whole pass after it. Two ticks' work (the thread's own time)
/// under [`EARLY_FROM`] is done in batches at the deadline, and so are the next 15 ticks after
/// an early wake-up for which no actor's frames were in (it would only have added a wake-up).
/// The thread turns from one way to the other after [`MANY_AFTER`] wake-ups in a row that say
/// so. The moving average of wall time it had before could let one actor's passes, slowed by
/// a loaded machine, turn it to waking early (the likely cause of two CI runs whose one-actor
/// thread woke 99 and 151 times a second where 60 and 120 were due).
pub fn run(
    wait: Wait,
    rate_hz: f64,
    mut cast: Cast,
    mut links: Links<impl Consumer<Item = InFrame>, impl Producer<Item = OutFrame>>,
    stats: Arc<Stats>,
    start: Instant,
    stop: Arc<AtomicBool>,
) {
    let period = Duration::from_secs_f64(1.0 / rate_hz);
    let mut out = OutFrame::empty();
    let mut pacer = Pacer::new(wait);
    let first = Instant::now().duration_since(start).as_secs_f64();
    // The next tick to compute.
    let mut next = (first * rate_hz).ceil() as u64;
    cast.done.fill(next);
    // The largest recent work of one tick (fading), and how early to wake before a deadline.
    let (mut peak, mut lead) = (Duration::ZERO, Duration::ZERO);
    // Whether the thread has many actors (one actor's slow ticks, after a sleep left its
    // caches cold or while the machine is loaded, do not make it so).
    let mut many = Many::default();
    // Wake-ups left before waking early again.
    let mut quiet = 0u32;
    // A tick's figures as they gather over its wake-ups: wall and thread time recorded once
    // it is done, and the work and actors computed for it ahead, at the previous deadline.
    let mut cost = (0, 0);
    let (mut ahead_took, mut ahead_computed, mut ahead_cpu) = (Duration::ZERO, 0, 0);
    while !stop.load(Ordering::Relaxed) {
        // This wake-up's last tick: the first that some output sends.
        let last = cast
            .order
            .iter()
            .filter_map(|&s| cast.table[s].as_ref())
            .flat_map(|a| a.steps.iter().map(|&st| sent_from(next, st)))
            .min()
            .unwrap_or(next)
            .min(next + MAX_BATCH - 1);
        // Many actors: every tick at its own time, not two at the second's (the ticks between
        // sent ones were computed at the sent one's deadline: a pass twice as long, all of it
        // when the frames of every actor arrive).
        let last = if lead > Duration::ZERO { next } else { last };
        let deadline = start + period.mul_f64(last as f64);
        let now = Instant::now();
        // Every actor computed ahead: only the deadline's wake-up, for the next tick's.
        let early = match quiet {
            0 if cast.owes(last) => deadline.checked_sub(lead).unwrap_or(deadline),
            _ => deadline,
        };
        if early > now {
            pacer.wait_until(early);
        } else if now > deadline && now - deadline > period * 4 {
            // Far behind (the machine stalled us): skip to the present rather than burst.
            let behind = ((now - deadline).as_secs_f64() * rate_hz) as u64;
            stats
                .overruns
                .fetch_add(last - next + behind, Ordering::Relaxed);
            next = last + behind;
            cast.done.fill(next);
            (cost, ahead_took, ahead_computed, ahead_cpu) = ((0, 0), Duration::ZERO, 0, 0);
            continue;
        }
        let woke = Instant::now();
        if cast.intake(&mut links, &stats, next) {
            pacer.input_arrived(woke);
        }
        let span = (next, last, rate_hz);
        let before = woke < deadline && quiet == 0;
        let (computed, mut left, wait_for, mut cpu) =
            cast.compute(span, before, &mut out, &mut links, &stats, &mut cost);
        let mut computed = computed + std::mem::take(&mut ahead_computed);
        cpu += std::mem::take(&mut ahead_cpu);
        let mut took = woke.elapsed() + std::mem::take(&mut ahead_took);
        // The actors left wait for frames that cannot come before they are captured: when
        // that is well before the deadline, look again just after it (a frame that bridges
        // a hidden marker comes a period after the one that completed the instant; computing
        // those actors at the deadline put them behind the whole tick's sending).
        let look = Duration::try_from_secs_f64(wait_for.max(0.0))
            .ok()
            .map(|w| start + w + ARRIVAL_MARGIN)
            .filter(|&l| left > 0 && before && l > woke && l + ARRIVAL_MARGIN < deadline);
        if let Some(look) = look {
            pacer.wait_until(look);
            let again = Instant::now();
            if cast.intake(&mut links, &stats, next) {
                pacer.input_arrived(again);
            }
            let (c, l, _, u) = cast.compute(span, true, &mut out, &mut links, &stats, &mut cost);
            (computed, left, cpu) = (computed + c, l, cpu + u);
            took += again.elapsed();
        }
        // An early wake-up for which no actor was ready only added one: none for the next
        // 15 (an eighth of a second at 120 Hz; a stream's first frames, before its delay has
        // passed, are never ready early, and a second of waiting out that start left a
        // second of every actor at the deadline).
        quiet = if before && computed == 0 && left > 0 {
            15
        } else {
            quiet.saturating_sub(1)
        };
        if left > 0 {
            pacer.wait_until(deadline);
            let again = Instant::now();
            if cast.intake(&mut links, &stats, next) {
                pacer.input_arrived(again);
            }
            cpu += cast
                .compute(span, false, &mut out, &mut links, &stats, &mut cost)
                .3;
            took += again.elapsed();
        }
        let per_tick = took / (last + 1 - next) as u32;
        peak = peak.mul_f64(0.99).max(per_tick);
        // Work is the thread's own time: the time others had the processors is not its.
        let work = Duration::from_nanos(cpu / (last + 1 - next));
        lead = if many.observe(work) {
            peak.mul_f64(1.25).min(period / 2)
        } else {
            Duration::ZERO
        };
        links
            .early_ns
            .store(lead.as_nanos() as u64, Ordering::Relaxed);
        next = last + 1;
        if lead > Duration::ZERO && quiet == 0 {
            // Many actors: the next tick's actors whose frames are in already, now. When a
            // stream's frame that completes an instant comes just after it, that is a whole
            // period before the deadline, and waiting for the lead would leave every actor's
            // work to the lead's few milliseconds.
            // First let the sender have the processors. After a tick that an output sends,
            // wait while it has not taken this thread's frames: the pass would hold a
            // processor it needs. After a tick between sent ones, whose frames it takes only
            // at the next sent tick, wait half a period. On 2 processors, the sender's
            // wake-ups at the deadline came 0.7-1.4 ms late without this; the scale bench,
            // with and without, in runs taken in turn: 75, 75, 70 against 60, 50, 55.
            let sent = cast
                .order
                .iter()
                .filter_map(|&s| cast.table[s].as_ref())
                .any(|a| {
                    a.steps.is_empty() || a.steps.iter().any(|&st| sent_from(last, st) == last)
                });
            let until = deadline + period / 2;
            if sent {
                while links.output.occupied_len() > 0 && Instant::now() < until {
                    pacer.wait_until(Instant::now() + GIVE_WAY_POLL);
                }
            } else {
                pacer.wait_until(until);
            }
            let t0 = Instant::now();
            if cast.intake(&mut links, &stats, next) {
                pacer.input_arrived(t0);
            }
            let span = (next, next, rate_hz);
            let (done, _, _, u) = cast.compute(span, true, &mut out, &mut links, &stats, &mut cost);
            (ahead_took, ahead_computed, ahead_cpu) = (t0.elapsed(), done, u);
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_thread_turns_to_many_actors_only_after_a_run_of_heavy_wake_ups_and_back_likewise() {
        let (light, heavy) = (Duration::from_micros(50), Duration::from_micros(400));
        let mut m = Many::default();
        // Nine heavy wake-ups (a loaded machine's spell), then a light one: still few.
        for _ in 0..MANY_AFTER - 1 {
            assert!(!m.observe(heavy));
        }
        assert!(!m.observe(light));
        // The run starts again: the tenth heavy one in a row turns it.
        for _ in 0..MANY_AFTER - 1 {
            assert!(!m.observe(heavy));
        }
        assert!(m.observe(heavy));
        // Back the same way: nine light ones and a heavy one keep it; ten light ones turn it.
        for _ in 0..MANY_AFTER - 1 {
            assert!(m.observe(light));
        }
        assert!(m.observe(heavy));
        for _ in 0..MANY_AFTER - 1 {
            assert!(m.observe(light));
        }
        assert!(!m.observe(light));
    }

    #[test]
    fn the_pacer_returns_at_its_deadline_both_ways() {
        for wait in [Wait::Sleep, Wait::Spin] {
            let mut p = Pacer::new(wait);
            p.input_arrived(Instant::now());
            assert_eq!(p.spinning(Instant::now()), wait == Wait::Spin);
            for _ in 0..20 {
                let deadline = Instant::now() + Duration::from_millis(2);
                p.wait_until(deadline);
                let now = Instant::now();
                assert!(now >= deadline, "{wait:?} returned before its deadline");
            }
            // A deadline that has passed returns at once.
            let past = Instant::now() - Duration::from_millis(5);
            let t = Instant::now();
            p.wait_until(past);
            assert!(t.elapsed() < Duration::from_millis(5));
        }
    }

    #[test]
    fn a_spinning_pacer_sleeps_once_frames_stop() {
        let mut p = Pacer::new(Wait::Spin);
        assert!(!p.spinning(Instant::now()), "no frame yet: it sleeps");
        let at = Instant::now();
        p.input_arrived(at);
        assert!(p.spinning(at + SPIN_QUIET / 2));
        assert!(!p.spinning(at + SPIN_QUIET + Duration::from_millis(1)));
        assert!(!Pacer::new(Wait::Sleep).spinning(at));
    }

    use super::super::resample::{ResampleParams, Resampler};
    use crate::formats::Take;
    use crate::model::Model;
    use crate::rig::Rig;
    use std::sync::OnceLock;

    struct Assets {
        model: Model,
        rig: Rig,
        neutral: Take,
    }

    /// The built-in model and rig (built once into the cache), and 10 s of the built-in
    /// neutral speech.
    fn assets() -> &'static Assets {
        static A: OnceLock<Assets> = OnceLock::new();
        A.get_or_init(|| {
            let (model, rig) = crate::live::builtin::assets(false).unwrap();
            let mut neutral = crate::live::builtin::neutral_take().unwrap();
            neutral.data.truncate(1200 * neutral.markers() * 3);
            Assets {
                model,
                rig,
                neutral,
            }
        })
    }

    fn timing() -> Timing {
        // No delay: the tests drive the core on the capture grid itself.
        Timing {
            delay_s: 0.0,
            auto: None,
            ..Timing::default()
        }
    }

    /// Makes `f` frame `k` of the take on the exact 120 Hz grid; returns its time.
    fn grid_frame(f: &mut InFrame, take: &Take, k: usize) -> f64 {
        let t = k as f64 / 120.0;
        f.recv_s = t;
        f.capture_us = 0;
        f.frame_number = k as u32;
        f.xyz[..take.markers() * 3].copy_from_slice(take.frame(k));
        t
    }

    /// What a thread of many actors gave: its actor count, a tick's work, each output's tick,
    /// actor, time against its deadline when it was read (seconds), weights, and the newest
    /// frame it had.
    struct ManyRun {
        n: usize,
        per: f64,
        got: Vec<Got>,
    }

    type Got = (u64, usize, f64, Vec<f32>, u32);

    /// Whether an actor's (slot's) frame `k` hides its first marker.
    type Hide = fn(usize, usize) -> bool;

    /// Frame `k` of the neutral take into `f` (numbered `k + 1`: an output's frame number 0
    /// is "none yet"), its first marker hidden when `hide(slot, k)`.
    fn many_frame(f: &mut InFrame, a: &Assets, slot: usize, k: usize, hide: Hide) {
        let m3 = a.neutral.markers() * 3;
        f.frame_number = k as u32 + 1;
        f.capture_us = (k as f64 / 120.0 * 1e6) as u64 + 1;
        f.xyz[..m3].copy_from_slice(a.neutral.frame(k));
        if hide(slot, k) {
            f.xyz[..3].fill(f32::NAN);
        }
    }

    /// What a synthesis thread runs on: a cast of `n` actors (slots 0..n, each its `core`),
    /// its rings (64 frames an actor) and channels, and the ends the test holds.
    struct Threaded {
        cast: Cast,
        in_tx: ringbuf::HeapProd<InFrame>,
        out_rx: ringbuf::HeapCons<OutFrame>,
        links: Links<ringbuf::HeapCons<InFrame>, ringbuf::HeapProd<OutFrame>>,
        _ctl: crossbeam_channel::Sender<(usize, Command)>,
        _chg: crossbeam_channel::Sender<Change>,
        _ret: crossbeam_channel::Receiver<Box<Actor>>,
    }

    fn threaded(n: usize, core: impl Fn(usize) -> Core) -> Threaded {
        use ringbuf::traits::Split;
        let actor = |slot: usize| {
            let c = core(slot);
            let stats = Arc::new(ActorStats::new(
                c.calibration().len() / 3,
                c.emotion(),
                c.intensities(),
                c.calibration(),
            ));
            Box::new(Actor {
                slot,
                core: c,
                stats,
                steps: vec![2],
            })
        };
        let cast = Cast::new((0..n).map(actor).collect());
        let (in_tx, input) = ringbuf::HeapRb::<InFrame>::new(n * 64).split();
        let (output, out_rx) = ringbuf::HeapRb::<OutFrame>::new(n * 64).split();
        let (ctl, control) = crossbeam_channel::bounded(1);
        let (chg, changes) = crossbeam_channel::bounded(1);
        let (retired, ret) = crossbeam_channel::bounded(1);
        Threaded {
            cast,
            in_tx,
            out_rx,
            links: Links {
                input,
                control,
                changes,
                retired,
                output,
                early_ns: Arc::default(),
            },
            _ctl: ctl,
            _chg: chg,
            _ret: ret,
        }
    }

    /// Runs a thread of enough actors for a wake-up's work of `work_s`, every actor's frame
    /// `k` arriving `offset_s` after its grid instant (the last actor's from the second
    /// second: a stream that joins the stage late), and reads the outputs as they come; then
    /// checks each weight is what a core ticked at each deadline with the frames that had come
    /// by then gives (and any that came after it, when the thread computed the tick late).
    fn many_actors(work_s: f64, delay_s: f64, offset_s: f64, hide: Option<Hide>) -> ManyRun {
        let hide = hide.unwrap_or(|_, _| false);
        let a = assets();
        let timing = Timing {
            delay_s,
            auto: None,
            ..Timing::default()
        };
        let core = |seed| Core::new(&a.rig, Some(&a.model), "sad", 0.8, seed, timing).unwrap();
        let frames = 240usize;
        // Enough actors for a wake-up's work of `work_s` on this build.
        let mut probe = core(1);
        let (mut f, mut o) = (InFrame::empty(), OutFrame::empty());
        let t0 = Instant::now();
        for k in 0..60 {
            grid_frame(&mut f, &a.neutral, k);
            probe.push(&f);
            probe.tick(k as u64, k as f64 / 120.0, &mut o);
        }
        let per = t0.elapsed().as_secs_f64() / 60.0;
        let n = ((work_s / per).ceil() as usize).clamp(2, 40);
        let Threaded {
            cast,
            mut in_tx,
            mut out_rx,
            links,
            _ctl,
            _chg,
            _ret,
        } = threaded(n, |slot| core(slot as u64));
        let stats = Arc::new(Stats::default());
        let stop = Arc::new(AtomicBool::new(false));
        let start = Instant::now();
        let thread = {
            let (stats, stop) = (stats.clone(), stop.clone());
            std::thread::spawn(move || run(Wait::Sleep, 120.0, cast, links, stats, start, stop))
        };
        // The outputs read as they come (when, against their deadline, and what).
        let mut recv = vec![vec![f64::NAN; frames]; n];
        let mut got: Vec<Got> = Vec::new();
        let mut f = Box::new(InFrame::empty());
        let mut k = 0;
        while k < frames || start.elapsed().as_secs_f64() < (frames as f64 + 4.0) / 120.0 {
            let now = start.elapsed().as_secs_f64();
            if k < frames && now >= k as f64 / 120.0 + offset_s {
                for (slot, r) in recv.iter_mut().enumerate() {
                    // The last actor's stream starts a second after the others'.
                    if slot == n - 1 && k < 120 {
                        continue;
                    }
                    f.actor = slot as u32;
                    f.recv_s = start.elapsed().as_secs_f64();
                    many_frame(&mut f, a, slot, k, hide);
                    r[k] = f.recv_s;
                    assert!(in_tx.try_push(*f).is_ok());
                }
                k += 1;
            }
            while let Some(o) = out_rx.try_pop() {
                let late = start.elapsed().as_secs_f64() - o.tick as f64 / 120.0;
                let w = o.weights[..o.n].to_vec();
                got.push((o.tick, o.actor as usize, late, w, o.frame_number));
            }
            std::thread::sleep(Duration::from_micros(20));
        }
        stop.store(true, Ordering::Relaxed);
        thread.join().unwrap();
        // The same weights as at the deadline.
        for slot in 0..n {
            let mut c = core(slot as u64);
            let mut pushed = 0;
            for g in got.iter().filter(|g| g.1 == slot) {
                let t = g.0 as f64 / 120.0;
                // Every frame that came by the deadline, and any that came after it and before
                // the thread computed the tick (it woke late): up to the newest it had. (When
                // it was read says nothing of when it was computed: a test thread kept off the
                // processor reads late what was computed in time.)
                let had = g.4 as usize;
                while pushed < frames
                    && (recv[slot][pushed].is_nan() || recv[slot][pushed] <= t || pushed < had)
                {
                    // (A frame never sent has no arrival.)
                    if recv[slot][pushed].is_finite() {
                        f.recv_s = recv[slot][pushed];
                        many_frame(&mut f, a, slot, pushed, hide);
                        c.push(&f);
                    }
                    pushed += 1;
                }
                c.tick(g.0, t, &mut o);
                assert_eq!(g.3, o.weights[..o.n], "actor {slot} tick {}", g.0);
            }
        }
        ManyRun { n, per, got }
    }

    /// A thread of many actors computes an actor's tick before its deadline once that actor's
    /// frames for it are in, and computes what the deadline would have given.
    #[test]
    fn many_actors_are_computed_before_the_deadline_and_the_same_as_at_it() {
        // Every frame 1 ms after its grid instant, 20 ms of delay: two periods and more.
        let ManyRun { n, per, got, .. } = many_actors(1.2e-3, 0.02, 1e-3, None);
        // After the first half second (the wake-ups' work learnt), most frames were there
        // before their deadline.
        let first = got.iter().map(|g| g.0).min().unwrap();
        let settled: Vec<_> = got.iter().filter(|g| g.0 >= first + 60).collect();
        let early = settled.iter().filter(|g| g.2 < 0.0).count();
        eprintln!(
            "{n} actors ({:.0} us a tick): {early} of {} frames before their deadline",
            per * 1e6,
            settled.len()
        );
        assert!(
            early * 2 > settled.len(),
            "{n} actors ({:.0} us a tick): {early} of {} frames before their deadline",
            per * 1e6,
            settled.len()
        );
        // Frames that are in a whole period early are computed ahead: a tick between sent
        // ones right after the sent tick's deadline (a period early), a sent tick half a
        // period after the deadline before it, once the sender has had the processors (waking
        // only by the lead, 1.25 times a tick's work, would leave most of them later).
        for (between, before) in [(true, 0.5), (false, 0.25)] {
            let these: Vec<_> = settled
                .iter()
                .filter(|g| (g.0 % 2 == 0) == between)
                .collect();
            let ahead = these.iter().filter(|g| g.2 < -before / 120.0).count();
            assert!(
                ahead * 2 > these.len(),
                "{n} actors: {ahead} of {} frames (between sent ones: {between}) computed over {before} of a period before their deadline",
                these.len()
            );
        }
        // The ticks between sent ones (the default 60 Hz output sends every second) too: a
        // thread of many actors computes each at its own time, not with the next.
        let between: Vec<_> = settled.iter().filter(|g| g.0 % 2 == 0).collect();
        let early_between = between.iter().filter(|g| g.2 < 0.0).count();
        assert!(
            early_between * 2 > between.len(),
            "{n} actors: {early_between} of {} ticks between sent ones before their deadline",
            between.len()
        );
    }

    /// A frame after the instant that hides a marker: a later frame could bridge it. When that
    /// frame is captured after the deadline it cannot come in time, and the actor is computed
    /// as soon as its frames are in, as early as the others; when it is captured before, the
    /// thread waits for it (looking again just after it can come, or at the deadline). Either
    /// way each weight is what the deadline gives (`many_actors`). (When such an instant has
    /// every frame it would have at the deadline is the resampler's readiness test; when the
    /// thread looks again, `an_actor_left_for_a_bridging_frame_says_when_it_can_come`.)
    #[test]
    fn a_marker_hidden_after_the_instant_waits_only_for_a_frame_that_can_come() {
        // 14 ms of delay: the frame after the instant is the one captured a period before the
        // deadline, and the one after it is captured at the deadline. It comes 1 ms after it,
        // or 2.5 ms before it. (How early the ticks that wait for it are computed turns on
        // how busy the machine is: the look leaves the lead's last part, less 0.15 ms, for
        // their work and their reading. Under a whole test run beside it, 39-92% were read
        // before their deadline, 34% without the look: no test.)
        for offset in [1e-3, -2.5e-3] {
            // After the first half second, an eighth of the actors' frames, a different eighth
            // each frame.
            let hide: Hide = |slot, k| k >= 60 && (k + slot) % 8 == 0;
            let ManyRun { n, got, .. } = many_actors(1.2e-3, 0.014, offset, Some(hide));
            if offset < 0.0 {
                continue;
            }
            let first = got.iter().map(|g| g.0).min().unwrap();
            // Ticks whose frame after the instant (frame tick - 1) hides the marker, and the
            // others, once the joining actor's stream has begun.
            let settled = |g: &&Got| g.0 >= first + 130;
            let (hid, shown): (Vec<_>, Vec<_>) = got
                .iter()
                .filter(settled)
                .partition(|g| hide(g.1, g.0 as usize - 1));
            let early =
                |v: &[&Got]| v.iter().filter(|g| g.2 < 0.0).count() as f64 / v.len().max(1) as f64;
            let (e_hid, e_shown) = (early(&hid), early(&shown));
            let what = format!(
                "{n} actors: before their deadline {:.0}% of the ticks with the marker hidden after the instant, {:.0}% of the others",
                100.0 * e_hid,
                100.0 * e_shown
            );
            eprintln!("{what}");
            // Both computed at the early wake-up (without the bound: 0% against 97%).
            assert!(e_shown > 0.2 && e_hid > 0.5 * e_shown, "{what}");
        }
    }

    /// Before its deadline, an actor whose frame after the instant hides a marker is left,
    /// with the soonest time the frame that could bridge it can come (the newest held a period
    /// on: what the thread looks again at); once that frame is in, it is computed, and gives
    /// what the deadline gives. An actor with no such frame is computed at once.
    #[test]
    fn an_actor_left_for_a_bridging_frame_says_when_it_can_come() {
        let a = assets();
        let timing = Timing {
            delay_s: 0.01,
            auto: None,
            ..Timing::default()
        };
        let core = || Core::new(&a.rig, Some(&a.model), "sad", 0.8, 3, timing).unwrap();
        let Threaded {
            mut cast,
            mut in_tx,
            mut out_rx,
            mut links,
            _ctl,
            _chg,
            _ret,
        } = threaded(2, |_| core());
        let stats = Stats::default();
        // Actor 0's frame 29 hides a marker; frames come 0.5 ms before
        // their grid instant on our clock.
        let hide: Hide = |slot, k| slot == 0 && k == 29;
        let mut f = Box::new(InFrame::empty());
        let mut send = |slot: usize, k: usize, f: &mut InFrame| {
            many_frame(f, a, slot, k, hide);
            f.actor = slot as u32;
            f.recv_s = k as f64 / 120.0 - 5e-4;
            assert!(in_tx.try_push(*f).is_ok());
        };
        // Tick 30's instant (10 ms before its deadline) lies between frames 28 and 29.
        let tick = 30u64;
        let mut o = OutFrame::empty();
        cast.done.fill(tick);
        for k in 0..30 {
            send(0, k, &mut f);
            send(1, k, &mut f);
        }
        let mut cost = (0, 0);
        // The thread's look before the deadline: take what came in, compute who can be.
        let mut look = |cast: &mut Cast, o: &mut OutFrame| {
            cast.intake(&mut links, &stats, tick);
            cast.compute((tick, tick, 120.0), true, o, &mut links, &stats, &mut cost)
        };
        let (computed, left, wait_for, _) = look(&mut cast, &mut o);
        assert_eq!((computed, left), (1, 1));
        let first = out_rx.try_pop().expect("actor 1 computed");
        assert_eq!(first.actor, 1);
        // Frame 30, captured at the deadline, can come 0.5 ms before it.
        assert!(
            (wait_for - (30.0 / 120.0 - 5e-4)).abs() < 1e-6,
            "the bridging frame can come at {wait_for} s"
        );
        send(0, 30, &mut f);
        let (computed, left, _, _) = look(&mut cast, &mut o);
        assert_eq!((computed, left), (1, 0));
        let got = out_rx.try_pop().expect("actor 0 computed");
        assert_eq!(got.actor, 0);
        // A core given actor 0's frames up to `last`, at the tick.
        let given = |last: usize| {
            let (mut c, mut f) = (core(), InFrame::empty());
            for k in 0..=last {
                many_frame(&mut f, a, 0, k, hide);
                f.recv_s = k as f64 / 120.0 - 5e-4;
                c.push(&f);
            }
            let mut o = OutFrame::empty();
            c.tick(tick, tick as f64 / 120.0, &mut o);
            o.weights[..o.n].to_vec()
        };
        // The same as at the deadline, with every frame then in (31, captured after it, is
        // not); held rather than bridged (without 30), it would differ.
        assert_eq!(got.weights[..got.n], given(30)[..]);
        assert_ne!(got.weights[..got.n], given(29)[..]);
    }

    /// Feeds the take to a core on the exact 120 Hz grid and collects the weights.
    fn run_core(
        core: &mut Core,
        take: &Take,
        mut on_tick: impl FnMut(usize, &mut Core),
    ) -> Vec<Vec<f64>> {
        let mut out = OutFrame::empty();
        let mut res = Vec::new();
        let mut f = InFrame::empty();
        for k in 0..take.frames() {
            let t = grid_frame(&mut f, take, k);
            core.push(&f);
            on_tick(k, core);
            core.tick(k as u64, t, &mut out);
            res.push(out.weights[..out.n].iter().map(|&w| w as f64).collect());
        }
        res
    }

    /// Live Link Face frames (ARKit weights, head angles) at 60 Hz into a weights-input core:
    /// at intensity 0 the output is the input; at intensity 1 it is the input plus the
    /// weight-space expression of an engine with the same model and seed, clamped, shape by
    /// shape; the head comes out as the rotation of the angles sent.
    #[test]
    fn weights_in_come_out_with_the_weight_space_expression_added() {
        let a = assets();
        let model = crate::live::builtin::weights_model(false).unwrap();
        let c = crate::shapes::COUNT;
        let input = |k: usize, f: &mut InFrame| {
            for i in 0..c {
                f.xyz[i] = (0.3 + 0.25 * ((k as f32) * 0.05 + i as f32).sin()).clamp(0.0, 1.0);
            }
            f.xyz[c..c + 3].copy_from_slice(&[0.1, -0.05, 0.02]);
            f.xyz[c + 3..WEIGHTS_IN].fill(0.0);
        };
        for intensity in [0.0f32, 1.0] {
            let mut core =
                Core::weights_input(&a.rig, Some(&model), "happy", intensity, 5, timing()).unwrap();
            assert!(core.takes_weights() && core.expression_on());
            let emotions = core.emotions().to_vec();
            let mut engine = Engine::new(&model, &emotions, PatchParams::default(), 5).unwrap();
            let mut mix = vec![0.0f32; emotions.len()];
            mix[emotions.iter().position(|e| e == "happy").unwrap()] = intensity;
            let (mut f, mut out) = (InFrame::empty(), OutFrame::empty());
            let (mut checked, mut moved) = (0, 0);
            for tick in 0..600u64 {
                let t = tick as f64 / 120.0;
                // A frame every other tick (60 Hz), exactly on the tick it is sampled at.
                if tick % 2 == 0 {
                    input(tick as usize, &mut f);
                    f.recv_s = t;
                    f.frame_number = tick as u32 / 2;
                    core.push(&f);
                }
                core.tick(tick, t, &mut out);
                let expr = engine.step_active(&mix).to_vec();
                if tick % 2 != 0 || out.state != State::Live {
                    continue;
                }
                assert_eq!(out.n, a.rig.shapes.len());
                for (r, name) in a.rig.shapes.iter().enumerate() {
                    let i = crate::shapes::ARKIT.iter().position(|x| x == name).unwrap();
                    let e = model
                        .shapes
                        .iter()
                        .position(|x| x == name)
                        .map_or(0.0, |k| expr[k]);
                    let want = (f.xyz[i] + e).clamp(0.0, 1.0);
                    assert_eq!(
                        out.weights[r], want,
                        "{name} at tick {tick}, intensity {intensity}"
                    );
                    if intensity == 0.0 {
                        assert_eq!(out.weights[r], f.xyz[i]);
                    }
                    moved += usize::from((out.weights[r] - f.xyz[i]).abs() > 0.01);
                }
                let h = out.head.unwrap();
                let back = super::super::livelink::head_angles([h[3], h[4], h[5], h[6]]);
                for (g, w) in back.iter().zip([0.1, -0.05, 0.02]) {
                    assert!((g - w).abs() < 1e-5, "{back:?}");
                }
                checked += 1;
            }
            assert!(checked > 280, "{checked} live frames checked");
            assert_eq!(
                moved > checked,
                intensity > 0.0,
                "{moved} weights moved by expression"
            );
            // Calibrate does not touch weights in (the app calibrates them).
            core.command(Command::Calibrate);
            core.tick(600, 5.0, &mut out);
            assert!(!core.take_calibrated());
        }
        let marker_model = &a.model;
        let e = Core::weights_input(&a.rig, Some(marker_model), "happy", 1.0, 5, timing());
        assert!(e.is_err_and(|e| e.to_string().contains("weight-space model")));
    }

    #[test]
    fn intensity_zero_gives_the_neutral_solve_and_commands_act_on_the_next_frame() {
        let a = assets();
        let mut core = Core::new(&a.rig, Some(&a.model), "happy", 0.0, 1, timing()).unwrap();
        let live = run_core(&mut core, &a.neutral, |_, _| {});
        // The offline solve of the same stream as the resampler delivers it (short gaps bridged).
        let mut r = Resampler::new(a.neutral.markers(), ResampleParams { max_gap_s: 0.1 });
        let mut bridged = a.neutral.clone();
        for k in 0..a.neutral.frames() {
            r.push(k as f64 / 120.0, a.neutral.frame(k));
            r.sample(k as f64 / 120.0, bridged.frame_mut(k));
        }
        let (offline, _) =
            crate::rig::solve::solve_take(&a.rig, &bridged, Default::default()).unwrap();
        for (f, (x, y)) in live.iter().zip(&offline).enumerate() {
            for (p, q) in x.iter().zip(y) {
                assert!((p - q).abs() < 1e-5, "frame {f}: live {p} vs offline {q}");
            }
        }
        // An intensity change applies from the very next tick.
        let mut core = Core::new(&a.rig, Some(&a.model), "happy", 0.0, 1, timing()).unwrap();
        let smile = a
            .rig
            .shapes
            .iter()
            .position(|s| s == "mouthSmileLeft")
            .unwrap();
        let w = run_core(&mut core, &a.neutral, |k, c| {
            if k == 100 {
                c.command(Command::Intensity(1.0));
            }
        });
        assert!((w[99][smile] - offline[99][smile]).abs() < 1e-5);
        assert!(
            w[100][smile] > offline[100][smile] + 0.1,
            "frame 100 smiles {} (neutral {})",
            w[100][smile],
            offline[100][smile]
        );
        for f in &w {
            assert!(f.iter().all(|v| (0.0..=1.0).contains(v)));
        }
    }

    #[test]
    fn a_stalled_stream_holds_then_eases_to_neutral_and_resumes() {
        let a = assets();
        let mut core = Core::new(&a.rig, Some(&a.model), "angry", 1.0, 1, timing()).unwrap();
        let mut out = OutFrame::empty();
        let mut f = InFrame::empty();
        let take = &a.neutral;
        let brow = a
            .rig
            .shapes
            .iter()
            .position(|s| s == "browDownLeft")
            .unwrap();
        let mut k = 0u64;
        let mut feed = |core: &mut Core, frame: usize, t: f64| {
            f.recv_s = t;
            f.frame_number = frame as u32;
            f.xyz[..take.markers() * 3].copy_from_slice(take.frame(frame % take.frames()));
            core.push(&f);
        };
        for i in 0..120 {
            feed(&mut core, i, i as f64 / 120.0);
            core.tick(k, i as f64 / 120.0, &mut out);
            k += 1;
        }
        let live = out.weights[brow];
        assert!(live > 0.2);
        // No input for 1.5 s: held for 0.25 s, then eased out over 0.5 s.
        let mut seen = Vec::new();
        for i in 120..300 {
            core.tick(k, i as f64 / 120.0, &mut out);
            k += 1;
            seen.push((out.state, out.weights[brow]));
        }
        assert_eq!(seen[10].0, State::Stalled);
        assert!((seen[10].1 - live).abs() < 0.05, "held");
        assert_eq!(seen.last().unwrap().0, State::Neutral);
        assert!(seen.last().unwrap().1.abs() < 1e-6, "eased to neutral");
        let steps: f32 = seen
            .windows(2)
            .map(|w| (w[1].1 - w[0].1).abs())
            .fold(0.0, f32::max);
        assert!(steps < 0.05, "easing jumps by {steps}");
        // Frames return: live again, easing back in without a jump.
        let mut back = Vec::new();
        for i in 300..420 {
            feed(&mut core, i, i as f64 / 120.0);
            core.tick(k, i as f64 / 120.0, &mut out);
            k += 1;
            back.push((out.state, out.weights[brow]));
        }
        assert_eq!(back.last().unwrap().0, State::Live);
        assert!(back.last().unwrap().1 > 0.2);
        let steps: f32 = back
            .windows(2)
            .map(|w| (w[1].1 - w[0].1).abs())
            .fold(0.0, f32::max);
        assert!(steps < 0.1, "resuming jumps by {steps}");
    }

    #[test]
    fn the_facial_capture_resamples_from_60_to_120_hz() {
        let p = std::path::Path::new(env!("CARGO_MANIFEST_DIR"))
            .join("../shared/data/facial/AnimFace_JawMoCap.c3d");
        if !p.exists() {
            assert!(
                std::env::var_os("EXPRESSD_REQUIRE_SHARED_DATA").is_none(),
                "{} is missing",
                p.display()
            );
            eprintln!("skipped: {} is missing", p.display());
            return;
        }
        let take = crate::formats::read_c3d_file(&p).unwrap().take;
        assert_eq!(take.rate_hz, 60.0);
        let mut r = Resampler::new(take.markers(), ResampleParams::default());
        let mut out = vec![0f32; take.markers() * 3];
        let mut next = 0;
        let (mut shared, mut between) = (0, 0);
        for k in 0..2 * take.frames() - 2 {
            let t = k as f64 / 120.0;
            // Frames arrive as their capture time passes.
            while next < take.frames() && next as f64 / 60.0 <= t + 1e-9 {
                r.push(next as f64 / 60.0, take.frame(next));
                next += 1;
            }
            // One frame of delay behind the newest, as the daemon runs.
            let ts = t - 1.0 / 60.0;
            if ts < 0.0 {
                continue;
            }
            r.sample(ts, &mut out);
            let src = ts * 60.0;
            if (src - src.round()).abs() < 1e-9 {
                let f = src.round() as usize;
                for i in 0..out.len() {
                    let s = take.frame(f)[i];
                    assert!(
                        s.is_nan() && out[i].is_nan() || (s - out[i]).abs() < 1e-4,
                        "frame {f} value {i}: {} vs {s}",
                        out[i]
                    );
                }
                shared += 1;
            } else {
                let f = src.floor() as usize;
                for i in 0..out.len() {
                    let (x, y) = (take.frame(f)[i], take.frame(f + 1)[i]);
                    if x.is_finite() && y.is_finite() {
                        assert!((out[i] - 0.5 * (x + y)).abs() < 1e-3);
                    }
                }
                between += 1;
            }
        }
        assert!(shared > 1500 && between > 1500);
    }
}

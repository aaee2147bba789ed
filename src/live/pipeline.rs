//! The synthesis thread.
//!
//! Contract: after start, a tick allocates nothing, takes no lock and never waits on I/O. Its
//! only system calls are the clocks and the sleep towards the next absolute deadline (short of
//! it by as much as sleeps lately ran over, the rest polling the clock; with `[realtime] wait =
//! "spin"`, an opt-in for an isolated processor, polling all the way while frames arrive). The
//! same holds for each tick's rehearsal on a twin of the core shortly before the deadline
//! ([`Rehearsal`], `[realtime] rehearse_us`, off by default), which readies the tick's code and
//! memory and leaves its results unchanged. Input frames arrive through a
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

use super::resample::{ResampleParams, Resampler, Sample};
use super::stats::Stats;
use crate::model::Model;
use crate::rig::solve::{Solver, SolverParams};
use crate::rig::Rig;
use crate::synthesis::{Engine, PatchParams};
use ringbuf::traits::{Consumer, Producer};
use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::Arc;
use std::time::{Duration, Instant};

/// Most markers a frame may hold.
pub const MAX_MARKERS: usize = 256;
/// Most shapes a rig may have for live output.
pub const MAX_SHAPES: usize = 64;

/// A marker frame on its way to the synthesis thread (markers in rig order, mm, NaN = missing).
#[derive(Clone, Copy)]
pub struct InFrame {
    /// Receive time, seconds since the daemon started.
    pub recv_s: f64,
    /// Sender capture time, microseconds (0 = unknown).
    pub capture_us: u64,
    /// Sender frame number.
    pub frame_number: u32,
    /// The first frame of a new sequence (the sender started again): its capture clock is
    /// not the last one's.
    pub restart: bool,
    /// Positions.
    pub xyz: [f32; MAX_MARKERS * 3],
}

impl InFrame {
    /// An empty frame.
    pub fn empty() -> Self {
        InFrame {
            recv_s: 0.0,
            capture_us: 0,
            frame_number: 0,
            restart: false,
            xyz: [f32::NAN; MAX_MARKERS * 3],
        }
    }
}

/// What a tick produced.
#[derive(Clone, Copy, Debug)]
pub struct OutFrame {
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
    /// When the tick finished, seconds since start (NaN until the synthesis thread sets it):
    /// the sender learns from it when frames are ready.
    pub done_s: f64,
}

impl OutFrame {
    /// A neutral frame with no weights yet (what the synthesis thread fills in).
    pub fn empty() -> Self {
        OutFrame {
            tick: 0,
            t_s: 0.0,
            frame_number: 0,
            capture_us: 0,
            recv_s: f64::NAN,
            n: 0,
            weights: [0.0; MAX_SHAPES],
            head: None,
            intensity: 0.0,
            emotion: 0,
            state: State::Neutral,
            done_s: f64::NAN,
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

/// Timing of stalls (the default is config/expressd.toml's: 120 Hz, 10 ms delay, 250 ms hold,
/// 500 ms ease, gaps bridged up to 100 ms).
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
}

impl Default for Timing {
    fn default() -> Self {
        Timing {
            rate_hz: 120.0,
            delay_s: 0.010,
            hold_s: 0.25,
            ease_s: 0.5,
            max_gap_s: 0.1,
        }
    }
}

/// Everything one tick needs, preallocated. Deterministic: the same inputs and commands give
/// the same output, which is how the tests drive it without threads. A clone is an independent
/// core in the same state (what [`Rehearsal`] runs).
#[derive(Clone)]
pub struct Core {
    timing: Timing,
    resampler: Resampler,
    engine: Option<Engine>,
    solver: Solver,
    /// For each model marker, its index in the rig's markers.
    model_to_rig: Vec<usize>,
    frame: Vec<f32>,
    face: Vec<f64>,
    offset: Vec<f64>,
    intensities: Vec<f32>,
    emotion: usize,
    clock_offset: Option<f64>,
    newest: (u32, u64, f64),
    ease_in: f64,
    last_weights: Vec<f32>,
    /// (mapped capture time, receive time) of recent frames, newest last, fixed size.
    arrivals: [(f64, f64); super::resample::HISTORY],
    n_arrivals: usize,
    /// Index of the oldest of `arrivals` (a ring: no shifting per frame).
    arrivals_head: usize,
    calibrate: bool,
    rig_neutral: Vec<f64>,
    n_shapes: usize,
}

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
        if let Some(model) = model {
            let map: Option<Vec<usize>> = model
                .markers
                .iter()
                .map(|l| rig.markers.iter().position(|x| x == l))
                .collect();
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
            frame: vec![f32::NAN; m3],
            face: vec![0.0; m3],
            offset: vec![0.0; m3],
            intensities,
            emotion: current,
            clock_offset: None,
            newest: (0, 0, f64::NAN),
            ease_in: 1.0,
            last_weights: vec![0.0; rig.shapes.len()],
            arrivals: [(0.0, 0.0); super::resample::HISTORY],
            n_arrivals: 0,
            arrivals_head: 0,
            calibrate: false,
            rig_neutral: rig.neutral.clone(),
            n_shapes: rig.shapes.len(),
        })
    }

    /// The engine's emotions (empty when expression is off).
    pub fn emotions(&self) -> &[String] {
        self.engine.as_ref().map_or(&[], |e| e.emotions())
    }

    /// Each emotion's intensity, in the order of [`Core::emotions`].
    pub fn intensities(&self) -> &[f32] {
        &self.intensities
    }

    /// The solver (for its counters).
    pub fn solver(&self) -> &Solver {
        &self.solver
    }

    /// Whether expression can be added (a model fits the rig's markers).
    pub fn expression_on(&self) -> bool {
        self.engine.is_some()
    }

    /// Takes an input frame (markers already in rig order).
    pub fn push(&mut self, f: &InFrame) {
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
        }
        let off = match self.clock_offset {
            None => d,
            Some(o) if d < o => d,
            Some(o) => o + (d - o) * 1e-3,
        };
        self.clock_offset = Some(off);
        let m3 = self.frame.len();
        if self.resampler.push(cap + off, &f.xyz[..m3]) {
            self.newest = (f.frame_number, f.capture_us, f.recv_s);
            let h = self.arrivals.len();
            if self.n_arrivals == h {
                self.arrivals_head = (self.arrivals_head + 1) % h;
                self.n_arrivals -= 1;
            }
            self.arrivals[(self.arrivals_head + self.n_arrivals) % h] = (cap + off, f.recv_s);
            self.n_arrivals += 1;
        }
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

    /// Asks the processor to keep everything the next pushes and tick read in cache (about
    /// 100 KB at 10x). A thread polling the clock to its next tick calls this every
    /// [`WARM_EVERY`], so that what else runs on the processor's core between ticks leaves
    /// less of it out of cache (the tick still starts cold when the host takes the processor
    /// away for longer). A hint: no effect on results; allocates nothing.
    pub fn keep_warm(&self) {
        use crate::prefetch::prefetch_slice;
        self.resampler.keep_warm();
        prefetch_slice(&self.frame);
        prefetch_slice(&self.face);
        prefetch_slice(&self.offset);
        prefetch_slice(&self.rig_neutral);
        prefetch_slice(&self.model_to_rig);
        prefetch_slice(&self.last_weights);
        prefetch_slice(&self.intensities);
        prefetch_slice(&self.arrivals);
        if let Some(e) = &self.engine {
            e.keep_warm(&self.intensities);
        }
        self.solver.keep_warm();
    }

    /// One output frame at time `t` (seconds since start). Allocates nothing.
    pub fn tick(&mut self, tick: u64, t: f64, out: &mut OutFrame) {
        // The solve comes last and reads the most memory: start bringing it in now, while the
        // resampler, the samplers and the head fit run.
        self.solver.prefetch();
        let state = self
            .resampler
            .sample(t - self.timing.delay_s, &mut self.frame);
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
        if fade > 0.0 {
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
        let w = self.solver.weights();
        for k in 0..self.n_shapes {
            let v = if solved {
                w[k] as f32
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
        let ts = t - self.timing.delay_s;
        out.recv_s = f64::NAN;
        if st == State::Live {
            let h = self.arrivals.len();
            for k in 0..self.n_arrivals {
                let (m, r) = self.arrivals[(self.arrivals_head + k) % h];
                if m >= ts - 1e-9 {
                    out.recv_s = r;
                    break;
                }
            }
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
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default)]
pub enum Wait {
    /// Sleep to the deadline: the processor may idle between ticks (the default).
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

impl std::str::FromStr for Wait {
    type Err = String;
    fn from_str(s: &str) -> std::result::Result<Self, String> {
        match s {
            "sleep" => Ok(Wait::Sleep),
            "spin" => Ok(Wait::Spin),
            other => Err(format!("{other:?}: use \"sleep\" or \"spin\"")),
        }
    }
}

/// The median of the last 32 durations recorded (clamped to 0..10 ms), so that one outlier
/// does not move it: how long a thread's sleeps run over, how long after its deadline a frame
/// is ready. Fixed size: recording allocates nothing.
#[derive(Debug, Clone)]
pub struct RecentMedian {
    recent: [f64; 32],
    n: usize,
    next: usize,
    median: Duration,
}

impl RecentMedian {
    /// Empty: `get` gives `before_any` until something is recorded.
    pub fn new(before_any: Duration) -> Self {
        RecentMedian {
            recent: [0.0; 32],
            n: 0,
            next: 0,
            median: before_any,
        }
    }

    /// Records one duration, seconds (not finite: ignored).
    pub fn record(&mut self, s: f64) {
        if !s.is_finite() {
            return;
        }
        self.recent[self.next] = s.clamp(0.0, 0.01);
        self.next = (self.next + 1) % self.recent.len();
        self.n = (self.n + 1).min(self.recent.len());
        let mut v = self.recent;
        let v = &mut v[..self.n];
        let mid = v.len() / 2;
        let (_, m, _) = v.select_nth_unstable_by(mid, f64::total_cmp);
        self.median = Duration::from_secs_f64(*m);
    }

    /// The median of what was recorded lately.
    pub fn get(&self) -> Duration {
        self.median
    }
}

/// The most the synthesis thread wakes before a deadline to poll the clock to it. It bounds the
/// processor time polling may take (3% of one at 120 Hz) however late sleeps end: on a crowded
/// machine they run over by milliseconds, mostly waiting for a processor, and polling longer
/// would only crowd it more.
pub const MAX_EARLY: Duration = Duration::from_micros(250);

/// How often a thread polling the clock to its next tick asks for the tick's memory again
/// ([`Core::keep_warm`]). Each time costs about a microsecond of a processor the thread holds
/// anyway.
pub const WARM_EVERY: Duration = Duration::from_micros(200);

/// Waits for the synthesis thread's deadlines as `[realtime] wait` says, keeping the core's
/// memory in cache while it polls. Allocates nothing.
#[derive(Debug, Clone)]
pub struct Pacer {
    wait: Wait,
    oversleep: RecentMedian,
    /// When the last input frame came ([`Pacer::input_arrived`]).
    last_input: Option<Instant>,
}

impl Pacer {
    /// A pacer that waits as `wait` says.
    pub fn new(wait: Wait) -> Self {
        Pacer {
            wait,
            oversleep: RecentMedian::new(Duration::ZERO),
            last_input: None,
        }
    }

    /// Tells the pacer that input frames came at `at`: with [`Wait::Spin`], it polls the clock
    /// between ticks until [`SPIN_QUIET`] after the last of them.
    pub fn input_arrived(&mut self, at: Instant) {
        self.last_input = Some(at);
    }

    /// Whether the next wait polls the clock all the way ([`Wait::Spin`] with input frames in
    /// the last [`SPIN_QUIET`]) rather than sleeping first.
    pub fn spinning(&self, now: Instant) -> bool {
        self.wait == Wait::Spin
            && self
                .last_input
                .is_some_and(|at| now.saturating_duration_since(at) < SPIN_QUIET)
    }

    /// Returns at `deadline` (at once if it has passed). Unless [spinning](Pacer::spinning),
    /// sleeps short of it by as much as sleeps have lately run over (a sleep ends late by the
    /// machine's wake-up latency: tens to hundreds of microseconds; the thread's timer slack is
    /// the least there is), up to [`MAX_EARLY`], and polls the clock the rest of the way, as it
    /// does all the way when spinning. While polling, it calls `core.keep_warm()` every
    /// [`WARM_EVERY`].
    pub fn wait_until(&mut self, deadline: Instant, core: &Core) {
        let now = Instant::now();
        if deadline <= now {
            return;
        }
        if !self.spinning(now) {
            let early = self.oversleep.get().min(MAX_EARLY);
            if let Some(d) = deadline.checked_duration_since(now + early) {
                std::thread::sleep(d);
                self.oversleep
                    .record(now.elapsed().saturating_sub(d).as_secs_f64());
            }
        }
        Self::poll_until(deadline, core);
    }

    /// As [`Pacer::wait_until`], running a rehearsal of tick `tick` (at time `t`) `r.lead()`
    /// before `deadline`: waits to then, lets `feed` give the twin the frames that have
    /// arrived, runs the twin's tick, asks for the core's memory again and polls the clock the
    /// rest of the way (it never sleeps after the rehearsal). When less than the lead is left,
    /// it only waits; woken past the deadline, it does not rehearse (`feed` is not called).
    /// Returns the rehearsal's CPU time, nanoseconds, when there was one.
    pub fn wait_rehearsing(
        &mut self,
        deadline: Instant,
        core: &Core,
        r: &mut Rehearsal,
        tick: u64,
        t: f64,
        feed: impl FnOnce(&mut Rehearsal),
    ) -> Option<u64> {
        let at = deadline.checked_sub(r.lead).unwrap_or(deadline);
        if Instant::now() >= at {
            self.wait_until(deadline, core);
            return None;
        }
        self.wait_until(at, core);
        if Instant::now() >= deadline {
            // Woken too late to rehearse: the tick goes first.
            return None;
        }
        let c0 = thread_cpu_ns();
        feed(r);
        r.twin.tick(tick, t, &mut r.out);
        let cpu = thread_cpu_ns().saturating_sub(c0);
        // Polling asks for the core's memory again at once, then every `WARM_EVERY`.
        Self::poll_until(deadline, core);
        Some(cpu)
    }

    /// Polls the clock to `deadline`, calling `core.keep_warm()` every [`WARM_EVERY`].
    fn poll_until(deadline: Instant, core: &Core) {
        let mut warm_at = Instant::now();
        loop {
            let now = Instant::now();
            if now >= deadline {
                break;
            }
            if now >= warm_at {
                core.keep_warm();
                warm_at = now + WARM_EVERY;
            }
            std::hint::spin_loop();
        }
    }
}

/// A rehearsal of each tick shortly before its deadline (`[realtime] rehearse_us`): a twin of
/// the core (a clone, in the same state) gets the same frames and commands and runs the same
/// tick first, its output thrown away, so that the real tick finds its code, the processor's
/// branch history and its memory ready. The real core's results are unchanged by it: the
/// twin shares nothing with it. Costs a second tick's processor time, spent while the thread
/// would be waiting. Allocates nothing after [`Rehearsal::new`].
pub struct Rehearsal {
    twin: Core,
    out: OutFrame,
    lead: Duration,
}

impl Rehearsal {
    /// A rehearsal `lead` before each deadline, with a twin of `core` as it is now (call it
    /// before the first tick: cloning allocates).
    pub fn new(core: &Core, lead: Duration) -> Self {
        Rehearsal {
            twin: core.clone(),
            out: OutFrame::empty(),
            lead,
        }
    }

    /// How long before each deadline the rehearsal runs.
    pub fn lead(&self) -> Duration {
        self.lead
    }

    /// Gives the twin a frame; give it every frame the core gets, in the same order.
    pub fn push(&mut self, f: &InFrame) {
        self.twin.push(f);
    }

    /// Runs the twin's tick `tick` after the fact, for a tick that was not rehearsed (the
    /// thread was late), so the twin stays a tick for tick copy of the core.
    pub fn catch_up(&mut self, tick: u64, t: f64) {
        self.twin.tick(tick, t, &mut self.out);
    }

    /// The output of the last rehearsed tick (the same as the tick's own when the twin had the
    /// same frames and commands).
    pub fn output(&self) -> &OutFrame {
        &self.out
    }

    /// Gives the twin a control message the core gets.
    pub fn command(&mut self, c: Command) {
        self.twin.command(c);
    }
}

/// Runs the synthesis thread until `stop` is set: ticks on absolute deadlines, reading input
/// and control without waiting, writing output without waiting. With a `rehearsal`, each tick
/// is rehearsed by its twin `rehearsal.lead()` before the deadline, on the frames in the ring
/// by then (they stay in the ring for the tick itself); a tick the thread was too late to
/// rehearse is run by the twin after its output, so the twin keeps in step.
#[allow(clippy::too_many_arguments)]
pub fn run(
    wait: Wait,
    mut core: Core,
    mut rehearsal: Option<Rehearsal>,
    mut input: impl Consumer<Item = InFrame>,
    control: crossbeam_channel::Receiver<Command>,
    mut output: impl Producer<Item = OutFrame>,
    stats: Arc<Stats>,
    start: Instant,
    stop: Arc<AtomicBool>,
) {
    let period = Duration::from_secs_f64(1.0 / core.timing.rate_hz);
    let mut out = OutFrame::empty();
    let mut pacer = Pacer::new(wait);
    let mut k: u64 = 0;
    let first = Instant::now().duration_since(start).as_secs_f64();
    let k0 = (first * core.timing.rate_hz).ceil() as u64;
    while !stop.load(Ordering::Relaxed) {
        let tick = k0 + k;
        let t = tick as f64 / core.timing.rate_hz;
        let deadline = start + period.mul_f64(tick as f64);
        let now = Instant::now();
        // Frames at the front of the ring the twin has already been given.
        let mut rehearsed = 0;
        let mut was_rehearsed = false;
        if deadline > now {
            match rehearsal.as_mut() {
                Some(r) => {
                    let cpu = pacer.wait_rehearsing(deadline, &core, r, tick, t, |r| {
                        for f in input.iter() {
                            r.push(f);
                            rehearsed += 1;
                        }
                    });
                    if let Some(cpu) = cpu {
                        stats.rehearsal_cpu.record(cpu);
                        was_rehearsed = true;
                    }
                }
                None => pacer.wait_until(deadline, &core),
            }
        } else if now - deadline > period * 4 {
            // Far behind (the machine stalled us): skip to the present rather than burst.
            let behind = ((now - deadline).as_secs_f64() * core.timing.rate_hz) as u64;
            stats.overruns.fetch_add(behind, Ordering::Relaxed);
            k += behind;
            continue;
        }
        let t0 = Instant::now();
        let c0 = thread_cpu_ns();
        while let Ok(c) = control.try_recv() {
            core.command(c);
            if let Some(r) = rehearsal.as_mut() {
                r.command(c);
            }
            for (slot, &v) in stats.mix.iter().zip(core.intensities()) {
                slot.store(v.to_bits(), Ordering::Relaxed);
            }
        }
        // Read the frames in place (a frame is 3 KB: no copies out of the ring).
        let mut n_in = 0;
        for f in input.iter() {
            core.push(f);
            n_in += 1;
        }
        if n_in > 0 {
            pacer.input_arrived(t0);
        }
        core.tick(tick, t, &mut out);
        // Both clocks are read before either figure is recorded (recording is not the tick's).
        let cost = t0.elapsed();
        let cpu = thread_cpu_ns().saturating_sub(c0);
        out.done_s = (t0.duration_since(start) + cost).as_secs_f64();
        stats.record_synth(cost.as_nanos() as u64);
        stats.synth_cpu.record(cpu);
        stats.ticks.fetch_add(1, Ordering::Relaxed);
        if output.try_push(out).is_err() {
            stats.drop_output_ring.fetch_add(1, Ordering::Relaxed);
        }
        // After the output, so it costs the tick nothing: the twin gets the frames that came
        // after its rehearsal (they leave the ring only now), and runs a tick it missed.
        if let Some(r) = rehearsal.as_mut() {
            for f in input.iter().take(n_in).skip(rehearsed) {
                r.push(f);
            }
            if !was_rehearsed {
                r.catch_up(tick, t);
            }
        }
        input.skip(n_in);
        k += 1;
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn recent_median_follows_the_recent_middle_and_ignores_one_outlier() {
        let mut m = RecentMedian::new(Duration::from_micros(150));
        assert_eq!(m.get(), Duration::from_micros(150));
        m.record(f64::NAN);
        assert_eq!(m.get(), Duration::from_micros(150));
        for us in [100.0, 300.0, 200.0] {
            m.record(us * 1e-6);
        }
        assert_eq!(m.get().as_micros(), 200);
        // One late tick among the last 32 does not move it.
        m.record(0.5);
        let before = m.get();
        assert!(before <= Duration::from_micros(300), "{before:?}");
        // The window is 32 long: after 32 of a new value, that is the median.
        for _ in 0..32 {
            m.record(40e-6);
        }
        assert_eq!(m.get().as_micros(), 40);
        // Negative and huge durations are clamped to 0..10 ms.
        for _ in 0..32 {
            m.record(-1.0);
        }
        assert_eq!(m.get(), Duration::ZERO);
        for _ in 0..32 {
            m.record(5.0);
        }
        assert_eq!(m.get(), Duration::from_millis(10));
    }
}

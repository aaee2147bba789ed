//! Counters and latency histograms shared by the daemon's threads (atomics only: the
//! synthesis thread updates them without locking).

/// An output frame sent later than this after its grid instant counts as sent late.
pub const SENT_LATE: std::time::Duration = std::time::Duration::from_millis(2);

use super::reject::Reject;
use std::sync::atomic::{AtomicU32, AtomicU64, AtomicU8, AtomicUsize, Ordering};

/// Bins per octave (about 4.4% wide).
const PER_OCTAVE: f64 = 16.0;
/// Bins of a histogram: 16 per octave from 1 microsecond to about 1 second.
pub const BINS: usize = 336;

/// A fixed-bin histogram of durations (nanoseconds), updated with atomics.
#[derive(Debug)]
pub struct Histogram {
    bins: [AtomicU64; BINS],
    /// The sum of every duration recorded (for Prometheus's `_sum`).
    sum_ns: AtomicU64,
}

impl Default for Histogram {
    fn default() -> Self {
        Histogram {
            bins: std::array::from_fn(|_| AtomicU64::new(0)),
            sum_ns: AtomicU64::new(0),
        }
    }
}

fn bin(ns: u64) -> usize {
    let us = (ns as f64 / 1000.0).max(1.0);
    ((us.log2() * PER_OCTAVE) as usize).min(BINS - 1)
}

/// The upper edge of bin `b`, nanoseconds.
pub fn bin_upper_ns(b: usize) -> f64 {
    2f64.powf((b + 1) as f64 / PER_OCTAVE) * 1000.0
}

impl Histogram {
    /// Records one duration.
    pub fn record(&self, ns: u64) {
        self.bins[bin(ns)].fetch_add(1, Ordering::Relaxed);
        self.sum_ns.fetch_add(ns, Ordering::Relaxed);
    }

    /// The sum of every duration recorded, nanoseconds.
    pub fn sum_ns(&self) -> u64 {
        self.sum_ns.load(Ordering::Relaxed)
    }

    /// A copy of the counts.
    pub fn snapshot(&self) -> [u64; BINS] {
        std::array::from_fn(|i| self.bins[i].load(Ordering::Relaxed))
    }
}

/// Percentile (0..1) of counts (the difference of two snapshots, say), as an upper bound in ns.
pub fn percentile(counts: &[u64; BINS], q: f64) -> Option<f64> {
    let total: u64 = counts.iter().sum();
    if total == 0 {
        return None;
    }
    let want = (q * total as f64).ceil().max(1.0) as u64;
    let mut acc = 0;
    for (b, &c) in counts.iter().enumerate() {
        acc += c;
        if acc >= want {
            return Some(bin_upper_ns(b));
        }
    }
    Some(bin_upper_ns(BINS - 1))
}

/// Everything the daemon counts.
#[derive(Debug, Default)]
pub struct Stats {
    /// Good marker frames received.
    pub frames_in: AtomicU64,
    /// Datagrams rejected as malformed, by cause (indexed by [`Reject`] as `usize`).
    pub bad: [AtomicU64; Reject::ALL.len()],
    /// Frames that came too late to be used: older than the stream's last 64 frames, or
    /// after their instant was sampled.
    pub late: AtomicU64,
    /// New sequences: a sender that started again (new origin, numbers back, a pause).
    pub restarts: AtomicU64,
    /// Frames that came out of order (used when their instant had not been sampled yet).
    pub reordered: AtomicU64,
    /// Frames that came twice (the second refused).
    pub duplicates: AtomicU64,
    /// Output ticks (at the synthesis rate) sent from the newest frame held, because the
    /// next had not come in time: stalls, lost frames, a delay too short for the arrivals.
    pub held: AtomicU64,
    /// Lone frames far ahead of the stream, refused.
    pub far_ahead: AtomicU64,
    /// Steps of a sender's capture clock (followed).
    pub clock_steps: AtomicU64,
    /// Connections to a Vicon server closed because it went silent, and made again.
    pub reconnects: AtomicU64,
    /// Datagrams from sources not allowed.
    pub not_allowed: AtomicU64,
    /// Frames of a stream no actor claims (and frames for an actor just removed).
    pub unclaimed: AtomicU64,
    /// Frames before their labels were known.
    pub unlabelled: AtomicU64,
    /// Live Link Face packets with an ARKit weight outside 0..1 (clamped into it).
    pub out_of_range: AtomicU64,
    /// Frames dropped because the input ring was full.
    pub drop_input_ring: AtomicU64,
    /// Output frames dropped because the output ring was full.
    pub drop_output_ring: AtomicU64,
    /// Synthesis ticks.
    pub ticks: AtomicU64,
    /// Ticks skipped because the thread was stalled.
    pub overruns: AtomicU64,
    /// OSC frames sent (to all targets).
    pub frames_out: AtomicU64,
    /// Datagrams a target refused (target down).
    pub send_errors: AtomicU64,
    /// Output frames written to `[record] weights`.
    pub recorded: AtomicU64,
    /// Output frames not recorded because the recorder's ring was full.
    pub record_dropped: AtomicU64,
    /// Failures to open or write the weights file.
    pub record_errors: AtomicU64,
    /// Output frames sent more than [`SENT_LATE`] after their tick's grid instant.
    pub sent_late: AtomicU64,
    /// Control messages applied, and rejected.
    pub control_ok: AtomicU64,
    /// Control messages that were not understood.
    pub control_bad: AtomicU64,
    /// Synthesis time per tick, wall clock (includes preemption by other processes).
    pub synth: Histogram,
    /// Synthesis CPU time per tick (the thread's own cost).
    pub synth_cpu: Histogram,
    /// Receive-to-send latency.
    pub latency: Histogram,
    /// Capture-to-send age, where the input's capture times can be compared with ours.
    pub capture_age: Histogram,
    /// The current emotion (index into the engine's emotions), for the status line.
    pub emotion: AtomicUsize,
    /// The current emotion's intensity (`f32` bits), for the status line.
    pub intensity: AtomicU32,
    /// Every emotion's intensity (`f32` bits; the first [`MIX`]), as of the last control
    /// message, for the status line's mix.
    pub mix: [AtomicU32; MIX],
    /// The rig's markers, and how many of them the newest input frame carried.
    pub markers_rig: AtomicU64,
    /// See `markers_rig`.
    pub markers_seen: AtomicU64,
    /// Fader lines that were not values (or named no emotion).
    pub fader_ignored: AtomicU64,
    /// Monitor requests without the token.
    pub monitor_refused: AtomicU64,
    /// OSC control datagrams from senders `control.allow` does not list.
    pub control_refused: AtomicU64,
    /// MIDI messages that moved something.
    pub midi_ok: AtomicU64,
    /// MIDI messages no mapping takes (note offs aside), or whose target is gone.
    pub midi_ignored: AtomicU64,
    /// MIDI data bytes that belonged to no message.
    pub midi_stray: AtomicU64,
    /// The serial fader: [`SURFACE_OFF`], [`SURFACE_WAITING`] (unplugged or not yet there)
    /// or [`SURFACE_OPEN`], for the monitor.
    pub fader_state: AtomicU8,
    /// The MIDI device, the same way.
    pub midi_state: AtomicU8,
}

/// A control surface that is not configured.
pub const SURFACE_OFF: u8 = 0;
/// A control surface configured but not open (unplugged, or not there yet).
pub const SURFACE_WAITING: u8 = 1;
/// A control surface that is open.
pub const SURFACE_OPEN: u8 = 2;

/// What the monitor says of a surface state.
pub fn surface_name(s: u8) -> &'static str {
    match s {
        SURFACE_OPEN => "open",
        SURFACE_WAITING => "unplugged",
        _ => "off",
    }
}

/// What one actor counts and publishes: for its status line, its summary, and its state file.
#[derive(Debug)]
pub struct ActorStats {
    /// Good marker frames received for this actor.
    pub frames_in: AtomicU64,
    /// Frames sent for this actor (to all its targets).
    pub frames_out: AtomicU64,
    /// Frames that came too late to be used.
    pub late: AtomicU64,
    /// Frames that came out of order, and twice.
    pub reordered: AtomicU64,
    /// See `reordered`.
    pub duplicates: AtomicU64,
    /// Output ticks sent from the newest frame held (see [`Stats::held`]).
    pub held: AtomicU64,
    /// The resampler's delay now, microseconds.
    pub delay_us: AtomicU64,
    /// New input sequences.
    pub restarts: AtomicU64,
    /// Frames dropped because the input ring was full.
    pub drop_input_ring: AtomicU64,
    /// Receive-to-send latency beyond the delay.
    pub latency: Histogram,
    /// Capture-to-send age (see [`Stats::capture_age`]).
    pub capture_age: Histogram,
    /// The rig's markers, and how many the newest frame carried.
    pub markers_rig: AtomicU64,
    /// See `markers_rig`.
    pub markers_seen: AtomicU64,
    /// The current emotion (index into the actor's emotions).
    pub emotion: AtomicUsize,
    /// Every emotion's intensity (`f32` bits; the first [`MIX`]).
    pub mix: [AtomicU32; MIX],
    /// The calibration offset (`f64` bits, rig order, 3 per marker).
    pub calibration: Box<[AtomicU64]>,
    /// Bumped (release) after each change to the emotion, the mix or the calibration; the
    /// state writer compares it with what it last wrote.
    pub state_gen: AtomicU64,
    /// The `state_gen` the state writer last wrote (a new actor's state is its start:
    /// restored, or the configuration's).
    pub state_written: AtomicU64,
    /// The newest markers, as the input task last published them for the monitor (`f32`
    /// bits, rig order, 3 per marker, NaN = missing; at most about 30 times a second).
    pub scope_markers: Box<[AtomicU32]>,
    /// When `scope_markers` was last written (ns since the daemon started).
    pub scope_markers_ns: AtomicU64,
    /// The weights of the newest frame sent (`f32` bits, rig order, as the first output's
    /// response left them), for the monitor.
    pub scope_weights: [AtomicU32; super::pipeline::MAX_SHAPES],
}

impl ActorStats {
    /// Counters for an actor whose rig has `markers` markers, starting from its first state.
    pub fn new(markers: usize, emotion: usize, mix: &[f32], calibration: &[f64]) -> Self {
        let st = ActorStats {
            frames_in: AtomicU64::new(0),
            frames_out: AtomicU64::new(0),
            late: AtomicU64::new(0),
            reordered: AtomicU64::new(0),
            duplicates: AtomicU64::new(0),
            held: AtomicU64::new(0),
            delay_us: AtomicU64::new(0),
            restarts: AtomicU64::new(0),
            drop_input_ring: AtomicU64::new(0),
            latency: Histogram::default(),
            capture_age: Histogram::default(),
            markers_rig: AtomicU64::new(markers as u64),
            markers_seen: AtomicU64::new(0),
            emotion: AtomicUsize::new(emotion),
            mix: std::array::from_fn(|_| AtomicU32::new(0)),
            calibration: (0..markers * 3).map(|_| AtomicU64::new(0)).collect(),
            state_gen: AtomicU64::new(0),
            state_written: AtomicU64::new(0),
            scope_markers: (0..markers * 3)
                .map(|_| AtomicU32::new(f32::NAN.to_bits()))
                .collect(),
            scope_markers_ns: AtomicU64::new(0),
            scope_weights: std::array::from_fn(|_| AtomicU32::new(0)),
        };
        for (s, v) in st.mix.iter().zip(mix) {
            s.store(v.to_bits(), Ordering::Relaxed);
        }
        for (s, v) in st.calibration.iter().zip(calibration) {
            s.store(v.to_bits(), Ordering::Relaxed);
        }
        st
    }

    /// The emotion and the mix as last published.
    pub fn mix(&self, emotions: usize) -> (usize, Vec<f32>) {
        (
            self.emotion.load(Ordering::Relaxed),
            self.mix
                .iter()
                .take(emotions)
                .map(|v| f32::from_bits(v.load(Ordering::Relaxed)))
                .collect(),
        )
    }

    /// Publishes a frame's markers for the monitor, unless it did so under `every_ns` ago
    /// (`now_ns` since the daemon started). Stores only: the input task never waits on it.
    pub fn publish_markers(&self, xyz: &[f32], now_ns: u64, every_ns: u64) {
        let last = self.scope_markers_ns.load(Ordering::Relaxed);
        if last != 0 && now_ns.saturating_sub(last) < every_ns {
            return;
        }
        for (s, v) in self.scope_markers.iter().zip(xyz) {
            s.store(v.to_bits(), Ordering::Relaxed);
        }
        self.scope_markers_ns
            .store(now_ns.max(1), Ordering::Relaxed);
    }

    /// Publishes the weights of a frame sent (stores only).
    pub fn publish_weights(&self, w: &[f32]) {
        for (s, v) in self.scope_weights.iter().zip(w) {
            s.store(v.to_bits(), Ordering::Relaxed);
        }
    }

    /// The calibration as last published.
    pub fn calibration(&self) -> Vec<f64> {
        self.calibration
            .iter()
            .map(|v| f64::from_bits(v.load(Ordering::Relaxed)))
            .collect()
    }
}

/// Emotions whose mix levels the status line can show.
pub const MIX: usize = 16;

impl Stats {
    /// Records a tick's synthesis cost.
    pub fn record_synth(&self, ns: u64) {
        self.synth.record(ns);
    }

    /// The current emotion's index and intensity, as of the last frame the sender took.
    pub fn expression(&self) -> (usize, f32) {
        (
            self.emotion.load(Ordering::Relaxed),
            f32::from_bits(self.intensity.load(Ordering::Relaxed)),
        )
    }

    /// Traffic that was counted and ignored, by cause (zeros left out): what the status line
    /// and the final summary show.
    pub fn ignored(&self) -> Vec<(&'static str, u64)> {
        [
            ("not-allowed", &self.not_allowed),
            ("unclaimed", &self.unclaimed),
            ("before-labels", &self.unlabelled),
            ("out-of-range", &self.out_of_range),
            ("far-ahead", &self.far_ahead),
            ("control", &self.control_bad),
            ("control-refused", &self.control_refused),
            ("monitor-refused", &self.monitor_refused),
            ("fader", &self.fader_ignored),
            ("midi", &self.midi_ignored),
            ("midi-stray", &self.midi_stray),
        ]
        .into_iter()
        .map(|(k, v)| (k, v.load(Ordering::Relaxed)))
        .filter(|(_, v)| *v > 0)
        .collect()
    }

    /// The ignored counts as the status line and the summary print them.
    pub fn ignored_text(&self) -> String {
        let v = self.ignored();
        if v.is_empty() {
            "ignored 0".to_string()
        } else {
            let parts: Vec<String> = v.iter().map(|(k, n)| format!("{k} {n}")).collect();
            format!("ignored {}", parts.join(" "))
        }
    }

    /// All malformed datagrams.
    pub fn bad_total(&self) -> u64 {
        self.bad.iter().map(|a| a.load(Ordering::Relaxed)).sum()
    }

    /// The causes of the malformed datagrams, as the status line and the summary print them
    /// after the total: "" when there were none, else " (truncated 2, length 1)".
    pub fn bad_causes(&self) -> String {
        let causes: Vec<String> = Reject::ALL
            .iter()
            .zip(&self.bad)
            .map(|(r, n)| (r, n.load(Ordering::Relaxed)))
            .filter(|(_, n)| *n > 0)
            .map(|(r, n)| format!("{} {n}", r.name()))
            .collect();
        if causes.is_empty() {
            String::new()
        } else {
            format!(" ({})", causes.join(", "))
        }
    }
}

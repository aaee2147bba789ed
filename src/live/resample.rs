//! The resampler: marker frames at any rate (60, 100, 120, 240 Hz, jittery, reordered,
//! duplicated, with gaps) onto an exact output grid on capture time, behind a fixed delay.
//!
//! A marker missing in one frame is bridged by interpolation between its nearest visible
//! samples when they are at most `max_gap_s` apart, or held from the last one for up to
//! `max_gap_s`; beyond that it is missing. When the stream stalls the last frame is held;
//! the caller eases to neutral (see [`Sample::Stalled`]).
//!
//! A frame that arrives out of order is put in its place while its instant is still ahead of
//! what has been sampled; after that it is too late. [`AutoDelay`] chooses the delay from the
//! arrivals when `[resample] delay = "auto"`.
//!
//! Fixed memory: [`Resampler::new`] allocates the history; `push` and `sample` allocate nothing.

/// Frames of history kept (enough for 240 Hz input behind 100 ms of delay and jitter).
pub const HISTORY: usize = 48;

/// What the output frame is.
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum Sample {
    /// Interpolated from frames either side.
    Live,
    /// Past the newest frame by this many seconds: the newest frame held.
    Stalled(f64),
    /// Nothing received yet.
    Empty,
}

/// Resampler settings.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct ResampleParams {
    /// Longest marker gap bridged or held, seconds.
    pub max_gap_s: f64,
}

impl Default for ResampleParams {
    fn default() -> Self {
        ResampleParams { max_gap_s: 0.1 }
    }
}

/// Fixed-memory resampler for one stream.
#[derive(Debug, Clone)]
pub struct Resampler {
    m3: usize,
    p: ResampleParams,
    times: Vec<f64>,
    data: Vec<f32>,
    /// Index of the oldest frame and the number held.
    head: usize,
    len: usize,
    /// The latest instant sampled: a frame at or before it comes too late.
    floor: f64,
}

/// What [`Resampler::push`] did with a frame.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Pushed {
    /// Newer than every frame held.
    Newest,
    /// Older than the newest, put in its place: its instant had not been sampled yet.
    InPlace,
    /// Refused: its instant has been sampled already, or a frame of the same instant is held.
    TooLate,
}

impl Resampler {
    /// A resampler for frames of `markers` markers.
    pub fn new(markers: usize, p: ResampleParams) -> Self {
        Resampler {
            m3: markers * 3,
            p,
            times: vec![0.0; HISTORY],
            data: vec![f32::NAN; HISTORY * markers * 3],
            head: 0,
            len: 0,
            floor: f64::NEG_INFINITY,
        }
    }

    /// Time of the newest frame held.
    pub fn newest(&self) -> Option<f64> {
        (self.len > 0).then(|| self.times[self.slot(self.len - 1)])
    }

    /// The stream's period: the least spacing of the frames held.
    fn period(&self) -> f64 {
        (1..self.len)
            .map(|i| self.times[self.slot(i)] - self.times[self.slot(i - 1)])
            .fold(f64::INFINITY, f64::min)
    }

    /// The soonest the frame after the newest held can come: it is captured a period after
    /// it, and the times held are capture instants on the receiver's clock at the stream's
    /// least latency (infinite while fewer than two frames are held).
    pub fn next_at(&self) -> f64 {
        self.newest().map_or(f64::INFINITY, |n| n + self.period())
    }

    fn slot(&self, k: usize) -> usize {
        (self.head + k) % HISTORY
    }

    /// Adds a frame captured at `t` seconds: the newest, or an older one put in its place
    /// while its instant is still ahead of the latest one sampled. A frame of an instant
    /// already held (a duplicate) or already sampled is refused.
    pub fn push(&mut self, t: f64, xyz: &[f32]) -> Pushed {
        if !t.is_finite() || t <= self.floor {
            return Pushed::TooLate;
        }
        let newest = self.newest();
        if newest.is_some_and(|n| t <= n) && (0..self.len).any(|k| self.times[self.slot(k)] == t) {
            return Pushed::TooLate;
        }
        if self.len == HISTORY {
            if self.times[self.slot(0)] > t {
                // Older than all the history: nothing to put it beside.
                return Pushed::TooLate;
            }
            self.head = (self.head + 1) % HISTORY;
            self.len -= 1;
        }
        let s = self.slot(self.len);
        self.times[s] = t;
        let m3 = self.m3;
        let n = xyz.len().min(m3);
        self.data[s * m3..s * m3 + n].copy_from_slice(&xyz[..n]);
        self.data[s * m3 + n..(s + 1) * m3].fill(f32::NAN);
        self.len += 1;
        // Into its place: swap back past the newer frames (out of order arrivals are a few
        // frames off at most).
        let mut k = self.len - 1;
        while k > 0 && self.times[self.slot(k - 1)] > t {
            let (a, b) = (self.slot(k - 1), self.slot(k));
            self.times.swap(a, b);
            for i in 0..m3 {
                self.data.swap(a * m3 + i, b * m3 + i);
            }
            k -= 1;
        }
        if k == self.len - 1 {
            Pushed::Newest
        } else {
            Pushed::InPlace
        }
    }

    /// Whether [`sample`](Self::sample) at `t` already has every frame it will have by `by`
    /// (the same clock): a frame later than `t` is held, it follows the frame before `t` by no
    /// more than the stream's period (none is missing between them, so none can still arrive
    /// in place), and each of its markers is visible, or was seen in no frame held, or is
    /// bridged: shown in a later frame held with none missing between, or hidden in every
    /// frame since with none missing, when the next frame is captured (and so arrives) after
    /// `by`. Then the instant can be computed before its deadline `by`.
    pub fn ready(&self, t: f64, by: f64) -> bool {
        let Some(k) = (0..self.len).find(|&i| self.times[self.slot(i)] > t) else {
            return false;
        };
        if k == 0 || self.len < 3 {
            return false;
        }
        let gap = |i: usize| self.times[self.slot(i)] - self.times[self.slot(i - 1)];
        let period = self.period();
        if gap(k) > 1.5 * period {
            return false;
        }
        // The frames from the one after `t` with none missing between them.
        let run = (k + 1..self.len)
            .find(|&i| gap(i) > 1.5 * period)
            .unwrap_or(self.len);
        // (`next_at`, with the period at hand.)
        let none_by = run == self.len && self.times[self.slot(self.len - 1)] + period > by;
        let m3 = self.m3;
        let shown = |i: usize, m: usize| self.data[self.slot(i) * m3 + 3 * m].is_finite();
        (0..m3 / 3).all(|m| {
            shown(k, m)
                || (0..self.len).all(|i| !shown(i, m))
                || none_by
                || (k + 1..run).any(|i| shown(i, m))
        })
    }

    /// The frame at time `t` into `out` (`markers * 3`). Frames at or before the latest
    /// instant sampled are too late from then on.
    pub fn sample(&mut self, t: f64, out: &mut [f32]) -> Sample {
        if self.len == 0 {
            out[..self.m3].fill(f32::NAN);
            return Sample::Empty;
        }
        if t > self.floor {
            self.floor = t;
        }
        let newest = self.times[self.slot(self.len - 1)];
        let state = if t > newest {
            Sample::Stalled(t - newest)
        } else {
            Sample::Live
        };
        // k: first held frame later than t (len if none).
        let mut k = self.len;
        for i in 0..self.len {
            if self.times[self.slot(i)] > t {
                k = i;
                break;
            }
        }
        let m3 = self.m3;
        for m in 0..m3 / 3 {
            // Nearest visible sample at or before t, and after t.
            let mut before = None;
            for i in (0..k).rev() {
                let s = self.slot(i);
                if self.data[s * m3 + 3 * m].is_finite() {
                    before = Some(s);
                    break;
                }
            }
            let mut after = None;
            for i in k..self.len {
                let s = self.slot(i);
                if self.data[s * m3 + 3 * m].is_finite() {
                    after = Some(s);
                    break;
                }
            }
            let o = &mut out[3 * m..3 * m + 3];
            match (before, after) {
                (Some(a), Some(b))
                    if self.times[b] - self.times[a] <= self.p.max_gap_s.max(1e-9)
                        || self.times[a] == t =>
                {
                    let (ta, tb) = (self.times[a], self.times[b]);
                    let u = if tb > ta {
                        ((t - ta) / (tb - ta)) as f32
                    } else {
                        0.0
                    };
                    for ax in 0..3 {
                        let (x, y) = (
                            self.data[a * m3 + 3 * m + ax],
                            self.data[b * m3 + 3 * m + ax],
                        );
                        o[ax] = if u == 0.0 { x } else { x + u * (y - x) };
                    }
                }
                (Some(a), _)
                    if t - self.times[a] <= self.p.max_gap_s
                        || matches!(state, Sample::Stalled(_)) && self.times[a] == newest =>
                {
                    o.copy_from_slice(&self.data[a * m3 + 3 * m..a * m3 + 3 * m + 3]);
                }
                (None, Some(b)) if self.times[b] - t <= self.p.max_gap_s => {
                    o.copy_from_slice(&self.data[b * m3 + 3 * m..b * m3 + 3 * m + 3]);
                }
                _ => o.fill(f32::NAN),
            }
        }
        state
    }
}

/// How far back [`AutoDelay`] looks at arrivals, seconds.
pub const AUTO_WINDOW_S: f64 = 10.0;
/// What [`AutoDelay`] adds to the period and the lateness, seconds ...
pub const AUTO_MARGIN_S: f64 = 0.0001;
/// ... and this share of the lateness: the largest of a window is a sample of the tail, and
/// the next late frame may come a little later still.
pub const AUTO_SPREAD: f64 = 0.1;
/// The share of a window's latest arrivals the delay leaves out (0.25%: three frames in 10 s at
/// 120 Hz). They are the machines' own hiccups (a sender or receiver woken a millisecond late),
/// and each costs one held tick; covering them would keep the delay up by that millisecond for
/// every frame. A real tail of the network (1% of frames 20 ms late) is four times this share
/// and is covered.
pub const AUTO_TAIL: f64 = 0.0025;
/// How fast the delay grows (5%: the output grid runs at 95% of real time while it grows).
pub const AUTO_GROW: f64 = 0.05;
/// How fast it shrinks (1%: the grid runs at 101%).
pub const AUTO_SHRINK: f64 = 0.01;
/// Lateness is binned in steps of this, seconds.
const BIN_S: f64 = 1e-4;
const BINS: usize = 1501;
/// Arrivals the window holds at most (10 s of 400 Hz).
const WINDOW_FRAMES: usize = 4096;
/// Input periods the period estimate takes the median of.
const GAPS: usize = 15;

/// `[resample] delay = "auto"`: the delay is one input period, plus the largest lateness of
/// the last [`AUTO_WINDOW_S`] but for the latest [`AUTO_TAIL`] of frames (lateness: arrival minus
/// mapped capture time, how much later than the stream's earliest-arriving frames a frame
/// came) and [`AUTO_SPREAD`] of it, plus [`AUTO_MARGIN_S`], kept within `[min, max]`. It starts at `max`; it grows as soon as a frame comes later than the delay
/// covers, and shrinks only once a whole window has been seen; in both directions it moves
/// by at most [`AUTO_GROW`] or [`AUTO_SHRINK`] of the time passing, so the instant sampled
/// always moves forward, at 95% to 101% of real time. Fixed memory; nothing allocates after
/// [`AutoDelay::new`].
#[derive(Debug, Clone)]
pub struct AutoDelay {
    min_s: f64,
    max_s: f64,
    delay_s: f64,
    bins: Vec<u32>,
    /// The highest bin in use (0 when none).
    top: usize,
    /// (receive time, bin) of the arrivals in the window, oldest first (a ring).
    ring: Vec<(f64, u16)>,
    head: usize,
    len: usize,
    first_s: f64,
    last_mapped: f64,
    gaps: [f64; GAPS],
    n_gaps: usize,
    period_s: f64,
}

impl AutoDelay {
    /// A delay within `[min_s, max_s]`, starting at `max_s`.
    pub fn new(min_s: f64, max_s: f64) -> Self {
        AutoDelay {
            min_s,
            max_s,
            delay_s: max_s,
            bins: vec![0; BINS],
            top: 0,
            ring: vec![(0.0, 0); WINDOW_FRAMES],
            head: 0,
            len: 0,
            first_s: f64::NAN,
            last_mapped: f64::NAN,
            gaps: [0.0; GAPS],
            n_gaps: 0,
            period_s: f64::NAN,
        }
    }

    /// The current delay, seconds.
    #[cfg(test)]
    fn delay(&self) -> f64 {
        self.delay_s
    }

    /// A frame arrived at `recv_s` whose capture time maps to `mapped_s`; `newest` when it
    /// is newer than every frame before it (only those measure the input period).
    pub fn arrival(&mut self, mapped_s: f64, recv_s: f64, newest: bool) {
        if self.first_s.is_nan() {
            self.first_s = recv_s;
        }
        if newest {
            if self.last_mapped.is_finite() {
                let gap = mapped_s - self.last_mapped;
                if gap > 0.0 {
                    self.gaps[self.n_gaps % GAPS] = gap;
                    self.n_gaps += 1;
                    let n = self.n_gaps.min(GAPS);
                    let mut g = self.gaps;
                    g[..n].sort_unstable_by(f64::total_cmp);
                    self.period_s = g[n / 2];
                }
            }
            self.last_mapped = mapped_s;
        }
        let late = (recv_s - mapped_s).clamp(0.0, self.max_s);
        let bin = ((late / BIN_S).round() as usize).min(BINS - 1);
        if self.len == WINDOW_FRAMES {
            self.drop_oldest();
        }
        self.ring[(self.head + self.len) % WINDOW_FRAMES] = (recv_s, bin as u16);
        self.len += 1;
        self.bins[bin] += 1;
        self.top = self.top.max(bin);
    }

    /// The oldest arrival leaves the window.
    fn drop_oldest(&mut self) {
        let (_, b) = self.ring[self.head];
        self.bins[b as usize] -= 1;
        self.head = (self.head + 1) % WINDOW_FRAMES;
        self.len -= 1;
        while self.top > 0 && self.bins[self.top] == 0 {
            self.top -= 1;
        }
    }

    /// A stream that starts again (a new sender, a stepped clock): its lateness is measured
    /// anew, its period too; the delay moves from where it is.
    pub fn restart(&mut self) {
        self.bins.iter_mut().for_each(|b| *b = 0);
        self.top = 0;
        self.head = 0;
        self.len = 0;
        self.last_mapped = f64::NAN;
        self.n_gaps = 0;
        self.first_s = f64::NAN;
    }

    /// What the delay is moving to: period + largest lateness in the window + margin (the
    /// current delay while no period is known).
    pub fn target(&self) -> f64 {
        if !self.period_s.is_finite() || self.len == 0 {
            return self.delay_s;
        }
        // The largest lateness, leaving out the latest [`AUTO_TAIL`] (three frames in 10 s at 120 Hz: a
        // hiccup of either machine, not the network's tail).
        let skip = (self.len as f64 * AUTO_TAIL) as usize;
        let (mut b, mut seen) = (self.top, 0usize);
        loop {
            seen += self.bins[b] as usize;
            if seen > skip || b == 0 {
                break;
            }
            b -= 1;
        }
        let late = b as f64 * BIN_S;
        (self.period_s + late * (1.0 + AUTO_SPREAD) + AUTO_MARGIN_S).clamp(self.min_s, self.max_s)
    }

    /// Moves the delay on by one tick of `dt_s` at `now_s` (receive clock); returns it.
    pub fn step(&mut self, now_s: f64, dt_s: f64) -> f64 {
        while self.len > 0 && self.ring[self.head].0 < now_s - AUTO_WINDOW_S {
            self.drop_oldest();
        }
        let target = self.target();
        if target > self.delay_s {
            self.delay_s = target.min(self.delay_s + AUTO_GROW * dt_s);
        } else if now_s - self.first_s >= AUTO_WINDOW_S {
            self.delay_s = target.max(self.delay_s - AUTO_SHRINK * dt_s);
        }
        self.delay_s
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn interpolates_holds_and_stalls() {
        let mut r = Resampler::new(1, ResampleParams::default());
        let mut out = [0f32; 3];
        assert_eq!(r.sample(0.0, &mut out), Sample::Empty);
        r.push(0.0, &[0.0, 0.0, 0.0]);
        r.push(1.0 / 60.0, &[6.0, 0.0, 0.0]);
        assert_eq!(r.sample(1.0 / 120.0, &mut out), Sample::Live);
        assert!((out[0] - 3.0).abs() < 1e-5);
        assert_eq!(
            r.push(1.0 / 60.0, &[9.0, 0.0, 0.0]),
            Pushed::TooLate,
            "duplicates are ignored"
        );
        r.push(2.0 / 60.0, &[f32::NAN; 3]);
        r.push(3.0 / 60.0, &[18.0, 0.0, 0.0]);
        r.sample(2.0 / 60.0, &mut out);
        assert!(
            (out[0] - 12.0).abs() < 1e-4,
            "a one-frame gap is bridged: {}",
            out[0]
        );
        assert!(matches!(r.sample(1.0, &mut out), Sample::Stalled(_)));
        assert_eq!(out[0], 18.0);
    }
    #[test]
    fn an_instant_is_ready_once_the_frames_either_side_are_in_and_none_can_come_between() {
        let p = 1.0 / 120.0;
        // A deadline far off: any frame could still come by then.
        let never = f64::INFINITY;
        let mut r = Resampler::new(2, ResampleParams::default());
        for k in 0..3 {
            assert!(!r.ready(k as f64 * p, never), "{k}: nothing later held yet");
            r.push(k as f64 * p, &[k as f32, 0.0, 0.0, 1.0, 1.0, 1.0]);
        }
        assert!(r.ready(1.5 * p, never) && !r.ready(2.0 * p, never) && !r.ready(2.5 * p, never));
        // Frame 4 before frame 3: until 3 comes, instants between 2 and 4 are not ready.
        r.push(4.0 * p, &[4.0, 0.0, 0.0, 1.0, 1.0, 1.0]);
        assert!(!r.ready(2.5 * p, never) && !r.ready(3.5 * p, never));
        r.push(3.0 * p, &[3.0, 0.0, 0.0, 1.0, 1.0, 1.0]);
        assert!(r.ready(2.5 * p, never) && r.ready(3.5 * p, never));
        // A marker hidden in the frame after the instant: a later frame could bridge it, if it
        // came by the deadline (frame 6 is captured at 6p, so it cannot come before).
        r.push(5.0 * p, &[5.0, 0.0, 0.0, f32::NAN, f32::NAN, f32::NAN]);
        assert!(!r.ready(4.5 * p, 6.0 * p) && r.ready(4.5 * p, 5.9 * p));
        r.push(6.0 * p, &[6.0, 0.0, 0.0, 1.0, 1.0, 1.0]);
        assert!(r.ready(4.5 * p, 9.0 * p) && r.ready(5.5 * p, 9.0 * p));
        // Hidden again, and frame 8 before frame 7: 7 could still come and show it.
        r.push(8.0 * p, &[8.0, 0.0, 0.0, f32::NAN, f32::NAN, f32::NAN]);
        r.push(7.0 * p, &[7.0, 0.0, 0.0, f32::NAN, f32::NAN, f32::NAN]);
        assert!(!r.ready(6.5 * p, 9.0 * p) && r.ready(6.5 * p, 8.9 * p));
        let mut q = r.clone();
        q.push(10.0 * p, &[10.0, 0.0, 0.0, 1.0, 1.0, 1.0]);
        assert!(
            !q.ready(6.5 * p, 9.0 * p) && !q.ready(6.5 * p, 8.9 * p),
            "9 is missing"
        );
        // A marker no frame has shown does not hold an instant back.
        let mut r = Resampler::new(2, ResampleParams::default());
        for k in 0..3 {
            r.push(
                k as f64 * p,
                &[k as f32, 0.0, 0.0, f32::NAN, f32::NAN, f32::NAN],
            );
        }
        assert!(r.ready(1.5 * p, never));
    }

    #[test]
    fn a_frame_out_of_order_is_put_in_its_place_until_its_instant_is_sampled() {
        let mut r = Resampler::new(1, ResampleParams::default());
        let mut out = [0f32; 3];
        let p = 1.0 / 120.0;
        assert_eq!(r.push(0.0, &[0.0; 3]), Pushed::Newest);
        assert_eq!(r.push(2.0 * p, &[20.0, 0.0, 0.0]), Pushed::Newest);
        assert_eq!(r.push(p, &[5.0, 0.0, 0.0]), Pushed::InPlace);
        r.sample(p, &mut out);
        assert_eq!(out[0], 5.0, "the frame that came late is used");
        assert_eq!(r.push(p, &[6.0, 0.0, 0.0]), Pushed::TooLate, "a duplicate");
        assert_eq!(r.push(3.0 * p, &[30.0, 0.0, 0.0]), Pushed::Newest);
        r.sample(2.5 * p, &mut out);
        assert_eq!(
            r.push(2.2 * p, &[1.0, 0.0, 0.0]),
            Pushed::TooLate,
            "its instant was sampled"
        );
        r.sample(2.5 * p, &mut out);
        assert!((out[0] - 25.0).abs() < 1e-4, "{}", out[0]);
    }

    #[test]
    fn the_auto_delay_settles_on_period_and_lateness_and_never_jumps() {
        let p = 1.0 / 120.0;
        let dt = 1.0 / 120.0;
        let mut a = AutoDelay::new(0.002, 0.05);
        let mut last_ts = f64::NEG_INFINITY;
        let mut run = |a: &mut AutoDelay, from: usize, to: usize, late: &dyn Fn(usize) -> f64| {
            for k in from..to {
                let t = k as f64 * dt;
                a.arrival(k as f64 * p, k as f64 * p + 0.0002 + late(k), true);
                let d = a.step(t, dt);
                let ts = t - d;
                assert!(ts > last_ts, "the sampled instant goes back at {t}");
                if last_ts.is_finite() {
                    let rate = (ts - last_ts) / dt;
                    assert!((0.949..=1.011).contains(&rate), "grid rate {rate} at {t}");
                }
                last_ts = ts;
            }
        };
        // Clean: from 50 ms down to a period + 0.2 ms + the margin.
        run(&mut a, 0, 120 * 20, &|_| 0.0);
        let want = p + 0.0002 * (1.0 + AUTO_SPREAD) + AUTO_MARGIN_S;
        assert!((a.delay() - want).abs() < 1.5e-4, "{} vs {want}", a.delay());
        // Every 100th frame 20 ms late: it grows to cover them, at 5%.
        run(&mut a, 120 * 20, 120 * 30, &|k| {
            if k % 100 == 0 {
                0.02
            } else {
                0.0
            }
        });
        assert!(
            (a.delay() - (want + 0.02 * (1.0 + AUTO_SPREAD))).abs() < 2e-4,
            "{}",
            a.delay()
        );
        // They stop: it shrinks back once they are out of the window.
        run(&mut a, 120 * 30, 120 * 45, &|_| 0.0);
        assert!((a.delay() - want).abs() < 2e-4, "{}", a.delay());
    }
}

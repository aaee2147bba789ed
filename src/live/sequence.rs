//! Frame-number order of one input stream, and when a sender has started again.
//!
//! A frame newer than the last one taken is taken. One older than it but among the last 64
//! numbers, and not seen yet, came out of order: it is taken too (the resampler puts it in
//! its place if its instant is still ahead); one seen already is a duplicate, and one older
//! still is late. But a
//! sender that restarts (a Vicon server restarted, a second `expressd replay`) numbers its
//! frames from the start again, and holding it to the old numbers would refuse a whole take.
//! So a new sequence starts when the frames come from another origin (a new source port, a
//! new TCP session), when the numbers jump back by more than a second's worth of frames, or
//! after a pause longer than the stall hold. A lone far-ahead number (a corrupt or stray
//! frame) is dropped rather than followed; two in a row that agree are a real jump.
//!
//! The sender's capture clock is watched too: when it moves by more than [`CLOCK_STEP_S`]
//! more (or less) than the receive clock between two frames (NTP stepped it, an operator set
//! it), the frame starts a new clock, so the resampler follows it instead of waiting for the
//! old clock to come back.

use std::net::SocketAddr;

/// Why a new sequence started.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Restart {
    /// The frames come from another source address or port, or a new connection.
    Origin,
    /// The numbers went back by more than a second's worth of frames.
    Back,
    /// The numbers went forward by more than a second's worth, twice in a row.
    Ahead,
    /// The stream paused for longer than the stall hold.
    Pause,
}

impl Restart {
    /// What happened, for the log.
    pub fn name(self) -> &'static str {
        match self {
            Restart::Origin => "the frames come from a new sender (source port or connection)",
            Restart::Back => "the frame numbers went back by more than a second's worth",
            Restart::Ahead => "the frame numbers jumped ahead by more than a second's worth",
            Restart::Pause => "the stream paused for longer than the stall hold",
        }
    }
}

/// A capture clock that moves this much more or less than the receive clock between two
/// frames has stepped, seconds.
pub const CLOCK_STEP_S: f64 = 1.0;

/// How far back (in frame numbers) a frame out of order is still taken.
pub const REORDER: u32 = 64;

/// What to do with a frame.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Verdict {
    /// Newer than the last: take it.
    Take,
    /// The first frame of a new sequence: take it.
    Restart(Restart),
    /// Older than the last, among the last [`REORDER`] numbers and not seen yet: take it.
    Reordered,
    /// A number seen already: refuse it.
    Duplicate,
    /// Older than the last [`REORDER`] numbers: refuse it.
    Late,
    /// Far ahead of the stream, alone: refuse it (the next frame tells whether it was a jump).
    FarAhead,
}

/// The order of one input stream.
#[derive(Debug, Clone)]
pub struct Sequence {
    hold_s: f64,
    last: Option<(u32, f64)>,
    /// Which of the [`REORDER`] numbers up to the last have been seen (bit k: last - k).
    seen: u64,
    origin: Option<u64>,
    ahead: Option<u32>,
    // The stream's frame rate, measured from an anchor frame (number, time).
    anchor: Option<(u32, f64)>,
    rate: f64,
    /// The last frame's (capture time, receive time), seconds, when it carried a capture time.
    clock: Option<(f64, f64)>,
}

/// A stable key for a UDP sender's address.
pub fn origin_of(addr: SocketAddr) -> u64 {
    use std::hash::{Hash, Hasher};
    let mut h = std::collections::hash_map::DefaultHasher::new();
    addr.hash(&mut h);
    h.finish()
}

impl Sequence {
    /// A stream whose pauses longer than `hold_s` start a new sequence.
    pub fn new(hold_s: f64) -> Self {
        Sequence {
            hold_s,
            last: None,
            seen: 0,
            origin: None,
            ahead: None,
            anchor: None,
            rate: 120.0,
            clock: None,
        }
    }

    /// A second's worth of frames at the stream's rate.
    fn window(&self) -> u32 {
        self.rate.round().clamp(30.0, 2000.0) as u32
    }

    /// The capture time of a frame just taken (`capture_s`, received at `now_s`): the step
    /// of the sender's clock, in seconds, when it stepped since the last frame. A new
    /// sequence (`restart`) starts a new clock without a step.
    pub fn clock(&mut self, capture_s: f64, now_s: f64, restart: bool) -> Option<f64> {
        let last = self.clock.replace((capture_s, now_s));
        match last {
            Some((c, r)) if !restart => {
                let step = (capture_s - c) - (now_s - r);
                (step.abs() > CLOCK_STEP_S).then_some(step)
            }
            _ => None,
        }
    }

    /// Frame `n` from `origin`, received at `now_s` seconds.
    pub fn accept(&mut self, origin: u64, n: u32, now_s: f64) -> Verdict {
        let verdict = match self.last {
            None => Verdict::Take,
            Some(_) if self.origin != Some(origin) => Verdict::Restart(Restart::Origin),
            Some((_, t)) if now_s - t > self.hold_s => Verdict::Restart(Restart::Pause),
            Some((l, _)) => {
                let d = n.wrapping_sub(l) as i32;
                let w = self.window() as i32;
                if d > w {
                    match self.ahead.take() {
                        Some(a)
                            if n.wrapping_sub(a) as i32 > 0 && n.wrapping_sub(a) as i32 <= w =>
                        {
                            Verdict::Restart(Restart::Ahead)
                        }
                        _ => {
                            self.ahead = Some(n);
                            return Verdict::FarAhead;
                        }
                    }
                } else if d > 0 {
                    Verdict::Take
                } else if d < -w {
                    Verdict::Restart(Restart::Back)
                } else if ((-d) as u32) < REORDER {
                    let bit = 1u64 << ((-d) as u32);
                    if self.seen & bit != 0 {
                        return Verdict::Duplicate;
                    }
                    self.seen |= bit;
                    return Verdict::Reordered;
                } else {
                    Verdict::Late
                }
            }
        };
        if verdict == Verdict::Late {
            return verdict;
        }
        self.ahead = None;
        if matches!(verdict, Verdict::Restart(_)) || self.last.is_none() {
            self.anchor = Some((n, now_s));
        } else if let Some((n0, t0)) = self.anchor {
            let dt = now_s - t0;
            if dt >= 1.0 {
                let frames = n.wrapping_sub(n0) as f64;
                if frames > 0.0 {
                    self.rate = frames / dt;
                }
                self.anchor = Some((n, now_s));
            }
        }
        let d = self.last.map_or(0, |(l, _)| n.wrapping_sub(l));
        self.seen = if matches!(verdict, Verdict::Restart(_)) || self.last.is_none() || d >= 64 {
            1
        } else {
            (self.seen << d) | 1
        };
        self.origin = Some(origin);
        self.last = Some((n, now_s));
        verdict
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn run(
        s: &mut Sequence,
        origin: u64,
        frames: impl IntoIterator<Item = u32>,
        t0: f64,
    ) -> Vec<Verdict> {
        frames
            .into_iter()
            .enumerate()
            .map(|(k, n)| s.accept(origin, n, t0 + k as f64 / 120.0))
            .collect()
    }

    #[test]
    fn newer_frames_are_taken_and_older_or_repeated_ones_are_late() {
        let mut s = Sequence::new(0.25);
        let v = run(&mut s, 1, [5, 6, 8, 7, 8, 9, 7, 10], 0.0);
        use Verdict::*;
        assert_eq!(
            v,
            [Take, Take, Take, Reordered, Duplicate, Take, Duplicate, Take]
        );
        let v = run(
            &mut s,
            1,
            (11..100).filter(|&n| n != 35 && n != 36),
            8.0 / 120.0,
        );
        assert!(v.iter().all(|v| *v == Take), "{v:?}");
        let t = 100.0 / 120.0;
        assert_eq!(s.accept(1, 99 - 63, t), Reordered, "63 back: in time");
        assert_eq!(s.accept(1, 99 - 64, t), Late, "64 back: too old");
    }

    #[test]
    fn a_sender_that_starts_again_is_a_new_sequence_at_once() {
        use Verdict::*;
        // The same sender numbering from 0 again after 600 frames: a jump back of over 1 s.
        let mut s = Sequence::new(0.25);
        run(&mut s, 1, 0..600, 0.0);
        let v = run(&mut s, 1, 0..5, 5.0 + 1.0 / 120.0);
        assert_eq!(v[0], Restart(super::Restart::Back), "{v:?}");
        assert_eq!(&v[1..], [Take; 4]);
        // A new source port, numbers just behind the last: new at once.
        let mut s = Sequence::new(0.25);
        run(&mut s, 1, 0..100, 0.0);
        let v = run(&mut s, 2, 90..95, 100.0 / 120.0);
        assert_eq!(v[0], Restart(super::Restart::Origin));
        assert_eq!(&v[1..], [Take; 4]);
        // A pause longer than the hold, then numbers behind the last: new.
        let mut s = Sequence::new(0.25);
        run(&mut s, 1, 0..100, 0.0);
        let v = run(&mut s, 1, 50..53, 2.0);
        assert_eq!(v, [Restart(super::Restart::Pause), Take, Take]);
    }

    #[test]
    fn a_lone_far_ahead_number_does_not_poison_the_stream() {
        use Verdict::*;
        let mut s = Sequence::new(0.25);
        run(&mut s, 1, 0..100, 0.0);
        let t = 100.0 / 120.0;
        assert_eq!(s.accept(1, 1_000_000, t), FarAhead);
        let v = run(&mut s, 1, 100..110, t);
        assert_eq!(v, [Take; 10]);
        // Two in a row that agree are a real jump ahead.
        assert_eq!(s.accept(1, 50_000, t + 0.1), FarAhead);
        assert_eq!(
            s.accept(1, 50_001, t + 0.11),
            Restart(super::Restart::Ahead)
        );
        assert_eq!(s.accept(1, 50_002, t + 0.12), Take);
    }

    #[test]
    fn a_capture_clock_that_steps_is_seen_once_each_way() {
        let mut s = Sequence::new(0.25);
        let p = 1.0 / 120.0;
        assert_eq!(s.clock(100.0, 0.0, false), None);
        // Jitter of arrivals is not a step.
        assert_eq!(s.clock(100.0 + p, p + 0.02, false), None);
        let back = s.clock(90.0 + 2.0 * p, 2.0 * p, false).unwrap();
        assert!((back + 10.0).abs() < 0.03, "{back}");
        assert_eq!(s.clock(90.0 + 3.0 * p, 3.0 * p, false), None);
        let ahead = s.clock(100.0 + 4.0 * p, 4.0 * p, false).unwrap();
        assert!((ahead - 10.0).abs() < 1e-9, "{ahead}");
        // A new sequence brings its own clock.
        assert_eq!(s.clock(5.0, 5.0 * p, true), None);
    }

    #[test]
    fn the_window_follows_the_stream_rate() {
        use Verdict::*;
        // At 30 Hz a second is 30 frames: a jump back of 40 is a restart, of 20 is late.
        let mut s = Sequence::new(0.5);
        for k in 0..100u32 {
            s.accept(1, k, k as f64 / 30.0);
        }
        assert_eq!(s.window(), 30);
        assert_eq!(s.accept(1, 80, 100.0 / 30.0), Duplicate);
        assert_eq!(s.accept(1, 59, 100.0 / 30.0), Restart(super::Restart::Back));
    }
}

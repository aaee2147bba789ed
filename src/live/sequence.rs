//! Frame-number order of one input stream, and when a sender has started again.
//!
//! A frame newer than the last one taken is taken; an older or repeated one is late. But a
//! sender that restarts (a Vicon server restarted, a second `expressd replay`) numbers its
//! frames from the start again, and holding it to the old numbers would refuse a whole take.
//! So a new sequence starts when the frames come from another origin (a new source port, a
//! new TCP session), when the numbers jump back by more than a second's worth of frames, or
//! after a pause longer than the stall hold. A lone far-ahead number (a corrupt or stray
//! frame) is dropped rather than followed; two in a row that agree are a real jump.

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

/// What to do with a frame.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Verdict {
    /// Newer than the last: take it.
    Take,
    /// The first frame of a new sequence: take it.
    Restart(Restart),
    /// Older than the last, or the same: refuse it.
    Late,
    /// Far ahead of the stream, alone: refuse it (the next frame tells whether it was a jump).
    FarAhead,
}

/// The order of one input stream.
#[derive(Debug, Clone)]
pub struct Sequence {
    hold_s: f64,
    last: Option<(u32, f64)>,
    origin: Option<u64>,
    ahead: Option<u32>,
    // The stream's frame rate, measured from an anchor frame (number, time).
    anchor: Option<(u32, f64)>,
    rate: f64,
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
            origin: None,
            ahead: None,
            anchor: None,
            rate: 120.0,
        }
    }

    /// A second's worth of frames at the stream's rate.
    fn window(&self) -> u32 {
        self.rate.round().clamp(30.0, 2000.0) as u32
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
        let v = run(&mut s, 1, [5, 6, 8, 7, 8, 9], 0.0);
        use Verdict::*;
        assert_eq!(v, [Take, Take, Take, Late, Late, Take]);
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
    fn the_window_follows_the_stream_rate() {
        use Verdict::*;
        // At 30 Hz a second is 30 frames: a jump back of 40 is a restart, of 20 is late.
        let mut s = Sequence::new(0.5);
        for k in 0..100u32 {
            s.accept(1, k, k as f64 / 30.0);
        }
        assert_eq!(s.window(), 30);
        assert_eq!(s.accept(1, 80, 100.0 / 30.0), Late);
        assert_eq!(s.accept(1, 59, 100.0 / 30.0), Restart(super::Restart::Back));
    }
}

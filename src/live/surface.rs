//! What the physical control surfaces share (the serial fader, MIDI): a device that is held
//! while it is unplugged and reopened with backoff, each change said once, and its state
//! published for the monitor.

use super::stats::{SURFACE_OPEN, SURFACE_WAITING};
use std::fmt::Display;
use std::sync::atomic::{AtomicBool, AtomicU8, Ordering};
use std::time::{Duration, Instant};

/// First wait before trying an absent device again; it doubles up to [`BACKOFF_MAX`].
const BACKOFF_MIN: Duration = Duration::from_millis(250);
/// Longest wait between tries.
const BACKOFF_MAX: Duration = Duration::from_secs(5);

/// One surface's device: where it is, what it is called in the log, and its state.
pub(crate) struct Device<'a> {
    /// "fader" or "midi".
    pub what: &'static str,
    /// Its path.
    pub path: &'a str,
    /// What is held while it is away ("the last value", "the last values").
    pub holding: &'static str,
    /// Where its state is published (`Stats::fader_state`, `Stats::midi_state`).
    pub state: &'a AtomicU8,
    /// Set when the daemon stops.
    pub stop: &'a AtomicBool,
    backoff: Duration,
    said_missing: bool,
}

impl<'a> Device<'a> {
    pub(crate) fn new(
        what: &'static str,
        path: &'a str,
        holding: &'static str,
        state: &'a AtomicU8,
        stop: &'a AtomicBool,
    ) -> Self {
        Device {
            what,
            path,
            holding,
            state,
            stop,
            backoff: BACKOFF_MIN,
            said_missing: false,
        }
    }

    /// Opens the device with `open`, trying again with backoff while it fails (said once),
    /// until it opens or the daemon stops (`None`). `note` follows the "open" line.
    pub(crate) fn open<T, E: Display>(
        &mut self,
        mut open: impl FnMut() -> Result<T, E>,
        note: &str,
    ) -> Option<T> {
        while !self.stop.load(Ordering::Relaxed) {
            self.state.store(SURFACE_WAITING, Ordering::Relaxed);
            match open() {
                Ok(d) => {
                    tracing::warn!(
                        "{} {} {}{note}",
                        self.what,
                        self.path,
                        if self.said_missing {
                            "is back, open"
                        } else {
                            "open"
                        }
                    );
                    self.backoff = BACKOFF_MIN;
                    self.state.store(SURFACE_OPEN, Ordering::Relaxed);
                    return Some(d);
                }
                Err(e) => {
                    if !self.said_missing {
                        tracing::info!(
                            "{} {}: {e}; holding {}, retrying (said once)",
                            self.what,
                            self.path,
                            self.holding
                        );
                        self.said_missing = true;
                    }
                    self.sleep(self.backoff);
                    self.backoff = (self.backoff * 2).min(BACKOFF_MAX);
                }
            }
        }
        None
    }

    /// The open device went away: said, and the next [`Device::open`] waits for it.
    pub(crate) fn unplugged(&mut self, why: impl Display) {
        tracing::warn!(
            "{} {} unplugged ({why}); holding {}, reopening",
            self.what,
            self.path,
            self.holding
        );
        self.said_missing = true;
        self.state.store(SURFACE_WAITING, Ordering::Relaxed);
    }

    /// Sleeps for `d`, or less when the daemon stops.
    pub(crate) fn sleep(&self, d: Duration) {
        let end = Instant::now() + d;
        while Instant::now() < end && !self.stop.load(Ordering::Relaxed) {
            std::thread::sleep(Duration::from_millis(20));
        }
    }
}

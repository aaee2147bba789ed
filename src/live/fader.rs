//! The serial fader (SPEC section 7): text lines over a serial port (115200 8N1 by default),
//! `512` (raw, mapped from `raw_min..raw_max`), `0.42` (already 0..1), or `name=value` /
//! `name:value` for several faders (`intensity`, or an emotion's name). Anything else is
//! ignored and counted.
//!
//! Input is ignored for 2 s after opening (Arduino boards reset when a port opens; DTR is not
//! asserted, which keeps most from resetting at all). Changes inside the deadband are dropped;
//! smoothing averages the last two readings, and a reading that no other follows within
//! [`SETTLE_AFTER`] is then sent as it is (a real fader sends only while it moves, so its last
//! line must take effect): the smoothing adds at most one output frame of lag. When the
//! port goes away the last value holds, the loss is logged once, and the port is reopened with
//! backoff. This runs on its own blocking thread; it reaches the synthesis thread only through
//! the bounded control channel.

use std::io::Read;
use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::Arc;
use std::time::{Duration, Instant};

/// Seconds of input ignored after the port opens.
pub const SETTLE_S: f64 = 2.0;

/// One reading: which fader (`None` = the current emotion's intensity) and its value 0..1.
pub type Reading = (Option<String>, f32);

/// Parses one line. `None` for lines that are not a reading.
pub fn parse_line(line: &str, raw_min: f64, raw_max: f64) -> Option<Reading> {
    let line = line.trim();
    if line.is_empty() {
        return None;
    }
    let (name, value) = match line.split_once(['=', ':']) {
        Some((n, v)) => {
            let n = n.trim();
            if n.is_empty()
                || !n
                    .chars()
                    .all(|c| c.is_ascii_alphanumeric() || c == '_' || c == '-')
            {
                return None;
            }
            (
                if n == "intensity" {
                    None
                } else {
                    Some(n.to_string())
                },
                v.trim(),
            )
        }
        None => (None, line),
    };
    let v = if value.contains('.') || value.contains('e') || value.contains('E') {
        let x: f64 = value.parse().ok()?;
        if !(0.0..=1.0).contains(&x) {
            return None;
        }
        x
    } else {
        let raw: i64 = value.parse().ok()?;
        ((raw as f64 - raw_min) / (raw_max - raw_min)).clamp(0.0, 1.0)
    };
    Some((name, v as f32))
}

/// How long after a reading that no other follows it is sent unsmoothed (about one output
/// frame at 60 Hz).
pub const SETTLE_AFTER: Duration = Duration::from_millis(15);

/// One fader's state: the last reading, the value last sent, and a reading still to be sent
/// unsmoothed (with when it is due).
#[derive(Debug, Clone)]
struct Track {
    name: Option<String>,
    raw: f32,
    sent: f32,
    pending: Option<Instant>,
}

/// Deadband and two-reading smoothing per fader.
#[derive(Debug, Clone, Default)]
pub struct Smoother {
    deadband: f32,
    tracks: Vec<Track>,
}

impl Smoother {
    /// A smoother with this deadband.
    pub fn new(deadband: f32) -> Self {
        Smoother {
            deadband,
            tracks: Vec::new(),
        }
    }

    /// The value to send for a reading that came at `now`, or `None` when it moved less than
    /// the deadband. A smoothed value leaves the reading itself due at `now +`
    /// [`SETTLE_AFTER`] (see [`Smoother::settle`]).
    pub fn feed(&mut self, r: &Reading, now: Instant) -> Option<f32> {
        let Some(t) = self.tracks.iter_mut().find(|t| t.name == r.0) else {
            self.tracks.push(Track {
                name: r.0.clone(),
                raw: r.1,
                sent: r.1,
                pending: None,
            });
            return Some(r.1);
        };
        let smooth = 0.5 * (t.raw + r.1);
        t.raw = r.1;
        // The ends are exact: a fader pushed fully up or down reaches 1 or 0.
        let out = if r.1 <= 0.0 || r.1 >= 1.0 {
            r.1
        } else {
            smooth
        };
        t.pending = (out != r.1).then_some(now + SETTLE_AFTER);
        if (out - t.sent).abs() < self.deadband && out != 0.0 && out != 1.0 {
            return None;
        }
        t.sent = out;
        Some(out)
    }

    /// Readings due by `now` that no other followed: each fader's last reading, sent as it is
    /// (unless it is within the deadband of what was sent).
    pub fn settle(&mut self, now: Instant, mut send: impl FnMut(&Option<String>, f32)) {
        for t in &mut self.tracks {
            if t.pending.is_some_and(|due| due <= now) {
                t.pending = None;
                if (t.raw - t.sent).abs() >= self.deadband || t.raw == 0.0 || t.raw == 1.0 {
                    t.sent = t.raw;
                    send(&t.name, t.raw);
                }
            }
        }
    }

    /// When the next settling reading is due, if any.
    pub fn next_due(&self) -> Option<Instant> {
        self.tracks.iter().filter_map(|t| t.pending).min()
    }
}

/// Settings of the fader thread.
#[derive(Debug, Clone)]
pub struct FaderConfig {
    /// Device path.
    pub device: String,
    /// Baud rate.
    pub baud: u32,
    /// Raw range.
    pub raw_min: f64,
    /// Raw range.
    pub raw_max: f64,
    /// Deadband.
    pub deadband: f32,
}

/// Reads the fader until `stop`; readings become control commands for the actors they name
/// (see [`super::control::fader_reading`]).
pub(crate) fn run(
    cfg: FaderConfig,
    roster: tokio::sync::watch::Receiver<super::actors::Roster>,
    controls: super::control::Controls,
    stats: Arc<super::stats::Stats>,
    stop: Arc<AtomicBool>,
) {
    let mut device = super::surface::Device::new(
        "fader",
        &cfg.device,
        "the last value",
        &stats.fader_state,
        &stop,
    );
    let mut smoother = Smoother::new(cfg.deadband);
    let mut unknown: Vec<String> = Vec::new();
    let open = || {
        serialport::new(cfg.device.as_str(), cfg.baud)
            .timeout(Duration::from_millis(100))
            .dtr_on_open(false)
            .open()
    };
    let settle = format!(" (its lines count from {SETTLE_S} s on)");
    while let Some(mut port) = device.open(open, &settle) {
        let opened = Instant::now();
        let mut line = Vec::with_capacity(128);
        let mut buf = [0u8; 256];
        let mut send = |name: &Option<String>, v: f32| {
            let r = roster.borrow().clone();
            if let Err(e) = super::control::fader_reading(&r, &controls, name.as_deref(), v) {
                stats.fader_ignored.fetch_add(1, Ordering::Relaxed);
                let name = name.as_deref().unwrap_or("");
                if !unknown.iter().any(|u| u == name) && unknown.len() < 16 {
                    unknown.push(name.to_string());
                    tracing::warn!(
                        "fader {}: {e}; its lines are ignored (counted; said once)",
                        cfg.device
                    );
                }
            }
        };
        loop {
            if stop.load(Ordering::Relaxed) {
                return;
            }
            // Wake in time for a reading that is due to settle.
            let wait = smoother.next_due().map_or(READ_WAIT, |d| {
                d.saturating_duration_since(Instant::now())
                    .clamp(Duration::from_millis(1), READ_WAIT)
            });
            let _ = port.set_timeout(wait);
            let got = port.read(&mut buf);
            smoother.settle(Instant::now(), &mut send);
            match got {
                Ok(0) => {}
                Ok(n) => {
                    for &b in &buf[..n] {
                        if b == b'\n' {
                            let settled = opened.elapsed().as_secs_f64() >= SETTLE_S;
                            let text = String::from_utf8_lossy(&line).into_owned();
                            line.clear();
                            if !settled {
                                continue;
                            }
                            match parse_line(&text, cfg.raw_min, cfg.raw_max) {
                                Some(r) => {
                                    if let Some(v) = smoother.feed(&r, Instant::now()) {
                                        send(&r.0, v);
                                    }
                                }
                                None => {
                                    stats.fader_ignored.fetch_add(1, Ordering::Relaxed);
                                }
                            }
                        } else if b != b'\r' && line.len() < 256 {
                            line.push(b);
                        }
                    }
                }
                Err(e) if e.kind() == std::io::ErrorKind::TimedOut => {}
                Err(e) => {
                    device.unplugged(e);
                    break;
                }
            }
        }
    }
}

/// Longest a read waits before the thread looks at `stop` again.
const READ_WAIT: Duration = Duration::from_millis(100);

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn lines() {
        assert_eq!(
            parse_line("512\r\n", 0.0, 1023.0).map(|r| (r.0, (r.1 * 1000.0).round())),
            Some((None, 500.0))
        );
        assert_eq!(parse_line("0.42", 0.0, 1023.0), Some((None, 0.42)));
        assert_eq!(
            parse_line("happy=0.5", 0.0, 1023.0),
            Some((Some("happy".into()), 0.5))
        );
        assert_eq!(parse_line("intensity:1023", 0.0, 1023.0), Some((None, 1.0)));
        assert_eq!(parse_line("hello", 0.0, 1023.0), None);
        assert_eq!(parse_line("1.7", 0.0, 1023.0), None);
        let t0 = Instant::now();
        let mut s = Smoother::new(0.01);
        assert_eq!(s.feed(&(None, 0.5), t0), Some(0.5));
        assert_eq!(s.feed(&(None, 0.505), t0), None);
        assert_eq!(s.feed(&(None, 1.0), t0), Some(1.0));
    }

    #[test]
    fn a_single_reading_reaches_its_value_once_it_settles() {
        let t0 = Instant::now();
        let mut s = Smoother::new(0.01);
        assert_eq!(s.feed(&(None, 0.0), t0), Some(0.0));
        // One line of 0.5 after 0: smoothed to 0.25 at once, 0.5 once nothing follows it.
        assert_eq!(s.feed(&(None, 0.5), t0), Some(0.25));
        assert_eq!(s.next_due(), Some(t0 + SETTLE_AFTER));
        let mut got = Vec::new();
        s.settle(t0 + SETTLE_AFTER / 2, |n, v| got.push((n.clone(), v)));
        assert!(got.is_empty(), "not due yet");
        s.settle(t0 + SETTLE_AFTER, |n, v| got.push((n.clone(), v)));
        assert_eq!(got, vec![(None, 0.5)]);
        assert_eq!(s.next_due(), None);
        // A reading followed by another settles at the second's value only.
        let t1 = t0 + Duration::from_secs(1);
        assert_eq!(s.feed(&(Some("sad".into()), 0.2), t1), Some(0.2));
        assert_eq!(s.feed(&(Some("sad".into()), 0.75), t1), Some(0.475));
        assert_eq!(s.feed(&(Some("sad".into()), 0.25), t1), Some(0.5));
        got.clear();
        s.settle(t1 + SETTLE_AFTER, |n, v| got.push((n.clone(), v)));
        assert_eq!(got, vec![(Some("sad".into()), 0.25)]);
    }
}

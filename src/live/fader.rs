//! The serial fader (SPEC section 7): text lines over a serial port (115200 8N1 by default),
//! `512` (raw, mapped from `raw_min..raw_max`), `0.42` (already 0..1), or `name=value` /
//! `name:value` for several faders (`intensity`, or an emotion's name). Anything else is
//! ignored and counted.
//!
//! Input is ignored for 2 s after opening (Arduino boards reset when a port opens; DTR is not
//! asserted, which keeps most from resetting at all). Changes inside the deadband are dropped;
//! smoothing averages the last two readings, so it adds at most one reading of lag. When the
//! port goes away the last value holds, the loss is logged once, and the port is reopened with
//! backoff. This runs on its own blocking thread; it reaches the synthesis thread only through
//! the bounded control channel.

use super::pipeline::Command;
use std::io::Read;
use std::sync::atomic::{AtomicBool, AtomicU64, Ordering};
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

/// Deadband and two-reading smoothing per fader.
#[derive(Debug, Clone, Default)]
pub struct Smoother {
    deadband: f32,
    last: Vec<(Option<String>, f32, f32)>,
}

impl Smoother {
    /// A smoother with this deadband.
    pub fn new(deadband: f32) -> Self {
        Smoother {
            deadband,
            last: Vec::new(),
        }
    }

    /// The value to send for a reading, or `None` when it moved less than the deadband.
    pub fn feed(&mut self, r: &Reading) -> Option<f32> {
        match self.last.iter_mut().find(|(n, _, _)| *n == r.0) {
            None => {
                self.last.push((r.0.clone(), r.1, r.1));
                Some(r.1)
            }
            Some((_, prev_raw, sent)) => {
                let smooth = 0.5 * (*prev_raw + r.1);
                *prev_raw = r.1;
                // The ends are exact: a fader pushed fully up or down reaches 1 or 0.
                let out = if r.1 <= 0.0 || r.1 >= 1.0 {
                    r.1
                } else {
                    smooth
                };
                if (out - *sent).abs() < self.deadband && out != 0.0 && out != 1.0 {
                    return None;
                }
                *sent = out;
                Some(out)
            }
        }
    }
}

/// Counters of the fader thread.
#[derive(Debug, Default)]
pub struct FaderStats {
    /// Readings sent on.
    pub readings: AtomicU64,
    /// Lines that were not readings.
    pub ignored: AtomicU64,
    /// Times the port was (re)opened.
    pub opens: AtomicU64,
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

/// Reads the fader until `stop`; readings become control commands (emotion names resolved
/// through `emotions`).
pub fn run(
    cfg: FaderConfig,
    emotions: Vec<String>,
    tx: crossbeam_channel::Sender<Command>,
    stats: Arc<FaderStats>,
    stop: Arc<AtomicBool>,
) {
    let mut backoff = Duration::from_millis(250);
    let mut said_missing = false;
    let mut smoother = Smoother::new(cfg.deadband);
    while !stop.load(Ordering::Relaxed) {
        let port = serialport::new(cfg.device.as_str(), cfg.baud)
            .timeout(Duration::from_millis(100))
            .dtr_on_open(false)
            .open();
        let mut port = match port {
            Ok(p) => p,
            Err(e) => {
                if !said_missing {
                    eprintln!(
                        "expressd: fader {}: {e}; holding the last value, retrying (said once)",
                        cfg.device
                    );
                    said_missing = true;
                }
                sleep_unless(&stop, backoff);
                backoff = (backoff * 2).min(Duration::from_secs(5));
                continue;
            }
        };
        stats.opens.fetch_add(1, Ordering::Relaxed);
        if said_missing {
            eprintln!("expressd: fader {} is back", cfg.device);
        }
        backoff = Duration::from_millis(250);
        let opened = Instant::now();
        let mut line = Vec::with_capacity(128);
        let mut buf = [0u8; 256];
        loop {
            if stop.load(Ordering::Relaxed) {
                return;
            }
            match port.read(&mut buf) {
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
                                    if let Some(v) = smoother.feed(&r) {
                                        let cmd = match &r.0 {
                                            None => Some(Command::Intensity(v)),
                                            Some(name) => emotions
                                                .iter()
                                                .position(|e| e == name)
                                                .map(|i| Command::Mix(i, v)),
                                        };
                                        match cmd {
                                            Some(c) => {
                                                let _ = tx.try_send(c);
                                                stats.readings.fetch_add(1, Ordering::Relaxed);
                                            }
                                            None => {
                                                stats.ignored.fetch_add(1, Ordering::Relaxed);
                                            }
                                        }
                                    }
                                }
                                None => {
                                    stats.ignored.fetch_add(1, Ordering::Relaxed);
                                }
                            }
                        } else if b != b'\r' && line.len() < 256 {
                            line.push(b);
                        }
                    }
                }
                Err(e) if e.kind() == std::io::ErrorKind::TimedOut => {}
                Err(e) => {
                    eprintln!(
                        "expressd: fader {} unplugged ({e}); holding the last value, reopening",
                        cfg.device
                    );
                    said_missing = true;
                    break;
                }
            }
        }
    }
}

fn sleep_unless(stop: &AtomicBool, d: Duration) {
    let end = Instant::now() + d;
    while Instant::now() < end && !stop.load(Ordering::Relaxed) {
        std::thread::sleep(Duration::from_millis(20));
    }
}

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
        let mut s = Smoother::new(0.01);
        assert_eq!(s.feed(&(None, 0.5)), Some(0.5));
        assert_eq!(s.feed(&(None, 0.505)), None);
        assert_eq!(s.feed(&(None, 1.0)), Some(1.0));
    }
}

//! `expressd replay`: a recorded take sent as a live MKF1 stream at its own rate (MKD1 at start
//! and every second), with optional speed-up, looping, loss and jitter for tests.

use super::mkf1::{self, FrameHeader};
use crate::error::{Error, Result};
use crate::formats::Take;
use std::net::{SocketAddr, UdpSocket};
use std::sync::atomic::{AtomicBool, Ordering};
use std::time::{Duration, Instant, SystemTime, UNIX_EPOCH};

/// The timecode replays send (NatNet and the Vicon server): film timecode, 24 frames a
/// second, from 10:00:00:00 at the take's frame 0, the capture frames within each timecode
/// frame as its subframes. Returns hours, minutes, seconds, frames, subframe and subframes per
/// frame.
pub fn film_timecode(frame: u64, rate_hz: f64) -> [u32; 6] {
    let at = frame as f64 * 24.0 / rate_hz.max(1.0);
    let frames = at.floor() as u64 + 10 * 3600 * 24;
    let per = (rate_hz / 24.0).round().max(1.0);
    let sub = ((at - at.floor()) * per).floor() as u32;
    let secs = frames / 24;
    [
        (secs / 3600 % 24) as u32,
        (secs / 60 % 60) as u32,
        (secs % 60) as u32,
        (frames % 24) as u32,
        sub,
        per as u32,
    ]
}

/// Replay settings.
#[derive(Debug, Clone)]
pub struct ReplayOptions {
    /// Destination.
    pub to: SocketAddr,
    /// Playback speed (2 = twice the take's rate).
    pub speed: f64,
    /// Start again at the end.
    pub looping: bool,
    /// Stream id.
    pub stream_id: u32,
    /// Fraction of frames not sent (0..1).
    pub loss: f64,
    /// Random extra delay per frame, up to this many ms.
    pub jitter_ms: f64,
    /// Seed of loss and jitter.
    pub seed: u64,
    /// Send NatNet 3.0 FrameOfData instead of MKF1.
    pub natnet: bool,
    /// NatNet: the asset (marker set) name the markers are also sent under.
    pub asset: Option<String>,
}

impl Default for ReplayOptions {
    fn default() -> Self {
        ReplayOptions {
            to: "127.0.0.1:9763"
                .parse()
                .unwrap_or(SocketAddr::from(([127, 0, 0, 1], 9763))),
            speed: 1.0,
            looping: false,
            stream_id: 0,
            loss: 0.0,
            jitter_ms: 0.0,
            seed: 1,
            natnet: false,
            asset: None,
        }
    }
}

/// Sends the take; returns the frames sent. Stops early when `stop` is set.
pub fn replay(take: &Take, opts: &ReplayOptions, stop: &AtomicBool) -> Result<u64> {
    if !(opts.speed > 0.0 && opts.speed.is_finite()) {
        return Err(Error::Usage(format!(
            "--speed {} must be positive",
            opts.speed
        )));
    }
    if take.frames() == 0 {
        return Err(Error::Usage("the take has no frames".into()));
    }
    // Frames leave on their instants: the wake-ups of this thread are not coarsened.
    super::realtime::tight_timer_slack();
    let sock = UdpSocket::bind(if opts.to.is_ipv4() {
        "0.0.0.0:0"
    } else {
        "[::]:0"
    })
    .map_err(|e| Error::Other(e.to_string()))?;
    let desc = mkf1::encode_description(opts.stream_id, &take.labels);
    let set = mkf1::marker_set_id(&take.labels);
    let period = 1.0 / (take.rate_hz * opts.speed);
    let start = Instant::now();
    let wall0 = SystemTime::now()
        .duration_since(UNIX_EPOCH)
        .map(|d| d.as_micros() as u64)
        .unwrap_or(0);
    let mut rng = opts.seed.wrapping_mul(0x9E37_79B9_7F4A_7C15) | 1;
    let mut next = || {
        rng ^= rng << 13;
        rng ^= rng >> 7;
        rng ^= rng << 17;
        (rng >> 11) as f64 / (1u64 << 53) as f64
    };
    let mut buf = Vec::with_capacity(32 + take.markers() * 12);
    let mut sent = 0u64;
    let mut k: u64 = 0;
    let mut last_desc = -1.0f64;
    if !opts.natnet {
        let _ = sock.send_to(&desc, opts.to);
    }
    loop {
        if stop.load(Ordering::Relaxed) {
            break;
        }
        let f = (k % take.frames() as u64) as usize;
        if k > 0 && f == 0 && !opts.looping {
            break;
        }
        let due = k as f64 * period
            + if opts.jitter_ms > 0.0 {
                next() * opts.jitter_ms * 1e-3
            } else {
                0.0
            };
        let now = start.elapsed().as_secs_f64();
        if due > now {
            std::thread::sleep(Duration::from_secs_f64(due - now));
        }
        let t = start.elapsed().as_secs_f64();
        if t - last_desc >= 1.0 && !opts.natnet {
            let _ = sock.send_to(&desc, opts.to);
            last_desc = t;
        }
        if opts.loss > 0.0 && next() < opts.loss {
            k += 1;
            continue;
        }
        let h = FrameHeader {
            stream_id: opts.stream_id,
            frame_number: k as u32,
            capture_time_us: wall0 + (k as f64 * period * 1e6) as u64,
            marker_set_id: set,
            marker_count: take.markers(),
        };
        if opts.natnet {
            let [h, m, s, ff, sub, _] = film_timecode(k, 1.0 / period);
            let tc = (h << 24 | m << 16 | s << 8 | ff, sub);
            super::natnet::encode_frame_v3(
                k as i32,
                k as f64 * period,
                tc,
                opts.asset.as_deref(),
                take.frame(f),
                &mut buf,
            );
            // The cameras exposed at the frame's instant; it goes out now (ticks since start).
            let hz = super::natnet::REPLAY_CLOCK_HZ as f64;
            let now = (start.elapsed().as_secs_f64() * hz) as u64;
            let mid = ((k as f64 * period * hz) as u64).max(1).min(now.max(1));
            super::natnet::stamp_clocks(&mut buf, [mid, now, now]);
        } else {
            mkf1::encode_frame(&h, take.frame(f), &mut buf);
        }
        if sock.send_to(&buf, opts.to).is_ok() {
            sent += 1;
        }
        k += 1;
    }
    Ok(sent)
}

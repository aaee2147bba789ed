//! The OSC sender thread: takes each tick's weights from the output ring, averages and
//! decimates them to the output rate, and sends them to every target, one non-blocking socket
//! each, so a target that is down is counted and never waited for. It wakes a fixed margin
//! after the deadline of each frame it sends.

use super::osc::{Encoder, FrameInfo};
use super::pipeline::{self, OutFrame, State};
use super::realtime;
use super::stats::{self, Stats};
use ringbuf::traits::Consumer;
use std::net::SocketAddr;
use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::{Arc, Mutex};
use std::time::{Duration, Instant};

#[allow(clippy::too_many_arguments)]
pub(crate) fn send_loop(
    mut ring: impl Consumer<Item = OutFrame>,
    mut enc: Encoder,
    step: u64,
    tick: Duration,
    delay: f64,
    targets: Arc<Mutex<Vec<SocketAddr>>>,
    stats: Arc<Stats>,
    start: Instant,
    stop: Arc<AtomicBool>,
) {
    // One socket per target: a target that is down answers with ICMP errors, which Linux
    // reports on the sending socket's next send; separate sockets keep that from the others.
    let mut socks: Vec<(SocketAddr, std::net::UdpSocket)> = Vec::new();
    let mut acc = [0f32; pipeline::MAX_SHAPES];
    let mut count = 0u64;
    let mut last_names = Instant::now() - Duration::from_secs(2);
    let mut said_down = super::reject::Once::new();
    let mut dests: Vec<SocketAddr> = Vec::new();
    let mut last_tick = None;
    loop {
        let mut any = false;
        while let Some(f) = ring.try_pop() {
            any = true;
            last_tick = Some(f.tick);
            stats.emotion.store(f.emotion, Ordering::Relaxed);
            stats
                .intensity
                .store(f.intensity.to_bits(), Ordering::Relaxed);
            // Lower output rates average the frames in between (a causal low-pass), then decimate.
            for k in 0..f.n {
                acc[k] += f.weights[k];
            }
            count += 1;
            if f.tick % step != step - 1 {
                continue;
            }
            let n = f.n;
            for v in acc[..n].iter_mut() {
                *v /= count as f32;
            }
            let info = FrameInfo {
                weights: &acc[..n],
                time_s: f.t_s as f32,
                head: if f.state == State::Neutral {
                    None
                } else {
                    f.head
                },
                stream_id: 0,
                frame_number: f.tick as u32,
                capture_time_us: f.capture_us,
            };
            if let Ok(g) = targets.lock() {
                if *g != dests {
                    dests.clear();
                    dests.extend_from_slice(&g);
                    socks = dests
                        .iter()
                        .filter_map(|t| {
                            let s = std::net::UdpSocket::bind(if t.is_ipv4() {
                                "0.0.0.0:0"
                            } else {
                                "[::]:0"
                            })
                            .ok()?;
                            s.set_nonblocking(true).ok()?;
                            Some((*t, s))
                        })
                        .collect();
                }
            }
            let dgrams = enc.encode(&info);
            for (t, sock) in &socks {
                for d in dgrams {
                    if sock.send_to(d, t).is_err() {
                        stats.send_errors.fetch_add(1, Ordering::Relaxed);
                        said_down.say(*t, || {
                            format!("OSC target {t} refuses datagrams (counted; output goes on)")
                        });
                    }
                }
            }
            if !enc.names().is_empty()
                && last_names.elapsed() >= Duration::from_secs(1)
                && !enc_is_vmc(&enc)
            {
                let nd = enc.names_datagram();
                for (t, sock) in &socks {
                    let _ = sock.send_to(&nd, t);
                }
                last_names = Instant::now();
            }
            if f.recv_s.is_finite() {
                // Receive-to-send time beyond the configured resampling delay.
                let lat = start.elapsed().as_secs_f64() - f.recv_s - delay;
                stats.latency.record((lat.max(0.0) * 1e9) as u64);
            }
            stats.frames_out.fetch_add(1, Ordering::Relaxed);
            if start.elapsed().as_secs_f64() - f.t_s > stats::SENT_LATE.as_secs_f64() {
                stats.sent_late.fetch_add(1, Ordering::Relaxed);
            }
            acc[..n].fill(0.0);
            count = 0;
        }
        if stop.load(Ordering::Relaxed) && !any {
            break;
        }
        // The synthesis thread writes a frame per tick on the grid `start + k * tick`. Wake for
        // the next frame that will be sent (the ones decimated away are read with it)
        // `SEND_MARGIN` after its deadline, then look again every `SEND_POLL` until it is there.
        let due = match last_tick {
            Some(last) => start + tick.mul_f64(next_sent(last, step) as f64) + SEND_MARGIN,
            None => Instant::now() + SEND_POLL,
        };
        if due > Instant::now() {
            realtime::sleep_until(due);
        } else {
            std::thread::sleep(SEND_POLL);
        }
    }
}

/// The first tick after `last` whose frame is sent when every `step`th is (`step - 1`,
/// `2 step - 1`, ...).
fn next_sent(last: u64, step: u64) -> u64 {
    let k = last + 1;
    k + (step - 1 - k % step) % step
}

/// How long after a tick's deadline the sender wakes for its frame: more than the tick takes
/// (p99 of the tick's cost is under 0.2 ms on the machines in BENCHMARKS.md).
const SEND_MARGIN: Duration = Duration::from_micros(300);
/// How often the sender looks again for a frame that is not there yet (or before the first).
const SEND_POLL: Duration = Duration::from_micros(200);

fn enc_is_vmc(e: &Encoder) -> bool {
    e.names().is_empty() || e.is_vmc()
}

#[cfg(test)]
mod tests {
    use super::next_sent;

    #[test]
    fn the_sender_wakes_for_the_next_frame_it_sends() {
        // Every frame at 120 Hz out.
        assert_eq!(next_sent(0, 1), 1);
        assert_eq!(next_sent(41, 1), 42);
        // 60 Hz: ticks 1, 3, 5, ... are sent; the ones between are read with them.
        assert_eq!(next_sent(0, 2), 1);
        assert_eq!(next_sent(1, 2), 3);
        assert_eq!(next_sent(2, 2), 3);
        // 30 Hz: ticks 3, 7, 11, ...
        assert_eq!(next_sent(3, 4), 7);
        assert_eq!(next_sent(4, 4), 7);
        assert_eq!(next_sent(6, 4), 7);
        assert_eq!(next_sent(7, 4), 11);
        for step in 1..=4u64 {
            for last in 0..40u64 {
                let k = next_sent(last, step);
                assert!(k > last && k - last <= step && k % step == step - 1);
            }
        }
    }
}

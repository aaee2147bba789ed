//! The OSC sender threads, one for each synthesis thread: each takes its thread's weights
//! from that thread's output ring, averages and decimates them to the output rate, and sends
//! them to every target, one non-blocking socket each, so a target that is down is counted and
//! never waited for. It wakes a fixed margin after the deadline of each frame it sends.

use super::actors::{ActorView, Roster};
use super::config::Profile;
use super::livelink;
use super::osc::{Encoder, FrameInfo};
use super::pipeline::{self, OutFrame, State};
use super::realtime;
use super::response::{NameMap, Stage};
use super::stats::{self, Stats};
use super::weights_record::RecFrame;
use ringbuf::traits::{Consumer, Producer};
use std::collections::HashMap;
use std::net::SocketAddr;
use std::sync::atomic::{AtomicBool, AtomicU64, Ordering};
use std::sync::Arc;
use std::time::{Duration, Instant};

/// How an output puts a frame on the wire.
enum Wire {
    /// OSC (VMC or compact).
    Osc(Box<Encoder>),
    /// Live Link Face.
    LiveLink(Box<livelink::Encoder>),
}

/// One output of one actor, as the sender keeps it.
struct Out {
    wire: Wire,
    /// Send every `step`th tick's frame (the average of the ticks since the last).
    step: u64,
    /// Frames sent per second (VMC's `/VMC/Ext/OK` goes with every this-many-th).
    per_second: u64,
    acc: [f32; pipeline::MAX_SHAPES],
    count: u64,
    /// The actor's response rules, then the output's.
    stages: Vec<Stage>,
    /// What each name sent is made of, and its values for the frame being sent.
    map: NameMap,
    named: Vec<f32>,
    targets: Vec<SocketAddr>,
    last_names: Option<Instant>,
}

/// An actor, as the sender keeps it: its view (to see when a reload changed it) and outputs.
struct Slot {
    view: Arc<ActorView>,
    outs: Vec<Out>,
    /// Its stream id, for the compact profile.
    stream_id: u32,
    /// The newest tick of its frames read.
    last: Option<u64>,
}

fn slot_for(view: &Arc<ActorView>, rate_hz: f64) -> Slot {
    let outs = view
        .outputs
        .iter()
        .map(|o| Out {
            wire: match o.cfg.profile {
                Profile::Livelink => Wire::LiveLink(Box::new(livelink::Encoder::new(
                    &livelink::device_id(&view.cfg.name),
                    &view.cfg.name,
                    &o.names,
                    o.cfg.rate_hz,
                ))),
                p => Wire::Osc(Box::new(Encoder::new(
                    &o.names,
                    p == Profile::Vmc,
                    o.cfg.bundle,
                    super::osc::HeadPose {
                        bone: o.cfg.head_pose,
                        root: o.cfg.root_pose,
                    },
                    o.cfg.max_datagram,
                ))),
            },
            step: o.cfg.step(rate_hz),
            per_second: o.cfg.rate_hz.round().max(1.0) as u64,
            acc: [0.0; pipeline::MAX_SHAPES],
            count: 0,
            stages: o.stages.clone(),
            map: o.map.clone(),
            named: vec![0.0; o.map.names.len()],
            targets: o.cfg.targets.clone(),
            last_names: None,
        })
        .collect();
    Slot {
        view: view.clone(),
        outs,
        stream_id: view.cfg.stream_id.unwrap_or(0),
        last: None,
    }
}

/// A target's socket, and whether this socket has been refused datagrams since the target
/// was last said to take them.
struct Target {
    sock: std::net::UdpSocket,
    refused: bool,
}

/// The targets said to refuse datagrams, and when one last refused (by any sender: each has
/// its own socket to a target, and an outage is said once for all of them). Taken only while
/// a target refuses, or for a second after.
pub(crate) type Refusals = std::sync::Mutex<HashMap<SocketAddr, Instant>>;

/// How long a target that refused datagrams takes every one before it is said to take them
/// again (a target that is down refuses about every other one: each ICMP error is reported
/// on one send).
const TAKES_AGAIN_AFTER: Duration = Duration::from_secs(1);

impl Target {
    fn new(sock: std::net::UdpSocket) -> Self {
        Target {
            sock,
            refused: false,
        }
    }

    /// Notes a send to `t`: the first refusal is said, and so is taking datagrams again
    /// after [`TAKES_AGAIN_AFTER`] without one, so the next refusal is said too.
    fn sent(&mut self, result: &std::io::Result<usize>, t: &SocketAddr, said: &Refusals) {
        if result.is_ok() && !self.refused {
            return;
        }
        let now = Instant::now();
        let mut said = said.lock().unwrap_or_else(|e| e.into_inner());
        match result {
            Err(e) => {
                self.refused = true;
                // (An entry that old is an outage nobody saw end: its target went and came.)
                let last = said.insert(*t, now);
                if last.is_none_or(|at| now - at >= TAKES_AGAIN_AFTER) {
                    let why = if e.kind() == std::io::ErrorKind::ConnectionRefused {
                        "nothing listens there".to_string()
                    } else {
                        e.to_string()
                    };
                    tracing::warn!(
                        "target {t} refuses datagrams: {why} (counted as send errors; output goes on)"
                    );
                }
            }
            Ok(_) => match said.get(t) {
                // Another sender said it takes them again.
                None => self.refused = false,
                Some(&at) if now - at >= TAKES_AGAIN_AFTER => {
                    tracing::info!("target {t} takes datagrams again");
                    said.remove(t);
                    self.refused = false;
                }
                Some(_) => {}
            },
        }
    }
}

/// A sender: the frames of one synthesis thread's ring (thread `thread`'s actors), each
/// actor's to its outputs. Each synthesis thread has its own, so a stage's datagrams go out
/// on as many processors as it is computed on.
#[allow(clippy::too_many_arguments)]
pub(crate) fn send_loop(
    mut ring: impl Consumer<Item = OutFrame>,
    thread: usize,
    early_ns: Arc<AtomicU64>,
    rate_hz: f64,
    mut roster_rx: tokio::sync::watch::Receiver<Roster>,
    stats: Arc<Stats>,
    refusals: Arc<Refusals>,
    start: Instant,
    stop: Arc<AtomicBool>,
    mut record: Option<impl Producer<Item = RecFrame>>,
) {
    let tick = Duration::from_secs_f64(1.0 / rate_hz);
    // One socket per target, connected to it and shared by the actors sending there: a
    // connected socket keeps its route (no lookup a datagram), and a target where nothing
    // listens answers with ICMP errors that Linux reports on that socket's next send (an
    // unconnected socket never hears of them); separate sockets keep them from the others.
    let mut socks: HashMap<SocketAddr, Target> = HashMap::new();
    let mut slots: Vec<Option<Slot>> = (0..pipeline::MAX_ACTORS).map(|_| None).collect();
    let mut said_down = super::reject::Once::new();
    // The newest tick the ring has given.
    let mut last_tick = None;
    // The outputs' steps, each once (for when to wake).
    let mut steps = vec![1u64];
    let mut first = true;
    loop {
        if first || roster_rx.has_changed().unwrap_or(false) {
            first = false;
            let roster = roster_rx.borrow_and_update().clone();
            for (k, s) in slots.iter_mut().enumerate() {
                match roster.iter().find(|v| v.slot == k && v.thread == thread) {
                    None => *s = None,
                    Some(v) => {
                        if s.as_ref().is_none_or(|s| !Arc::ptr_eq(&s.view, v)) {
                            *s = Some(slot_for(v, rate_hz));
                        }
                    }
                }
            }
            let wanted: std::collections::HashSet<SocketAddr> = slots
                .iter()
                .flatten()
                .flat_map(|s| s.outs.iter().flat_map(|o| o.targets.iter().copied()))
                .collect();
            socks.retain(|t, _| wanted.contains(t));
            for t in wanted {
                if let std::collections::hash_map::Entry::Vacant(e) = socks.entry(t) {
                    let bound =
                        std::net::UdpSocket::bind(if t.is_ipv4() { "0.0.0.0:0" } else { "[::]:0" });
                    match bound.and_then(|s| {
                        s.set_nonblocking(true)?;
                        s.connect(t)?;
                        Ok(s)
                    }) {
                        Ok(sock) => {
                            e.insert(Target::new(sock));
                        }
                        Err(err) => {
                            said_down.say(t, || {
                                format!("OSC target {t}: no socket to send from: {err}")
                            });
                        }
                    }
                }
            }
            steps = slots
                .iter()
                .flatten()
                .flat_map(|s| s.outs.iter().map(|o| o.step))
                .collect();
            steps.sort_unstable();
            steps.dedup();
        }
        let mut any = false;
        while let Some(f) = ring.try_pop() {
            any = true;
            last_tick = Some(f.tick);
            let Some(slot) = slots.get_mut(f.actor as usize).and_then(Option::as_mut) else {
                continue;
            };
            slot.last = Some(f.tick);
            let mut sent = false;
            for (j, o) in slot.outs.iter_mut().enumerate() {
                // Lower output rates average the frames in between (a causal low-pass),
                // then decimate.
                for k in 0..f.n {
                    o.acc[k] += f.weights[k];
                }
                o.count += 1;
                if f.tick % o.step != o.step - 1 {
                    continue;
                }
                let n = f.n;
                for v in o.acc[..n].iter_mut() {
                    *v /= o.count as f32;
                }
                for s in o.stages.iter_mut() {
                    s.apply(&mut o.acc[..n]);
                }
                let weights: &[f32] = if o.map.is_identity() {
                    &o.acc[..n]
                } else {
                    o.map.apply(&o.acc[..n], &mut o.named);
                    &o.named
                };
                // The first output's weights, for the monitor.
                if j == 0 {
                    slot.view.stats.publish_weights(&o.acc[..n]);
                }
                // The first output's frames, as sent, to `[record] weights`.
                if let (0, Some(r)) = (j, record.as_mut()) {
                    let mut rf = RecFrame {
                        actor: f.actor,
                        t_s: f.t_s,
                        rate_hz: o.per_second as f32,
                        n: weights.len().min(pipeline::MAX_SHAPES),
                        values: [0.0; pipeline::MAX_SHAPES],
                        head: if f.state == State::Neutral {
                            None
                        } else {
                            f.head.map(|h| [h[3], h[4], h[5], h[6]])
                        },
                        timecode: (f.timecode, f.timecode_rate),
                    };
                    rf.values[..rf.n].copy_from_slice(&weights[..rf.n]);
                    if r.try_push(rf).is_err() {
                        stats.record_dropped.fetch_add(1, Ordering::Relaxed);
                    }
                }
                let info = FrameInfo {
                    weights,
                    time_s: f.t_s as f32,
                    head: if f.state == State::Neutral {
                        None
                    } else {
                        f.head
                    },
                    stream_id: slot.stream_id,
                    frame_number: f.tick as u32,
                    capture_time_us: f.capture_us,
                };
                // OSC's datagrams, or Live Link Face's one.
                let (many, one): (&[Vec<u8>], &[u8]) = match &mut o.wire {
                    Wire::Osc(enc) => {
                        let ok = (f.tick / o.step) % o.per_second == 0;
                        (enc.encode_with(&info, ok), &[])
                    }
                    Wire::LiveLink(enc) => {
                        let head = info.head.map(|h| [h[3], h[4], h[5], h[6]]);
                        // The source timecode of the instant shown, else the tick.
                        let p = if f.timecode.is_finite() {
                            enc.encode_at(f.timecode, f.timecode_rate, &o.acc[..n], head)
                        } else {
                            enc.encode((f.tick / o.step) as u32, &o.acc[..n], head)
                        };
                        (&[], p)
                    }
                };
                for t in &o.targets {
                    let Some(target) = socks.get_mut(t) else {
                        continue;
                    };
                    let dgrams = many.iter().map(Vec::as_slice);
                    for d in dgrams.chain((!one.is_empty()).then_some(one)) {
                        let sent = target.sock.send(d);
                        if sent.is_err() {
                            stats.send_errors.fetch_add(1, Ordering::Relaxed);
                        }
                        target.sent(&sent, t, &refusals);
                    }
                }
                if let Wire::Osc(enc) = &o.wire {
                    if !enc.is_vmc()
                        && !enc.names().is_empty()
                        && o.last_names
                            .is_none_or(|at| at.elapsed() >= Duration::from_secs(1))
                    {
                        let nd = enc.names_datagram();
                        for t in &o.targets {
                            if let Some(target) = socks.get(t) {
                                let _ = target.sock.send(&nd);
                            }
                        }
                        o.last_names = Some(Instant::now());
                    }
                }
                o.acc[..n].fill(0.0);
                o.count = 0;
                sent = true;
            }
            if !sent {
                continue;
            }
            // One clock reading for both figures of this frame.
            let sent_s = start.elapsed().as_secs_f64();
            let st = &slot.view.stats;
            if f.recv_s.is_finite() {
                // Receive-to-send time beyond the frame's resampling delay.
                let lat = ((sent_s - f.recv_s - f.delay_s).max(0.0) * 1e9) as u64;
                stats.latency.record(lat);
                st.latency.record(lat);
                if f.transit_s.is_finite() {
                    // Capture to send of the instant shown: the network's share, then
                    // ours (the delay included).
                    let shown = f.t_s - f.delay_s;
                    let age = ((sent_s - shown + f.transit_s).max(0.0) * 1e9) as u64;
                    stats.capture_age.record(age);
                    st.capture_age.record(age);
                }
            }
            stats.frames_out.fetch_add(1, Ordering::Relaxed);
            st.frames_out.fetch_add(1, Ordering::Relaxed);
            if sent_s - f.t_s > stats::SENT_LATE.as_secs_f64() {
                stats.sent_late.fetch_add(1, Ordering::Relaxed);
            }
        }
        if stop.load(Ordering::Relaxed) && !any {
            break;
        }
        // The synthesis threads write a frame per actor per tick on the grid
        // `start + k * tick`. Wake for the next tick whose frames are sent (the ones
        // decimated away are read with it) `SEND_MARGIN` after its deadline, then look again
        // every `SEND_POLL` until they are there (a thread behind the others is waited for
        // the same way).
        // A synthesis thread still in the middle of a tick (its first actors' frames read, not
        // yet its last ones'): look again shortly, not at the next tick, or those actors' frames
        // would go out a whole output period late.
        let actors = slots.iter().flatten().map(|s| s.last);
        // A thread of many actors computes them from before the deadline: be there to send
        // each as it comes, not all of them after the last.
        let early = Duration::from_nanos(early_ns.load(Ordering::Relaxed));
        let due = next_wake(
            Instant::now(),
            start,
            tick,
            &steps,
            actors,
            last_tick,
            early,
        );
        if due > Instant::now() {
            realtime::sleep_until(due);
        } else {
            std::thread::sleep(SEND_POLL);
        }
    }
}

/// When the sender looks for frames next, at `now`: `SEND_MARGIN` after the deadline of the
/// next tick it sends, or in `SEND_POLL` while there is nothing yet or while its synthesis
/// thread is in the middle of a tick (`actors`: each actor's newest tick read; one of them
/// behind the newest tick read from the ring, `last`). A thread of many actors computes them
/// from `early` before the deadline (and some a tick ahead): the wake-up comes that much
/// sooner, and one in the middle of a tick waits for that actor's next sent tick's early time.
fn next_wake(
    now: Instant,
    start: Instant,
    tick: Duration,
    steps: &[u64],
    actors: impl Iterator<Item = Option<u64>>,
    last: Option<u64>,
    early: Duration,
) -> Instant {
    let at = |k: u64| start + tick.mul_f64(k as f64);
    // The first sent tick that an actor behind the ring's newest tick still owes.
    let owed = actors
        .filter_map(|a| match (a, last) {
            (Some(a), Some(b)) if a < b => Some(next_sent(a, steps)),
            _ => None,
        })
        .min();
    match (last, owed) {
        (Some(_), Some(o)) => (now + SEND_POLL).max(at(o).checked_sub(early).unwrap_or(now)),
        (Some(last), None) => {
            let due = at(next_sent(last, steps)) + SEND_MARGIN;
            due.checked_sub(early).unwrap_or(due)
        }
        (None, _) => now + SEND_POLL,
    }
}

/// The first tick after `last` whose frame some output sends, each output sending every
/// `step`th (`step - 1`, `2 step - 1`, ...).
fn next_sent(last: u64, steps: &[u64]) -> u64 {
    steps
        .iter()
        .map(|&s| pipeline::sent_from(last + 1, s))
        .min()
        .unwrap_or(last + 1)
}

/// How long after a tick's deadline the sender wakes for its frame: more than the tick takes
/// (p99 of the tick's cost is under 0.2 ms on the machines in BENCHMARKS.md).
const SEND_MARGIN: Duration = Duration::from_micros(300);
/// How often the sender looks again for a frame that is not there yet (or before the first).
const SEND_POLL: Duration = Duration::from_micros(200);

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn the_sender_looks_again_soon_while_a_thread_is_inside_a_tick() {
        let start = Instant::now();
        let tick = Duration::from_secs_f64(1.0 / 120.0);
        let now = start + tick.mul_f64(10.2);
        let wake = |steps: &[u64], actors: &[Option<u64>], last, early| {
            next_wake(now, start, tick, steps, actors.iter().copied(), last, early)
        };
        // Every actor's tick-10 frame read: wake for tick 11.
        let at_11 = start + tick.mul_f64(11.0) + SEND_MARGIN;
        let done = [Some(10), Some(10), Some(10)];
        assert_eq!(wake(&[1], &done, Some(10), Duration::ZERO), at_11);
        // The thread has written tick 10 for its first actor, not yet for its second: look
        // again in SEND_POLL (waking at tick 11 would send that actor's frame a period late).
        let midway = [Some(10), Some(9), Some(10)];
        assert_eq!(
            wake(&[1], &midway, Some(10), Duration::ZERO),
            now + SEND_POLL
        );
        // A thread of many actors (2 ms early) has computed tick 11 ahead for one actor, not
        // for the other: wait for tick 11's early time, not for SEND_POLL again and again.
        let early = Duration::from_millis(2);
        assert_eq!(
            wake(&[2], &[Some(11), Some(10)], Some(11), early),
            start + tick.mul_f64(11.0) - early
        );
        // Nothing read yet.
        assert_eq!(wake(&[1], &[None], None, Duration::ZERO), now + SEND_POLL);
    }

    #[test]
    fn the_sender_wakes_for_the_next_frame_it_sends() {
        // Every frame at 120 Hz out.
        assert_eq!(next_sent(0, &[1]), 1);
        assert_eq!(next_sent(41, &[1]), 42);
        // 60 Hz: ticks 1, 3, 5, ... are sent; the ones between are read with them.
        assert_eq!(next_sent(0, &[2]), 1);
        assert_eq!(next_sent(1, &[2]), 3);
        assert_eq!(next_sent(2, &[2]), 3);
        // 30 Hz: ticks 3, 7, 11, ...
        assert_eq!(next_sent(3, &[4]), 7);
        assert_eq!(next_sent(4, &[4]), 7);
        assert_eq!(next_sent(6, &[4]), 7);
        assert_eq!(next_sent(7, &[4]), 11);
        for step in 1..=4u64 {
            for last in 0..40u64 {
                let k = next_sent(last, &[step]);
                assert!(k > last && k - last <= step && k % step == step - 1);
            }
        }
        // 60 Hz and 40 Hz outputs: the 40 Hz one's tick 2 is not left for tick 3.
        assert_eq!(next_sent(0, &[2, 3]), 1);
        assert_eq!(next_sent(1, &[2, 3]), 2);
        assert_eq!(next_sent(2, &[2, 3]), 3);
        assert_eq!(next_sent(3, &[2, 3]), 5);
    }
}

//! A UDP impairment relay for tests and benchmarks: forwards datagrams from a loopback port of
//! its own to a destination, with seeded loss (independent, and in bursts by a Gilbert-Elliott
//! model), reordering, duplication, delay with jitter (normal, plus a long tail), a bandwidth
//! cap, and steps of an MKF1 sender's capture clock. User space only (no `tc netem`). What it
//! did is in its [`Report`], which prints as one line. And [`Proxy`], a TCP proxy that can make
//! a server go silent with its connection open.
#![allow(dead_code)]

use std::collections::BinaryHeap;
use std::net::{SocketAddr, UdpSocket};
use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::Arc;
use std::time::{Duration, Instant};

/// What the relay does to the datagrams (all off by default).
#[derive(Debug, Clone, Default)]
pub struct Impair {
    /// Seed of every random choice.
    pub seed: u64,
    /// Probability that a datagram is lost, each on its own.
    pub loss: f64,
    /// Gilbert-Elliott bursts: (probability of entering the bad state, of leaving it); every
    /// datagram in the bad state is lost.
    pub burst: Option<(f64, f64)>,
    /// Longest burst (the bad state is left after this many losses in a row); 0 = no limit.
    pub max_burst: usize,
    /// Probability that a datagram is held back and sent just after the next one.
    pub reorder: f64,
    /// Probability that a datagram is sent twice.
    pub duplicate: f64,
    /// Fixed delay, ms.
    pub delay_ms: f64,
    /// Normal jitter of the delay (standard deviation), ms; never below zero delay.
    pub jitter_ms: f64,
    /// A long tail: (probability, extra ms) that a datagram is this much later still.
    pub late: Option<(f64, f64)>,
    /// A Pareto tail on every datagram: (shape alpha, scale ms), extra = scale * (U^(-1/a) - 1).
    pub pareto: Option<(f64, f64)>,
    /// Link rate, bits per second (0 = no cap); datagrams queued more than 50 ms are dropped.
    pub bandwidth_bps: f64,
    /// Steps of the sender's capture clock: after `s` seconds, MKF1 frames' capture times are
    /// moved by `us` microseconds more (the steps add up).
    pub clock_steps: Vec<(f64, i64)>,
}

/// What the relay did.
#[derive(Debug, Clone, Default, PartialEq)]
pub struct Report {
    /// Datagrams received.
    pub received: u64,
    /// Datagrams sent on (duplicates included).
    pub sent: u64,
    /// Lost on their own.
    pub lost: u64,
    /// Lost in bursts, the number of bursts, and the longest.
    pub burst_lost: u64,
    pub bursts: u64,
    pub longest_burst: u64,
    /// Held back behind the next datagram.
    pub reordered: u64,
    /// Sent twice.
    pub duplicated: u64,
    /// Given the long tail's extra delay.
    pub tail: u64,
    /// Dropped by the bandwidth cap.
    pub capped: u64,
    /// MKF1 frames whose capture time was moved.
    pub restamped: u64,
}

impl std::fmt::Display for Report {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        write!(
            f,
            "relay: {} in, {} out; lost {} alone and {} in {} bursts (longest {}); {} reordered, {} duplicated, {} in the long tail, {} over the bandwidth cap, {} restamped",
            self.received,
            self.sent,
            self.lost,
            self.burst_lost,
            self.bursts,
            self.longest_burst,
            self.reordered,
            self.duplicated,
            self.tail,
            self.capped,
            self.restamped
        )
    }
}

/// A running relay.
pub struct Relay {
    /// Where to send the datagrams to be impaired.
    pub addr: SocketAddr,
    stop: Arc<AtomicBool>,
    thread: Option<std::thread::JoinHandle<Report>>,
}

struct Rng(u64);

impl Rng {
    fn f(&mut self) -> f64 {
        // xorshift64*
        self.0 ^= self.0 >> 12;
        self.0 ^= self.0 << 25;
        self.0 ^= self.0 >> 27;
        (self.0.wrapping_mul(0x2545_F491_4F6C_DD1D) >> 11) as f64 / (1u64 << 53) as f64
    }
    fn normal(&mut self) -> f64 {
        let (u, v) = (self.f().max(1e-12), self.f());
        (-2.0 * u.ln()).sqrt() * (std::f64::consts::TAU * v).cos()
    }
}

#[derive(PartialEq, Eq)]
struct Due(Instant, u64, Vec<u8>);

impl Ord for Due {
    fn cmp(&self, o: &Self) -> std::cmp::Ordering {
        // The earliest first (BinaryHeap is a max-heap), then in the order scheduled.
        o.0.cmp(&self.0).then(o.1.cmp(&self.1))
    }
}

impl PartialOrd for Due {
    fn partial_cmp(&self, o: &Self) -> Option<std::cmp::Ordering> {
        Some(self.cmp(o))
    }
}

impl Relay {
    /// Starts relaying to `to`.
    pub fn start(to: SocketAddr, imp: Impair) -> Relay {
        let sock = UdpSocket::bind("127.0.0.1:0").unwrap();
        let addr = sock.local_addr().unwrap();
        let stop = Arc::new(AtomicBool::new(false));
        let s2 = stop.clone();
        let thread = std::thread::Builder::new()
            .name("relay".into())
            .spawn(move || run(sock, to, imp, &s2))
            .unwrap();
        Relay {
            addr,
            stop,
            thread: Some(thread),
        }
    }

    /// Stops it (what is still queued is sent first) and says what it did.
    pub fn finish(mut self) -> Report {
        self.stop.store(true, Ordering::Relaxed);
        self.thread.take().unwrap().join().unwrap()
    }
}

impl Drop for Relay {
    fn drop(&mut self) {
        self.stop.store(true, Ordering::Relaxed);
        if let Some(t) = self.thread.take() {
            let _ = t.join();
        }
    }
}

fn run(sock: UdpSocket, to: SocketAddr, imp: Impair, stop: &AtomicBool) -> Report {
    let mut rng = Rng(imp.seed.wrapping_mul(0x9E37_79B9_7F4A_7C15) | 1);
    let mut rep = Report::default();
    let mut queue: BinaryHeap<Due> = BinaryHeap::new();
    let mut n: u64 = 0;
    let mut bad = false;
    let mut run_len = 0u64;
    let mut held: Option<Vec<u8>> = None;
    let mut link_free = Instant::now();
    let start = Instant::now();
    let mut buf = vec![0u8; 65_536];
    loop {
        let now = Instant::now();
        while queue.peek().is_some_and(|d| d.0 <= now) {
            let Due(_, _, d) = queue.pop().unwrap();
            if sock.send_to(&d, to).is_ok() {
                rep.sent += 1;
            }
        }
        if stop.load(Ordering::Relaxed) && queue.is_empty() {
            break;
        }
        let wait = queue
            .peek()
            .map_or(Duration::from_millis(5), |d| {
                d.0.saturating_duration_since(now)
            })
            .clamp(Duration::from_micros(50), Duration::from_millis(5));
        sock.set_read_timeout(Some(wait)).unwrap();
        let Ok((len, _)) = sock.recv_from(&mut buf) else {
            continue;
        };
        if stop.load(Ordering::Relaxed) {
            continue;
        }
        rep.received += 1;
        let mut d = buf[..len].to_vec();
        // Loss: bursts first (the channel's state), then on its own.
        if let Some((p, r)) = imp.burst {
            let cap = imp.max_burst > 0 && run_len >= imp.max_burst as u64;
            bad = if bad {
                !(cap || rng.f() < r)
            } else {
                rng.f() < p
            };
            if bad {
                if run_len == 0 {
                    rep.bursts += 1;
                }
                run_len += 1;
                rep.burst_lost += 1;
                rep.longest_burst = rep.longest_burst.max(run_len);
                continue;
            }
            run_len = 0;
        }
        if imp.loss > 0.0 && rng.f() < imp.loss {
            rep.lost += 1;
            continue;
        }
        // The sender's clock.
        let since = start.elapsed().as_secs_f64();
        let step: i64 = imp
            .clock_steps
            .iter()
            .filter(|(s, _)| since >= *s)
            .map(|(_, us)| us)
            .sum();
        if step != 0 && d.len() >= 24 && &d[..4] == b"MKF1" {
            let t = u64::from_le_bytes(d[16..24].try_into().unwrap());
            d[16..24].copy_from_slice(&(t as i64 + step).max(1).to_le_bytes());
            rep.restamped += 1;
        }
        // When it leaves.
        let mut delay = imp.delay_ms + imp.jitter_ms * rng.normal();
        if let Some((p, extra)) = imp.late {
            if rng.f() < p {
                delay += extra;
                rep.tail += 1;
            }
        }
        if let Some((a, scale)) = imp.pareto {
            delay += scale * (rng.f().max(1e-12).powf(-1.0 / a) - 1.0);
        }
        let mut due = Instant::now() + Duration::from_secs_f64(delay.max(0.0) * 1e-3);
        if imp.bandwidth_bps > 0.0 {
            let leave = due.max(link_free);
            if leave.saturating_duration_since(due) > Duration::from_millis(50) {
                rep.capped += 1;
                continue;
            }
            link_free = leave + Duration::from_secs_f64(len as f64 * 8.0 / imp.bandwidth_bps);
            due = leave;
        }
        let twice = imp.duplicate > 0.0 && rng.f() < imp.duplicate;
        if held.is_none() && imp.reorder > 0.0 && rng.f() < imp.reorder {
            rep.reordered += 1;
            held = Some(d);
            continue;
        }
        if twice {
            rep.duplicated += 1;
            queue.push(Due(due, n, d.clone()));
            n += 1;
        }
        queue.push(Due(due, n, d));
        n += 1;
        if let Some(h) = held.take() {
            // Just after the datagram that overtook it.
            queue.push(Due(due, n, h));
            n += 1;
        }
    }
    rep
}

/// A TCP proxy in front of a Vicon server: forwards each connection both ways, until told
/// to go silent, when the connection of the moment stays open but nothing more of the
/// server's reaches the client. Says when each connection was accepted.
pub struct Proxy {
    /// Where clients connect.
    pub addr: SocketAddr,
    /// The number of the connection to silence (connections count from 1; 0 = none).
    pub mute: std::sync::Arc<std::sync::atomic::AtomicU64>,
    /// When each connection was accepted.
    pub accepted: std::sync::mpsc::Receiver<Instant>,
}

impl Proxy {
    /// Forwards to `server`.
    pub fn start(server: String) -> Proxy {
        use std::io::{Read, Write};
        use std::sync::atomic::Ordering;
        let l = std::net::TcpListener::bind("127.0.0.1:0").unwrap();
        let addr = l.local_addr().unwrap();
        let mute = std::sync::Arc::new(std::sync::atomic::AtomicU64::new(0));
        let (tx, accepted) = std::sync::mpsc::channel();
        let m = mute.clone();
        std::thread::spawn(move || {
            for (id, c) in (1u64..).zip(l.incoming()) {
                let Ok(client) = c else { break };
                if tx.send(Instant::now()).is_err() {
                    break;
                }
                let Ok(up) = std::net::TcpStream::connect(&server) else {
                    break;
                };
                let (mut c1, mut u1) = (client.try_clone().unwrap(), up.try_clone().unwrap());
                std::thread::spawn(move || {
                    let mut b = [0u8; 4096];
                    while let Ok(n) = c1.read(&mut b) {
                        if n == 0 || u1.write_all(&b[..n]).is_err() {
                            break;
                        }
                    }
                    // The client closed: so does the proxy, towards the server.
                    let _ = u1.shutdown(std::net::Shutdown::Both);
                });
                let m2 = m.clone();
                let (mut up, mut client) = (up, client);
                std::thread::spawn(move || {
                    let mut b = [0u8; 65536];
                    let mut silent = false;
                    while let Ok(n) = up.read(&mut b) {
                        silent |= m2.load(Ordering::SeqCst) == id;
                        if n == 0 {
                            break;
                        }
                        if !silent && client.write_all(&b[..n]).is_err() {
                            break;
                        }
                    }
                    // Held open (not closed) while silent, until the server side ends.
                    drop(client);
                });
            }
        });
        Proxy {
            addr,
            mute,
            accepted,
        }
    }
}

/// One output frame as a VMC receiver saw it: its grid time and weights.
pub struct Out {
    /// `/VMC/Ext/T`.
    pub t: f64,
    /// Weights.
    pub w: Vec<f32>,
}

/// The VMC frames received until `until` (each with its `/VMC/Ext/T` time), the weights in
/// the order of `shapes` (the rig's; VMC names them in its own order and case).
pub fn collect(sock: &UdpSocket, until: Instant, shapes: &[String]) -> Vec<Out> {
    let index = |name: &str| shapes.iter().position(|s| s.eq_ignore_ascii_case(name));
    sock.set_read_timeout(Some(Duration::from_millis(20)))
        .unwrap();
    let mut frames = Vec::new();
    let (mut t, mut cur) = (f64::NAN, Vec::new());
    let mut buf = vec![0u8; 65_536];
    while Instant::now() < until {
        let Ok(n) = sock.recv(&mut buf) else { continue };
        for m in osc_messages(&buf[..n]) {
            match (m.addr.as_str(), m.args.first(), m.args.get(1)) {
                ("/VMC/Ext/T", Some(rosc::OscType::Float(v)), _) => {
                    t = *v as f64;
                    cur.clear();
                }
                (
                    "/VMC/Ext/Blend/Val",
                    Some(rosc::OscType::String(name)),
                    Some(rosc::OscType::Float(v)),
                ) => {
                    if let Some(i) = index(name) {
                        cur.push((i, *v));
                    }
                }
                ("/VMC/Ext/Blend/Apply", _, _) => {
                    if cur.len() == shapes.len() && t.is_finite() {
                        let mut w = vec![0.0; shapes.len()];
                        for &(i, v) in &cur {
                            w[i] = v;
                        }
                        frames.push(Out { t, w });
                    }
                    cur.clear();
                }
                _ => {}
            }
        }
    }
    frames
}

/// Output frames missing between the first and the last received (by grid time at `hz`).
pub fn missing(frames: &[Out], hz: f64) -> i64 {
    let (a, b) = (frames[0].t, frames[frames.len() - 1].t);
    ((b - a) * hz).round() as i64 + 1 - frames.len() as i64
}

/// The offline neutral solve of a take with a rig file, per take frame.
pub fn offline_solve(rig: &std::path::Path, take: &expressd::formats::Take) -> Vec<Vec<f32>> {
    let rig = expressd::rig::Rig::load(rig).unwrap();
    let (w, _) = expressd::rig::solve::solve_take(&rig, take, Default::default()).unwrap();
    w.into_iter()
        .map(|f| f.into_iter().map(|x| x as f32).collect())
        .collect()
}

/// RMS weight error of the output (intensity 0) against the offline solve of the looped take,
/// at the best alignment (the output's grid against the take's frames, to a tenth of a frame).
pub fn rms_vs_take(out: &[Out], solve: &[Vec<f32>], take_hz: f64) -> f64 {
    best_lag(out, solve, take_hz).0
}

/// The best alignment of the output with the looped take's per-frame values: (RMS, lag in
/// take frames).
pub fn best_lag(out: &[Out], solve: &[Vec<f32>], take_hz: f64) -> (f64, f64) {
    let n = solve.len() as f64;
    let at = |x: f64, s: usize| {
        let x = x.rem_euclid(n);
        let (i, u) = (x.floor() as usize % solve.len(), (x - x.floor()) as f32);
        let j = (i + 1) % solve.len();
        solve[i][s] + u * (solve[j][s] - solve[i][s])
    };
    let err = |lag: f64| {
        let mut e = 0.0f64;
        let mut c = 0usize;
        for o in out {
            let x = o.t * take_hz + lag;
            for (s, &w) in o.w.iter().enumerate() {
                let d = (w - at(x, s)) as f64;
                e += d * d;
                c += 1;
            }
        }
        (e / c as f64).sqrt()
    };
    let mut best = (f64::INFINITY, 0.0);
    for k in 0..solve.len() {
        let e = err(k as f64);
        if e < best.0 {
            best = (e, k as f64);
        }
    }
    let coarse = best.1;
    for k in -10..=10 {
        let lag = coarse + k as f64 * 0.1;
        let e = err(lag);
        if e < best.0 {
            best = (e, lag);
        }
    }
    best
}

/// RMS weight difference between two runs of the same looped take: each aligned with the
/// take's values `solve`, `b`'s frames compared with `a`'s interpolated at the same take
/// position.
pub fn rms_between(a: &[Out], b: &[Out], solve: &[Vec<f32>], take_hz: f64) -> f64 {
    let n = solve.len() as f64;
    let (_, la) = best_lag(a, solve, take_hz);
    let (_, lb) = best_lag(b, solve, take_hz);
    let mut at: Vec<(f64, &Vec<f32>)> = a
        .iter()
        .map(|o| ((o.t * take_hz + la).rem_euclid(n), &o.w))
        .collect();
    at.sort_by(|x, y| x.0.total_cmp(&y.0));
    let (mut e, mut c) = (0.0f64, 0usize);
    for o in b {
        let x = (o.t * take_hz + lb).rem_euclid(n);
        let i = at.partition_point(|p| p.0 <= x);
        if i == 0 || i == at.len() {
            continue;
        }
        let (p, q) = (&at[i - 1], &at[i]);
        let u = if q.0 > p.0 {
            ((x - p.0) / (q.0 - p.0)) as f32
        } else {
            0.0
        };
        for (s, &w) in o.w.iter().enumerate() {
            let d = (w - (p.1[s] + u * (q.1[s] - p.1[s]))) as f64;
            e += d * d;
            c += 1;
        }
    }
    (e / c.max(1) as f64).sqrt()
}

/// The OSC messages of a datagram (bundles opened).
pub fn osc_messages(d: &[u8]) -> Vec<rosc::OscMessage> {
    fn flat(p: rosc::OscPacket, out: &mut Vec<rosc::OscMessage>) {
        match p {
            rosc::OscPacket::Message(m) => out.push(m),
            rosc::OscPacket::Bundle(b) => b.content.into_iter().for_each(|p| flat(p, out)),
        }
    }
    let mut out = Vec::new();
    if let Ok((_, p)) = rosc::decoder::decode_udp(d) {
        flat(p, &mut out);
    }
    out
}

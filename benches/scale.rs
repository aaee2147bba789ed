//! Scale: how many 120 Hz actors this machine carries. By default one daemon serves them all
//! (an `[[actor]]` per actor, each on its own MKF1 stream id into one port, `[realtime]
//! threads` = the processors, or EXPRESSD_SCALE_THREADS); with EXPRESSD_SCALE_MODE=processes
//! each actor is its own daemon process (its own ports, the same model and rig). Every actor
//! is fed its own MKF1 stream at 120 Hz; all send VMC at 60 Hz to one receiver, with `[realtime] wait = "sleep"` (many actors on fewer processors:
//! a thread polling the clock per actor would take a processor each). The actor count doubles until a trial fails, then the last gap is
//! halved. A trial passes when every daemon took every frame, dropped none, was late on none,
//! sent at least 99% of its output frames and kept latency beyond the delay p99 under 1 ms.
//! The delay is fixed at 10 ms: the automatic one starts at its 50 ms ceiling and shrinks only
//! after 10 s of arrivals (about 14 s to settle on a clean stream), longer than a trial, and the
//! question here is how many actors the processors carry, not the delay.
//!
//! The streams run at 120.1 Hz, not 120 (EXPRESSD_SCALE_RATE_HZ): a stage's capture clock is
//! never the daemon's, and whether a count passes turns on where the input frames fall against
//! the daemon's ticks (a frame that completes an output just before its tick leaves the least
//! time). At 120.1 Hz the frames slide through every phase of the tick grid once every 10 s,
//! so a trial of 10 s or more meets the worst phase, every time, instead of the one its start
//! happened to draw.
//!
//! Run: `cargo bench --bench scale` (EXPRESSD_SCALE_SECONDS per trial, default 20;
//! EXPRESSD_SCALE_RATE_HZ, the streams' rate, default 120.1;
//! EXPRESSD_SCALE_MAX, default 512; EXPRESSD_SCALE_START, the first trial's count, default 1:
//! with EXPRESSD_SCALE_MAX the same, one trial at that count; EXPRESSD_SCALE_LATENCY_US, each
//! daemon's `[realtime] cpu_dma_latency_us`, default -1: leave the idle states alone).

mod common;

use common::{free_port, status_kb, summary_count, summary_line};
use expressd::live::mkf1::{self, FrameHeader};
use std::net::UdpSocket;
use std::process::{Child, Command, Stdio};
use std::sync::atomic::{AtomicBool, AtomicU64, Ordering};
use std::sync::Arc;
use std::time::{Duration, Instant, SystemTime, UNIX_EPOCH};

struct Outcome {
    ok: bool,
    worst_latency_ms: f64,
    worst_synth_us: f64,
    failures: Vec<String>,
    rss_mb: f64,
    /// CPU of every daemon while the streams ran, % of one processor.
    cpu_pct: f64,
    /// Output frames the daemons sent over 2 ms after their grid instant, of those sent.
    sent_late: (f64, f64),
    /// How late this bench began each tick's sends, p99 and worst, ms (the load generator
    /// shares the processors: frames it sends late reach the daemons late).
    send_late_ms: (f64, f64),
}

fn field(summary: &str, key: &str) -> f64 {
    summary_count(summary, key).map_or(f64::NAN, |v| v as f64)
}

fn after(summary: &str, key: &str, nth: usize) -> f64 {
    summary
        .split(key)
        .nth(1)
        .and_then(|r| r.split_whitespace().nth(nth))
        .and_then(|v| v.parse().ok())
        .unwrap_or(f64::NAN)
}

/// How the actors of a trial are served.
#[derive(Clone, Copy, PartialEq)]
enum Mode {
    /// One daemon with an `[[actor]]` per actor, all on one port (streams 0, 1, ...).
    One { threads: usize },
    /// A daemon process per actor.
    Processes,
}

#[allow(clippy::too_many_arguments)]
fn trial(
    n: usize,
    mode: Mode,
    seconds: f64,
    bin: &str,
    dir: &std::path::Path,
    model: &std::path::Path,
    rig: &std::path::Path,
    take: &expressd::formats::Take,
    rate_hz: f64,
) -> Outcome {
    let recv = UdpSocket::bind("127.0.0.1:0").unwrap();
    let out = recv.local_addr().unwrap();
    let latency_us = common::env_or("EXPRESSD_SCALE_LATENCY_US", -1i64);
    // Each daemon: the process, its port, its log, and its actors' stream ids.
    let mut daemons: Vec<(Child, u16, std::path::PathBuf, Vec<usize>)> = Vec::new();
    let groups: Vec<Vec<usize>> = match mode {
        Mode::One { .. } => vec![(0..n).collect()],
        Mode::Processes => (0..n).map(|i| vec![i]).collect(),
    };
    for (i, streams) in groups.into_iter().enumerate() {
        let port = free_port();
        let mut cfg = format!(
            "[input]\nbind = \"127.0.0.1:{port}\"\n[model]\npath = {:?}\n[rig]\npath = {:?}\n[control]\nlisten = \"\"\n[output]\ntargets = [\"{out}\"]\nrate_hz = 60.0\n[log]\nstatus_interval_s = 60.0\n[state]\nkeep = false\n[resample]\ndelay = \"fixed\"\ndelay_ms = 10.0\n[realtime]\nwait = \"sleep\"\ncpu_dma_latency_us = {latency_us}\n",
            model.to_str().unwrap(),
            rig.to_str().unwrap(),
        );
        if let Mode::One { threads } = mode {
            cfg += &format!("threads = {threads}\n");
            for a in &streams {
                cfg += &format!("[[actor]]\nname = \"a{a}\"\nstream_id = {a}\n");
            }
        }
        let path = dir.join(format!("daemon{i}.toml"));
        std::fs::write(&path, cfg).unwrap();
        let log = dir.join(format!("daemon{i}.log"));
        let child = Command::new(bin)
            .args(["serve", "--config"])
            .arg(&path)
            .stderr(Stdio::from(std::fs::File::create(&log).unwrap()))
            .spawn()
            .unwrap();
        daemons.push((child, port, log, streams));
    }
    // Ready when every daemon has said where it listens.
    let ready = Instant::now() + Duration::from_secs(60);
    while Instant::now() < ready
        && !daemons
            .iter()
            .all(|d| std::fs::read_to_string(&d.2).is_ok_and(|t| t.contains("expressd: listening")))
    {
        std::thread::sleep(Duration::from_millis(50));
    }
    let done = Arc::new(AtomicBool::new(false));
    let got = Arc::new(AtomicU64::new(0));
    let counter = {
        let (done, got) = (done.clone(), got.clone());
        recv.set_read_timeout(Some(Duration::from_millis(100)))
            .unwrap();
        std::thread::spawn(move || {
            let mut buf = vec![0u8; 65536];
            while !done.load(Ordering::Relaxed) {
                if recv.recv(&mut buf).is_ok() {
                    got.fetch_add(1, Ordering::Relaxed);
                }
            }
        })
    };
    // Every actor's stream at 120 Hz on absolute deadlines, descriptions every second.
    let sock = UdpSocket::bind("127.0.0.1:0").unwrap();
    let set = mkf1::marker_set_id(&take.labels);
    let frames = (seconds * rate_hz) as u64;
    let wall0 = SystemTime::now()
        .duration_since(UNIX_EPOCH)
        .unwrap()
        .as_micros() as u64;
    let start = Instant::now();
    let cpu0: f64 = daemons
        .iter()
        .map(|d| common::process_cpu_s(d.0.id()))
        .sum();
    let mut buf = Vec::new();
    let mut rss_peak = 0u64;
    let mut late = Vec::with_capacity(frames as usize);
    for k in 0..frames {
        let due = Duration::from_secs_f64(k as f64 / rate_hz);
        if let Some(w) = due.checked_sub(start.elapsed()) {
            std::thread::sleep(w);
        }
        late.push(start.elapsed().saturating_sub(due).as_secs_f64() * 1e3);
        let f = (k % take.frames() as u64) as usize;
        for (_, port, _, streams) in daemons.iter() {
            for &a in streams {
                if k % 120 == 0 {
                    let desc = mkf1::encode_description(a as u32, &take.labels);
                    let _ = sock.send_to(&desc, ("127.0.0.1", *port));
                }
                let h = FrameHeader {
                    stream_id: a as u32,
                    frame_number: k as u32,
                    capture_time_us: wall0 + (k as f64 * 1e6 / rate_hz) as u64,
                    marker_set_id: set,
                    marker_count: take.markers(),
                };
                mkf1::encode_frame(&h, take.frame((f + 97 * a) % take.frames()), &mut buf);
                let _ = sock.send_to(&buf, ("127.0.0.1", *port));
            }
        }
        if k % 600 == 300 {
            rss_peak = rss_peak.max(daemons.iter().map(|d| status_kb(d.0.id(), "VmRSS:")).sum());
        }
    }
    let cpu_s: f64 = daemons
        .iter()
        .map(|d| common::process_cpu_s(d.0.id()))
        .sum::<f64>()
        - cpu0;
    let wall_s = start.elapsed().as_secs_f64();
    std::thread::sleep(Duration::from_millis(300));
    late.sort_by(f64::total_cmp);
    let send_late_ms = (
        late.get(late.len() * 99 / 100).copied().unwrap_or(0.0),
        late.last().copied().unwrap_or(0.0),
    );
    let mut o = Outcome {
        sent_late: (0.0, 0.0),
        send_late_ms,
        ok: true,
        worst_latency_ms: 0.0,
        worst_synth_us: 0.0,
        failures: Vec::new(),
        rss_mb: rss_peak as f64 / 1024.0,
        cpu_pct: 100.0 * cpu_s / wall_s,
    };
    for (child, _, _, _) in &daemons {
        let _ = Command::new("kill")
            .args(["-TERM", &child.id().to_string()])
            .status();
    }
    for (mut child, _, log, streams) in daemons.into_iter() {
        let status = child.wait().unwrap();
        let text = std::fs::read_to_string(&log).unwrap_or_default();
        let s = summary_line(&text);
        o.worst_synth_us = o.worst_synth_us.max(after(&s, "synth per tick CPU p50", 2));
        o.sent_late.0 += field(&s, "sent over 2 ms late");
        o.sent_late.1 += after(&s, "frames in,", 0);
        // Each actor's figures: its own stop line with several actors, else the daemon's.
        let lines: Vec<(usize, String)> = if streams.len() > 1 {
            streams
                .iter()
                .map(|a| {
                    let key = format!("expressd: actor a{a}: ");
                    (
                        *a,
                        text.lines()
                            .find(|l| l.starts_with(&key))
                            .unwrap_or("(no stop line)")
                            .to_string(),
                    )
                })
                .collect()
        } else {
            vec![(streams[0], s.clone())]
        };
        for (a, l) in lines {
            let (fin, fout, drop, late) = (
                field(&l, "frames in"),
                after(&l, "frames in,", 0),
                field(&l, "dropped"),
                field(&l, "late"),
            );
            let lat = after(&l, "latency beyond delay p50", 2);
            o.worst_latency_ms = o.worst_latency_ms.max(lat);
            let want_out = seconds * 60.0;
            let fine = status.success()
                && fin == frames as f64
                && drop == 0.0
                && late == 0.0
                && fout >= 0.99 * want_out
                && lat < 1.0;
            if !fine {
                o.ok = false;
                if o.failures.len() < 3 {
                    o.failures.push(format!("actor {a}: {status}; {l}"));
                    if streams.len() > 1 && o.failures.len() == 1 {
                        o.failures.push(format!("the daemon: {s}"));
                    }
                }
            }
        }
    }
    done.store(true, Ordering::Relaxed);
    counter.join().unwrap();
    o
}

fn main() {
    if common::listing("scale_actors") {
        return;
    }
    let seconds: f64 = common::env_or("EXPRESSD_SCALE_SECONDS", 20.0);
    let rate_hz: f64 = common::env_or("EXPRESSD_SCALE_RATE_HZ", 120.1);
    let max: usize = common::env_or("EXPRESSD_SCALE_MAX", 512);
    let bin = env!("CARGO_BIN_EXE_expressd");
    let a = common::assets(6);
    let (dir, model, rig) = (&a.dir, &a.model, &a.rig);
    let take = common::neutral_take(&a.corpus);
    let cores = std::thread::available_parallelism().map_or(0, |n| n.get());
    let latency_us: i64 = common::env_or("EXPRESSD_SCALE_LATENCY_US", -1);
    let mode = match std::env::var("EXPRESSD_SCALE_MODE").as_deref() {
        Ok("processes") => Mode::Processes,
        _ => Mode::One {
            threads: common::env_or("EXPRESSD_SCALE_THREADS", cores.max(1)),
        },
    };
    println!(
        "scale: 120 Hz actors (streams at {rate_hz} Hz), {}, {seconds} s per trial, {cores} cores{}",
        match mode {
            Mode::One { threads } =>
                format!("one daemon ([[actor]] each, {threads} synthesis threads)"),
            Mode::Processes => "one daemon process each".to_string(),
        },
        if latency_us >= 0 {
            format!(", [realtime] cpu_dma_latency_us = {latency_us}")
        } else {
            String::new()
        }
    );
    let (mut good, mut bad) = (0usize, usize::MAX);
    let mut n = common::env_or("EXPRESSD_SCALE_START", 1usize).clamp(1, max.max(1));
    // START = MAX: that one trial, sustained or not.
    let once = n == max;
    loop {
        let o = trial(
            n,
            mode,
            seconds,
            bin,
            dir.path(),
            model,
            rig,
            &take,
            rate_hz,
        );
        println!(
            "  {n:>4} actors: {}  worst latency beyond delay p99 {:.2} ms, worst synth p99 {:.1} us, RSS of all daemons {:.0} MB ({:.2} MB per actor), CPU {:.1}% of one processor ({:.2}% per actor); {:.0} of {:.0} frames sent over 2 ms late; this bench's sends began p99 {:.2} ms, at worst {:.2} ms late",
            if o.ok { "sustained" } else { "NOT sustained" },
            o.worst_latency_ms,
            o.worst_synth_us,
            o.rss_mb,
            o.rss_mb / n as f64,
            o.cpu_pct,
            o.cpu_pct / n as f64,
            o.sent_late.0,
            o.sent_late.1,
            o.send_late_ms.0,
            o.send_late_ms.1
        );
        for f in &o.failures {
            println!("        {f}");
        }
        if o.ok {
            good = n;
        } else {
            bad = n;
        }
        let next = if bad == usize::MAX {
            (n * 2).min(max)
        } else {
            (good + bad) / 2
        };
        if once
            || next == n
            || next <= good
            || next >= bad
            || (bad != usize::MAX && bad - good <= (good / 8).max(1))
        {
            break;
        }
        n = next;
    }
    println!(
        "scale: {good} actors at 120 Hz sustained with no drops on {cores} cores{}",
        if bad == usize::MAX {
            format!(" (the largest tried; EXPRESSD_SCALE_MAX={max})")
        } else {
            format!(" ({bad} were not)")
        }
    );
}

//! The live pipeline under load: a 10-minute, 102-marker, 120 Hz take replayed at 10x into the
//! real daemon (a separate process), OSC read back from a real socket. Prints frames in and
//! out, drops (target 0), frames sent over 2 ms after their grid instant (target 0),
//! receive-to-send latency beyond the resampler delay p99 (target under 1 ms), the CPU the whole
//! daemon used while the take streamed (target under 2% of one core at 1x), synthesis cost per
//! tick p50/p99 (reported), the daemon's peak RSS and the CPU time of its threads.
//!
//! The per-tick figure depends on the machine as much as on the code, so the harness also
//! measures the machine's noise floor just before and just after the run: a fixed amount of
//! arithmetic as long as the per-frame path's warm median (EXPRESSD_LIVE_FLOOR_US, 14 us),
//! paced at 120 Hz and waiting between runs as the daemon's synthesis thread is told to (its
//! `wait`), under the same `cpu_dma_latency_us` request when the daemon holds one
//! (`common::noise_floor`).
//!
//! Run: `cargo bench --bench live` (EXPRESSD_LIVE_MINUTES for a shorter take). The daemon runs
//! on the default `[realtime]` settings unless EXPRESSD_LIVE_LATENCY_US (its
//! `cpu_dma_latency_us`), EXPRESSD_LIVE_SYNTH_CPU (its `synth_cpu`), EXPRESSD_LIVE_WAIT
//! (its `wait`, "spin" or "sleep") say otherwise;
//! EXPRESSD_LIVE_SPEED replays at another speed (1 = as captured); EXPRESSD_LIVE_WS_CLIENTS
//! attaches that many browser-like monitor clients (each a `/ws` WebSocket read at the 30 Hz the
//! daemon sends, as the page reads it) for the whole run.

mod common;
#[path = "../tests/common/ws.rs"]
mod ws;

use common::{free_port, noise_floor, status_kb};
use std::net::UdpSocket;
use std::process::{Command, Stdio};
use std::time::{Duration, Instant};

fn main() {
    if common::listing("live_10min_at_10x") {
        return;
    }
    let minutes: f64 = common::env_or("EXPRESSD_LIVE_MINUTES", 10.0);
    let speed: f64 = common::env_or("EXPRESSD_LIVE_SPEED", 10.0);
    let bin = env!("CARGO_BIN_EXE_expressd");
    let a = common::assets(12);
    let dir = &a.dir;
    let (model, corpus) = (&a.model, &a.corpus);
    // The take: the performer's neutral speech, over and over, for `minutes`.
    let parts = common::neutral_takes(corpus);
    let frames = (minutes * 60.0 * 120.0) as usize;
    let mut take = parts[0].clone();
    take.data.clear();
    'fill: loop {
        for p in &parts {
            take.data.extend_from_slice(&p.data);
            if take.frames() >= frames {
                break 'fill;
            }
        }
    }
    take.data.truncate(frames * take.markers() * 3);
    let take_path = dir.path().join("take.c3d");
    expressd::formats::write_c3d_file(&take_path, &take).unwrap();
    let (inp, outp, monp) = (free_port(), free_port(), free_port());
    let ws_clients: usize = common::env_or("EXPRESSD_LIVE_WS_CLIENTS", 0);
    let latency_us: i64 = common::env_or("EXPRESSD_LIVE_LATENCY_US", -1);
    let wait: String = common::env_or("EXPRESSD_LIVE_WAIT", "sleep".to_string());
    // Spinning needs a processor set aside for it: the last one, unless told.
    let synth_cpu: i64 = common::env_or(
        "EXPRESSD_LIVE_SYNTH_CPU",
        if wait == "spin" {
            std::thread::available_parallelism().map_or(0, |n| n.get() as i64 - 1)
        } else {
            -1
        },
    );
    // The noise floor runs under the daemon's conditions: the same wait between ticks and,
    // if the daemon asks for one, the same PM QoS latency request (held only while it runs).
    let floor_us: f64 = common::env_or("EXPRESSD_LIVE_FLOOR_US", 14.0);
    let floor = || {
        let held = if latency_us >= 0 {
            expressd::live::realtime::hold_cpu_latency(latency_us as i32).ok()
        } else {
            None
        };
        (noise_floor(floor_us, 10.0, wait == "spin"), held.is_some())
    };
    let (floor_before, held_before) = floor();
    let cfg = format!(
        "[input]\nbind = \"127.0.0.1:{inp}\"\n[model]\npath = {:?}\n[rig]\npath = {:?}\n[control]\nlisten = \"\"\n[output]\ntargets = [\"127.0.0.1:{outp}\"]\nrate_hz = 60.0\n[log]\nstatus_interval_s = 5.0\n[state]\nkeep = false\n[realtime]\ncpu_dma_latency_us = {latency_us}\nsynth_cpu = {synth_cpu}\nwait = {wait:?}\n[monitor]\nlisten = \"127.0.0.1:{monp}\"\n",
        model.to_str().unwrap(),
        corpus.join("rig.json").to_str().unwrap()
    );
    let cfg_path = dir.path().join("expressd.toml");
    std::fs::write(&cfg_path, cfg).unwrap();

    let osc = UdpSocket::bind(("127.0.0.1", outp)).unwrap();
    osc.set_read_timeout(Some(Duration::from_millis(200)))
        .unwrap();
    let log = dir.path().join("daemon.log");
    let born = Instant::now();
    let mut daemon = Command::new(bin)
        .args(["serve", "--config"])
        .arg(&cfg_path)
        .stderr(Stdio::from(std::fs::File::create(&log).unwrap()))
        .spawn()
        .unwrap();
    let pid = daemon.id();
    std::thread::sleep(Duration::from_millis(800));
    let counter = std::thread::spawn(move || {
        let mut buf = vec![0u8; 65536];
        let mut n = 0u64;
        let mut idle = Instant::now();
        while idle.elapsed() < Duration::from_secs(2) {
            if osc.recv(&mut buf).is_ok() {
                n += 1;
                idle = Instant::now();
            }
        }
        n
    });
    // Browser-like pages on the monitor: each reads every frame the daemon sends it.
    let pages_done = std::sync::Arc::new(std::sync::atomic::AtomicBool::new(false));
    let pages: Vec<_> = (0..ws_clients)
        .map(|_| {
            let done = pages_done.clone();
            let at: std::net::SocketAddr = format!("127.0.0.1:{monp}").parse().unwrap();
            let mut page = ws::connect(at, "/ws").expect("the monitor's /ws");
            std::thread::spawn(move || {
                let (mut n, mut bytes) = (0u64, 0u64);
                while !done.load(std::sync::atomic::Ordering::Relaxed) {
                    match page.recv() {
                        Some(m) => {
                            n += 1;
                            bytes += m.len() as u64;
                        }
                        None => break,
                    }
                }
                (n, bytes)
            })
        })
        .collect();
    // A sleeper paced as the synthesis thread is, beside the daemon for the whole run: how
    // often this machine wakes a thread over 2 ms late, for reading "sent over 2 ms late".
    let beside_done = std::sync::Arc::new(std::sync::atomic::AtomicBool::new(false));
    let beside = {
        let done = beside_done.clone();
        let spin = wait == "spin";
        std::thread::spawn(move || {
            common::paced_floor(floor_us, spin, |_| {
                done.load(std::sync::atomic::Ordering::Relaxed)
            })
        })
    };
    let t0 = Instant::now();
    let cpu0 = common::process_cpu_s(pid);
    let threads0 = common::thread_cpu_s(pid);
    let mut replay = Command::new(bin)
        .arg("replay")
        .arg(&take_path)
        .args([
            "--to",
            &format!("127.0.0.1:{inp}"),
            "--speed",
            &speed.to_string(),
        ])
        .stdout(Stdio::null())
        .spawn()
        .unwrap();
    let mut peak = 0;
    while replay.try_wait().unwrap().is_none() {
        peak = peak.max(status_kb(pid, "VmHWM:"));
        std::thread::sleep(Duration::from_millis(250));
    }
    let wall = t0.elapsed().as_secs_f64();
    let streaming_cpu = common::process_cpu_s(pid) - cpu0;
    let threads1 = common::thread_cpu_s(pid);
    beside_done.store(true, std::sync::atomic::Ordering::Relaxed);
    let beside = beside.join().unwrap();
    pages_done.store(true, std::sync::atomic::Ordering::Relaxed);
    std::thread::sleep(Duration::from_millis(300));
    peak = peak.max(status_kb(pid, "VmHWM:"));
    let (threads, alive) = (common::thread_cpu_s(pid), born.elapsed().as_secs_f64());
    let _ = Command::new("kill")
        .args(["-TERM", &pid.to_string()])
        .status();
    let status = daemon.wait().unwrap();
    let read: Vec<(u64, u64)> = pages.into_iter().map(|p| p.join().unwrap()).collect();
    let datagrams = counter.join().unwrap();
    let (floor_after, held_after) = floor();
    let text = std::fs::read_to_string(&log).unwrap();
    let last = common::summary_line(&text);
    println!(
        "  [realtime] cpu_dma_latency_us = {latency_us}, synth_cpu = {synth_cpu}, wait = {wait:?}{}",
        if latency_us < 0 && synth_cpu < 0 && wait == "sleep" {
            " (the defaults)"
        } else {
            ""
        }
    );
    for l in text
        .lines()
        .filter(|l| l.contains("realtime.") || l.contains("holding") || l.contains("pinned"))
    {
        println!("    {l}");
    }
    println!("  the daemon's status lines during the run:");
    for l in text.lines().filter(|l| l.contains("| synth p99")) {
        println!("    {l}");
    }
    println!(
        "live pipeline: {minutes} min take ({} frames, 102 markers) replayed at {speed}x in {wall:.1} s",
        take.frames()
    );
    println!("  daemon exit: {status}");
    if ws_clients > 0 {
        let msgs: u64 = read.iter().map(|r| r.0).sum();
        let bytes: u64 = read.iter().map(|r| r.1).sum();
        println!(
            "  monitor /ws clients: {ws_clients}, {msgs} messages read ({:.1} per second each, {:.0} bytes each)",
            msgs as f64 / wall / ws_clients as f64,
            bytes as f64 / msgs.max(1) as f64
        );
    }
    println!("  {last}");
    println!(
        "  OSC datagrams received: {datagrams} (60 Hz output, bundles of 2 datagrams per frame)"
    );
    println!(
        "  CPU of the whole daemon while the take streamed: {streaming_cpu:.2} s in {wall:.1} s ({:.2}% of one core)",
        100.0 * streaming_cpu / wall
    );
    println!("  peak RSS of the daemon: {:.1} MB", peak as f64 / 1024.0);
    println!(
        "  a 120 Hz sleeper beside the daemon during the run woke over 2 ms after its deadline {} times in {} (p99 {:.1} us late)",
        beside.woke_over_2ms, beside.waits, beside.woke_p99
    );
    // Where the whole daemon's CPU went while the take streamed, by thread name.
    let mut by_name: Vec<(String, f64)> = Vec::new();
    for (name, end) in &threads1 {
        let was: f64 = threads0.iter().filter(|t| &t.0 == name).map(|t| t.1).sum();
        let now: f64 = threads1.iter().filter(|t| &t.0 == name).map(|t| t.1).sum();
        if !by_name.iter().any(|b| &b.0 == name) {
            let _ = end;
            by_name.push((name.clone(), now - was));
        }
    }
    by_name.sort_by(|x, y| y.1.total_cmp(&x.1));
    println!(
        "  CPU of the daemon's threads while the take streamed: {}",
        by_name
            .iter()
            .map(|(n, c)| format!("{n} {:.2}%", 100.0 * c / wall))
            .collect::<Vec<_>>()
            .join(", ")
    );
    for (name, cpu) in threads
        .iter()
        .filter(|(n, _)| n == "expressd-synth" || n == "expressd-osc")
    {
        println!(
            "  CPU time of the daemon's {name} thread: {cpu:.2} s in the {alive:.1} s it ran ({:.1}% of a processor)",
            100.0 * cpu / alive
        );
    }
    for (when, ((work, p50, p99), woke), held) in [
        ("before", floor_before, held_before),
        ("after", floor_after, held_after),
    ] {
        let mut floor_how = if wait == "spin" {
            "spinning"
        } else {
            "sleeping"
        }
        .to_string();
        if held {
            floor_how += &format!(", cpu_dma_latency held at {latency_us} us");
        }
        println!(
            "  noise floor {when} the run: fixed work of {work:.1} us (its fastest), paced at 120 Hz for 10 s, {floor_how}: CPU p50 {p50:.1} p99 {p99:.1} us; woke after its deadline p99 {woke:.1} us"
        );
    }
}

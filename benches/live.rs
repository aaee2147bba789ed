//! The live pipeline under load: a 10-minute, 102-marker, 120 Hz take replayed at 10x into the
//! real daemon (a separate process), OSC read back from a real socket. Prints frames in and
//! out, drops (target 0), synthesis cost per tick p50/p99 (target p99 under 50 us),
//! receive-to-send latency beyond the resampler delay p99 (target under 1 ms) and the daemon's
//! peak RSS (target under 64 MB).
//!
//! Run: `cargo bench --bench live` (EXPRESSD_LIVE_MINUTES for a shorter take).

use std::net::UdpSocket;
use std::process::{Command, Stdio};
use std::time::{Duration, Instant};

fn free_port() -> u16 {
    UdpSocket::bind("127.0.0.1:0")
        .unwrap()
        .local_addr()
        .unwrap()
        .port()
}

fn rss_kb(pid: u32, key: &str) -> u64 {
    std::fs::read_to_string(format!("/proc/{pid}/status"))
        .ok()
        .and_then(|s| {
            s.lines()
                .find(|l| l.starts_with(key))
                .and_then(|l| l.split_whitespace().nth(1))
                .and_then(|v| v.parse().ok())
        })
        .unwrap_or(0)
}

fn main() {
    if std::env::args().any(|a| a == "--list") {
        println!("live_10min_at_10x: bench");
        return;
    }
    let minutes: f64 = std::env::var("EXPRESSD_LIVE_MINUTES")
        .ok()
        .and_then(|v| v.parse().ok())
        .unwrap_or(10.0);
    let bin = env!("CARGO_BIN_EXE_expressd");
    let dir = tempfile::tempdir().unwrap();
    let corpus = dir.path().join("corpus");
    expressd::performer::write_corpus_with(&corpus, 12, 1, false, false).unwrap();
    let model = dir.path().join("model.json");
    expressd::analysis::analyze(&corpus, &Default::default())
        .unwrap()
        .model
        .save(&model)
        .unwrap();
    // The take: the performer's neutral speech, over and over, for `minutes`.
    let mut parts = Vec::new();
    for e in std::fs::read_dir(corpus.join("neutral")).unwrap() {
        let p = e.unwrap().path();
        if p.extension().is_some_and(|x| x == "c3d") {
            parts.push(expressd::formats::read_c3d_file(&p).unwrap().take);
        }
    }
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
    let (inp, outp) = (free_port(), free_port());
    let cfg = format!(
        "[input]\nbind = \"127.0.0.1:{inp}\"\n[model]\npath = {:?}\n[rig]\npath = {:?}\n[control]\nlisten = \"\"\n[output]\ntargets = [\"127.0.0.1:{outp}\"]\nrate_hz = 60.0\n[log]\nstatus_interval_s = 5.0\n",
        model.to_str().unwrap(),
        corpus.join("rig.json").to_str().unwrap()
    );
    let cfg_path = dir.path().join("expressd.toml");
    std::fs::write(&cfg_path, cfg).unwrap();

    let osc = UdpSocket::bind(("127.0.0.1", outp)).unwrap();
    osc.set_read_timeout(Some(Duration::from_millis(200)))
        .unwrap();
    let log = dir.path().join("daemon.log");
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
    let t0 = Instant::now();
    let mut replay = Command::new(bin)
        .arg("replay")
        .arg(&take_path)
        .args(["--to", &format!("127.0.0.1:{inp}"), "--speed", "10"])
        .stdout(Stdio::null())
        .spawn()
        .unwrap();
    let mut peak = 0;
    while replay.try_wait().unwrap().is_none() {
        peak = peak.max(rss_kb(pid, "VmHWM:"));
        std::thread::sleep(Duration::from_millis(250));
    }
    let wall = t0.elapsed().as_secs_f64();
    std::thread::sleep(Duration::from_millis(300));
    peak = peak.max(rss_kb(pid, "VmHWM:"));
    let _ = Command::new("kill")
        .args(["-TERM", &pid.to_string()])
        .status();
    let status = daemon.wait().unwrap();
    let datagrams = counter.join().unwrap();
    let text = std::fs::read_to_string(&log).unwrap();
    let last = text
        .lines()
        .rfind(|l| l.contains("stopped:"))
        .unwrap_or("(no summary)")
        .to_string();
    println!(
        "live pipeline: {minutes} min take ({} frames, 102 markers) replayed at 10x in {wall:.1} s",
        take.frames()
    );
    println!("  daemon exit: {status}");
    println!("  {last}");
    println!(
        "  OSC datagrams received: {datagrams} (60 Hz output, bundles of 2 datagrams per frame)"
    );
    println!("  peak RSS of the daemon: {:.1} MB", peak as f64 / 1024.0);
}

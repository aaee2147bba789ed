//! Soak: a day of capture (10,368,000 frames at 120 Hz) pushed through the real daemon process
//! at an accelerated rate, with faults on a schedule, every simulated hour in turn:
//! a burst of malformed datagrams, an input pause, the OSC target down, the serial fader
//! unplugged (a `socat` pty pair; skipped with a note when socat is absent) and a SIGHUP
//! reload. Prints the daemon's RSS over time, drops, errors, and whether it is alive at the
//! end. Passes when RSS after warm-up stays within 5%, nothing is dropped outside the
//! injected faults, and the daemon is alive and exits 0 on SIGTERM.
//!
//! Run: `cargo bench --bench soak` (EXPRESSD_SOAK_FRAMES, default 10,368,000;
//! EXPRESSD_SOAK_SPEED, default 100 = 12,000 frames a second; EXPRESSD_SOAK_FAULT_EVERY, frames
//! between faults, default 432,000 = an hour).

mod common;

use common::{free_port, status_kb, summary_count, summary_line};
use expressd::live::mkf1::{self, FrameHeader};
use std::io::Write;
use std::net::UdpSocket;
use std::process::{Command, Stdio};
use std::sync::atomic::{AtomicBool, AtomicU64, Ordering};
use std::sync::Arc;
use std::time::{Duration, Instant, SystemTime, UNIX_EPOCH};

/// Datagrams the kernel dropped on the UDP socket bound to `port` (a full receive buffer), from
/// /proc/net/udp.
fn kernel_drops(port: u16) -> Option<u64> {
    let text = std::fs::read_to_string("/proc/net/udp").ok()?;
    let want = format!(":{port:04X}");
    text.lines().skip(1).find_map(|l| {
        let f: Vec<&str> = l.split_whitespace().collect();
        (f.len() > 12 && f[1].ends_with(&want))
            .then(|| f.last().and_then(|d| d.parse().ok()))
            .flatten()
    })
}

/// Faults, one per simulated hour in this order.
#[derive(Debug, Clone, Copy, PartialEq)]
enum Fault {
    BadDatagrams,
    InputPause,
    TargetDown,
    FaderUnplug,
    Sighup,
}
const FAULTS: [Fault; 5] = [
    Fault::BadDatagrams,
    Fault::InputPause,
    Fault::TargetDown,
    Fault::FaderUnplug,
    Fault::Sighup,
];

fn socat_pair(dir: &std::path::Path) -> Option<(std::process::Child, std::path::PathBuf)> {
    let (a, b) = (dir.join("ttyFader"), dir.join("ttyFeed"));
    let child = Command::new("socat")
        .arg(format!("pty,raw,echo=0,link={}", a.display()))
        .arg(format!("pty,raw,echo=0,link={}", b.display()))
        .stderr(Stdio::null())
        .spawn()
        .ok()?;
    for _ in 0..100 {
        if a.exists() && b.exists() {
            return Some((child, b));
        }
        std::thread::sleep(Duration::from_millis(50));
    }
    None
}

fn main() {
    if common::listing("soak_one_day") {
        return;
    }
    let total = common::env_or::<f64>("EXPRESSD_SOAK_FRAMES", 10_368_000.0) as u64;
    let speed = common::env_or::<f64>("EXPRESSD_SOAK_SPEED", 100.0);
    // Frames between faults: a simulated hour unless EXPRESSD_SOAK_FAULT_EVERY says otherwise.
    let hour = common::env_or::<f64>("EXPRESSD_SOAK_FAULT_EVERY", 432_000.0) as u64;
    let bin = env!("CARGO_BIN_EXE_expressd");
    let a = common::assets(12);
    let (dir, model, corpus) = (&a.dir, &a.model, &a.corpus);
    let take = common::neutral_take(corpus);

    let socat = Command::new("socat").arg("-V").output().is_ok();
    let fader_dev = dir.path().join("ttyFader");
    let mut pty = if socat { socat_pair(dir.path()) } else { None };
    if pty.is_none() {
        println!("note: socat not found; the fader-unplug fault is skipped");
    }
    let (inp, outp) = (free_port(), free_port());
    let has_fader = pty.is_some();
    let write_cfg = |emotion: &str| {
        let cfg = format!(
            "[input]\nbind = \"127.0.0.1:{inp}\"\n[model]\npath = {:?}\n[rig]\npath = {:?}\n[expression]\nemotion = \"{emotion}\"\n[fader]\ndevice = {:?}\n[control]\nlisten = \"\"\n[output]\ntargets = [\"127.0.0.1:{outp}\"]\nrate_hz = 60.0\n[log]\nstatus_interval_s = 10.0\n[state]\nkeep = false\n",
            model.to_str().unwrap(),
            corpus.join("rig.json").to_str().unwrap(),
            if has_fader { fader_dev.to_str().unwrap() } else { "" },
        );
        std::fs::write(dir.path().join("expressd.toml"), cfg).unwrap();
    };
    write_cfg("happy");
    let log = dir.path().join("daemon.log");
    let mut daemon = Command::new(bin)
        .args(["serve", "--config"])
        .arg(dir.path().join("expressd.toml"))
        .stderr(Stdio::from(std::fs::File::create(&log).unwrap()))
        .spawn()
        .unwrap();
    let pid = daemon.id();
    std::thread::sleep(Duration::from_millis(1500));

    // The OSC receiver: counts datagrams; closes its socket while the target is "down".
    let target_down = Arc::new(AtomicBool::new(false));
    let done = Arc::new(AtomicBool::new(false));
    let received = Arc::new(AtomicU64::new(0));
    let receiver = {
        let (down, done, received) = (target_down.clone(), done.clone(), received.clone());
        std::thread::spawn(move || {
            let mut buf = vec![0u8; 65536];
            while !done.load(Ordering::Relaxed) {
                let sock = UdpSocket::bind(("127.0.0.1", outp)).unwrap();
                sock.set_read_timeout(Some(Duration::from_millis(100)))
                    .unwrap();
                while !down.load(Ordering::Relaxed) && !done.load(Ordering::Relaxed) {
                    if sock.recv(&mut buf).is_ok() {
                        received.fetch_add(1, Ordering::Relaxed);
                    }
                }
                drop(sock);
                while down.load(Ordering::Relaxed) && !done.load(Ordering::Relaxed) {
                    std::thread::sleep(Duration::from_millis(20));
                }
            }
        })
    };
    // The fader feed: a slow sweep, one line every 50 ms, while plugged in.
    let feed = pty.as_ref().map(|p| p.1.clone());
    let plugged = Arc::new(AtomicBool::new(true));
    let fader = feed.map(|feed| {
        let (plugged, done) = (plugged.clone(), done.clone());
        std::thread::spawn(move || {
            let mut k = 0u64;
            while !done.load(Ordering::Relaxed) {
                if plugged.load(Ordering::Relaxed) {
                    if let Ok(mut f) = std::fs::OpenOptions::new().write(true).open(&feed) {
                        while plugged.load(Ordering::Relaxed) && !done.load(Ordering::Relaxed) {
                            let v = (k % 200) as f64 / 199.0;
                            if writeln!(f, "{:.3}", 0.5 + 0.5 * v).is_err() {
                                break;
                            }
                            k += 1;
                            std::thread::sleep(Duration::from_millis(50));
                        }
                    }
                }
                std::thread::sleep(Duration::from_millis(50));
            }
        })
    });

    // The sender: MKF1 at `speed` x 120 Hz on absolute deadlines, MKD1 every second.
    let sock = UdpSocket::bind("127.0.0.1:0").unwrap();
    let to = format!("127.0.0.1:{inp}");
    let desc = mkf1::encode_description(1, &take.labels);
    let set = mkf1::marker_set_id(&take.labels);
    let period = 1.0 / (120.0 * speed);
    let wall0 = SystemTime::now()
        .duration_since(UNIX_EPOCH)
        .unwrap()
        .as_micros() as u64;
    let mut buf = Vec::new();
    let mut rng = 0x2545_F491_4F6C_DD1Du64;
    let mut next = move || {
        rng ^= rng << 13;
        rng ^= rng >> 7;
        rng ^= rng << 17;
        rng
    };
    let (mut bad_sent, mut paused_s, mut faults_done) = (0u64, 0.0f64, Vec::new());
    let mut bad_left = 0u64;
    let mut rss: Vec<(f64, u64)> = Vec::new();
    let start = Instant::now();
    let mut last_desc = -1.0;
    let mut last_rss = -10.0;
    let mut shift = 0.0f64; // seconds of pauses, to keep deadlines absolute after a pause
    println!(
        "soak: {total} frames ({:.1} h at 120 Hz) at {speed}x, 102 markers, a fault every {hour} frames",
        total as f64 / 432_000.0
    );
    for k in 0..total {
        let due = k as f64 * period + shift;
        let now = start.elapsed().as_secs_f64();
        if due > now + 0.0005 {
            std::thread::sleep(Duration::from_secs_f64(due - now));
        }
        let t = start.elapsed().as_secs_f64();
        if t - last_desc >= 1.0 {
            let _ = sock.send_to(&desc, &to);
            last_desc = t;
        }
        if t - last_rss >= 5.0 {
            rss.push((t, status_kb(pid, "VmRSS:")));
            last_rss = t;
        }
        if k > 0 && k % hour == hour / 2 {
            let f = FAULTS[((k / hour) as usize) % FAULTS.len()];
            match f {
                // 10,000 malformed datagrams, one beside each good frame that follows.
                Fault::BadDatagrams => bad_left = 10_000,
                Fault::InputPause => {
                    std::thread::sleep(Duration::from_secs(2));
                    paused_s += 2.0;
                    shift += 2.0;
                }
                Fault::TargetDown => {
                    target_down.store(true, Ordering::Relaxed);
                    std::thread::sleep(Duration::from_secs(2));
                    target_down.store(false, Ordering::Relaxed);
                    shift += 2.0;
                }
                Fault::FaderUnplug => {
                    if let Some((child, _)) = pty.as_mut() {
                        plugged.store(false, Ordering::Relaxed);
                        let _ = child.kill();
                        let _ = child.wait();
                        std::thread::sleep(Duration::from_secs(2));
                        pty = socat_pair(dir.path());
                        plugged.store(true, Ordering::Relaxed);
                        shift += 2.0;
                    }
                }
                Fault::Sighup => {
                    write_cfg(if (k / hour) % 2 == 0 { "sad" } else { "happy" });
                    let _ = Command::new("kill")
                        .args(["-HUP", &pid.to_string()])
                        .status();
                }
            }
            faults_done.push((k, f));
            println!(
                "  {:>6.1} s  frame {k:>9}  fault: {f:?}",
                start.elapsed().as_secs_f64()
            );
        }
        if bad_left > 0 {
            let mut d = vec![0u8; (next() % 1500) as usize];
            d.iter_mut().for_each(|b| *b = next() as u8);
            if bad_left % 3 == 0 && d.len() >= 4 {
                d[..4].copy_from_slice(b"MKF1");
            }
            let _ = sock.send_to(&d, &to);
            bad_sent += 1;
            bad_left -= 1;
        }
        let f = (k % take.frames() as u64) as usize;
        let h = FrameHeader {
            stream_id: 1,
            frame_number: k as u32,
            capture_time_us: wall0 + ((k as f64 * period + shift) * 1e6) as u64,
            marker_set_id: set,
            marker_count: take.markers(),
        };
        mkf1::encode_frame(&h, take.frame(f), &mut buf);
        let _ = sock.send_to(&buf, &to);
    }
    let wall = start.elapsed().as_secs_f64();
    std::thread::sleep(Duration::from_millis(500));
    let socket_drops = kernel_drops(inp);
    rss.push((start.elapsed().as_secs_f64(), status_kb(pid, "VmRSS:")));
    let alive = daemon.try_wait().unwrap().is_none();
    let _ = Command::new("kill")
        .args(["-TERM", &pid.to_string()])
        .status();
    let status = daemon.wait().unwrap();
    done.store(true, Ordering::Relaxed);
    receiver.join().unwrap();
    if let Some(f) = fader {
        f.join().unwrap();
    }
    if let Some((mut c, _)) = pty {
        let _ = c.kill();
    }
    let text = std::fs::read_to_string(&log).unwrap();
    let summary = summary_line(&text);
    let num = |key: &str| summary_count(&summary, key).unwrap_or(u64::MAX);
    let (frames_in, dropped, malformed, late) = (
        num("frames in"),
        num("dropped"),
        num("malformed"),
        num("late"),
    );
    println!("soak: {total} frames sent in {wall:.0} s ({:.0} frames/s), {paused_s:.0} s of input pauses", total as f64 / wall);
    println!("  {summary}");
    println!(
        "  OSC datagrams received: {}",
        received.load(Ordering::Relaxed)
    );
    println!(
        "  faults injected: {} ({} malformed datagrams)",
        faults_done.len(),
        bad_sent
    );
    for line in text.lines().filter(|l| {
        l.contains("fader") || l.contains("reload") || l.contains("target") || l.contains("refused")
    }) {
        println!("  daemon said: {line}");
    }
    println!("  RSS over time (s: MB):");
    for chunk in rss.chunks(8) {
        let row: Vec<String> = chunk
            .iter()
            .map(|(t, kb)| format!("{t:>5.0}: {:.1}", *kb as f64 / 1024.0))
            .collect();
        println!("    {}", row.join("  "));
    }
    // Warm-up: the first tenth of the run.
    let warm: Vec<u64> = rss
        .iter()
        .filter(|(t, _)| *t >= 0.1 * wall)
        .map(|r| r.1)
        .collect();
    let (lo, hi) = (
        *warm.iter().min().unwrap_or(&0),
        *warm.iter().max().unwrap_or(&0),
    );
    let spread = if lo > 0 {
        (hi - lo) as f64 / lo as f64
    } else {
        f64::NAN
    };
    println!(
        "  RSS after warm-up: {:.1}..{:.1} MB (spread {:.2}%, target within 5%)",
        lo as f64 / 1024.0,
        hi as f64 / 1024.0,
        spread * 100.0
    );
    println!(
        "  frames in {frames_in} of {total}; drops {dropped} (target 0); late {late}; malformed {malformed} counted of {bad_sent} sent"
    );
    println!(
        "  datagrams the kernel dropped at the daemon's input socket (buffer full): {}",
        socket_drops.map_or("unknown".to_string(), |d| d.to_string())
    );
    println!("  daemon alive at the end: {alive}; exit on SIGTERM: {status}");
    let ok = alive
        && status.success()
        && dropped == 0
        && spread <= 0.05
        && frames_in == total
        && malformed >= bad_sent;
    println!("soak: {}", if ok { "PASS" } else { "FAIL" });
    if !ok {
        std::process::exit(1);
    }
}

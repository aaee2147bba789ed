//! Faults of a real network between `expressd replay` and the real daemon, made by the
//! impairment relay (benches/common/relay.rs): loss alone and in bursts, reordering and
//! duplicates, jitter with a long tail (fixed and automatic delay), clean streams under the
//! automatic delay, a sender that restarts, a capture clock that steps, and a Vicon server
//! that goes silent with its connection open. One line per case, "network: CASE: ...": the
//! output frames missing, ticks held, frames late, the RMS weight error against the clean run,
//! the delay, capture-to-send age; for the jitter cases the late frames and held ticks after
//! the first second too.
//!
//! The loss, reorder and restart cases run with `delay = "fixed"` at 10 ms (the stricter
//! case: nothing but the delay absorbs them); the clean cases go straight from replay to the
//! daemon (the relay's own thread would add wake-up jitter of its own).
//!
//! Run: `cargo bench --bench network` (EXPRESSD_NET_SECS per case, 30 by default;
//! EXPRESSD_NET_ONLY=TEXT runs the clean reference and the cases whose names contain TEXT,
//! e.g. `clean 2` for the clean streams under the automatic delay).

mod common;
#[path = "common/relay.rs"]
mod relay;

use relay::{collect, missing, offline_solve, rms_between, Impair, Out, Proxy, Relay};
use std::io::BufRead;
use std::net::{SocketAddr, UdpSocket};
use std::process::{Child, Command, Stdio};
use std::time::{Duration, Instant};

/// The daemon as a process, its stderr read line by line.
struct Daemon {
    child: Child,
    input: SocketAddr,
    lines: std::sync::mpsc::Receiver<(Instant, String)>,
    log: Vec<(Instant, String)>,
    _dir: tempfile::TempDir,
}

impl Daemon {
    fn start(text: &str) -> Daemon {
        let dir = tempfile::tempdir().unwrap();
        let config = dir.path().join("expressd.toml");
        std::fs::write(&config, text).unwrap();
        let mut child = Command::new(env!("CARGO_BIN_EXE_expressd"))
            .args(["serve", "--config"])
            .arg(&config)
            .env("STATE_DIRECTORY", dir.path().join("state"))
            .stderr(Stdio::piped())
            .spawn()
            .unwrap();
        let err = child.stderr.take().unwrap();
        let (tx, lines) = std::sync::mpsc::channel();
        std::thread::spawn(move || {
            for l in std::io::BufReader::new(err).lines() {
                let Ok(l) = l else { break };
                if tx.send((Instant::now(), l)).is_err() {
                    break;
                }
            }
        });
        let mut d = Daemon {
            child,
            input: "127.0.0.1:0".parse().unwrap(),
            lines,
            log: Vec::new(),
            _dir: dir,
        };
        loop {
            let (at, l) = d.lines.recv_timeout(Duration::from_secs(60)).unwrap();
            d.log.push((at, l.clone()));
            if l.starts_with("expressd: listening") {
                if let Some(a) = l
                    .split_once(" on ")
                    .and_then(|(_, r)| r.split([',', ' ']).next())
                    .and_then(|a| a.parse().ok())
                {
                    d.input = a;
                }
                break;
            }
        }
        d
    }

    fn read(&mut self) {
        while let Ok(l) = self.lines.try_recv() {
            self.log.push(l);
        }
    }

    /// SIGTERM; the log, whole.
    fn stop(mut self) -> Vec<(Instant, String)> {
        let _ = Command::new("kill")
            .args(["-TERM", &self.child.id().to_string()])
            .status();
        let _ = self.child.wait();
        while let Ok(l) = self.lines.recv_timeout(Duration::from_secs(5)) {
            self.log.push(l);
        }
        std::mem::take(&mut self.log)
    }
}

impl Drop for Daemon {
    fn drop(&mut self) {
        let _ = self.child.kill();
        let _ = self.child.wait();
    }
}

struct Kill(Child);
impl Drop for Kill {
    fn drop(&mut self) {
        let _ = self.0.kill();
        let _ = self.0.wait();
    }
}

fn replay(take: &std::path::Path, to: SocketAddr, extra: &[&str]) -> Kill {
    Kill(
        Command::new(env!("CARGO_BIN_EXE_expressd"))
            .arg("replay")
            .arg(take)
            .args(["--to", &to.to_string(), "--loop"])
            .args(extra)
            .stdout(Stdio::null())
            .stderr(Stdio::null())
            .spawn()
            .unwrap(),
    )
}

/// The number after `key` in a status line ("late 3" -> 3).
fn after(line: &str, key: &str) -> Option<f64> {
    let at = line.find(key)? + key.len();
    line[at..]
        .split_whitespace()
        .next()?
        .trim_end_matches([',', ';'])
        .parse()
        .ok()
}

struct Run {
    out: Vec<Out>,
    relay: String,
    stop: String,
    /// (late, held) on the first status line after the first second, and at the end.
    first_s: (f64, f64),
    /// The delay on the status lines of the last third of the run: (median, min, max), ms.
    last_delay: Option<(f64, f64, f64)>,
}

fn config(a: &common::Assets, osc: u16, resample: &str) -> String {
    format!(
        "[input]\nbind = \"127.0.0.1:0\"\n[resample]\n{resample}\n[model]\npath = {:?}\n[rig]\npath = {:?}\n[expression]\nintensity = 0.0\n[control]\nlisten = \"\"\n[output]\ntargets = [\"127.0.0.1:{osc}\"]\n[log]\nstatus_interval_s = 0.5\n",
        a.model.to_str().unwrap(),
        a.rig.to_str().unwrap()
    )
}

/// One case: the daemon, the relay between a looping replay and it, for `secs`.
#[allow(clippy::too_many_arguments)]
fn run(
    a: &common::Assets,
    take: &std::path::Path,
    shapes: &[String],
    imp: Impair,
    resample: &str,
    speed: &str,
    secs: f64,
    restart_at: Option<f64>,
) -> Run {
    let osc = UdpSocket::bind("127.0.0.1:0").unwrap();
    let mut d = Daemon::start(&config(a, osc.local_addr().unwrap().port(), resample));
    // A clean case goes straight in: the relay's own thread adds wake-up jitter of its own.
    let direct = imp.seed == 0 && imp.clock_steps.is_empty() && imp.loss == 0.0;
    let relay = Relay::start(d.input, imp);
    let to = if direct { d.input } else { relay.addr };
    let started = Instant::now();
    let mut sender = replay(take, to, &["--speed", speed]);
    let sink = {
        let osc = osc.try_clone().unwrap();
        let shapes = shapes.to_vec();
        std::thread::spawn(move || {
            collect(
                &osc,
                Instant::now() + Duration::from_secs_f64(secs),
                &shapes,
            )
        })
    };
    if let Some(at) = restart_at {
        std::thread::sleep(Duration::from_secs_f64(at));
        drop(sender);
        sender = replay(take, to, &["--speed", speed]);
    }
    let out = sink.join().unwrap();
    drop(sender);
    let rep = relay.finish();
    d.read();
    let log = d.stop();
    let status: Vec<&(Instant, String)> = log
        .iter()
        .filter(|(_, l)| l.starts_with("expressd: in "))
        .collect();
    let first = status
        .iter()
        .find(|(at, _)| *at > started + Duration::from_secs(1))
        .map_or((f64::NAN, f64::NAN), |(_, l)| {
            (
                after(l, " late ").unwrap_or(f64::NAN),
                after(l, " held ").unwrap_or(f64::NAN),
            )
        });
    let late_part = started + Duration::from_secs_f64(secs * 2.0 / 3.0);
    let mut delays: Vec<f64> = status
        .iter()
        .filter(|(at, _)| *at >= late_part)
        .filter_map(|(_, l)| after(l, "| delay "))
        .collect();
    delays.sort_by(f64::total_cmp);
    let last_delay = (!delays.is_empty()).then(|| {
        (
            delays[delays.len() / 2],
            delays[0],
            delays[delays.len() - 1],
        )
    });
    let stop = log
        .iter()
        .rfind(|(_, l)| l.contains("stopped:"))
        .map_or("(no summary)".to_string(), |(_, l)| l.clone());
    Run {
        out,
        relay: rep.to_string(),
        stop,
        first_s: first,
        last_delay,
    }
}

fn count(stop: &str, key: &str) -> u64 {
    common::summary_count(stop, key).unwrap_or(u64::MAX)
}

fn main() {
    if common::listing("network_faults") {
        return;
    }
    let secs: f64 = common::env_or("EXPRESSD_NET_SECS", 30.0);
    let a = common::assets(12);
    let take = common::neutral_takes(&a.corpus).remove(2);
    let take_path = a.dir.path().join("take.c3d");
    expressd::formats::write_c3d_file(&take_path, &take).unwrap();
    let rig = expressd::rig::Rig::load(&a.rig).unwrap();
    let shapes = rig.shapes.clone();
    let solve = offline_solve(&a.rig, &take);
    let only = std::env::var("EXPRESSD_NET_ONLY").unwrap_or_default();
    let wanted = |name: &str| name.contains(only.as_str());
    let fixed = "delay = \"fixed\"";
    let auto = "delay = \"auto\"";
    let case = |name: &str, imp: Impair, resample: &str, speed: &str| {
        let r = run(&a, &take_path, &shapes, imp, resample, speed, secs, None);
        eprintln!("  {}", r.relay);
        (name.to_string(), r)
    };
    let (_, clean) = case("clean", Impair::default(), fixed, "1");
    // RMS against the clean run from `from` s on (an automatic delay moves the instants shown
    // while it settles, and a restarted take starts again: neither is aligned with one lag).
    let line = |name: &str, r: &Run, extra: String, from: Option<f64>| {
        let rms = match from {
            Some(s) => {
                let k = ((s * 60.0) as usize).min(r.out.len().saturating_sub(60));
                format!(
                    "{:.4}{}",
                    rms_between(&clean.out[60..], &r.out[k..], &solve, take.rate_hz),
                    if s > 1.0 {
                        format!(" (from {s:.0} s on)")
                    } else {
                        String::new()
                    }
                )
            }
            None => "n/a (the take starts again)".to_string(),
        };
        let age = r
            .stop
            .split("capture to send ")
            .nth(1)
            .map_or("-".to_string(), |s| {
                s.split(';').next().unwrap_or("-").to_string()
            });
        println!(
            "network: {name}: {} output frames, {} missing, {} ticks held, {} late, {} reordered, {} duplicates, RMS weight error against the clean run {rms}; capture to send {age}{extra}",
            r.out.len(),
            missing(&r.out, 60.0),
            count(&r.stop, "held"),
            count(&r.stop, "late"),
            count(&r.stop, "reordered"),
            count(&r.stop, "duplicates"),
        );
    };
    line("clean, delay fixed 10 ms", &clean, String::new(), Some(1.0));
    for (name, imp) in [
        (
            "loss 1% alone",
            Impair {
                seed: 11,
                loss: 0.01,
                ..Default::default()
            },
        ),
        (
            "loss 5% alone",
            Impair {
                seed: 12,
                loss: 0.05,
                ..Default::default()
            },
        ),
        (
            "loss 10% alone",
            Impair {
                seed: 13,
                loss: 0.10,
                ..Default::default()
            },
        ),
        (
            "loss 5% in bursts of up to 5",
            Impair {
                seed: 14,
                burst: Some((0.02, 0.35)),
                max_burst: 5,
                ..Default::default()
            },
        ),
        (
            "reorder 5% and duplicates 5%",
            Impair {
                seed: 15,
                reorder: 0.05,
                duplicate: 0.05,
                ..Default::default()
            },
        ),
    ] {
        if !wanted(name) {
            continue;
        }
        let (n, r) = case(name, imp, fixed, "1");
        let rep = r.relay.clone();
        line(
            &n,
            &r,
            format!(" ({})", rep.trim_start_matches("relay: ")),
            Some(1.0),
        );
    }
    let jitter = || Impair {
        seed: 16,
        delay_ms: 3.0,
        jitter_ms: 2.0,
        late: Some((0.01, 20.0)),
        ..Default::default()
    };
    for (name, resample) in [
        ("jitter 2 ms and 1% 20 ms late, delay fixed 10 ms", fixed),
        ("jitter 2 ms and 1% 20 ms late, delay auto", auto),
    ] {
        if !wanted(name) {
            continue;
        }
        let (n, r) = case(name, jitter(), resample, "1");
        let (late, held) = (count(&r.stop, "late") as f64, count(&r.stop, "held") as f64);
        let extra = format!(
            "; after the first second {} late and {} ticks held; delay over the last third of the run, median {} ms",
            late - r.first_s.0,
            held - r.first_s.1,
            r.last_delay.map_or("-".into(), |d| format!("{:.2} (from {:.2} to {:.2})", d.0, d.1, d.2))
        );
        line(
            &n,
            &r,
            extra,
            Some(if resample == auto { secs * 0.7 } else { 1.0 }),
        );
    }
    for (name, speed) in [
        ("clean 120 Hz, delay auto", "1"),
        ("clean 240 Hz, delay auto", "2"),
    ] {
        if !wanted(name) {
            continue;
        }
        let (n, r) = case(name, Impair::default(), auto, speed);
        let d = r.last_delay.map_or("-".into(), |d| {
            format!("{:.2} (from {:.2} to {:.2})", d.0, d.1, d.2)
        });
        if speed == "1" {
            line(
                &n,
                &r,
                format!("; delay over the last third of the run, median {d} ms"),
                Some(secs * 0.7),
            );
        } else {
            println!(
                "network: {n}: delay over the last third of the run, median {d} ms, {} ticks held, {} late; capture to send {}",
                count(&r.stop, "held"),
                count(&r.stop, "late"),
                r.stop
                    .split("capture to send ")
                    .nth(1)
                    .unwrap_or("-")
                    .split(';')
                    .next()
                    .unwrap_or("-")
            );
        }
    }
    if !only.is_empty() {
        return;
    }
    // The sender restarts half way; the capture clock steps back 10 s at a quarter and
    // forward again at three quarters.
    let r = run(
        &a,
        &take_path,
        &shapes,
        Impair {
            clock_steps: vec![(secs / 4.0, -10_000_000), (secs * 0.75, 10_000_000)],
            ..Default::default()
        },
        fixed,
        "1",
        secs,
        Some(secs / 2.0),
    );
    line(
        "sender restarts, capture clock steps -10 s and +10 s",
        &r,
        format!(
            "; {} restarts, {} clock steps",
            count(&r.stop, "restarts"),
            count(&r.stop, "clock steps")
        ),
        None,
    );
    // A Vicon server that goes silent with its connection open.
    let server = {
        let mut c = Command::new(env!("CARGO_BIN_EXE_expressd"))
            .arg("replay")
            .arg(&take_path)
            .args(["--format", "vicon", "--to", "127.0.0.1:0", "--loop"])
            .stdout(Stdio::null())
            .stderr(Stdio::piped())
            .spawn()
            .unwrap();
        let mut l = String::new();
        std::io::BufReader::new(c.stderr.take().unwrap())
            .read_line(&mut l)
            .unwrap();
        let at = l
            .split(" on ")
            .last()
            .and_then(|r| r.split_whitespace().next())
            .unwrap()
            .to_string();
        (Kill(c), at)
    };
    let proxy = Proxy::start(server.1.clone());
    let osc = UdpSocket::bind("127.0.0.1:0").unwrap();
    let text = config(&a, osc.local_addr().unwrap().port(), fixed).replace(
        "[input]\nbind = \"127.0.0.1:0\"\n",
        &format!(
            "[input]\nbind = \"127.0.0.1:0\"\nformat = \"vicon\"\nserver = \"{}\"\n",
            proxy.addr
        ),
    );
    let d = Daemon::start(&text);
    let mut took = Vec::new();
    let _ = proxy.accepted.recv_timeout(Duration::from_secs(10));
    for k in 1..=5u64 {
        std::thread::sleep(Duration::from_secs(2));
        let silent = Instant::now();
        proxy.mute.store(k, std::sync::atomic::Ordering::SeqCst);
        if let Ok(at) = proxy.accepted.recv_timeout(Duration::from_secs(10)) {
            took.push((at - silent).as_secs_f64() * 1e3);
        }
    }
    let stop = d
        .stop()
        .into_iter()
        .rfind(|(_, l)| l.contains("stopped:"))
        .map(|(_, l)| l)
        .unwrap_or_default();
    println!(
        "network: Vicon server silent with its connection open, 5 times: reconnected after {} ms; {} reconnects counted",
        took.iter().map(|t| format!("{t:.0}")).collect::<Vec<_>>().join(", "),
        count(&stop, "reconnects")
    );
    drop(server);
}

//! What the harness benches share: a performer corpus with its model, the performer's neutral
//! speech as one take, free ports, and a process's memory.
#![allow(dead_code)]

use expressd::formats::Take;
use std::net::UdpSocket;
use std::path::{Path, PathBuf};

/// A performer corpus of `utterances` per emotion (seed 1) in a temporary folder, analysed.
pub struct Assets {
    /// The folder (removed on drop).
    pub dir: tempfile::TempDir,
    /// The corpus.
    pub corpus: PathBuf,
    /// Its model file.
    pub model: PathBuf,
    /// Its rig file.
    pub rig: PathBuf,
}

/// Writes and analyses the corpus.
pub fn assets(utterances: usize) -> Assets {
    let dir = tempfile::tempdir().unwrap();
    let corpus = dir.path().join("corpus");
    expressd::performer::write_corpus_with(&corpus, utterances, 1, false, false).unwrap();
    let model = dir.path().join("model.json");
    expressd::analysis::analyze(&corpus, &Default::default())
        .unwrap()
        .model
        .save(&model)
        .unwrap();
    let rig = corpus.join("rig.json");
    Assets {
        dir,
        corpus,
        model,
        rig,
    }
}

/// The corpus' neutral takes, in name order.
pub fn neutral_takes(corpus: &Path) -> Vec<Take> {
    let mut names: Vec<PathBuf> = std::fs::read_dir(corpus.join("neutral"))
        .unwrap()
        .map(|e| e.unwrap().path())
        .filter(|p| p.extension().is_some_and(|x| x == "c3d"))
        .collect();
    names.sort();
    names
        .iter()
        .map(|p| expressd::formats::read_c3d_file(p).unwrap().take)
        .collect()
}

/// The corpus' neutral takes one after another, as one take.
pub fn neutral_take(corpus: &Path) -> Take {
    let mut parts = neutral_takes(corpus).into_iter();
    let mut all = parts.next().unwrap();
    for p in parts {
        all.data.extend_from_slice(&p.data);
    }
    all
}

/// A UDP port free on loopback just now.
pub fn free_port() -> u16 {
    UdpSocket::bind("127.0.0.1:0")
        .unwrap()
        .local_addr()
        .unwrap()
        .port()
}

/// A `/proc/PID/status` figure in kB (`VmRSS:`, `VmHWM:`), 0 when unreadable.
pub fn status_kb(pid: u32, key: &str) -> u64 {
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

/// CPU time (user + system, seconds) each thread of process `pid` has used, by thread name.
pub fn thread_cpu_s(pid: u32) -> Vec<(String, f64)> {
    let mut out = Vec::new();
    let Ok(dir) = std::fs::read_dir(format!("/proc/{pid}/task")) else {
        return out;
    };
    for e in dir.flatten() {
        let stat = std::fs::read_to_string(e.path().join("stat")).unwrap_or_default();
        if let Some(v) = stat_cpu(&stat) {
            out.push(v);
        }
    }
    out.sort_by(|x, y| x.0.cmp(&y.0));
    out
}

/// The CPU time (user and system) a whole process has used, seconds, from /proc/PID/stat.
pub fn process_cpu_s(pid: u32) -> f64 {
    let stat = std::fs::read_to_string(format!("/proc/{pid}/stat")).unwrap_or_default();
    stat_cpu(&stat).map_or(0.0, |v| v.1)
}

/// The name and the CPU time (utime + stime, seconds) in a /proc stat file.
fn stat_cpu(stat: &str) -> Option<(String, f64)> {
    // SAFETY: sysconf has no memory arguments.
    let hz = unsafe { libc::sysconf(libc::_SC_CLK_TCK) }.max(1) as f64;
    // The name is in parentheses and may hold spaces; the fields after it are plain.
    let (a, b) = (stat.find('(')?, stat.rfind(')')?);
    let f: Vec<&str> = stat[b + 1..].split_whitespace().collect();
    // utime and stime are fields 14 and 15 of stat, 12 and 13 after the name.
    let t = |i: usize| f.get(i).and_then(|v| v.parse::<f64>().ok()).unwrap_or(0.0);
    Some((stat[a + 1..b].to_string(), (t(11) + t(12)) / hz))
}

/// The daemon's closing summary line ("stopped: ...") from its log, or "(no summary)".
pub fn summary_line(log: &str) -> String {
    log.lines()
        .rfind(|l| l.contains("stopped:"))
        .unwrap_or("(no summary)")
        .to_string()
}

/// A count from the summary: the number before `key` ("frames in", "dropped", ...).
pub fn summary_count(summary: &str, key: &str) -> Option<u64> {
    summary
        .split([',', ';', ':'])
        .find(|p| p.trim().ends_with(key))
        .and_then(|p| p.split_whitespace().next())
        .and_then(|v| v.parse().ok())
}

/// For the harness benches (no criterion): when cargo asks for the list of benchmarks
/// (`--list`), prints this one's name and returns true, and the bench then does nothing else.
pub fn listing(name: &str) -> bool {
    let asked = std::env::args().any(|a| a == "--list");
    if asked {
        println!("{name}: bench");
    }
    asked
}

/// An environment variable parsed, or `default` when unset or unreadable.
pub fn env_or<T: std::str::FromStr>(name: &str, default: T) -> T {
    std::env::var(name)
        .ok()
        .and_then(|v| v.parse().ok())
        .unwrap_or(default)
}

/// Arithmetic with a fixed amount of work and no memory to speak of: a chain of dependent
/// multiply-adds over a 4 KB array (always in cache).
fn fixed_work(rounds: u64, buf: &mut [f64; 512]) -> f64 {
    let mut x = 1.0f64;
    for i in 0..rounds {
        x = x * 1.000_000_1 + 1e-9;
        buf[(i as usize * 7) & 511] += x;
    }
    x
}

/// The machine's noise floor for the per-tick figures: the thread CPU time of a fixed
/// amount of arithmetic that takes `target_us` on a warm, quiet processor (its fastest of
/// 200 runs back to back), run `seconds` long paced at 120 Hz, waiting between runs as the
/// synthesis thread does: sleeping, or spinning when `spin`. Returns (work in µs at its
/// fastest, p50, p99, in µs) and how late the waits ended after their deadlines, p99, µs (the
/// machine's wake-up latency, the floor under any latency figure). The work never changes, so
/// everything above its fastest time is the machine: caches and processors the wait gave to
/// others, interrupts, the host.
pub fn noise_floor(target_us: f64, seconds: f64, spin: bool) -> ((f64, f64, f64), f64) {
    let f = paced_floor(target_us, spin, |k| k as f64 >= seconds * 120.0);
    ((f.work_us, f.cpu_p50, f.cpu_p99), f.woke_p99)
}

/// What [`paced_floor`] measured.
pub struct Floor {
    pub work_us: f64,
    pub cpu_p50: f64,
    pub cpu_p99: f64,
    /// How late the waits ended, p99, µs.
    pub woke_p99: f64,
    /// Waits that ended over 2 ms after their deadline (a frame the daemon sends that late is
    /// counted "sent over 2 ms late"), and the waits.
    pub woke_over_2ms: usize,
    pub waits: usize,
}

/// The noise floor's loop, until `done(waits so far)`: for [`noise_floor`], and beside a live
/// run (a sleeper paced as the synthesis thread is, on the same machine at the same time).
pub fn paced_floor(target_us: f64, spin: bool, done: impl Fn(usize) -> bool) -> Floor {
    use expressd::live::pipeline::thread_cpu_ns;
    use std::time::{Duration, Instant};
    let mut buf = [0.0f64; 512];
    let mut sink = 0.0;
    let fastest = |rounds: u64, buf: &mut [f64; 512], sink: &mut f64| {
        (0..200)
            .map(|_| {
                let c0 = thread_cpu_ns();
                *sink += fixed_work(std::hint::black_box(rounds), buf);
                thread_cpu_ns() - c0
            })
            .min()
            .unwrap_or(1)
            .max(1)
    };
    let probe = 10_000;
    let ns = fastest(probe, &mut buf, &mut sink);
    let rounds = ((probe as f64) * target_us * 1e3 / ns as f64).max(1.0) as u64;
    let work_us = fastest(rounds, &mut buf, &mut sink) as f64 / 1e3;
    let mut v = Vec::with_capacity(1 << 16);
    let mut woke = Vec::with_capacity(1 << 16);
    let start = Instant::now();
    let mut k = 0;
    while k == 0 || !done(k) {
        let deadline = start + Duration::from_secs_f64((k + 1) as f64 / 120.0);
        if spin {
            while Instant::now() < deadline {
                std::hint::spin_loop();
            }
        } else {
            expressd::live::realtime::sleep_until(deadline);
        }
        woke.push(
            Instant::now()
                .saturating_duration_since(deadline)
                .as_nanos() as u64,
        );
        let c0 = thread_cpu_ns();
        sink += fixed_work(std::hint::black_box(rounds), &mut buf);
        v.push(thread_cpu_ns() - c0);
        k += 1;
    }
    std::hint::black_box(sink);
    v.sort_unstable();
    woke.sort_unstable();
    let at = |v: &[u64], q: f64| v[((v.len() - 1) as f64 * q).round() as usize] as f64 / 1e3;
    Floor {
        work_us,
        cpu_p50: at(&v, 0.5),
        cpu_p99: at(&v, 0.99),
        woke_p99: at(&woke, 0.99),
        woke_over_2ms: woke.iter().filter(|&&w| w > 2_000_000).count(),
        waits: woke.len(),
    }
}

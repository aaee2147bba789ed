//! `expressd record`: a clean stop leaves the whole take; `kill -9` leaves a valid take
//! missing at most the last second, every frame in it bit-identical to what was sent. Both
//! read back by expressd and by py-c3d.

mod common;

use expressd::formats::Take;
use std::process::{Command, Stdio};
use std::time::{Duration, Instant};

fn long_take(frames: usize) -> Take {
    let dir = tempfile::tempdir().unwrap();
    expressd::performer::write_corpus_with(dir.path(), 4, 6, false, false).unwrap();
    let parts: Vec<Take> = (1..=4)
        .map(|i| {
            expressd::formats::read_c3d_file(&dir.path().join(format!("neutral/utt{i:03}.c3d")))
                .unwrap()
                .take
        })
        .collect();
    let mut t = parts[0].clone();
    t.data.clear();
    while t.frames() < frames {
        for p in &parts {
            t.data.extend_from_slice(&p.data);
        }
    }
    t.data.truncate(frames * t.markers() * 3);
    t
}

fn same(a: &[f32], b: &[f32]) -> bool {
    a.iter()
        .zip(b)
        .all(|(x, y)| x.to_bits() == y.to_bits() || (x.is_nan() && y.is_nan()))
}

fn py_check(path: &std::path::Path, take: &Take, frames: usize) {
    if !common::python_has("c3d, ezc3d") {
        return;
    }
    let dir = path.parent().unwrap();
    let values = dir.join("want.f32");
    let bytes: Vec<u8> = take.data[..frames * take.markers() * 3]
        .iter()
        .flat_map(|v| v.to_le_bytes())
        .collect();
    std::fs::write(&values, bytes).unwrap();
    let meta = dir.join("want.json");
    std::fs::write(&meta, serde_json::json!({"labels": take.labels, "rate_hz": 120.0, "first_frame": 1, "frames": frames}).to_string()).unwrap();
    let out = Command::new("python3")
        .arg(concat!(
            env!("CARGO_MANIFEST_DIR"),
            "/tools/c3d_readback.py"
        ))
        .arg(path)
        .arg(&values)
        .arg(&meta)
        .output()
        .unwrap();
    eprintln!(
        "{}{}",
        String::from_utf8_lossy(&out.stdout),
        String::from_utf8_lossy(&out.stderr)
    );
    assert!(out.status.success());
}

/// `expressd record` on a port of its own choosing, once it says it is recording (its first
/// line: "expressd: recording 127.0.0.1:PORT to ..."); its port. The rest of what it says is
/// read until it exits.
fn start_recorder(out: &std::path::Path, extra: &[&str]) -> (std::process::Child, u16) {
    use std::io::BufRead;
    let mut rec = Command::new(env!("CARGO_BIN_EXE_expressd"))
        .args(["record", "--listen", "127.0.0.1:0", "-o"])
        .arg(out)
        .args(extra)
        .stdout(Stdio::null())
        .stderr(Stdio::piped())
        .spawn()
        .unwrap();
    let mut err = std::io::BufReader::new(rec.stderr.take().unwrap());
    let mut first = String::new();
    err.read_line(&mut first).unwrap();
    let port = first
        .strip_prefix("expressd: recording 127.0.0.1:")
        .and_then(|r| r.split(' ').next())
        .and_then(|p| p.parse().ok())
        .unwrap_or_else(|| panic!("not the recorder's first line: {first:?}"));
    std::thread::spawn(move || std::io::copy(&mut err, &mut std::io::sink()));
    (rec, port)
}

fn replay(path: &std::path::Path, port: u16, speed: &str) -> std::process::Child {
    Command::new(env!("CARGO_BIN_EXE_expressd"))
        .arg("replay")
        .arg(path)
        .args(["--to", &format!("127.0.0.1:{port}"), "--speed", speed])
        .stdout(Stdio::null())
        .spawn()
        .unwrap()
}

#[test]
fn a_clean_stop_keeps_a_long_take_whole_and_kill_9_keeps_all_but_the_last_second() {
    let take = long_take(70_000);
    let dir = tempfile::tempdir().unwrap();
    let src = dir.path().join("src.c3d");
    expressd::formats::write_c3d_file(&src, &take).unwrap();

    // Clean stop, past 65,535 frames.
    let out = dir.path().join("clean.c3d");
    let (mut rec, port) = start_recorder(&out, &[]);
    assert!(replay(&src, port, "40").wait().unwrap().success());
    std::thread::sleep(Duration::from_millis(300));
    Command::new("kill")
        .args(["-TERM", &rec.id().to_string()])
        .status()
        .unwrap();
    assert!(rec.wait().unwrap().success());
    let got = expressd::formats::read_c3d_file(&out).unwrap();
    let gaps = (0..got.take.frames())
        .filter(|&f| got.take.frame(f).iter().all(|v| v.is_nan()))
        .count();
    eprintln!(
        "clean stop: {} frames recorded of {} sent ({gaps} gap frames)",
        got.take.frames(),
        take.frames()
    );
    assert_eq!(got.take.frames(), take.frames());
    assert_eq!(got.take.labels, take.labels);
    assert_eq!(gaps, 0, "frames were lost on loopback");
    assert!(same(&got.take.data, &take.data));
    py_check(&out, &take, take.frames());

    // kill -9 mid-take.
    let out = dir.path().join("killed.c3d");
    let (mut rec, port) = start_recorder(&out, &[]);
    let mut player = replay(&src, port, "10");
    let t0 = Instant::now();
    std::thread::sleep(Duration::from_millis(2500));
    let sent_by_now = (t0.elapsed().as_secs_f64() * 1200.0) as usize;
    Command::new("kill")
        .args(["-KILL", &rec.id().to_string()])
        .status()
        .unwrap();
    let _ = rec.wait();
    let _ = player.kill();
    let _ = player.wait();
    let got = expressd::formats::read_c3d_file(&out).unwrap();
    let n = got.take.frames();
    eprintln!("kill -9 after about {sent_by_now} frames: {n} frames in the file");
    // At most the last second (plus the time it takes to die) is missing.
    assert!(
        n > 0 && n + 1300 >= sent_by_now && n <= sent_by_now + 200,
        "{n} frames for about {sent_by_now} sent"
    );
    assert!(
        same(&got.take.data, &take.data[..n * take.markers() * 3]),
        "recorded frames differ from what was sent"
    );
    py_check(&out, &take, n);
}

#[test]
fn natnet_input_records_too() {
    let take = long_take(600);
    let dir = tempfile::tempdir().unwrap();
    let src = dir.path().join("src.c3d");
    expressd::formats::write_c3d_file(&src, &take).unwrap();
    let out = dir.path().join("natnet.c3d");
    let (mut rec, port) = start_recorder(&out, &["--format", "natnet"]);
    let ok = Command::new(env!("CARGO_BIN_EXE_expressd"))
        .arg("replay")
        .arg(&src)
        .args([
            "--to",
            &format!("127.0.0.1:{port}"),
            "--speed",
            "4",
            "--format",
            "natnet",
        ])
        .stdout(Stdio::null())
        .status()
        .unwrap();
    assert!(ok.success());
    std::thread::sleep(Duration::from_millis(300));
    Command::new("kill")
        .args(["-TERM", &rec.id().to_string()])
        .status()
        .unwrap();
    assert!(rec.wait().unwrap().success());
    let got = expressd::formats::read_c3d_file(&out).unwrap().take;
    assert_eq!(got.frames(), take.frames());
    assert_eq!(got.labels[0], "M1_1");
    // Sent in metres as f32: back in mm to within the rounding of that.
    for (a, b) in got.data.iter().zip(&take.data) {
        assert!(
            a.is_nan() == b.is_nan() && (a.is_nan() || (a - b).abs() < 1e-3),
            "{a} vs {b}"
        );
    }
}

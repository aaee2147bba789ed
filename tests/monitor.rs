//! The monitor's HTTP side (SPEC section 13) through the real binary: `/metrics` read by
//! PyPI's `prometheus_client` text parser, its frame counter equal to the stop line's;
//! `/api/status` valid against `tools/status.schema.json` (PyPI `jsonschema`); `/api/control`
//! acting as OSC control does; a monitor other machines reach refused without a token, and
//! with one, a request without it answered 401 and changing nothing.

mod common;

use common::{Served, StageAssets};
use std::io::{Read, Write};
use std::time::{Duration, Instant};

/// One HTTP/1.1 request; (status, body).
fn http(
    to: std::net::SocketAddr,
    method: &str,
    path: &str,
    headers: &str,
    body: &str,
) -> (u16, String) {
    let mut s = std::net::TcpStream::connect(to).unwrap();
    s.set_read_timeout(Some(Duration::from_secs(5))).unwrap();
    write!(
        s,
        "{method} {path} HTTP/1.1\r\nHost: {to}\r\nConnection: close\r\nContent-Length: {}\r\nContent-Type: application/json\r\n{headers}\r\n{body}",
        body.len()
    )
    .unwrap();
    let mut out = String::new();
    s.read_to_string(&mut out).unwrap();
    let status = out.split(' ').nth(1).unwrap().parse().unwrap();
    let body = out
        .split_once("\r\n\r\n")
        .map(|(_, b)| b.to_string())
        .unwrap_or_default();
    (status, body)
}

/// The monitor's address from its line ("monitor on http://ADDR/").
fn monitor_addr(d: &mut Served) -> std::net::SocketAddr {
    let l = d
        .wait_line(|l| l.contains("monitor on http://"), Duration::from_secs(5))
        .unwrap_or_else(|| panic!("no monitor line: {}", d.log.join("\n")));
    l.split("http://")
        .nth(1)
        .unwrap()
        .split('/')
        .next()
        .unwrap()
        .parse()
        .unwrap()
}

fn config(a: &StageAssets, monitor: &str) -> String {
    format!(
        "[input]\nbind = \"127.0.0.1:0\"\n[model]\npath = {:?}\n[rig]\npath = {:?}\n[control]\nlisten = \"\"\n[output]\ntargets = [\"127.0.0.1:9\"]\n[log]\nstatus_interval_s = 0.3\n[monitor]\n{monitor}\n",
        a.model.to_str().unwrap(),
        a.rig.to_str().unwrap(),
    )
}

#[test]
fn metrics_parse_with_prometheus_and_status_fits_its_schema() {
    let a = StageAssets::get();
    let mut d = Served::start_text(&config(a, "listen = \"127.0.0.1:0\""), &[]);
    let at = monitor_addr(&mut d);
    // A whole take, then quiet: the counters hold still.
    let out = std::process::Command::new(common::bin())
        .arg("replay")
        .arg(&a.take)
        .args(["--to", &d.input.to_string(), "--speed", "4"])
        .output()
        .unwrap();
    assert!(out.status.success());
    let t0 = Instant::now();
    let frames = |body: &str| -> Option<u64> {
        body.lines()
            .find(|l| l.starts_with("expressd_frames_in_total{actor=\"default\"}"))
            .and_then(|l| l.rsplit(' ').next())
            .and_then(|v| v.parse().ok())
    };
    let mut last = None;
    let metrics = loop {
        let (code, body) = http(at, "GET", "/metrics", "", "");
        assert_eq!(code, 200, "{body}");
        let n = frames(&body);
        if n.is_some_and(|n| n > 0) && n == last {
            break body;
        }
        last = n;
        assert!(
            t0.elapsed() < Duration::from_secs(10),
            "the frame counter never settles: {body}"
        );
        std::thread::sleep(Duration::from_millis(300));
    };
    let (code, status) = http(at, "GET", "/api/status", "", "");
    assert_eq!(code, 200);
    // Control through the monitor acts as OSC control does.
    let (code, body) = http(at, "POST", "/api/control", "", "{\"intensity\": 0.65}");
    assert_eq!((code, body.as_str()), (200, "{\"reached\":1}"));
    d.drain();
    d.wait_line(
        |l| l.starts_with("expressd: in ") && l.ends_with("0.65"),
        Duration::from_secs(3),
    )
    .unwrap_or_else(|| panic!("{}", d.log.join("\n")));
    let (code, body) = http(
        at,
        "POST",
        "/api/control",
        "",
        "{\"expression\": \"joyful\"}",
    );
    assert_eq!(code, 400, "{body}");
    let log = d.stop();
    let stopped = common::stopped_count(&log, "frames in");
    assert_eq!(
        frames(&metrics),
        Some(stopped),
        "the counter and the stop line differ"
    );

    if !common::python_has("prometheus_client, jsonschema") {
        return;
    }
    let dir = tempfile::tempdir().unwrap();
    std::fs::write(dir.path().join("metrics.txt"), &metrics).unwrap();
    std::fs::write(dir.path().join("status.json"), &status).unwrap();
    let script = r#"
import json, sys
from prometheus_client.parser import text_string_to_metric_families
import jsonschema
fams = {f.name: f for f in text_string_to_metric_families(open(sys.argv[1]).read())}
frames = [s.value for s in fams["expressd_frames_in"].samples if s.labels.get("actor") == "default"]
assert fams["expressd_frames_in"].type == "counter", fams["expressd_frames_in"].type
assert fams["expressd_latency_seconds"].type == "histogram"
buckets = [s for s in fams["expressd_latency_seconds"].samples if s.name.endswith("_bucket")]
assert buckets[-1].labels["le"] == "+Inf" and len(buckets) > 10
assert [s.value for s in fams["expressd_up"].samples] == [1.0]
schema = json.load(open(sys.argv[3]))
status = json.load(open(sys.argv[2]))
jsonschema.validate(status, schema)
print(int(frames[0]), status["actors"][0]["frames_in"])
"#;
    let out = std::process::Command::new("python3")
        .args(["-c", script])
        .arg(dir.path().join("metrics.txt"))
        .arg(dir.path().join("status.json"))
        .arg(concat!(
            env!("CARGO_MANIFEST_DIR"),
            "/tools/status.schema.json"
        ))
        .output()
        .unwrap();
    assert!(
        out.status.success(),
        "{}",
        String::from_utf8_lossy(&out.stderr)
    );
    let got = String::from_utf8_lossy(&out.stdout);
    assert_eq!(
        got.trim(),
        format!("{stopped} {stopped}"),
        "prometheus_client and the status read other counts"
    );
}

#[test]
fn a_monitor_other_machines_reach_needs_a_token() {
    let a = StageAssets::get();
    // Without a token: refused at --check and at start.
    let dir = tempfile::tempdir().unwrap();
    let cfg = dir.path().join("expressd.toml");
    std::fs::write(&cfg, config(a, "listen = \"0.0.0.0:0\"")).unwrap();
    for check in [true, false] {
        let mut c = std::process::Command::new(common::bin());
        c.args(["serve", "--config"]).arg(&cfg);
        if check {
            c.arg("--check");
        }
        let out = common::output_within(&mut c, 30.0);
        let err = String::from_utf8_lossy(&out.stderr);
        assert_eq!(out.status.code(), Some(2), "{err}");
        assert!(err.contains("monitor.token"), "{err}");
    }
    // With one: a request without it (or with another) gets 401 and changes nothing.
    let mut d = Served::start_text(
        &config(a, "listen = \"0.0.0.0:0\"\ntoken = \"s3cret\""),
        &[],
    );
    let port = monitor_addr(&mut d).port();
    let at: std::net::SocketAddr = format!("127.0.0.1:{port}").parse().unwrap();
    for headers in ["", "Authorization: Bearer wrong\r\n"] {
        let (code, _) = http(at, "POST", "/api/control", headers, "{\"intensity\": 0.9}");
        assert_eq!(code, 401);
        let (code, _) = http(at, "GET", "/metrics", headers, "");
        assert_eq!(code, 401);
    }
    d.drain();
    let l = d
        .wait_line(|l| l.starts_with("expressd: in "), Duration::from_secs(3))
        .unwrap();
    assert!(
        !l.ends_with("0.90") && l.contains("monitor-refused 4"),
        "{l}"
    );
    let (code, _) = http(
        at,
        "POST",
        "/api/control",
        "Authorization: Bearer s3cret\r\n",
        "{\"intensity\": 0.9}",
    );
    assert_eq!(code, 200);
    d.drain();
    d.wait_line(
        |l| l.starts_with("expressd: in ") && l.ends_with("0.90"),
        Duration::from_secs(3),
    )
    .unwrap_or_else(|| panic!("{}", d.log.join("\n")));
    d.stop();
}

#[test]
fn a_monitor_address_in_use_is_said_and_the_daemon_runs_without_it() {
    let a = StageAssets::get();
    let mut first = Served::start_text(&config(a, "listen = \"127.0.0.1:0\""), &[]);
    let taken = monitor_addr(&mut first);
    let mut second = Served::start_text(&config(a, &format!("listen = \"{taken}\"")), &[]);
    assert!(
        second
            .log
            .iter()
            .any(|l| l.contains(&format!("monitor {taken}:"))
                && l.ends_with("running without the monitor")),
        "{}",
        second.log.join("\n")
    );
    // It streams on: a status line comes, and the first daemon's monitor still answers.
    second
        .wait_line(|l| l.starts_with("expressd: in "), Duration::from_secs(3))
        .unwrap_or_else(|| panic!("{}", second.log.join("\n")));
    assert_eq!(http(taken, "GET", "/api/status", "", "").0, 200);
    let log = second.stop();
    assert_eq!(
        log.matches("running without the monitor").count(),
        1,
        "{log}"
    );
    first.stop();
}

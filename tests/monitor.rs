//! The monitor's HTTP side (SPEC section 13) through the real binary: `/metrics` read by
//! PyPI's `prometheus_client` text parser, its frame counter equal to the stop line's;
//! `/api/status` valid against `tools/status.schema.json` (PyPI `jsonschema`); `/api/control`
//! acting as OSC control does; a monitor other machines reach refused without a token, and
//! with one, a request without it answered 401 and changing nothing.

mod common;

use common::{http, monitor_addr, Kill, Served, StageAssets};
use std::time::{Duration, Instant};

fn config(a: &StageAssets, monitor: &str) -> String {
    format!(
        "[input]\nbind = \"127.0.0.1:0\"\n[model]\npath = {:?}\n[rig]\npath = {:?}\n[control]\nlisten = \"\"\n[output]\ntargets = [\"127.0.0.1:9\"]\n[log]\nstatus_interval_s = 0.3\n[monitor]\n{monitor}\n",
        a.model.to_str().unwrap(),
        a.rig.to_str().unwrap(),
    )
}

#[test]
fn metrics_parse_with_prometheus_and_status_fits_its_schema() {
    // One at a time: the browser test beside them takes most of the machine.
    let _one = common::serial();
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
    // One at a time: the browser test beside them takes most of the machine.
    let _one = common::serial();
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
    // One at a time: the browser test beside them takes most of the machine.
    let _one = common::serial();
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

#[test]
fn the_page_and_its_stream_carry_what_the_daemon_does() {
    // One at a time: the browser test beside them takes most of the machine.
    let _one = common::serial();
    let a = StageAssets::get();
    let mut d = Served::start_text(&config(a, "listen = \"127.0.0.1:0\""), &[]);
    let at = monitor_addr(&mut d);
    // The page: one self-contained file (nothing fetched from elsewhere).
    let (code, page) = http(at, "GET", "/", "", "");
    assert_eq!(code, 200);
    assert!(page.contains("<title>expressd monitor</title>"));
    for outside in ["src=\"http", "href=\"http", "@import", "url(", "//cdn"] {
        assert!(
            !page.contains(outside),
            "the page refers elsewhere: {outside}"
        );
    }
    let mut ws = common::ws::connect(at, "/ws").expect("/ws upgrades");
    let layout = ws.recv_type("layout").unwrap();
    let rig = common::json(&a.rig);
    let actor = &layout["actors"][0];
    assert_eq!(actor["name"], "default");
    assert_eq!(actor["shapes"], rig["shapes"]);
    assert_eq!(actor["markers"], rig["markers"]);
    let shapes = actor["shapes"].as_array().unwrap().len();
    let markers = actor["markers"].as_array().unwrap().len();
    // A take streams in: frames come at about 30 a second, with the markers and the weights.
    let input = d.input;
    let take = a.take.clone();
    let player = std::thread::spawn(move || {
        std::process::Command::new(common::bin())
            .arg("replay")
            .arg(&take)
            .args(["--to", &input.to_string()])
            .output()
            .unwrap()
    });
    let t0 = Instant::now();
    let live = loop {
        let f = ws.recv_type("frame").unwrap();
        if f["actors"][0]["frames_out"].as_u64() > Some(0)
            && f["actors"][0]["markers"][0].is_array()
        {
            break f;
        }
        assert!(t0.elapsed() < Duration::from_secs(10), "no live frame: {f}");
    };
    let f = &live["actors"][0];
    assert_eq!(f["weights"].as_array().unwrap().len(), shapes);
    assert_eq!(f["markers"].as_array().unwrap().len(), markers);
    assert!(f["markers"][0].as_array().unwrap().len() == 3);
    let t1 = Instant::now();
    let mut n = 0;
    let mut weights = std::collections::HashSet::new();
    while t1.elapsed() < Duration::from_secs(1) {
        let f = ws.recv_type("frame").unwrap();
        weights.insert(f["actors"][0]["weights"].to_string());
        n += 1;
    }
    assert!((20..=34).contains(&n), "{n} frames in a second");
    assert!(
        weights.len() > 10,
        "the weights hardly moved: {}",
        weights.len()
    );
    // Controls over the stream act as OSC control does, one value at a time.
    for v in ["0.37", "0.81"] {
        ws.send(&format!("{{\"intensity\": {v}}}"));
        let r = ws.recv_type("reply").unwrap();
        assert_eq!(r["reached"], 1, "{r}");
        d.drain();
        d.wait_line(
            |l| l.starts_with("expressd: in ") && l.ends_with(v),
            Duration::from_secs(3),
        )
        .unwrap_or_else(|| panic!("intensity {v} not read back: {}", d.log.join("\n")));
        // Frames sent before the change may still be queued on the socket: the stream shows
        // the value within a second of the status line.
        let until = Instant::now() + Duration::from_secs(1);
        let mut shown = String::new();
        while shown != v && Instant::now() < until {
            shown = ws.recv_type("frame").unwrap()["actors"][0]["intensity"].to_string();
        }
        assert_eq!(shown, v, "the stream shows intensity {v}");
    }
    ws.send("{\"expression\": \"joyful\"}");
    let r = ws.recv_type("reply").unwrap();
    assert!(r["error"].as_str().unwrap().contains("joyful"), "{r}");
    // A second page at once, and the first one gone: the daemon streams on.
    let mut second = common::ws::connect(at, "/ws").unwrap();
    drop(ws);
    assert!(second.recv_type("layout").is_some());
    assert!(second.recv_type("frame").is_some());
    let out = player.join().unwrap();
    assert!(out.status.success());
    let log = d.stop();
    assert!(log.contains(" 0 malformed"), "{log}");
    assert!(
        log.contains("ignored control 1"),
        "the bad control was not counted: {log}"
    );
}

/// How many times the daemon's event loop (its main thread) went to sleep and was woken,
/// from /proc: voluntary context switches.
fn loop_wakes(d: &Served) -> u64 {
    let pid = d.child.id();
    let status = std::fs::read_to_string(format!("/proc/{pid}/task/{pid}/status")).unwrap();
    status
        .lines()
        .find_map(|l| l.strip_prefix("voluntary_ctxt_switches:"))
        .and_then(|v| v.trim().parse().ok())
        .unwrap()
}

#[test]
fn a_monitor_no_page_watches_wakes_nothing_and_a_page_that_comes_back_is_fed() {
    let _one = common::serial();
    let a = StageAssets::get();
    let text = config(a, "listen = \"127.0.0.1:0\"")
        .replace("status_interval_s = 0.3", "status_interval_s = 0.0");
    let mut d = Served::start_text(&text, &[]);
    let at = monitor_addr(&mut d);
    // Twice: before any page, and after a page has come and gone.
    for round in 0..2 {
        // No page: the event loop sleeps (it woke 30 times a second for a feed nobody read).
        let w0 = loop_wakes(&d);
        std::thread::sleep(Duration::from_secs(1));
        let idle = loop_wakes(&d) - w0;
        assert!(
            idle < 10,
            "round {round}: {idle} wake-ups in a second with no page"
        );
        // A page: frames at about 30 a second from the first.
        let mut ws = common::ws::connect(at, "/ws").expect("/ws upgrades");
        assert!(ws.recv_type("layout").is_some());
        let t0 = Instant::now();
        let mut n = 0;
        while t0.elapsed() < Duration::from_millis(500) {
            ws.recv_type("frame").expect("a frame");
            n += 1;
        }
        assert!(
            (10..=18).contains(&n),
            "round {round}: {n} frames in half a second"
        );
        drop(ws);
        // The session ends when its next frame finds the page gone.
        let t0 = Instant::now();
        loop {
            let w0 = loop_wakes(&d);
            std::thread::sleep(Duration::from_millis(300));
            if loop_wakes(&d) - w0 < 3 {
                break;
            }
            assert!(
                t0.elapsed() < Duration::from_secs(5),
                "round {round}: the feed goes on with its page gone"
            );
        }
    }
    d.stop();
}

#[test]
fn the_synthesis_thread_wakes_for_the_ticks_an_output_sends() {
    let _one = common::serial();
    let a = StageAssets::get();
    // 120 Hz synthesis: at 60 Hz out (the default) a wake-up computes two ticks; at 120 Hz
    // out, one.
    for (rate, low, high) in [("60.0", 45, 80), ("120.0", 100, 140)] {
        let text = config(a, "").replace(
            "targets = [\"127.0.0.1:9\"]",
            &format!("targets = [\"127.0.0.1:9\"]\nrate_hz = {rate}"),
        );
        let mut d = Served::start_text(&text, &[]);
        let _replay = d.replay_loop(&a.take);
        d.wait_line(
            |l| l.starts_with("expressd: in ") && !l.starts_with("expressd: in 0/s"),
            Duration::from_secs(10),
        )
        .unwrap_or_else(|| panic!("no frames: {}", d.log.join("\n")));
        let w0 = d.thread_wakes("expressd-synth");
        std::thread::sleep(Duration::from_secs(2));
        let per_s = (d.thread_wakes("expressd-synth") - w0) / 2;
        assert!(
            (low..=high).contains(&per_s),
            "output at {rate} Hz: the synthesis thread woke {per_s} times a second"
        );
        let log = d.stop();
        assert!(log.contains(" 0 dropped"), "{log}");
    }
}

#[test]
fn the_page_and_its_stream_need_the_token_off_loopback() {
    // One at a time: the browser test beside them takes most of the machine.
    let _one = common::serial();
    let a = StageAssets::get();
    let mut d = Served::start_text(
        &config(a, "listen = \"0.0.0.0:0\"\ntoken = \"s3cret\""),
        &[],
    );
    let port = monitor_addr(&mut d).port();
    let at: std::net::SocketAddr = format!("127.0.0.1:{port}").parse().unwrap();
    assert_eq!(http(at, "GET", "/", "", "").0, 401);
    assert_eq!(http(at, "GET", "/?token=wrong", "", "").0, 401);
    assert_eq!(http(at, "GET", "/?token=s3cret", "", "").0, 200);
    assert_eq!(common::ws::connect(at, "/ws").err(), Some(401));
    assert_eq!(common::ws::connect(at, "/ws?token=wrong").err(), Some(401));
    let mut ws = common::ws::connect(at, "/ws?token=s3cret").expect("the token opens /ws");
    ws.recv_type("layout").unwrap();
    ws.send("{\"intensity\": 0.42}");
    assert_eq!(ws.recv_type("reply").unwrap()["reached"], 1);
    d.drain();
    let l = d
        .wait_line(
            |l| l.starts_with("expressd: in ") && l.ends_with("0.42"),
            Duration::from_secs(3),
        )
        .unwrap_or_else(|| panic!("{}", d.log.join("\n")));
    assert!(l.contains("monitor-refused 4"), "{l}");
    d.stop();
}

/// The page in Debian's headless Chromium, through `expressd demo` (tools/page_check.py: bars
/// and markers move, the slider sets the intensity and the weights sent over OSC follow, the
/// emotion buttons and calibrate act, and the page asks for nothing but the daemon's address).
#[test]
fn the_page_works_in_a_real_browser() {
    if !common::tool("chromium") || !common::python_has("websocket, pythonosc") {
        return;
    }
    let _one = common::serial();
    let dir = tempfile::tempdir().unwrap();
    let out = common::output_within(
        std::process::Command::new("python3")
            .arg(concat!(env!("CARGO_MANIFEST_DIR"), "/tools/page_check.py"))
            .arg(common::bin())
            .arg(dir.path()),
        240.0,
    );
    let err = String::from_utf8_lossy(&out.stderr);
    let said = String::from_utf8_lossy(&out.stdout);
    let demo = std::fs::read_to_string(dir.path().join("page_demo.log")).unwrap_or_default();
    assert!(out.status.success(), "{err}\n{said}\ndemo:\n{demo}");
    assert!(said.contains("52 bars"), "{said}");
    println!("{said}");
}

/// The actors a layout message names.
fn layout_names(l: &serde_json::Value) -> Vec<String> {
    l["actors"]
        .as_array()
        .unwrap()
        .iter()
        .map(|a| a["name"].as_str().unwrap().to_string())
        .collect()
}

#[test]
fn the_stream_follows_the_stage_on_sighup_and_a_slow_page_only_misses_frames() {
    let _one = common::serial();
    let a = StageAssets::get();
    let base = config(a, "listen = \"127.0.0.1:0\"");
    let actor = |name: &str, id: u32| format!("[[actor]]\nname = \"{name}\"\nstream_id = {id}\n");
    let mut d = Served::start_text(&format!("{base}{}", actor("ana", 1)), &[]);
    let at = monitor_addr(&mut d);
    let mut ws = common::ws::connect(at, "/ws").unwrap();
    assert_eq!(layout_names(&ws.recv_type("layout").unwrap()), ["ana"]);
    // A page that reads its layout and then nothing, on a small receive buffer.
    let mut slow = common::ws::connect_small(at, "/ws", 4096).unwrap();
    assert_eq!(layout_names(&slow.recv_type("layout").unwrap()), ["ana"]);
    let _player = Kill(
        std::process::Command::new(common::bin())
            .arg("replay")
            .arg(&a.take)
            .args(["--to", &d.input.to_string(), "--loop", "--stream-id", "1"])
            .stdout(std::process::Stdio::null())
            .spawn()
            .unwrap(),
    );
    // bob joins on SIGHUP, then leaves on the next: the page hears each, and the frames after
    // each layout carry its actors.
    for (text, want) in [
        (
            format!("{base}{}{}", actor("ana", 1), actor("bob", 2)),
            vec!["ana", "bob"],
        ),
        (format!("{base}{}", actor("ana", 1)), vec!["ana"]),
    ] {
        std::fs::write(&d.config, text).unwrap();
        d.signal("HUP");
        let t0 = Instant::now();
        let layout = loop {
            let m: serde_json::Value = serde_json::from_str(&ws.recv().unwrap()).unwrap();
            if m["type"] == "layout" {
                break m;
            }
            assert!(t0.elapsed() < Duration::from_secs(10), "no new layout");
        };
        assert_eq!(layout_names(&layout), want);
        let f = ws.recv_type("frame").unwrap();
        assert_eq!(f["actors"].as_array().unwrap().len(), want.len(), "{f}");
    }
    // Meanwhile the slow page read nothing; the other one kept its 30 frames a second.
    std::thread::sleep(Duration::from_millis(1500));
    // (What the daemon sent it in its last second, by the frames' own times: the page's
    // socket holds what came while the test slept.)
    let t1 = Instant::now();
    let mut times = Vec::new();
    while t1.elapsed() < Duration::from_millis(1500) {
        times.push(ws.recv_type("frame").unwrap()["uptime_s"].as_f64().unwrap());
    }
    let newest = *times.last().unwrap();
    let n = times.iter().filter(|&&t| t > newest - 1.0).count();
    assert!(
        (20..=34).contains(&n),
        "{n} frames in a second beside a stalled page"
    );
    // The slow page reads again: what it gets is whole, it missed frames on the way (gaps in
    // their times), its layout is the stage's as it is now, and it catches up to the present.
    let (mut last, mut gaps, mut layouts) = (f64::NAN, 0, Vec::new());
    let t2 = Instant::now();
    loop {
        let m: serde_json::Value = serde_json::from_str(&slow.recv().unwrap()).unwrap();
        if m["type"] == "layout" {
            layouts.push(layout_names(&m));
            continue;
        }
        let t = m["uptime_s"].as_f64().unwrap();
        if t - last > 0.2 {
            gaps += 1;
        }
        last = t;
        if t >= newest {
            break;
        }
        assert!(
            t2.elapsed() < Duration::from_secs(10),
            "the slow page never caught up"
        );
    }
    assert!(gaps >= 1, "the stalled page missed no frame");
    assert_eq!(
        layouts.last().map(|v| v.as_slice()),
        Some(&["ana".to_string()][..])
    );
    let log = d.stop();
    assert!(log.contains(" 0 dropped"), "{log}");
}

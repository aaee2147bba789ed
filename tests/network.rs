//! Faults of a real network between `expressd replay` and `expressd serve`, made by the
//! impairment relay (benches/common/relay.rs): loss alone and in bursts, reordering and
//! duplicates, jitter with a long tail under `delay = "auto"`, a sender that restarts, a
//! capture clock that steps, and a Vicon server that goes silent with its connection open.

mod common;
#[path = "../benches/common/relay.rs"]
mod relay;

use common::{bin, Kill, Served, StageAssets};
use relay::{collect, missing, offline_solve, rms_vs_take, Impair, Out, Proxy, Relay, Report};
use std::net::{SocketAddr, UdpSocket};
use std::time::{Duration, Instant};

/// `expressd replay TAKE --loop` to `to` (a relay).
fn replay(take: &std::path::Path, to: SocketAddr, extra: &[&str]) -> Kill {
    Kill(
        std::process::Command::new(bin())
            .arg("replay")
            .arg(take)
            .args(["--to", &to.to_string(), "--loop"])
            .args(extra)
            .stdout(std::process::Stdio::null())
            .spawn()
            .unwrap(),
    )
}

/// A number after `what` on the daemon's stop line ("12 held" -> 12).
fn stopped(log: &str, what: &str) -> u64 {
    common::stopped_count(log, what)
}

/// The daemon, the relay between a looping replay and it, for `secs`: the output frames,
/// the relay's report and the daemon's log.
fn impaired(imp: Impair, extra: &[(&str, &str)], secs: f64) -> (Vec<Out>, Report, String) {
    let a = StageAssets::get();
    let osc = UdpSocket::bind("127.0.0.1:0").unwrap();
    // Intensity 0: the output is the neutral solve of what arrived.
    let mut with: Vec<(&str, &str)> = vec![("expression", "intensity = 0.0")];
    with.extend_from_slice(extra);
    let d = Served::start(a, &osc, 60.0, &with);
    let relay = Relay::start(d.input, imp);
    let sender = replay(&a.take, relay.addr, &[]);
    let out = collect(
        &osc,
        Instant::now() + Duration::from_secs_f64(secs),
        &a.shapes,
    );
    drop(sender);
    let rep = relay.finish();
    let log = d.stop();
    eprintln!("{rep}");
    (out, rep, log)
}

#[test]
fn lost_datagrams_alone_and_in_bursts_never_cost_an_output_frame() {
    let _one = common::serial();
    let a = StageAssets::get();
    let solve = offline_solve(&a.rig, &a.neutral);
    let cases = [
        (
            "1% alone",
            Impair {
                seed: 1,
                loss: 0.01,
                ..Default::default()
            },
        ),
        (
            "5% alone",
            Impair {
                seed: 2,
                loss: 0.05,
                ..Default::default()
            },
        ),
        (
            "10% alone",
            Impair {
                seed: 3,
                loss: 0.10,
                ..Default::default()
            },
        ),
        (
            "5% in bursts of up to 5",
            Impair {
                seed: 4,
                burst: Some((0.02, 0.35)),
                max_burst: 5,
                ..Default::default()
            },
        ),
    ];
    for (name, imp) in cases {
        let (out, rep, log) = impaired(imp, &[], 4.0);
        let lost = rep.lost + rep.burst_lost;
        let frac = lost as f64 / rep.received as f64;
        let rms = rms_vs_take(&out[30..], &solve, a.neutral.rate_hz);
        let held = stopped(&log, "held");
        eprintln!(
            "{name}: {:.1}% lost, {} output frames, {} missing, {held} ticks held, RMS {rms:.4} against the offline solve",
            100.0 * frac,
            out.len(),
            missing(&out, 60.0)
        );
        assert!(out.len() > 200, "{name}: {} frames", out.len());
        assert_eq!(missing(&out, 60.0), 0, "{name}: output frames missing");
        assert_eq!(stopped(&log, "dropped"), 0, "{name}: {log}");
        if rep.bursts > 0 {
            assert!(rep.longest_burst <= 5 && rep.longest_burst >= 2, "{rep}");
        }
        // A lost frame is held (or bridged) for a tick or two, and the face goes on.
        assert!(held < 2 * lost + 10, "{name}: {held} held for {lost} lost");
        assert!(rms < 0.03, "{name}: RMS {rms}");
        // The output never fell to neutral: every frame carries the face.
        let quiet = out[30..]
            .iter()
            .filter(|o| o.w.iter().all(|&w| w == 0.0))
            .count();
        assert_eq!(quiet, 0, "{name}");
        // MKF1 from `replay` carries wall-clock capture times: the age is measured.
        let age = capture_to_send(&log).unwrap_or_else(|| panic!("{log}"));
        assert!(
            age.0 > 5.0 && age.1 < 100.0,
            "{name}: capture to send {age:?}"
        );
    }
}

/// The stop line's capture-to-send age, (p50, p99) ms, when the input allowed one.
fn capture_to_send(log: &str) -> Option<(f64, f64)> {
    let l = log.lines().find(|l| l.contains("expressd: stopped:"))?;
    let t = l.split("capture to send ").nth(1)?;
    let mut w = t.split_whitespace();
    (w.next()? == "p50").then_some(())?;
    let p50 = w.next()?.parse().ok()?;
    (w.next()? == "p99").then_some(())?;
    Some((p50, w.next()?.parse().ok()?))
}

#[test]
fn a_bandwidth_cap_drops_what_it_cannot_carry_and_the_output_goes_on() {
    let _one = common::serial();
    // About 1 Mbit/s of frames through a 600 kbit/s link: roughly every other frame is lost.
    let (out, rep, log) = impaired(
        Impair {
            bandwidth_bps: 600_000.0,
            ..Default::default()
        },
        &[],
        3.0,
    );
    assert!(rep.capped > 50, "{rep}");
    assert_eq!(missing(&out, 60.0), 0);
    // The loss is shown where a user reads it: the stop line counts the frames that came
    // through the link (the relay's datagrams on, less the few marker descriptions among
    // them), about half of what the sender sent. Whether a tick is then held depends on
    // where the surviving frames fall against the ticks, so that is not asserted.
    let came = stopped(&log, "frames in");
    assert!(
        came <= rep.sent && came + 10 >= rep.sent,
        "{came} frames in vs {rep}\n{log}"
    );
    assert!(came * 10 < rep.received * 7, "{came} frames in vs {rep}");
}

#[test]
fn reordered_and_duplicated_frames_are_each_used_once_in_their_place() {
    let _one = common::serial();
    let a = StageAssets::get();
    let solve = offline_solve(&a.rig, &a.neutral);
    let imp = Impair {
        seed: 5,
        reorder: 0.05,
        duplicate: 0.05,
        ..Default::default()
    };
    // A fixed delay: each frame the relay holds back (until after the next, a period later)
    // must still come in time for its instant. 15 ms, not the default 10: at 10 the margin is
    // 1.7 ms, which the relay's thread overran once on CI's loaded machine.
    let (out, rep, log) = impaired(
        imp,
        &[("resample", "delay = \"fixed\"\ndelay_ms = 15.0")],
        4.0,
    );
    assert!(log.contains("; delay 15.00 ms"), "{log}");
    let (reordered, duplicates, late) = (
        stopped(&log, "reordered"),
        stopped(&log, "duplicates"),
        stopped(&log, "late"),
    );
    let rms = rms_vs_take(&out[30..], &solve, a.neutral.rate_hz);
    eprintln!("daemon: {reordered} reordered, {duplicates} duplicates, {late} late; RMS {rms:.4}");
    // The relay also reorders and repeats the marker descriptions (once a second), which are
    // not frames: the daemon's counts are the frames' share.
    assert!(rep.reordered > 10 && rep.duplicated > 10, "{rep}");
    assert!(
        reordered <= rep.reordered && reordered + 10 >= rep.reordered,
        "{reordered} vs {rep}"
    );
    assert!(
        duplicates <= rep.duplicated && duplicates + 10 >= rep.duplicated,
        "{duplicates} vs {rep}"
    );
    // Each came well within the delay: every one was used in its place.
    assert_eq!(late, 0, "{log}");
    assert_eq!(missing(&out, 60.0), 0);
    assert!(rms < 0.02, "RMS {rms}");
    assert!(
        log.contains("reordered") && log.contains(&format!("{duplicates} duplicates")),
        "counts shown: {log}"
    );
}

/// A status value after `key` on the last status line that has it ("delay 9.12 ms" -> 9.12).
fn status_value(log: &[String], key: &str) -> f64 {
    let l = log
        .iter()
        .rev()
        .find(|l| l.contains("expressd: in ") && l.contains(key))
        .unwrap_or_else(|| panic!("no status line with {key:?}"));
    let at = l.find(key).unwrap() + key.len();
    l[at..]
        .split_whitespace()
        .next()
        .unwrap()
        .trim_end_matches(',')
        .parse()
        .unwrap_or_else(|_| panic!("{key:?} in {l}"))
}

#[test]
fn the_auto_delay_covers_jitter_and_late_datagrams() {
    let _one = common::serial();
    let a = StageAssets::get();
    // Jitter 2 ms (normal) and 1% of datagrams 20 ms late.
    let osc = UdpSocket::bind("127.0.0.1:0").unwrap();
    let mut d = Served::start(a, &osc, 0.5, &[("resample", "delay = \"auto\"")]);
    let relay = Relay::start(
        d.input,
        Impair {
            seed: 6,
            delay_ms: 3.0,
            jitter_ms: 2.0,
            late: Some((0.01, 20.0)),
            ..Default::default()
        },
    );
    let sender = replay(&a.take, relay.addr, &[]);
    let sink = std::thread::spawn({
        let osc = osc.try_clone().unwrap();
        move || collect(&osc, Instant::now() + Duration::from_secs(14), &a.shapes)
    });
    // After the first second: no frame late and no tick held from then on.
    d.wait_line(|l| l.starts_with("expressd: in "), Duration::from_secs(5))
        .unwrap();
    d.wait_line(|l| l.starts_with("expressd: in "), Duration::from_secs(5))
        .unwrap();
    let (late0, held0) = (
        status_value(&d.log, " late "),
        status_value(&d.log, " held "),
    );
    let out = sink.join().unwrap();
    drop(sender);
    let rep = relay.finish();
    d.drain();
    let (late, held) = (
        status_value(&d.log, " late "),
        status_value(&d.log, " held "),
    );
    let settled = status_value(&d.log, "| delay ");
    eprintln!(
        "{rep}; delay settled at {settled} ms; late {late0} -> {late}, held {held0} -> {held}"
    );
    assert!(rep.tail > 5, "{rep}");
    assert_eq!(late, late0, "frames came too late after the first second");
    assert_eq!(held, held0, "ticks held after the first second");
    // One input period, the 20 ms tail (plus the jitter), the margin.
    assert!(settled > 8.33 + 20.0 && settled < 50.0, "{settled}");
    assert_eq!(missing(&out, 60.0), 0);
    d.stop();
}

#[test]
fn on_a_clean_stream_the_auto_delay_comes_down_to_one_period_and_a_little() {
    let _one = common::serial();
    let a = StageAssets::get();
    // At 120 and 240 Hz, one after the other: one input period plus what this machine's own
    // scheduling makes the frames late by. The stage's figure (a period plus 1 ms: 9.3 and
    // 5.2 ms) is the network bench's; on a shared 2-core machine the sender's and the
    // daemon's wake-ups alone are up to 1-3 ms late a few times in 10 s at 120 Hz and up to
    // 7-10 ms at 240 Hz (measured with a plain UDP receiver, no daemon), so the test asks that
    // it comes down from its start to a period plus 3 ms at 120 Hz, and at 240 Hz below one
    // 120 Hz period: the delay follows the stream's own period.
    for (speed, limit) in [("1", 11.33), ("2", 8.33)] {
        let osc = UdpSocket::bind("127.0.0.1:0").unwrap();
        let mut d = Served::start(
            a,
            &osc,
            0.5,
            // The default delay ("auto"), from 12 ms down.
            &[("resample", "delay_max_ms = 12.0")],
        );
        let s = replay(&a.take, d.input, &["--speed", speed]);
        // It starts at delay_max_ms and shrinks once it has seen 10 s of arrivals, to cover
        // the latest arrivals of the last 10 s: a few frames made 3+ ms late by the machine
        // hold it up until they leave that window (CI's loaded machine once held it at 12 ms
        // for the 10 s a 20 s wait left), so it has 30 s to get there.
        let line = d.wait_line(
            |l| {
                l.starts_with("expressd: in ")
                    && status_value(&[l.to_string()], "| delay ") <= limit
            },
            Duration::from_secs(40),
        );
        let reached = status_value(&d.log, "| delay ");
        // Where it stays for the next 2 s.
        let end = Instant::now() + Duration::from_secs(2);
        let mut after = Vec::new();
        while let Some(l) = d.wait_line(
            |l| l.starts_with("expressd: in "),
            end.saturating_duration_since(Instant::now()),
        ) {
            after.push(status_value(&[l], "| delay "));
        }
        drop(s);
        eprintln!(
            "clean {} Hz stream: delay came down to {reached} ms (limit {limit}), then {after:?}",
            if speed == "1" { 120 } else { 240 }
        );
        assert!(line.is_some(), "{reached} > {limit}");
        d.stop();
    }
}

#[test]
fn a_sender_that_restarts_and_a_clock_that_steps_are_followed_within_the_hold() {
    let _one = common::serial();
    let a = StageAssets::get();
    // The capture clock steps back 10 s after 1.5 s, and forward 10 s after 3 s.
    let osc = UdpSocket::bind("127.0.0.1:0").unwrap();
    let mut d = Served::start(a, &osc, 60.0, &[]);
    let relay = Relay::start(
        d.input,
        Impair {
            clock_steps: vec![(1.5, -10_000_000), (3.0, 10_000_000)],
            ..Default::default()
        },
    );
    let first = replay(&a.take, relay.addr, &[]);
    let sink = std::thread::spawn({
        let osc = osc.try_clone().unwrap();
        move || collect(&osc, Instant::now() + Duration::from_secs(7), &a.shapes)
    });
    std::thread::sleep(Duration::from_millis(4500));
    // The sender restarts (numbering from 0 again, through the same relay port), and again
    // 1.2 s later.
    drop(first);
    let second = replay(&a.take, relay.addr, &[]);
    std::thread::sleep(Duration::from_millis(1200));
    drop(second);
    let third = replay(&a.take, relay.addr, &[]);
    let out = sink.join().unwrap();
    drop(third);
    let rep = relay.finish();
    d.drain();
    let log = d.stop();
    eprintln!("{rep}");
    assert!(rep.restamped > 100, "{rep}");
    assert_eq!(stopped(&log, "clock steps"), 2, "{log}");
    assert_eq!(
        log.matches("capture clock stepped by").count(),
        1,
        "named once: {log}"
    );
    assert!(log.contains("capture clock stepped by -"), "{log}");
    assert_eq!(stopped(&log, "restarts"), 2, "{log}");
    assert_eq!(log.matches("new input sequence").count(), 1, "{log}");
    // Output went on throughout; each event held the face for less than the stall hold
    // (250 ms = 30 ticks at 120 Hz).
    assert_eq!(missing(&out, 60.0), 0);
    let held = stopped(&log, "held");
    assert!(held < 4 * 30, "{held} ticks held: {log}");
    let quiet = out[30..]
        .iter()
        .filter(|o| o.w.iter().all(|&w| w == 0.0))
        .count();
    assert_eq!(quiet, 0, "the face eased to neutral");
}

#[test]
fn a_vicon_server_that_goes_silent_with_its_connection_open_is_reconnected_to() {
    let _one = common::serial();
    let a = StageAssets::get();
    let (_server, at) = common::vicon_server(&a.take, &["--loop"]);
    let proxy = Proxy::start(at);
    let osc = UdpSocket::bind("127.0.0.1:0").unwrap();
    let mut d = Served::start(
        a,
        &osc,
        0.5,
        &[(
            "input",
            &format!("format = \"vicon\"\nserver = \"{}\"", proxy.addr),
        )],
    );
    proxy
        .accepted
        .recv_timeout(Duration::from_secs(10))
        .unwrap();
    d.wait_line(
        |l| l.starts_with("expressd: in ") && !l.contains("in 0/s"),
        Duration::from_secs(10),
    )
    .expect("frames flow");
    // Twice: the server goes silent on the first connection, then on the one made after it.
    for conn in 1..=2u64 {
        let silent = Instant::now();
        proxy.mute.store(conn, std::sync::atomic::Ordering::SeqCst);
        let again = proxy
            .accepted
            .recv_timeout(Duration::from_secs(5))
            .expect("no new connection within 5 s of the silence");
        let took = again - silent;
        eprintln!(
            "reconnected {:.0} ms after the server went silent ({conn})",
            took.as_secs_f64() * 1e3
        );
        assert!(took < Duration::from_secs(2), "{took:?}");
        // Frames flow again on the new connection.
        d.drain();
        d.wait_line(
            |l| l.starts_with("expressd: in ") && !l.contains("in 0/s"),
            Duration::from_secs(5),
        )
        .expect("frames flow again");
    }
    let log = d.stop();
    assert_eq!(stopped(&log, "reconnects"), 2, "{log}");
    // The server's LatencyInfo (capture to its send) plus the daemon's own share.
    let age = capture_to_send(&log).unwrap_or_else(|| panic!("{log}"));
    assert!(age.0 > 5.0 && age.1 < 100.0, "capture to send {age:?}");
    assert_eq!(
        log.matches("stopped sending for").count(),
        1,
        "named once: {log}"
    );
}

#[test]
fn natnet_capture_times_are_motives_own_clock_so_the_age_is_receive_based_and_said_once() {
    let _one = common::serial();
    let a = StageAssets::get();
    let osc = UdpSocket::bind("127.0.0.1:0").unwrap();
    let mut d = Served::start(a, &osc, 60.0, &[("input", "format = \"natnet\"")]);
    let sender = replay(&a.take, d.input, &["--format", "natnet"]);
    d.wait_line(
        |l| l.contains("capture-to-send age is receive-based only"),
        Duration::from_secs(10),
    )
    .expect("said");
    let _ = collect(&osc, Instant::now() + Duration::from_secs(1), &a.shapes);
    drop(sender);
    let log = d.stop();
    assert!(stopped(&log, "frames in") > 60, "{log}");
    assert!(
        log.contains("capture to send - (receive-based only)"),
        "{log}"
    );
    assert_eq!(
        log.matches("capture-to-send age is receive-based only")
            .count(),
        1,
        "{log}"
    );
}

/// With a NatNet server that answers the connect message (a stand-in for Motive's command
/// port, replying with the real session's server-info message, its clock set to the one
/// `expressd replay` stamps at): the daemon asks once, learns the clock, and reports
/// capture-to-send age from the cameras' mid-exposure, not receive-based.
#[test]
fn natnet_capture_age_counts_from_the_cameras_once_the_server_describes_its_clock() {
    let _one = common::serial();
    let Some(dir) = common::shared("natnet") else {
        return;
    };
    let a = StageAssets::get();
    let script = r#"
import socket, struct, sys
info = bytearray(open(sys.argv[1], "rb").read())
struct.pack_into("<Q", info, 4 + 256 + 8, int(sys.argv[2]))
s = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
s.bind(("127.0.0.1", 0))
print(s.getsockname()[1], flush=True)
s.settimeout(float(sys.argv[3]))
n = 0
try:
    while True:
        d, at = s.recvfrom(2048)
        if len(d) >= 264 and struct.unpack_from("<H", d, 0)[0] == 0 and d[4:12] == b"expressd":
            n += 1
            s.sendto(bytes(info), at)
except socket.timeout:
    pass
print(n, flush=True)
"#;
    let mut motive = std::process::Command::new("python3")
        .args(["-c", script])
        .arg(dir.join("serverinfo_packet_v3.bin"))
        .arg(expressd::live::natnet::REPLAY_CLOCK_HZ.to_string())
        .arg("6")
        .stdout(std::process::Stdio::piped())
        .spawn()
        .unwrap();
    let mut out = std::io::BufReader::new(motive.stdout.take().unwrap());
    let mut port = String::new();
    std::io::BufRead::read_line(&mut out, &mut port).unwrap();
    let port: u16 = port.trim().parse().unwrap();
    let osc = UdpSocket::bind("127.0.0.1:0").unwrap();
    let input = format!("format = \"natnet\"\nnatnet_server = \"127.0.0.1:{port}\"");
    let mut d = Served::start(
        a,
        &osc,
        60.0,
        &[("input", &input), ("resample", "delay = \"fixed\"")],
    );
    let sender = replay(&a.take, d.input, &["--format", "natnet"]);
    let said = d
        .wait_line(
            |l| l.contains("NatNet server Motive 2.1.0 speaks NatNet 3.0; its frames' clocks count at 10000000 Hz"),
            Duration::from_secs(10),
        )
        .unwrap_or_else(|| panic!("{}", d.log.join("\n")));
    eprintln!("{said}");
    let _ = collect(&osc, Instant::now() + Duration::from_secs(2), &a.shapes);
    drop(sender);
    let log = d.stop();
    let (p50, p99) = capture_to_send(&log).unwrap_or_else(|| panic!("{log}"));
    eprintln!("capture to send p50 {p50} p99 {p99} ms");
    // The fixed 10 ms delay, plus the replay's and the daemon's own sending lateness.
    assert!((10.0..12.0).contains(&p50), "{log}");
    let mut connects = String::new();
    std::io::BufRead::read_line(&mut out, &mut connects).unwrap();
    let _ = motive.wait();
    assert_eq!(
        connects.trim(),
        "1",
        "asked once, answered: not asked again"
    );
}

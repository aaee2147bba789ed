//! What a stage relies on, seen from outside: the real `expressd` binary with a configuration
//! file, real sockets, a socat pty for the fader, and the daemon's own stderr lines.

mod common;

use common::{Served, StageAssets};
use std::net::UdpSocket;
use std::time::{Duration, Instant};

/// The expression value in a status line (`... | expression happy 0.50`).
fn status_value(line: &str) -> Option<(String, f32)> {
    let rest = line.rsplit_once("| expression ")?.1;
    let mut it = rest.split_whitespace();
    let name = it.next()?.to_string();
    let v = it.next()?.parse().ok()?;
    Some((name, v))
}

/// One fader line per value, as a real fader sends only when it moves: each one reaches its
/// value (within the deadband) within the smoothing time, and the weights read back over OSC
/// follow it.
#[test]
fn a_single_fader_line_reaches_its_value() {
    if !common::tool("socat") {
        return;
    }
    let _one = common::serial();
    let a = StageAssets::get();
    let dir = tempfile::tempdir().unwrap();
    let (dev, feed) = (dir.path().join("ttyFader"), dir.path().join("ttyFeed"));
    let _socat = common::pty_pair(&dev, &feed);
    let osc = UdpSocket::bind("127.0.0.1:0").unwrap();
    let fader = format!("device = {:?}\ndeadband = 0.01", dev.to_str().unwrap());
    let mut d = Served::start(
        a,
        &osc,
        0.1,
        &[
            ("fader", &fader),
            ("expression", "emotion = \"happy\"\nintensity = 0.0"),
        ],
    );
    d.wait_line(
        |l| l.contains("fader") && l.contains("open"),
        Duration::from_secs(10),
    )
    .expect("the daemon says the fader is open");
    let replay = d.replay_loop(&a.still);
    // Readings count from 2 s after the port opens (boards reset when it opens).
    std::thread::sleep(Duration::from_millis(2200));
    let mut w = std::fs::OpenOptions::new().write(true).open(&feed).unwrap();
    // How far the weights are from the still face's neutral solve (its last frame before the
    // first line: the face has been still at intensity 0 for two seconds).
    let neutral = common::collect_vmc(&osc, Instant::now() + Duration::from_millis(200), 52)
        .pop()
        .expect("weights over OSC");
    let mut moved = Vec::new();
    for (line, want) in [
        ("0", 0.0),
        ("512", 0.5),
        ("0.8", 0.8),
        ("0.2", 0.2),
        ("1023", 1.0),
    ] {
        use std::io::Write;
        d.drain();
        w.write_all(format!("{line}\r\n").as_bytes()).unwrap();
        w.flush().unwrap();
        let sent = Instant::now();
        // The smoothing time (15 ms) plus a tick, then a status line printed after it.
        std::thread::sleep(Duration::from_millis(40));
        let seen = d
            .wait_line(|l| l.contains("| expression "), Duration::from_secs(2))
            .and_then(|l| status_value(&l))
            .expect("a status line");
        assert_eq!(seen.0, "happy");
        assert!(
            (seen.1 - want).abs() <= 0.01,
            "after one line {line:?} the intensity is {} ({} ms later), not {want}",
            seen.1,
            sent.elapsed().as_millis()
        );
        // It stays there.
        std::thread::sleep(Duration::from_millis(250));
        let frames = common::collect_vmc(&osc, Instant::now() + Duration::from_millis(400), 52);
        d.drain();
        let later = d
            .wait_line(|l| l.contains("| expression "), Duration::from_secs(2))
            .and_then(|l| status_value(&l))
            .unwrap();
        assert!((later.1 - want).abs() <= 0.01, "{line:?}: then {}", later.1);
        assert!(frames.len() > 10, "weights keep coming over OSC");
        let m = frames
            .iter()
            .map(|f| {
                f.iter()
                    .zip(&neutral)
                    .map(|(a, b)| (a - b).abs())
                    .sum::<f32>()
            })
            .sum::<f32>()
            / frames.len() as f32;
        eprintln!(
            "fader line {line:?}: intensity {:.2}, weights {m:.3} from neutral over OSC ({} frames)",
            seen.1,
            frames.len()
        );
        moved.push(m);
    }
    // The weights follow the fader: the still face's neutral solve at 0, moved by the
    // expression at every other value.
    assert!(moved[0] < 0.05, "{moved:?}");
    assert!(moved[1..].iter().all(|&m| m > 0.2), "{moved:?}");
    drop(replay);
    let log = d.stop();
    assert!(log.contains("stopped:"), "{log}");
}

/// Sends MKF1 frames of a still face from one socket, as a relay or a capture PC would.
struct Sender {
    sock: UdpSocket,
    to: std::net::SocketAddr,
    labels: Vec<String>,
    xyz: Vec<f32>,
    buf: Vec<u8>,
}

impl Sender {
    fn new(to: std::net::SocketAddr, a: &StageAssets) -> Sender {
        let t = &a.neutral;
        let s = Sender {
            sock: UdpSocket::bind("127.0.0.1:0").unwrap(),
            to,
            labels: t.labels.clone(),
            xyz: t.frame(0).to_vec(),
            buf: Vec::new(),
        };
        let d = expressd::live::mkf1::encode_description(0, &s.labels);
        s.sock.send_to(&d, to).unwrap();
        s
    }

    /// Frame `n` with `markers` markers (the set's own count unless told otherwise).
    fn frame(&mut self, n: u32, markers: usize) {
        let h = expressd::live::mkf1::FrameHeader {
            stream_id: 0,
            frame_number: n,
            capture_time_us: n as u64 * 1_000_000 / 120,
            marker_set_id: expressd::live::mkf1::marker_set_id(&self.labels),
            marker_count: markers,
        };
        let xyz: Vec<f32> = (0..markers * 3)
            .map(|i| self.xyz[i % self.xyz.len()])
            .collect();
        expressd::live::mkf1::encode_frame(&h, &xyz, &mut self.buf);
        self.sock.send_to(&self.buf, self.to).unwrap();
    }

    /// Frames `from..to` paced at 240 Hz.
    fn frames(&mut self, range: std::ops::Range<u32>) {
        let n = self.labels.len();
        for k in range {
            self.frame(k, n);
            std::thread::sleep(Duration::from_micros(4166));
        }
    }
}

/// A sender that starts again (a second `expressd replay`, a new source port, numbers back
/// to 0) flows at once; a lone far-ahead frame number does not lock out the frames after it;
/// frames whose marker count is not their set's are malformed. Each is counted and named.
#[test]
fn a_restarted_sender_flows_at_once_and_a_stray_number_does_not_lock_the_stream() {
    let _one = common::serial();
    let a = StageAssets::get();
    let osc = UdpSocket::bind("127.0.0.1:0").unwrap();
    let mut d = Served::start(a, &osc, 0.25, &[]);
    let take_frames = a.neutral.frames() as u64;
    // One sender: 120 frames, one frame a million ahead, 120 more.
    let mut s1 = Sender::new(d.input, a);
    s1.frames(0..120);
    s1.frame(1_000_000, s1.labels.len());
    s1.frames(120..240);
    // Marker counts that are not the set's 102: none, fewer, more.
    for m in [0, 50, 150] {
        s1.frame(240, m);
    }
    // The same stream from a new source port, numbered from 0 again.
    let mut s2 = Sender::new(d.input, a);
    s2.frames(0..120);
    // `expressd replay` twice, one after the other: the second numbers from 0 again.
    for round in 0..2 {
        let mut replay = std::process::Command::new(common::bin())
            .arg("replay")
            .arg(&a.take)
            .args(["--to", &d.input.to_string(), "--speed", "2"])
            .stdout(std::process::Stdio::null())
            .spawn()
            .unwrap();
        // The take's frames reach synthesis while it plays: a status line measures their
        // receive-to-send latency (frames the resampler refused would have none).
        d.drain();
        let live = d.wait_line(
            |l| l.contains("restarts") && l.contains("latency beyond delay p50 0"),
            Duration::from_secs(3),
        );
        assert!(replay.wait().unwrap().success(), "replay {round}");
        assert!(
            live.is_some(),
            "replay {round} reached the output: {}",
            d.log.join("\n")
        );
    }
    let log = d.stop();
    let frames_in = common::stopped_count(&log, "frames in");
    let want = 240 + 120 + 2 * take_frames;
    assert_eq!(frames_in, want, "every frame of every sender is taken");
    assert_eq!(common::stopped_count(&log, "late"), 0);
    assert_eq!(common::stopped_count(&log, "malformed"), 3);
    assert!(log.contains("far-ahead 1"), "{log}");
    assert_eq!(
        common::stopped_count(&log, "restarts"),
        3,
        "s2 and the two replays"
    );
    assert!(
        log.contains("new input sequence from frame 0: the frames come from a new sender"),
        "{log}"
    );
    assert!(
        log.contains("0 markers under a marker set of 102 labels"),
        "{log}"
    );
}

/// Every SIGHUP reloads (four in a row, each with another emotion, each seen in the status
/// line); keys that cannot change live are named; systemd hears READY=1, WATCHDOG=1 while the
/// synthesis thread ticks, RELOADING=1 on every SIGHUP, and STOPPING=1.
#[test]
fn every_sighup_reloads_and_systemd_hears_each_state() {
    let _one = common::serial();
    let a = StageAssets::get();
    let osc = UdpSocket::bind("127.0.0.1:0").unwrap();
    let port = osc.local_addr().unwrap().port();
    let dir = tempfile::tempdir().unwrap();
    let notify_path = dir.path().join("notify");
    let notify = std::os::unix::net::UnixDatagram::bind(&notify_path).unwrap();
    notify
        .set_read_timeout(Some(Duration::from_millis(50)))
        .unwrap();
    let text = |emotion: &str, rate: f64| {
        common::stage_config(
            a,
            port,
            0.1,
            &[
                ("expression", &format!("emotion = \"{emotion}\"")),
                ("resample", &format!("hold_ms = {rate:?}")),
            ],
        )
    };
    let mut d = Served::start_text(
        &text("happy", 60.0),
        &[
            ("NOTIFY_SOCKET", notify_path.to_str().unwrap()),
            ("WATCHDOG_USEC", "200000"),
        ],
    );
    let _replay = d.replay_loop(&a.take);
    let mut states: Vec<String> = Vec::new();
    let read_notify = |states: &mut Vec<String>| {
        let mut buf = [0u8; 256];
        while let Ok(n) = notify.recv(&mut buf) {
            states.push(String::from_utf8_lossy(&buf[..n]).into_owned());
        }
    };
    for (k, (emotion, rate)) in [
        ("angry", 60.0),
        ("sad", 30.0),
        ("happy", 30.0),
        ("angry", 60.0),
    ]
    .into_iter()
    .enumerate()
    {
        let said = d.reload(&text(emotion, rate));
        assert!(said.contains(&format!("expression {emotion}")), "{said}");
        if k == 1 || k == 2 {
            let restart = d
                .wait_line(|l| l.contains("needs a restart"), Duration::from_secs(1))
                .expect("the key that needs a restart is named");
            assert!(restart.contains("resample.hold_ms"), "{restart}");
        }
        // The status line shows the new emotion.
        let seen = d
            .wait_line(
                |l| l.contains(&format!("| expression {emotion} ")),
                Duration::from_secs(2),
            )
            .is_some();
        assert!(seen, "SIGHUP {}: {emotion} never in the status line", k + 1);
        read_notify(&mut states);
    }
    let log = d.stop();
    std::thread::sleep(Duration::from_millis(60));
    read_notify(&mut states);
    let count = |s: &str| states.iter().filter(|x| x.as_str() == s).count();
    assert_eq!(count("RELOADING=1"), 4, "{states:?}");
    assert_eq!(
        count("READY=1"),
        5,
        "at start and after each reload: {states:?}"
    );
    assert!(count("WATCHDOG=1") >= 5, "{states:?}");
    assert_eq!(
        states.last().map(String::as_str),
        Some("STOPPING=1"),
        "{states:?}"
    );
    assert_eq!(log.matches("reloaded").count(), 4, "{log}");
}

/// A Vicon subject whose markers are all named otherwise than the rig's: one line names both
/// sides and the map that would join them, and the status line shows no rig marker seen.
#[test]
fn markers_that_match_no_rig_marker_are_named() {
    let _one = common::serial();
    let a = StageAssets::get();
    let dir = tempfile::tempdir().unwrap();
    let mut t = a.neutral.clone();
    t.labels = (0..t.labels.len()).map(|k| format!("F{k:02}")).collect();
    let renamed = dir.path().join("renamed.c3d");
    expressd::formats::write_c3d_file(&renamed, &t).unwrap();
    let (_server, at) = common::vicon_server(&renamed, &["--loop"]);
    let osc = UdpSocket::bind("127.0.0.1:0").unwrap();
    let mut d = Served::start(
        a,
        &osc,
        0.2,
        &[("input", &format!("format = \"vicon\"\nserver = \"{at}\""))],
    );
    let said = d
        .wait_line(
            |l| l.contains("none of the streamed markers"),
            Duration::from_secs(5),
        )
        .unwrap_or_else(|| panic!("{}", d.log.join("\n")));
    assert!(
        said.contains("Face:F00") && said.contains(&a.markers[0]),
        "{said}"
    );
    assert!(said.contains("input.vicon_map"), "{said}");
    let status = d
        .wait_line(|l| l.contains("rig markers seen"), Duration::from_secs(3))
        .unwrap();
    assert!(
        status.contains(&format!("rig markers seen 0/{}", a.markers.len())),
        "{status}"
    );
    let log = d.stop();
    assert_eq!(
        log.matches("none of the streamed markers").count(),
        1,
        "said once"
    );
}

fn osc_message(addr: &str, args: Vec<rosc::OscType>) -> Vec<u8> {
    rosc::encoder::encode(&rosc::OscPacket::Message(rosc::OscMessage {
        addr: addr.into(),
        args,
    }))
    .unwrap()
}

/// Control traffic the daemon cannot use is named once and counted where the user sees it; the
/// status line shows the mix levels; a run without input says so instead of "NaN".
#[test]
fn ignored_control_is_named_and_counted_and_the_mix_is_shown() {
    use rosc::OscType::{Float, String as S};
    let _one = common::serial();
    let a = StageAssets::get();
    let osc = UdpSocket::bind("127.0.0.1:0").unwrap();
    let mut d = Served::start(a, &osc, 0.1, &[("control", "listen = \"127.0.0.1:0\"")]);
    let ctl = common::control_addr(&d);
    let tx = UdpSocket::bind("127.0.0.1:0").unwrap();
    for _ in 0..3 {
        tx.send_to(
            &osc_message("/expressd/expression", vec![S("joyful".into())]),
            ctl,
        )
        .unwrap();
        tx.send_to(&osc_message("/expressd/bogus", vec![Float(1.0)]), ctl)
            .unwrap();
    }
    tx.send_to(
        &osc_message("/expressd/mix", vec![S("sad".into()), Float(0.3)]),
        ctl,
    )
    .unwrap();
    let mix = d
        .wait_line(|l| l.contains("+ sad 0.30"), Duration::from_secs(3))
        .unwrap_or_else(|| panic!("mix in the status line: {}", d.log.join("\n")));
    assert!(mix.contains("expression happy 1.00 + sad 0.30"), "{mix}");
    assert!(mix.contains("ignored control 6"), "{mix}");
    let log = d.stop();
    assert_eq!(log.matches("\"joyful\"").count(), 1, "named once: {log}");
    assert_eq!(
        log.matches("/expressd/bogus").count(),
        1,
        "named once: {log}"
    );
    let stop = log.lines().find(|l| l.contains("stopped:")).unwrap();
    assert!(stop.contains("ignored control 6"), "{stop}");
    assert!(!stop.contains("NaN"), "{stop}");
    assert!(
        stop.contains("latency beyond delay - (no input frame"),
        "{stop}"
    );
}

/// The daemon's stderr as a pipe of one page (4 KB) that the test reads only when it says so.
struct Stuck {
    child: std::process::Child,
    read: std::fs::File,
    _dir: tempfile::TempDir,
}

impl Stuck {
    fn start(text: &str) -> (Stuck, std::net::SocketAddr) {
        use std::io::Read;
        use std::os::fd::{FromRawFd, OwnedFd};
        let dir = tempfile::tempdir().unwrap();
        let config = dir.path().join("expressd.toml");
        std::fs::write(&config, text).unwrap();
        let mut fds = [0; 2];
        // SAFETY: pipe2 fills two descriptors that this test then owns.
        assert_eq!(unsafe { libc::pipe2(fds.as_mut_ptr(), libc::O_CLOEXEC) }, 0);
        // SAFETY: each descriptor is owned once.
        let (read, write) = unsafe { (OwnedFd::from_raw_fd(fds[0]), OwnedFd::from_raw_fd(fds[1])) };
        // SAFETY: sets the pipe's size on a descriptor this test owns.
        assert!(unsafe { libc::fcntl(fds[1], libc::F_SETPIPE_SZ, 4096) } >= 4096);
        let child = std::process::Command::new(common::bin())
            .args(["serve", "--config"])
            .arg(&config)
            .env("STATE_DIRECTORY", dir.path().join("state"))
            .stderr(std::process::Stdio::from(write))
            .spawn()
            .unwrap();
        let mut s = Stuck {
            child,
            read: std::fs::File::from(read),
            _dir: dir,
        };
        // Read up to the start line (byte by byte: nothing after it is taken).
        let mut line = Vec::new();
        let mut b = [0u8; 1];
        let input = loop {
            assert_eq!(
                s.read.read(&mut b).unwrap(),
                1,
                "stderr closed before the start line"
            );
            if b[0] != b'\n' {
                line.push(b[0]);
                continue;
            }
            let l = String::from_utf8_lossy(&std::mem::take(&mut line)).to_string();
            if let Some(a) = l
                .strip_prefix("expressd: listening for mkf1 on ")
                .and_then(|r| r.split([',', ' ']).next())
            {
                break a.parse().unwrap();
            }
        };
        (s, input)
    }

    /// Bytes written to the pipe and not read.
    fn pending(&self) -> usize {
        use std::os::fd::AsRawFd;
        let mut n: libc::c_int = 0;
        // SAFETY: FIONREAD writes one int.
        unsafe { libc::ioctl(self.read.as_raw_fd(), libc::FIONREAD, &mut n) };
        n as usize
    }

    /// Waits (up to 30 s) until the pipe has no room for another status line.
    fn wait_full(&self) {
        let end = Instant::now() + Duration::from_secs(30);
        while self.pending() < 4096 - 512 {
            assert!(
                Instant::now() < end,
                "stderr never filled: {} bytes",
                self.pending()
            );
            std::thread::sleep(Duration::from_millis(10));
        }
    }
}

impl Drop for Stuck {
    fn drop(&mut self) {
        let _ = self.child.kill();
        let _ = self.child.wait();
    }
}

/// A terminal paused with Ctrl-S, a pager nobody reads, a journald slow to take lines: the
/// daemon's stderr takes nothing. The daemon still reads every frame of two takes replayed one
/// after the other (a log write used to hold up the thread that reads input), says how many
/// lines it dropped once stderr takes lines again, and still stops at once on SIGTERM while
/// stderr takes nothing.
#[test]
fn a_stderr_that_takes_nothing_holds_up_no_frame_and_no_stop() {
    use std::io::{BufRead, BufReader};
    let _g = common::serial();
    let a = StageAssets::get();
    let osc = UdpSocket::bind("127.0.0.1:0").unwrap();
    // A status line every 2 ms fills the pipe at once, and the log's queue within seconds.
    let text = common::stage_config(a, osc.local_addr().unwrap().port(), 0.002, &[]);
    let (mut d, input) = Stuck::start(&text);
    d.wait_full();
    let frames = a.neutral.frames() as u64;
    for _ in 0..2 {
        let out = common::output_within(
            std::process::Command::new(common::bin())
                .arg("replay")
                .arg(&a.take)
                .args(["--to", &input.to_string()]),
            60.0,
        );
        assert!(out.status.success(), "{out:?}");
    }
    assert!(d.pending() >= 4096 - 512, "stderr was read meanwhile");
    // Now read stderr: the count of lines dropped comes first, then lines as before.
    let read = d.read.try_clone().unwrap();
    let (tx, lines) = std::sync::mpsc::channel();
    std::thread::spawn(move || {
        for l in BufReader::new(read).lines().map_while(Result::ok) {
            if tx.send(l).is_err() {
                break;
            }
        }
    });
    let mut log = Vec::new();
    let end = Instant::now() + Duration::from_secs(10);
    let said = loop {
        let l = lines
            .recv_timeout(end.saturating_duration_since(Instant::now()))
            .unwrap_or_else(|_| panic!("no line on drops: {}", log.join("\n")));
        log.push(l.clone());
        if l.contains("log line(s) dropped") {
            break l;
        }
    };
    let n: u64 = said
        .strip_prefix("expressd: ")
        .and_then(|r| r.split_whitespace().next())
        .and_then(|v| v.parse().ok())
        .unwrap_or_else(|| panic!("{said}"));
    assert!(n > 0, "{said}");
    let kill = |sig: &str, pid: u32| {
        assert!(std::process::Command::new("kill")
            .args([&format!("-{sig}"), &pid.to_string()])
            .status()
            .unwrap()
            .success());
    };
    kill("TERM", d.child.id());
    assert!(d.child.wait().unwrap().success());
    while let Ok(l) = lines.recv_timeout(Duration::from_secs(5)) {
        log.push(l);
    }
    let log = log.join("\n");
    assert_eq!(
        common::stopped_count(&log, "frames in"),
        2 * frames,
        "{log}"
    );
    assert_eq!(common::stopped_count(&log, "late"), 0, "{log}");

    // A stop asked for while stderr takes nothing: the daemon exits within a few seconds
    // (its closing lines, with nowhere to go, are given up).
    let (mut d, _) = Stuck::start(&text);
    d.wait_full();
    let asked = Instant::now();
    kill("TERM", d.child.id());
    let end = asked + Duration::from_secs(15);
    let status = loop {
        if let Some(s) = d.child.try_wait().unwrap() {
            break s;
        }
        assert!(Instant::now() < end, "still running 15 s after SIGTERM");
        std::thread::sleep(Duration::from_millis(20));
    };
    assert!(status.success(), "{status}");
    eprintln!(
        "{n} lines dropped; {} frames in; stopped {:.2} s after SIGTERM with stderr stuck",
        2 * frames,
        asked.elapsed().as_secs_f64()
    );
}

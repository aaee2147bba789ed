//! A stage of actors in one daemon (SPEC section 9), through the real binary: three replayed
//! takes on streams 1, 2 and 3 into one port, each actor with its own emotion, intensity and
//! target; control for one actor; a fourth actor added by SIGHUP mid-stream; and an actor's
//! state kept across a SIGKILL (SPEC section 15).

mod common;

use common::{Kill, Served, StageAssets};
use std::net::UdpSocket;
use std::path::{Path, PathBuf};
use std::time::{Duration, Instant};

/// The corpus's neutral takes (the stage assets' corpus), longest first.
fn takes(a: &StageAssets) -> Vec<(PathBuf, usize)> {
    let dir = a.take.parent().unwrap();
    let mut v: Vec<(PathBuf, usize)> = std::fs::read_dir(dir)
        .unwrap()
        .map(|e| e.unwrap().path())
        .filter(|p| p.extension().is_some_and(|e| e == "c3d"))
        .map(|p| {
            let n = expressd::formats::read_c3d_file(&p).unwrap().take.frames();
            (p, n)
        })
        .collect();
    v.sort_by_key(|(p, n)| (std::cmp::Reverse(*n), p.clone()));
    v
}

/// `expressd solve` of a take: each frame's weights.
fn solve(a: &StageAssets, take: &Path, dir: &Path) -> Vec<Vec<f32>> {
    let csv = dir.join(format!(
        "{}.csv",
        take.file_stem().unwrap().to_string_lossy()
    ));
    let out = std::process::Command::new(common::bin())
        .args(["solve", "--rig"])
        .arg(&a.rig)
        .arg(take)
        .arg("-o")
        .arg(&csv)
        .output()
        .unwrap();
    assert!(
        out.status.success(),
        "{}",
        String::from_utf8_lossy(&out.stderr)
    );
    std::fs::read_to_string(&csv)
        .unwrap()
        .lines()
        .skip(1)
        .map(|l| l.split(',').skip(2).map(|v| v.parse().unwrap()).collect())
        .collect()
}

/// Pearson correlation of `a` with `b` shifted by the best lag (b's frame k against a's
/// frame k + lag), over lags up to `max_lag`.
fn best_correlation(a: &[f32], b: &[f32], max_lag: usize) -> f64 {
    let mut best = f64::NEG_INFINITY;
    for lag in 0..=max_lag.min(a.len().saturating_sub(b.len().min(a.len()))) {
        let n = b.len().min(a.len() - lag);
        if n < 60 {
            continue;
        }
        let (x, y) = (&a[lag..lag + n], &b[..n]);
        let mx = x.iter().map(|&v| v as f64).sum::<f64>() / n as f64;
        let my = y.iter().map(|&v| v as f64).sum::<f64>() / n as f64;
        let (mut sxy, mut sxx, mut syy) = (0.0, 0.0, 0.0);
        for k in 0..n {
            let (dx, dy) = (x[k] as f64 - mx, y[k] as f64 - my);
            sxy += dx * dy;
            sxx += dx * dx;
            syy += dy * dy;
        }
        if sxx > 0.0 && syy > 0.0 {
            best = best.max(sxy / (sxx * syy).sqrt());
        }
    }
    best
}

/// How well one actor's jawOpen (sent at 60 Hz) follows each take's offline solve (120 Hz,
/// averaged in pairs), at the best lag.
fn jaw_correlations(sent: &[Vec<f32>], solved: &[Vec<Vec<f32>>], jaw: usize) -> Vec<f64> {
    let series: Vec<f32> = sent.iter().map(|w| w[jaw]).collect();
    solved
        .iter()
        .map(|s| {
            let at60: Vec<f32> = s
                .chunks(2)
                .map(|p| p.iter().map(|w| w[jaw]).sum::<f32>() / p.len() as f32)
                .collect();
            best_correlation(&series, &at60, 120)
        })
        .collect()
}

/// Actor `name` follows take `own` (correlation over 0.8) far better than every other take.
fn assert_follows(name: &str, own: usize, c: &[f64]) {
    for (j, other) in c.iter().enumerate() {
        if j != own {
            assert!(
                c[own] > 0.8 && c[own] > other + 0.2,
                "actor {name}: correlation with its take {:.3}, with take {} {other:.3}",
                c[own],
                j + 1
            );
        }
    }
}

fn replay(to: std::net::SocketAddr, take: &Path, stream: u32) -> Kill {
    replay_with(to, take, stream, &[])
}

fn replay_with(to: std::net::SocketAddr, take: &Path, stream: u32, more: &[&str]) -> Kill {
    Kill(
        std::process::Command::new(common::bin())
            .arg("replay")
            .arg(take)
            .args(["--to", &to.to_string(), "--stream-id", &stream.to_string()])
            .args(more)
            .stdout(std::process::Stdio::null())
            .spawn()
            .unwrap(),
    )
}

fn actor(name: &str, stream: u32, emotion: &str, intensity: f64, port: u16) -> String {
    format!(
        "[[actor]]\nname = \"{name}\"\nstream_id = {stream}\nexpression = \"{emotion}\"\nintensity = {intensity:?}\n[[actor.output]]\ntargets = [\"127.0.0.1:{port}\"]\nrate_hz = 60.0\n"
    )
}

fn config(a: &StageAssets, threads: usize, actors: &[String]) -> String {
    format!(
        "[input]\nbind = \"127.0.0.1:0\"\n[model]\npath = {:?}\n[rig]\npath = {:?}\n[control]\nlisten = \"127.0.0.1:0\"\n[output]\ntargets = [\"127.0.0.1:9\"]\n[log]\nstatus_interval_s = 0.5\n[realtime]\nthreads = {threads}\n{}",
        a.model.to_str().unwrap(),
        a.rig.to_str().unwrap(),
        actors.join("")
    )
}

fn send_control(to: std::net::SocketAddr, addr: &str, args: Vec<rosc::OscType>) {
    let m = rosc::OscPacket::Message(rosc::OscMessage {
        addr: addr.into(),
        args,
    });
    let s = UdpSocket::bind("127.0.0.1:0").unwrap();
    s.send_to(&rosc::encoder::encode(&m).unwrap(), to).unwrap();
}

/// Sets an actor's intensity by OSC and waits for its status line to show it.
fn set_intensity(d: &mut Served, ctl: std::net::SocketAddr, name: &str, emotion: &str, v: f32) {
    let addr = format!("/expressd/{name}/intensity");
    send_control(ctl, &addr, vec![rosc::OscType::Float(v)]);
    let (who, shows) = (
        format!("expressd: actor {name} "),
        format!("expression {emotion} {v:.2}"),
    );
    d.wait_line(
        |l| l.starts_with(&who) && l.ends_with(&shows),
        Duration::from_secs(5),
    )
    .unwrap_or_else(|| panic!("actor {name}'s status line shows no {shows}"));
}

/// An actor's stop line: frames in, out, dropped, late.
fn stop_figures(log: &str, name: &str) -> (u64, u64, u64, u64) {
    let l = log
        .lines()
        .find(|l| l.starts_with(&format!("expressd: actor {name}: ")) && l.contains(" frames in"))
        .unwrap_or_else(|| panic!("no stop line for actor {name}: {log}"));
    let n = |what: &str| -> u64 {
        let before = l.split(what).next().unwrap();
        before
            .rsplit([' ', ','])
            .find(|w| !w.is_empty())
            .unwrap()
            .parse()
            .unwrap_or_else(|_| panic!("{what} in {l}"))
    };
    (n(" frames in"), n(" out"), n(" dropped"), n(" late"))
}

#[test]
fn three_actors_on_one_port_each_get_their_own_stream_and_a_fourth_joins_on_sighup() {
    let _one = common::serial();
    let a = StageAssets::get();
    let dir = tempfile::tempdir().unwrap();
    let takes = takes(a);
    let socks = sinks(4);
    let port = |k: usize| socks[k].local_addr().unwrap().port();
    let three = vec![
        actor("ana", 1, "happy", 0.4, port(0)),
        actor("bob", 2, "sad", 0.7, port(1)),
        actor("cy", 3, "angry", 0.2, port(2)),
    ];
    // Two synthesis threads: ana and cy on one, bob on the other.
    let mut d = Served::start_text(&config(a, 2, &three), &[]);
    let start = start_line(&d);
    assert!(
        start.contains("3 actors on 2 synthesis threads (2, 1 actors each)")
            && start.contains("ana (stream 1, happy 0.40 in marker space, to 127.0.0.1:")
            && start.contains("bob (stream 2, sad 0.70")
            && start.contains("cy (stream 3, angry 0.20"),
        "{start}"
    );
    let ctl = common::control_addr(&d);
    let solved: Vec<Vec<Vec<f32>>> = (0..3).map(|k| solve(a, &takes[k].0, dir.path())).collect();
    let players: Vec<Kill> = (0..3)
        .map(|k| replay(d.input, &takes[k].0, k as u32 + 1))
        .collect();
    // Each actor's output, on its own target, while the takes play.
    let shapes = a.shapes.len();
    let seconds = takes[0].1 as f64 / 120.0 + 1.5;
    let until = Instant::now() + Duration::from_secs_f64(seconds);
    let (got, hup_seen) = std::thread::scope(|s| {
        let readers: Vec<_> = socks[..3]
            .iter()
            .map(|sock| {
                s.spawn(move || {
                    let t0 = Instant::now();
                    let f = common::collect_vmc(sock, until, shapes);
                    (f, t0.elapsed().as_secs_f64())
                })
            })
            .collect();
        // Mid-stream, once every actor's frames flow: a fourth actor joins on SIGHUP.
        for name in ["ana", "bob", "cy"] {
            d.wait_line(
                |l| l.starts_with(&format!("expressd: actor {name} ")) && !l.contains(" in 0/s"),
                Duration::from_secs(5),
            )
            .unwrap_or_else(|| panic!("actor {name} gets no frames"));
        }
        let mut four = three.clone();
        four.push(actor("dee", 4, "happy", 1.0, port(3)));
        let hup = d.reload(&config(a, 2, &four));
        (
            readers
                .into_iter()
                .map(|r| r.join().unwrap())
                .collect::<Vec<_>>(),
            hup,
        )
    });
    drop(players);
    assert!(hup_seen.contains("actor dee added"), "{hup_seen}");
    // Each actor's output follows its own take's motion (the offline solve at intensity 0)
    // far better than the others' (the expression is added on top).
    let jaw = a.shape("jawOpen");
    for (k, name) in ["ana", "bob", "cy"].iter().enumerate() {
        let (frames, secs) = &got[k];
        let rate = frames.len() as f64 / secs;
        assert!(
            (55.0..=62.0).contains(&rate),
            "actor {name}: {} frames in {secs:.1} s is not the output rate 60 Hz",
            frames.len()
        );
        let c = jaw_correlations(frames, &solved, jaw);
        eprintln!(
            "actor {name}: {} frames at {rate:.1} Hz, correlation with the takes {c:.3?}",
            frames.len()
        );
        assert_follows(name, k, &c);
    }
    // The fourth actor's stream reaches the fourth target.
    let dee = replay(d.input, &takes[3].0, 4);
    let f = common::collect_vmc(
        &socks[3],
        Instant::now() + Duration::from_secs_f64(takes[3].1 as f64 / 120.0 + 0.5),
        shapes,
    );
    drop(dee);
    assert!(
        f.iter().any(|w| w[jaw] > 0.05),
        "actor dee's target gets its motion ({} frames)",
        f.len()
    );

    // A control message to one actor changes that actor only.
    d.drain();
    set_intensity(&mut d, ctl, "bob", "sad", 0.0);
    let others: Vec<String> = ["ana", "cy"]
        .iter()
        .map(|n| {
            d.wait_line(
                |l| l.starts_with(&format!("expressd: actor {n} ")),
                Duration::from_secs(2),
            )
            .unwrap()
        })
        .collect();
    assert!(
        others[0].ends_with("expression happy 0.40"),
        "{}",
        others[0]
    );
    assert!(
        others[1].ends_with("expression angry 0.20"),
        "{}",
        others[1]
    );
    // One that names no actor on the stage is counted and named.
    send_control(
        ctl,
        "/expressd/zed/intensity",
        vec![rosc::OscType::Float(0.5)],
    );
    d.wait_line(
        |l| l.contains("names actor \"zed\", which is not on the stage"),
        Duration::from_secs(3),
    )
    .expect("the unknown actor is named");

    let log = d.stop();
    // Not a frame of the three lost to the reload, nor of the fourth.
    for (k, name) in ["ana", "bob", "cy", "dee"].iter().enumerate() {
        let (fin, out, dropped, late) = stop_figures(&log, name);
        eprintln!("actor {name}: {fin} in, {out} out, {dropped} dropped, {late} late");
        assert_eq!(
            (fin, dropped, late),
            (takes[k].1 as u64, 0, 0),
            "actor {name}: frames in, dropped, late"
        );
        assert!(out > 0);
    }
}

#[test]
fn an_actors_calibration_and_intensity_survive_a_sigkill() {
    let _one = common::serial();
    let a = StageAssets::get();
    let dir = tempfile::tempdir().unwrap();
    let state = dir.path().join("state");
    let osc = UdpSocket::bind("127.0.0.1:0").unwrap();
    let text = format!(
        "{}[state]\ndir = {:?}\n",
        common::stage_config(
            a,
            osc.local_addr().unwrap().port(),
            0.0,
            &[("control", "listen = \"127.0.0.1:0\"")]
        ),
        state.to_str().unwrap()
    );
    let shapes = a.shapes.len();
    let first_frames = |d: &Served| {
        let _still = d.replay_loop(&a.still);
        // Skip the first frames (easing in); take a second of the held face.
        let _ = common::collect_vmc(&osc, Instant::now() + Duration::from_millis(700), shapes);
        common::collect_vmc(&osc, Instant::now() + Duration::from_millis(800), shapes)
    };
    let biggest = |f: &[Vec<f32>]| {
        f.iter()
            .flat_map(|w| w.iter().copied())
            .fold(0f32, |m, v| m.max(v.abs()))
    };
    // Before: the still face at intensity 1, uncalibrated.
    let mut d = Served::start_text(&text, &[]);
    let ctl = common::control_addr(&d);
    let before = first_frames(&d);
    assert!(!before.is_empty());
    // Intensity 0 and a calibration on the still face: the output goes to zero.
    let player = d.replay_loop(&a.still);
    let _ = common::collect_vmc(&osc, Instant::now() + Duration::from_millis(500), shapes);
    send_control(ctl, "/expressd/intensity", vec![rosc::OscType::Float(0.0)]);
    send_control(ctl, "/expressd/calibrate", vec![]);
    let file = state.join("default.json");
    // Ready when the state file holds both.
    let deadline = Instant::now() + Duration::from_secs(5);
    let saved = loop {
        if let Ok(t) = std::fs::read_to_string(&file) {
            let v: serde_json::Value = serde_json::from_str(&t).unwrap();
            let calibrated = v["calibration"]
                .as_array()
                .is_some_and(|c| c.iter().any(|x| x.as_f64().unwrap() != 0.0));
            if v["mix"]["happy"].as_f64() == Some(0.0) && calibrated {
                break v;
            }
        }
        assert!(
            Instant::now() < deadline,
            "no state written: {}",
            d.log.join("\n")
        );
        std::thread::sleep(Duration::from_millis(50));
    };
    assert_eq!(saved["actor"], "default");
    drop(player);
    d.signal("KILL");
    let _ = d.child.wait();
    drop(d);

    // Started again: the same calibration and intensity from the first frames on.
    let d = Served::start_text(&text, &[]);
    let start = d.log.iter().find(|l| l.contains("listening")).unwrap();
    assert!(
        start.contains("expression in marker space: happy 0.00"),
        "{start}"
    );
    assert!(
        d.log
            .iter()
            .any(|l| l.contains("restored") && l.contains("default.json")),
        "{}",
        d.log.join("\n")
    );
    let after = first_frames(&d);
    assert!(!after.is_empty());
    eprintln!(
        "still face: peak weight {:.3} before, {:.3} restored",
        biggest(&before),
        biggest(&after)
    );
    assert!(
        biggest(&before) > 0.05 && biggest(&after) < 0.02,
        "uncalibrated at intensity 1 the still face peaks at {:.3}; restored (calibrated, intensity 0) at {:.3}",
        biggest(&before),
        biggest(&after)
    );
    d.stop();

    // A damaged state file is named, set aside, and the actor starts from its configuration.
    std::fs::write(&file, "{ not json").unwrap();
    let d = Served::start_text(&text, &[]);
    assert!(
        d.log
            .iter()
            .any(|l| l.contains("default.json") && l.contains("set aside")),
        "{}",
        d.log.join("\n")
    );
    let start = d.log.iter().find(|l| l.contains("listening")).unwrap();
    assert!(
        start.contains("expression in marker space: happy 1.00"),
        "{start}"
    );
    assert!(state.join("default.json.corrupt").exists());
    d.stop();
}

/// Bob's status lines for `secs` seconds, each within 1.5 s of the last and each with his
/// frames coming in at their rate: nothing else that happens holds up his input.
fn bob_flows(d: &mut Served, secs: f64, while_: &str) {
    let until = Instant::now() + Duration::from_secs_f64(secs);
    let mut rounds = 0;
    while Instant::now() < until {
        let l = d
            .wait_line(
                |l| l.starts_with("expressd: actor bob "),
                Duration::from_millis(1500),
            )
            .unwrap_or_else(|| {
                panic!(
                    "no status line for 1.5 s while {while_}: {}",
                    d.log.join("\n")
                )
            });
        let rate: f64 = l
            .split(" in ")
            .nth(1)
            .and_then(|r| r.split('/').next())
            .and_then(|r| r.parse().ok())
            .unwrap_or_else(|| panic!("no input rate in {l}"));
        assert!(rate > 60.0, "bob's frames stop while {while_}: {l}");
        rounds += 1;
    }
    assert!(
        rounds as f64 >= secs * 2.0 - 2.0,
        "{rounds} status rounds in {secs} s"
    );
}

/// What the state writer writes into the FIFO that stands for its temporary file (it cannot
/// sync a FIFO, and so fails, and says so).
fn read_fifo(fifo: &Path) -> serde_json::Value {
    use std::io::Read;
    use std::os::unix::fs::OpenOptionsExt;
    let mut f = std::fs::OpenOptions::new()
        .read(true)
        .custom_flags(libc::O_NONBLOCK)
        .open(fifo)
        .unwrap();
    let mut got = Vec::new();
    let end = Instant::now() + Duration::from_secs(5);
    loop {
        let mut buf = [0u8; 4096];
        match f.read(&mut buf) {
            Ok(0) if !got.is_empty() => break,
            Ok(n) => got.extend_from_slice(&buf[..n]),
            Err(e) if e.kind() == std::io::ErrorKind::WouldBlock => {}
            Err(e) => panic!("{e}"),
        }
        assert!(Instant::now() < end, "the state writer never wrote");
        std::thread::sleep(Duration::from_millis(10));
    }
    serde_json::from_slice(&got).unwrap()
}

/// Makes the state writer's temporary file for `actor` a FIFO: its next write waits there
/// until [`read_fifo`].
fn fifo_for(state: &Path, d: &Served, actor: &str) -> PathBuf {
    let fifo = state.join(format!(".{actor}.json.{}.tmp", d.child.id()));
    let made = std::process::Command::new("mkfifo")
        .arg(&fifo)
        .status()
        .unwrap();
    assert!(made.success(), "mkfifo");
    fifo
}

/// Waits (up to 5 s) for `actor`'s state file to have `want` as its happy intensity.
fn saved_happy(state: &Path, actor: &str, want: f32) {
    let end = Instant::now() + Duration::from_secs(5);
    loop {
        let v: Option<serde_json::Value> = std::fs::read(state.join(format!("{actor}.json")))
            .ok()
            .and_then(|b| serde_json::from_slice(&b).ok());
        let happy = v.as_ref().and_then(|v| v["mix"]["happy"].as_f64());
        if happy.is_some_and(|h| (h - f64::from(want)).abs() < 1e-6) {
            return;
        }
        assert!(
            Instant::now() < end,
            "{actor}.json has {happy:?}, not {want}"
        );
        std::thread::sleep(Duration::from_millis(20));
    }
}

/// Ana (stream 1, happy 0.4) and bob (stream 2, sad 0.7), keeping their state in a folder of
/// their own, each stream replayed in a loop: started, once bob's frames come in.
struct AnaBob {
    d: Served,
    ctl: std::net::SocketAddr,
    state: PathBuf,
    /// The configuration with ana on this stream.
    with: Box<dyn Fn(u32) -> String>,
    _players: Vec<Kill>,
    _sinks: Vec<UdpSocket>,
    _dir: tempfile::TempDir,
}

fn ana_and_bob() -> AnaBob {
    let a = StageAssets::get();
    let dir = tempfile::tempdir().unwrap();
    let state = dir.path().join("state");
    std::fs::create_dir_all(&state).unwrap();
    let sinks = sinks(2);
    let ports: Vec<u16> = sinks
        .iter()
        .map(|s| s.local_addr().unwrap().port())
        .collect();
    let folder = state.clone();
    let with = move |ana_stream: u32| {
        let two = vec![
            actor("ana", ana_stream, "happy", 0.4, ports[0]),
            actor("bob", 2, "sad", 0.7, ports[1]),
        ];
        format!(
            "{}[state]\ndir = {:?}\n",
            config(a, 1, &two),
            folder.to_str().unwrap()
        )
    };
    let mut d = Served::start_text(&with(1), &[]);
    let ctl = common::control_addr(&d);
    let takes = takes(a);
    let players: Vec<Kill> = (0..2)
        .map(|k| replay_with(d.input, &takes[k].0, k as u32 + 1, &["--loop"]))
        .collect();
    d.wait_line(
        |l| l.starts_with("expressd: actor bob ") && !l.contains(" in 0/s"),
        Duration::from_secs(5),
    )
    .expect("bob's frames come in");
    AnaBob {
        d,
        ctl,
        state,
        with: Box::new(with),
        _players: players,
        _sinks: sinks,
        _dir: dir,
    }
}

/// The state file is synced to disk, which on a disk busy with other work takes seconds. Here
/// the write never ends until the test lets it: the state writer's temporary file is a FIFO,
/// which cannot be opened for writing until someone reads it. Meanwhile frames still come in
/// and the status line still comes every half second, each actor's own lines too. The write
/// then fails (a FIFO cannot be synced), is named, and is tried again: the next one keeps the
/// state. Twice, with a plain change between.
#[test]
fn a_state_write_that_takes_long_holds_up_neither_frames_nor_the_status_line() {
    let _one = common::serial();
    // (The bindings keep the players, sinks and folder for the whole test.)
    let AnaBob {
        mut d,
        ctl,
        state,
        _players,
        _sinks,
        _dir,
        ..
    } = ana_and_bob();
    for (round, value) in [(1, 0.25), (2, 0.1)] {
        let fifo = fifo_for(&state, &d, "ana");
        // Ana's intensity changes: within a second the writer opens the FIFO, and stays there.
        set_intensity(&mut d, ctl, "ana", "happy", value);
        bob_flows(
            &mut d,
            3.0,
            &format!("ana's state is written (round {round})"),
        );
        let written = read_fifo(&fifo);
        assert_eq!(written["actor"], "ana");
        let happy = written["mix"]["happy"].as_f64().unwrap();
        assert!((happy - f64::from(value)).abs() < 1e-6, "{written}");
        d.wait_line(
            |l| l.contains("actor ana: cannot keep its state") && l.contains("ana.json"),
            Duration::from_secs(5),
        )
        .unwrap_or_else(|| panic!("the failed write is named (round {round})"));
        // The failed write took its temporary file with it: the next try keeps the state.
        d.wait_line(
            |l| l.contains("actor ana: its state is kept again"),
            Duration::from_secs(5),
        )
        .unwrap_or_else(|| panic!("the state is written again (round {round})"));
        assert!(!fifo.exists());
        saved_happy(&state, "ana", value);
        if round == 1 {
            // A plain change between the two: written within a second, nothing said.
            set_intensity(&mut d, ctl, "ana", "happy", 0.6);
            saved_happy(&state, "ana", 0.6);
        }
    }
    let log = d.stop();
    assert_eq!(
        log.matches("actor ana: cannot keep its state").count(),
        2,
        "{log}"
    );
}

/// A reload that replaces an actor writes her state first and waits for it (her successor
/// restores it). With that write slow, the reload waits, and the other actors do not: bob's
/// frames keep coming and a control message to him is taken. Once the write is done, ana is
/// replaced and starts from the state she had.
#[test]
fn a_reload_waiting_on_a_slow_state_write_holds_up_no_other_actor() {
    let _one = common::serial();
    let AnaBob {
        mut d,
        ctl,
        state,
        with,
        _players,
        _sinks,
        _dir,
    } = ana_and_bob();
    let fifo = fifo_for(&state, &d, "ana");
    set_intensity(&mut d, ctl, "ana", "happy", 0.3);
    // Ana moves to stream 3: a reload replaces her, and first waits for her state's write.
    std::fs::write(&d.config, with(3)).unwrap();
    d.signal("HUP");
    bob_flows(&mut d, 2.0, "a reload waits on ana's state");
    set_intensity(&mut d, ctl, "bob", "sad", 0.2);
    bob_flows(&mut d, 1.0, "a reload waits on ana's state");
    assert!(
        !d.log.iter().any(|l| l.contains("actor ana replaced")),
        "the reload did not wait for ana's state: {}",
        d.log.join("\n")
    );
    let written = read_fifo(&fifo);
    assert!((written["mix"]["happy"].as_f64().unwrap() - 0.3).abs() < 1e-6);
    d.wait_line(
        |l| l.contains("reloaded") && l.contains("actor ana replaced"),
        Duration::from_secs(5),
    )
    .unwrap_or_else(|| panic!("no reload line: {}", d.log.join("\n")));
    saved_happy(&state, "ana", 0.3);
    // The new ana (no frames on stream 3 yet) has the intensity the old one had.
    d.wait_line(
        |l| l.starts_with("expressd: actor ana ") && l.ends_with("expression happy 0.30"),
        Duration::from_secs(5),
    )
    .unwrap_or_else(|| panic!("ana restored: {}", d.log.join("\n")));
    // A second reload (ana back on stream 1), with nothing slow: at once.
    std::fs::write(&d.config, with(1)).unwrap();
    d.signal("HUP");
    d.wait_line(
        |l| l.contains("reloaded") && l.contains("actor ana replaced"),
        Duration::from_secs(5),
    )
    .unwrap_or_else(|| panic!("no second reload line: {}", d.log.join("\n")));
    d.wait_line(
        |l| l.starts_with("expressd: actor ana ") && !l.contains(" in 0/s"),
        Duration::from_secs(5),
    )
    .expect("ana's frames come in on stream 1 again");
    d.stop();
}

#[test]
fn bad_stages_are_refused_at_check_naming_the_actor() {
    let a = StageAssets::get();
    let dir = tempfile::tempdir().unwrap();
    let cases: Vec<(String, &str)> = vec![
        (
            format!(
                "{}{}",
                actor("ana", 1, "happy", 0.4, 9),
                actor("bob", 1, "sad", 0.4, 9)
            ),
            "actors \"ana\" and \"bob\" both claim stream 1",
        ),
        (
            format!(
                "{}{}",
                actor("ana", 1, "happy", 0.4, 9),
                actor("ana", 2, "sad", 0.4, 9)
            ),
            "two actors are named \"ana\"",
        ),
        (actor("a b", 1, "happy", 0.4, 9), "an actor's name is"),
        (
            format!(
                "{}rig = \"{}\"\n",
                actor("ana", 1, "happy", 0.4, 9).replace(
                    "[[actor.output]]\ntargets = [\"127.0.0.1:9\"]\nrate_hz = 60.0\n",
                    ""
                ),
                dir.path().join("missing.rig.json").display()
            ),
            "missing.rig.json",
        ),
        (
            actor("ana", 1, "nosuch", 0.4, 9),
            "actor ana: the model has no emotion \"nosuch\"",
        ),
    ];
    for (k, (actors, says)) in cases.iter().enumerate() {
        let cfg = dir.path().join(format!("c{k}.toml"));
        std::fs::write(&cfg, config(a, 1, std::slice::from_ref(actors))).unwrap();
        let out = common::output_within(
            std::process::Command::new(common::bin())
                .args(["serve", "--check", "--config"])
                .arg(&cfg),
            30.0,
        );
        let err = String::from_utf8_lossy(&out.stderr);
        assert_eq!(out.status.code(), Some(2), "case {k}: {err}");
        assert!(err.contains(says), "case {k}: wanted {says:?} in {err}");
    }
}

/// On Vicon input each actor takes its own subject's markers; a subject no actor claims is
/// named once and counted as unclaimed.
#[test]
fn vicon_subjects_pick_their_actors() {
    let _one = common::serial();
    let a = StageAssets::get();
    let (_server, at) = common::vicon_server(&a.take, &["--loop", "--subject", "Ana"]);
    let socks = sinks(2);
    let vicon = |actors: &[(&str, &str, u16)]| {
        let mut t = config(a, 1, &[]).replace(
            "[input]\nbind = \"127.0.0.1:0\"\n",
            &format!("[input]\nbind = \"127.0.0.1:0\"\nformat = \"vicon\"\nserver = \"{at}\"\n"),
        );
        for (name, subject, port) in actors {
            t += &format!(
                "[[actor]]\nname = \"{name}\"\nvicon_subject = \"{subject}\"\n[[actor.output]]\ntargets = [\"127.0.0.1:{port}\"]\n"
            );
        }
        t
    };
    let port = |k: usize| socks[k].local_addr().unwrap().port();
    let mut d = Served::start_text(
        &vicon(&[("ana", "Ana", port(0)), ("bob", "Bob", port(1))]),
        &[],
    );
    let jaw = a.shape("jawOpen");
    let shapes = a.shapes.len();
    let (ana, bob) = std::thread::scope(|s| {
        let until = Instant::now() + Duration::from_secs(3);
        let r: Vec<_> = socks
            .iter()
            .map(|sock| s.spawn(move || common::collect_vmc(sock, until, shapes)))
            .collect();
        let mut r = r.into_iter().map(|h| h.join().unwrap());
        (r.next().unwrap(), r.next().unwrap())
    });
    assert!(
        ana.iter().any(|w| w[jaw] > 0.05),
        "ana moves ({} frames)",
        ana.len()
    );
    assert!(
        !bob.is_empty() && bob.iter().all(|w| w.iter().all(|v| *v == 0.0)),
        "bob, whose subject is not streamed, stays neutral"
    );
    let bob_status = d
        .wait_line(
            |l| l.starts_with("expressd: actor bob "),
            Duration::from_secs(3),
        )
        .unwrap();
    assert!(
        bob_status.contains(" in 0/s") && bob_status.contains("(subject Bob)"),
        "{bob_status}"
    );
    let log = d.stop();
    assert!(!log.contains("unclaimed"), "{log}");

    let mut d = Served::start_text(
        &vicon(&[("bob", "Bob", port(1)), ("cy", "Cy", port(0))]),
        &[],
    );
    d.wait_line(
        |l| l.contains("Vicon subject \"Ana\" is no actor's") && l.contains("unclaimed"),
        Duration::from_secs(5),
    )
    .unwrap_or_else(|| panic!("{}", d.log.join("\n")));
    let status = d
        .wait_line(|l| l.contains("ignored unclaimed "), Duration::from_secs(3))
        .unwrap_or_else(|| panic!("{}", d.log.join("\n")));
    assert!(status.contains("actors 2"), "{status}");
    d.stop();
}

/// The serial fader's `name=value` lines move the actor whose `fader` is that name, and only
/// that actor; a name that is no actor's fader and no emotion is named once.
#[test]
fn a_named_fader_line_moves_its_actor_only() {
    let _one = common::serial();
    if !common::tool("socat") {
        return;
    }
    let a = StageAssets::get();
    let dir = tempfile::tempdir().unwrap();
    let (dev, feed) = (dir.path().join("ttyFader"), dir.path().join("ttyFeed"));
    let _socat = common::pty_pair(&dev, &feed);
    let actors = [
        format!(
            "{}fader = \"ana\"\n",
            actor("ana", 1, "happy", 0.1, 9)
                .split("[[actor.output]]")
                .next()
                .unwrap()
        ),
        format!(
            "{}fader = \"bob\"\n",
            actor("bob", 2, "sad", 0.2, 9)
                .split("[[actor.output]]")
                .next()
                .unwrap()
        ),
    ];
    // A table after the [[actor]] tables is top-level again.
    let text = format!(
        "{}[fader]\ndevice = {:?}\n",
        config(a, 1, &actors),
        dev.to_str().unwrap()
    );
    let mut d = Served::start_text(&text, &[]);
    d.wait_line(
        |l| l.contains("fader") && l.contains("open"),
        Duration::from_secs(10),
    )
    .expect("the daemon says the fader is open");
    // Readings count from 2 s after the port opens (boards reset when it opens).
    std::thread::sleep(Duration::from_millis(2200));
    let mut w = std::fs::OpenOptions::new().write(true).open(&feed).unwrap();
    let mut expect = [("ana", "happy 0.10"), ("bob", "sad 0.20")];
    for (line, who, value) in [
        ("ana=0.8", 0, "happy 0.80"),
        ("bob=512", 1, "sad 0.50"),
        ("ana=0.3", 0, "happy 0.30"),
    ] {
        use std::io::Write;
        w.write_all(format!("{line}\r\n").as_bytes()).unwrap();
        w.flush().unwrap();
        expect[who].1 = value;
        d.drain();
        // The next round of status lines shows both actors as they now are.
        let name = expect[who].0;
        d.wait_line(
            |l| l.starts_with(&format!("expressd: actor {name} ")) && l.ends_with(value),
            Duration::from_secs(3),
        )
        .unwrap_or_else(|| panic!("{line}: {}", d.log.join("\n")));
        for (n, v) in expect {
            let l = d
                .wait_line(
                    |l| l.starts_with(&format!("expressd: actor {n} ")),
                    Duration::from_secs(5),
                )
                .unwrap_or_else(|| panic!("after {line}, no line for {n}: {}", d.log.join("\n")));
            assert!(l.ends_with(&format!("expression {v}")), "after {line}: {l}");
        }
    }
    {
        use std::io::Write;
        w.write_all(b"zed=0.5\r\n").unwrap();
        w.flush().unwrap();
    }
    d.wait_line(
        |l| l.contains("\"zed\" is no actor's fader and no emotion"),
        Duration::from_secs(3),
    )
    .unwrap_or_else(|| panic!("{}", d.log.join("\n")));
    d.stop();
}

#[test]
fn an_actor_removed_on_sighup_keeps_its_last_state() {
    let _one = common::serial();
    // Bob's intensity is set, and bob is removed by a reload well inside the second the state
    // writer waits between writes: his file holds the value he had when he left. Twice: the
    // second time he comes back (restored from that file), is set again and removed again.
    let a = StageAssets::get();
    let dir = tempfile::tempdir().unwrap();
    let state = dir.path().join("state");
    let both = [
        actor("ana", 1, "happy", 0.5, 9),
        actor("bob", 2, "angry", 0.2, 9),
    ];
    let text = |actors: &[String]| {
        format!(
            "{}[monitor]\nlisten = \"127.0.0.1:0\"\n[state]\ndir = {:?}\n",
            config(a, 1, actors),
            state.to_str().unwrap()
        )
    };
    let mut d = Served::start_text(&text(&both), &[]);
    let ctl = common::control_addr(&d);
    let mon = common::monitor_addr(&mut d);
    let bob_file = state.join("bob.json");
    for (round, value) in [(1, 0.77f32), (2, 0.31)] {
        if round == 2 {
            // Bob comes back, restored from what he had when he left.
            let l = d.reload(&text(&both));
            assert!(l.contains("actor bob added"), "{l}");
            d.wait_line(
                |l| l.starts_with("expressd: actor bob ") && l.ends_with("angry 0.77"),
                Duration::from_secs(5),
            )
            .unwrap_or_else(|| panic!("bob was not restored: {}", d.log.join("\n")));
        }
        send_control(
            ctl,
            "/expressd/bob/intensity",
            vec![rosc::OscType::Float(value)],
        );
        // The moment the daemon shows it (the synthesis thread has it), bob goes.
        let t0 = Instant::now();
        loop {
            let (_, body) = common::http(mon, "GET", "/api/status", "", "");
            let v: serde_json::Value = serde_json::from_str(&body).unwrap();
            let bob = v["actors"]
                .as_array()
                .unwrap()
                .iter()
                .find(|x| x["name"] == "bob");
            if bob.and_then(|b| b["intensity"].as_f64()) == Some(value as f64) {
                break;
            }
            assert!(
                t0.elapsed() < Duration::from_secs(3),
                "bob never read {value}: {v}"
            );
            std::thread::sleep(Duration::from_millis(5));
        }
        let l = d.reload(&text(&both[..1]));
        assert!(l.contains("actor bob removed"), "{l}");
        let saved: serde_json::Value =
            serde_json::from_str(&std::fs::read_to_string(&bob_file).unwrap()).unwrap();
        assert_eq!(
            saved["mix"]["angry"].as_f64().map(|x| x as f32),
            Some(value),
            "round {round}: bob's file: {saved}"
        );
    }
    d.stop();
}

/// On NatNet input each actor takes its own asset's marker set (two Motive assets, "Ana" and
/// "Bob", each replaying its own take into one port): each actor's output follows its own
/// take's motion; an actor whose asset is not streamed stays neutral and gets no frames; frames
/// carrying no actor's asset are counted as unclaimed and named with the assets they carry.
#[test]
fn natnet_assets_pick_their_actors() {
    let _one = common::serial();
    let a = StageAssets::get();
    let dir = tempfile::tempdir().unwrap();
    let takes = takes(a);
    let socks = sinks(3);
    let port = |k: usize| socks[k].local_addr().unwrap().port();
    let natnet = |actors: &[(&str, &str, u16)]| {
        let mut t = config(a, 1, &[]).replace(
            "[input]\nbind = \"127.0.0.1:0\"\n",
            "[input]\nbind = \"127.0.0.1:0\"\nformat = \"natnet\"\n",
        );
        for (name, asset, port) in actors {
            t += &format!(
                "[[actor]]\nname = \"{name}\"\nnatnet_asset = \"{asset}\"\nintensity = 0.0\n[[actor.output]]\ntargets = [\"127.0.0.1:{port}\"]\nrate_hz = 60.0\n"
            );
        }
        t
    };
    let mut d = Served::start_text(
        &natnet(&[
            ("ana", "Ana", port(0)),
            ("bob", "Bob", port(1)),
            ("cy", "Cy", port(2)),
        ]),
        &[],
    );
    let send = |take: &Path, asset: &str, to: std::net::SocketAddr| {
        Kill(
            std::process::Command::new(common::bin())
                .arg("replay")
                .arg(take)
                .args([
                    "--format",
                    "natnet",
                    "--subject",
                    asset,
                    "--to",
                    &to.to_string(),
                ])
                .stdout(std::process::Stdio::null())
                .spawn()
                .unwrap(),
        )
    };
    let solved: Vec<Vec<Vec<f32>>> = (0..2).map(|k| solve(a, &takes[k].0, dir.path())).collect();
    let shapes = a.shapes.len();
    let jaw = a.shape("jawOpen");
    // Twice: the second time after a reload, with the senders started again (and in the other
    // order), each actor still takes its own asset.
    for run in 0..2 {
        let players = if run == 0 {
            [
                send(&takes[0].0, "Ana", d.input),
                send(&takes[1].0, "Bob", d.input),
            ]
        } else {
            d.hup();
            [
                send(&takes[1].0, "Bob", d.input),
                send(&takes[0].0, "Ana", d.input),
            ]
        };
        let until = Instant::now() + Duration::from_secs_f64(takes[0].1 as f64 / 120.0 + 1.0);
        let got: Vec<Vec<Vec<f32>>> = std::thread::scope(|s| {
            let r: Vec<_> = socks
                .iter()
                .map(|sock| s.spawn(move || common::collect_vmc(sock, until, shapes)))
                .collect();
            r.into_iter().map(|h| h.join().unwrap()).collect()
        });
        drop(players);
        for (k, name) in ["ana", "bob"].iter().enumerate() {
            let c = jaw_correlations(&got[k], &solved, jaw);
            eprintln!("run {run}: actor {name}: correlation with the takes {c:.3?}");
            assert_follows(name, k, &c);
        }
        assert!(
            !got[2].is_empty() && got[2].iter().all(|w| w.iter().all(|v| *v == 0.0)),
            "run {run}: cy, whose asset is not streamed, stays neutral"
        );
    }
    let cy = d
        .wait_line(
            |l| l.starts_with("expressd: actor cy "),
            Duration::from_secs(3),
        )
        .unwrap();
    assert!(cy.contains(" in 0/s") && cy.contains("(asset Cy)"), "{cy}");
    let log = d.stop();
    assert!(!log.contains("unclaimed"), "{log}");

    // Without Ana's actor, her frames are no actor's: counted, and her asset named.
    let mut d = Served::start_text(&natnet(&[("bob", "Bob", port(1))]), &[]);
    let _ana = send(&takes[0].0, "Ana", d.input);
    d.wait_line(
        |l| l.contains("carry no actor's asset (their assets: Ana)"),
        Duration::from_secs(5),
    )
    .unwrap_or_else(|| panic!("{}", d.log.join("\n")));
    d.wait_line(|l| l.contains("ignored unclaimed "), Duration::from_secs(3))
        .unwrap_or_else(|| panic!("{}", d.log.join("\n")));
    d.stop();
}

/// NatNet stages at `--check`: two actors on the labeled markers, or two on one asset, are
/// refused by name.
#[test]
fn natnet_stages_are_checked() {
    let a = StageAssets::get();
    let dir = tempfile::tempdir().unwrap();
    let two = |x: &str, y: &str| {
        config(a, 1, &[]).replace(
            "[input]\nbind = \"127.0.0.1:0\"\n",
            "[input]\nbind = \"127.0.0.1:0\"\nformat = \"natnet\"\n",
        ) + &format!("[[actor]]\nname = \"ana\"\n{x}[[actor]]\nname = \"bob\"\n{y}")
    };
    for (k, (text, says)) in [
        (
            two("", ""),
            "actor[1].natnet_asset: actors \"ana\" and \"bob\" both take the labeled markers",
        ),
        (
            two("natnet_asset = \"Ana\"\n", "natnet_asset = \"Ana\"\n"),
            "both claim asset \"Ana\"",
        ),
    ]
    .into_iter()
    .enumerate()
    {
        let cfg = dir.path().join(format!("n{k}.toml"));
        std::fs::write(&cfg, text).unwrap();
        let out = common::output_within(
            std::process::Command::new(common::bin())
                .args(["serve", "--check", "--config"])
                .arg(&cfg),
            30.0,
        );
        let err = String::from_utf8_lossy(&out.stderr);
        assert_eq!(out.status.code(), Some(2), "case {k}: {err}");
        assert!(err.contains(says), "case {k}: wanted {says:?} in {err}");
    }
}

/// `n` sockets for the actors' outputs.
fn sinks(n: usize) -> Vec<UdpSocket> {
    (0..n)
        .map(|_| UdpSocket::bind("127.0.0.1:0").unwrap())
        .collect()
}

/// The daemon's start line.
fn start_line(d: &Served) -> String {
    d.log
        .iter()
        .find(|l| l.contains("listening"))
        .expect("a start line")
        .clone()
}

/// The port an actor listens on, from the start line ("ana (port 127.0.0.1:PORT, ...").
fn actor_port(line: &str, name: &str) -> std::net::SocketAddr {
    line.split(&format!("{name} (port "))
        .nth(1)
        .and_then(|r| r.split([',', ')']).next())
        .and_then(|a| a.parse().ok())
        .unwrap_or_else(|| panic!("no port for actor {name}: {line}"))
}

/// Actors with input ports of their own (`[[actor]] bind`): two senders that both send stream 0
/// reach their own actors on their own ports, a third on the shared port reaches the actor
/// there; a reload keeps the ports (a sender started again after it still reaches its actor)
/// and adds a fourth actor on a port of its own, which then gets its sender's frames.
#[test]
fn actors_with_ports_of_their_own_take_every_frame_sent_there() {
    let _one = common::serial();
    let a = StageAssets::get();
    let dir = tempfile::tempdir().unwrap();
    let takes = takes(a);
    let socks = sinks(4);
    let port = |k: usize| socks[k].local_addr().unwrap().port();
    let own = |name: &str, k: usize| {
        format!(
            "[[actor]]\nname = \"{name}\"\nbind = \"127.0.0.1:0\"\nintensity = 0.0\n[[actor.output]]\ntargets = [\"127.0.0.1:{}\"]\nrate_hz = 60.0\n",
            port(k)
        )
    };
    let shared = format!(
        "[[actor]]\nname = \"cy\"\nintensity = 0.0\n[[actor.output]]\ntargets = [\"127.0.0.1:{}\"]\nrate_hz = 60.0\n",
        port(2)
    );
    let three = vec![own("ana", 0), own("bob", 1), shared];
    let mut d = Served::start_text(&config(a, 1, &three), &[]);
    let start = start_line(&d);
    let (ana, bob) = (actor_port(&start, "ana"), actor_port(&start, "bob"));
    assert!(
        ana != bob && ana != d.input && bob != d.input && start.contains("cy (first stream"),
        "{start}"
    );
    let solved: Vec<Vec<Vec<f32>>> = (0..4).map(|k| solve(a, &takes[k].0, dir.path())).collect();
    let jaw = a.shape("jawOpen");
    let shapes = a.shapes.len();
    let collect = |k: &[usize], secs: f64| -> Vec<Vec<Vec<f32>>> {
        let until = Instant::now() + Duration::from_secs_f64(secs);
        std::thread::scope(|s| {
            let r: Vec<_> = k
                .iter()
                .map(|&k| {
                    let sock = &socks[k];
                    s.spawn(move || common::collect_vmc(sock, until, shapes))
                })
                .collect();
            r.into_iter().map(|h| h.join().unwrap()).collect()
        })
    };
    // Every sender sends stream 0: only the port tells them apart.
    let players = [
        replay(ana, &takes[0].0, 0),
        replay(bob, &takes[1].0, 0),
        replay(d.input, &takes[2].0, 0),
    ];
    let got = collect(&[0, 1, 2], takes[0].1 as f64 / 120.0 + 1.0);
    drop(players);
    for (k, name) in ["ana", "bob", "cy"].iter().enumerate() {
        let c = jaw_correlations(&got[k], &solved[..3], jaw);
        eprintln!("actor {name}: correlation with the takes {c:.3?}");
        assert_follows(name, k, &c);
    }

    // A reload that adds dee on a port of its own; ana's port stays where it was.
    let mut four = three.clone();
    four.push(own("dee", 3));
    let hup = d.reload(&config(a, 1, &four));
    assert!(hup.contains("actor dee added"), "{hup}");
    // (The input side may name dee's port before the reload's line: the reload runs on a
    // thread of its own.)
    let said = d
        .log
        .iter()
        .find(|l| l.contains("actor dee: input on "))
        .cloned();
    let line = said
        .or_else(|| {
            d.wait_line(
                |l| l.contains("actor dee: input on "),
                Duration::from_secs(5),
            )
        })
        .unwrap_or_else(|| panic!("{}", d.log.join("\n")));
    let dee: std::net::SocketAddr = line
        .rsplit("input on ")
        .next()
        .unwrap()
        .trim()
        .parse()
        .unwrap();
    assert!(dee != ana && dee != bob && dee != d.input, "{line}");
    // The second time: ana's sender started again on the same port, and dee's.
    let players = [replay(ana, &takes[0].0, 0), replay(dee, &takes[3].0, 0)];
    let got = collect(&[0, 3], takes[0].1 as f64 / 120.0 + 1.0);
    drop(players);
    for (j, (k, name)) in [(0, "ana"), (3, "dee")].into_iter().enumerate() {
        let c = jaw_correlations(&got[j], &solved, jaw);
        eprintln!("after the reload: actor {name}: correlation with the takes {c:.3?}");
        assert_follows(name, k, &c);
    }
    let log = d.stop();
    for name in ["ana", "bob", "cy", "dee"] {
        let (fin, _, dropped, late) = stop_figures(&log, name);
        assert!(fin > 0 && dropped == 0 && late == 0, "{name}: {log}");
    }
    assert!(!log.contains("unclaimed"), "{log}");
}

/// Own ports at `--check`: one that is input.bind's, two actors on one port, and an output
/// sent to an actor's own port are refused by name.
#[test]
fn actor_ports_are_checked() {
    let a = StageAssets::get();
    let dir = tempfile::tempdir().unwrap();
    let check = |actors: &str| {
        // "vicon:" first: Vicon input from a server.
        let (input, actors) = match actors.strip_prefix("vicon:") {
            Some(rest) => (
                "bind = \"127.0.0.1:9100\"\nformat = \"vicon\"\nserver = \"127.0.0.1:801\"",
                rest,
            ),
            None => ("bind = \"127.0.0.1:9100\"", actors),
        };
        let text = config(a, 1, &[]).replace("bind = \"127.0.0.1:0\"", input) + actors;
        let path = dir.path().join("expressd.toml");
        std::fs::write(&path, text).unwrap();
        let out = std::process::Command::new(common::bin())
            .args(["serve", "--check", "--config"])
            .arg(&path)
            .output()
            .unwrap();
        (
            out.status.code(),
            String::from_utf8_lossy(&out.stderr).to_string(),
            String::from_utf8_lossy(&out.stdout).to_string(),
        )
    };
    let (code, _, out) = check(
        "[[actor]]\nname = \"ana\"\nbind = \"127.0.0.1:9101\"\n[[actor]]\nname = \"bob\"\nbind = \"127.0.0.1:9102\"\n",
    );
    assert_eq!(code, Some(0), "{out}");
    assert!(
        out.contains("actor ana: input on 127.0.0.1:9101, "),
        "{out}"
    );
    for (actors, says) in [
        (
            "[[actor]]\nname = \"ana\"\nbind = \"127.0.0.1:9100\"\n",
            "actor[0].bind: 127.0.0.1:9100 is input.bind's port",
        ),
        (
            "[[actor]]\nname = \"ana\"\nbind = \"127.0.0.1:9101\"\n[[actor]]\nname = \"bob\"\nbind = \"0.0.0.0:9101\"\n",
            "actor[1].bind: actors \"ana\" and \"bob\" both listen on 0.0.0.0:9101",
        ),
        (
            "[[actor]]\nname = \"ana\"\nbind = \"127.0.0.1:9101\"\n[[actor]]\nname = \"bob\"\n[[actor.output]]\ntargets = [\"127.0.0.1:9101\"]\n",
            "actor[1].output[0].targets: 127.0.0.1:9101 is this daemon's own input (actor[0].bind 127.0.0.1:9101)",
        ),
        (
            "vicon:[[actor]]\nname = \"ana\"\nbind = \"127.0.0.1:9101\"\n",
            "actor[0].bind: 127.0.0.1:9101: with input.server the frames come over the Vicon server's connection",
        ),
    ] {
        let (code, err, _) = check(actors);
        assert_eq!(code, Some(2), "{actors}: {err}");
        assert!(err.contains(says), "{actors}: {err}");
    }
}

/// A stage of many actors on one synthesis thread (twelve, a tick's work well over the 0.125 ms
/// that switches it): the thread wakes for every tick, about 120 times a second, to compute
/// each ahead of its deadline (one actor's thread at the default 60 Hz output wakes about 60
/// times: tests/monitor.rs), and every actor takes every frame of its own stream, a thirteenth
/// that joins the stage while the others stream too.
#[test]
fn a_thread_of_many_actors_wakes_for_every_tick_and_every_actor_takes_its_frames() {
    let _one = common::serial();
    let a = StageAssets::get();
    let n = 12u32;
    let actors: Vec<String> = (1..=n + 1)
        .map(|k| format!("[[actor]]\nname = \"m{k}\"\nstream_id = {k}\n"))
        .collect();
    let mut d = Served::start_text(&config(a, 1, &actors), &[]);
    let input = d.input.to_string();
    let play = |k: u32| {
        Kill(
            std::process::Command::new(common::bin())
                .arg("replay")
                .arg(&a.take)
                .args(["--to", &input, "--loop"])
                .args(["--stream-id", &k.to_string()])
                .stdout(std::process::Stdio::null())
                .spawn()
                .unwrap(),
        )
    };
    let mut players: Vec<Kill> = (1..=n).map(play).collect();
    d.wait_line(
        |l| l.starts_with("expressd: in ") && !l.starts_with("expressd: in 0/s"),
        Duration::from_secs(10),
    )
    .unwrap_or_else(|| panic!("no frames: {}", d.log.join("\n")));
    // A second for the thread to learn its work, then two counted, the thirteenth stream
    // joining as they begin.
    std::thread::sleep(Duration::from_secs(1));
    players.push(play(n + 1));
    let w0 = d.thread_wakes("expressd-synth");
    std::thread::sleep(Duration::from_secs(2));
    let per_s = (d.thread_wakes("expressd-synth") - w0) / 2;
    drop(players);
    let log = d.stop();
    assert!(
        (100..=250).contains(&per_s),
        "{n} actors on one thread: it woke {per_s} times a second\n{log}"
    );
    for k in 1..=n {
        let (fin, out, dropped, late) = stop_figures(&log, &format!("m{k}"));
        assert!(
            fin > 240 && out > 120,
            "actor m{k}: {fin} in, {out} out\n{log}"
        );
        assert_eq!((dropped, late), (0, 0), "actor m{k}\n{log}");
    }
    let (fin, out, dropped, _) = stop_figures(&log, &format!("m{}", n + 1));
    assert!(
        fin > 120 && out > 60 && dropped == 0,
        "actor m{} (joined late): {fin} in, {out} out, {dropped} dropped\n{log}",
        n + 1
    );
}

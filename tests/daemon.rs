//! The live daemon, black box: the real daemon on 127.0.0.1:0, takes replayed over loopback,
//! OSC read back from a real socket. (The synthesis core's own tests are in
//! src/live/pipeline.rs.)

#![allow(clippy::needless_range_loop)]

mod common;

use expressd::formats::Take;
use expressd::live::config::Config;
use expressd::live::mkf1;
use expressd::live::pipeline::{Wait, SPIN_QUIET};
use expressd::live::replay::{replay, ReplayOptions};
use expressd::model::Model;
use expressd::rig::Rig;
use std::net::UdpSocket;
use std::sync::atomic::AtomicBool;
use std::sync::OnceLock;
use std::time::{Duration, Instant};

/// The daemon tests share the machine's two cores: one at a time.
static SERIAL: std::sync::Mutex<()> = std::sync::Mutex::new(());

struct Assets {
    model: Model,
    rig: Rig,
    neutral: Take,
}

/// The built-in model and rig (built once into the cache), and a neutral take of the built-in
/// corpus.
fn assets() -> &'static Assets {
    static A: OnceLock<Assets> = OnceLock::new();
    A.get_or_init(|| {
        let (model, rig) = expressd::live::builtin::assets(false).unwrap();
        let take = expressd::live::builtin::cache_dir().join("corpus/neutral/utt003.c3d");
        let neutral = expressd::formats::read_c3d_file(&take).unwrap().take;
        Assets {
            model,
            rig,
            neutral,
        }
    })
}

/// The model and rig saved in `dir`, for a daemon process to load (their paths).
fn saved(a: &Assets, dir: &std::path::Path) -> (std::path::PathBuf, std::path::PathBuf) {
    let (model, rig) = (dir.join("m.json"), dir.join("r.json"));
    a.model.save(&model).unwrap();
    a.rig.save(&rig).unwrap();
    (model, rig)
}

fn cfg(out_port: u16) -> Config {
    let mut c = Config::default();
    c.input.bind = "127.0.0.1:0".parse().unwrap();
    c.control.listen = Some("127.0.0.1:0".parse().unwrap());
    c.output.targets = vec![format!("127.0.0.1:{out_port}").parse().unwrap()];
    c.expression.emotion = "happy".into();
    c
}

/// Reads OSC until `until`; returns (receive instant, frame time, weights) per VMC frame.
fn collect_vmc(sock: &UdpSocket, until: Instant) -> Vec<(Instant, f32, Vec<f32>)> {
    collect_vmc_n(sock, until, 52)
}

/// As [`collect_vmc`], for a rig of `shapes` shapes.
fn collect_vmc_n(sock: &UdpSocket, until: Instant, shapes: usize) -> Vec<(Instant, f32, Vec<f32>)> {
    sock.set_read_timeout(Some(Duration::from_millis(20)))
        .unwrap();
    let mut frames = Vec::new();
    let mut cur: Vec<f32> = Vec::new();
    let mut time = 0.0;
    let mut buf = vec![0u8; 65_536];
    while Instant::now() < until {
        let Ok(n) = sock.recv(&mut buf) else { continue };
        for m in common::osc_messages(&buf[..n]) {
            match m.addr.as_str() {
                "/VMC/Ext/Blend/Val" => {
                    if let Some(rosc::OscType::Float(v)) = m.args.get(1) {
                        cur.push(*v);
                    }
                }
                "/VMC/Ext/T" => {
                    if let Some(rosc::OscType::Float(v)) = m.args.first() {
                        time = *v;
                    }
                }
                "/VMC/Ext/Blend/Apply" => {
                    // A collection that starts inside a frame sees its tail only: skip that one.
                    let w = std::mem::take(&mut cur);
                    if !(frames.is_empty() && w.len() < shapes) {
                        frames.push((Instant::now(), time, w));
                    }
                }
                _ => {}
            }
        }
    }
    frames
}

#[test]
fn the_daemon_streams_vmc_at_the_output_rate_and_survives_garbage() {
    let _one = SERIAL.lock().unwrap_or_else(|e| e.into_inner());
    let a = assets();
    let osc = UdpSocket::bind("127.0.0.1:0").unwrap();
    let port = osc.local_addr().unwrap().port();
    let daemon =
        common::Daemon::start(cfg(port), Some((Some(a.model.clone()), a.rig.clone()))).unwrap();
    let bound = daemon.bound.clone();

    // A hostile sender: malformed datagrams of every kind, interleaved with the good stream.
    let bad_sent = std::thread::spawn(move || {
        let s = UdpSocket::bind("127.0.0.1:0").unwrap();
        let mut rng = 7u64;
        let mut next = || {
            rng ^= rng << 13;
            rng ^= rng >> 7;
            rng ^= rng << 17;
            rng
        };
        let labels: Vec<String> = (0..102).map(|i| format!("M{i}")).collect();
        let h = mkf1::FrameHeader {
            stream_id: 0,
            frame_number: 1,
            capture_time_us: 1,
            marker_set_id: 5,
            marker_count: 102,
        };
        let mut good = Vec::new();
        mkf1::encode_frame(&h, &vec![1.0; 306], &mut good);
        let mut sent = 0;
        for k in 0..100_000u32 {
            let mut d: Vec<u8> = match k % 6 {
                0 => (0..(next() % 200) as usize).map(|_| next() as u8).collect(),
                1 => good[..(next() as usize % (good.len() - 1)).max(1)].to_vec(),
                2 => {
                    let mut g = good.clone();
                    g[28] = 7; // wrong marker count
                    g
                }
                3 => {
                    let mut g = good.clone();
                    g[32..36].copy_from_slice(&f32::INFINITY.to_le_bytes());
                    g
                }
                4 => {
                    let mut g = good.clone();
                    g.extend(std::iter::repeat_n(0u8, 700)); // longer than its header says
                    g
                }
                _ => {
                    let mut g = mkf1::encode_description(0, &labels);
                    g[10] ^= 0xff; // marker-set id does not match the labels
                    g
                }
            };
            if d.is_empty() {
                d.push(0);
            }
            let _ = s.send_to(&d, bound.input);
            sent += 1;
            // Interleaved over seven seconds, not a flood: the kernel's socket buffer (not the
            // daemon) would drop a flood on a busy two-core machine, good frames with it.
            if k % 10 == 9 {
                std::thread::sleep(Duration::from_micros(650));
            }
        }
        sent
    });
    let take = a.neutral.clone();
    let to = bound.input;
    let t_start = Instant::now();
    let play_stop = std::sync::Arc::new(AtomicBool::new(false));
    let ps = play_stop.clone();
    // The good stream runs for 8 s (the take, looped) while the garbage arrives.
    let player = std::thread::spawn(move || {
        replay(
            &take,
            &ReplayOptions {
                to,
                looping: true,
                ..Default::default()
            },
            &ps,
        )
        .unwrap()
    });
    let frames = collect_vmc(&osc, t_start + Duration::from_secs(8));
    play_stop.store(true, std::sync::atomic::Ordering::Relaxed);
    let sent_good = player.join().unwrap();
    let bad = bad_sent.join().unwrap();
    std::thread::sleep(Duration::from_millis(50));
    let summary = daemon.stop();

    assert!(sent_good as usize > 900);
    assert_eq!(summary.frames_in, sent_good, "every good frame processed");
    assert_eq!(summary.bad, bad, "every bad datagram counted");
    assert_eq!(summary.ring_drops, 0);
    // Output at 60 Hz over the replay: count frames received while the take played.
    let dur = 8.0;
    let in_window = frames
        .iter()
        .filter(|f| f.0.duration_since(t_start).as_secs_f64() <= dur)
        .count();
    let want = dur * 60.0;
    let skipped = summary.skipped_ticks;
    eprintln!("{in_window} VMC frames in {dur:.3} s (want {want:.1}); {} frames in all; {} bad datagrams counted; {skipped} ticks skipped", frames.len(), summary.bad);
    // Ticks the machine stalled the synthesis thread past are skipped and counted (two 120 Hz
    // ticks per 60 Hz frame).
    assert!(
        (skipped as f64) < 0.05 * dur * 120.0,
        "the clock keeps up: {skipped} ticks skipped"
    );
    assert!(
        in_window as f64 <= want + 3.0
            && (in_window as u64 + skipped.div_ceil(2)) as f64 >= want - 3.0,
        "{in_window} frames for {want} ({skipped} ticks skipped)"
    );
    for (_, _, w) in &frames {
        assert_eq!(w.len(), 52);
        assert!(w.iter().all(|v| (0.0..=1.0).contains(v)));
    }
    let times: Vec<f32> = frames.iter().map(|f| f.1).collect();
    assert!(
        times.windows(2).all(|w| w[1] > w[0]),
        "frame times increase"
    );
}

#[test]
fn control_changes_intensity_and_a_dead_target_does_not_stop_output() {
    let _one = SERIAL.lock().unwrap_or_else(|e| e.into_inner());
    let a = assets();
    let osc = UdpSocket::bind("127.0.0.1:0").unwrap();
    let port = osc.local_addr().unwrap().port();
    let mut c = cfg(port);
    // A second target nobody listens on: sends to it fail, output to the first goes on.
    let dead = UdpSocket::bind("127.0.0.1:0").unwrap();
    let dead_port = dead.local_addr().unwrap().port();
    drop(dead);
    c.output
        .targets
        .push(format!("127.0.0.1:{dead_port}").parse().unwrap());
    c.output.rate_hz = 120.0;
    let daemon = common::Daemon::start(c, Some((Some(a.model.clone()), a.rig.clone()))).unwrap();
    let bound = daemon.bound.clone();
    let take = a.neutral.clone();
    let to = bound.input;
    let play_stop = std::sync::Arc::new(AtomicBool::new(false));
    let ps = play_stop.clone();
    let player = std::thread::spawn(move || {
        replay(
            &take,
            &ReplayOptions {
                to,
                looping: true,
                ..Default::default()
            },
            &ps,
        )
    });
    let smile = a
        .rig
        .shapes
        .iter()
        .position(|s| s == "mouthSmileLeft")
        .unwrap();
    let ctl = UdpSocket::bind("127.0.0.1:0").unwrap();
    let send = |v: f32| {
        let m = rosc::OscPacket::Message(rosc::OscMessage {
            addr: "/expressd/intensity".into(),
            args: vec![rosc::OscType::Float(v)],
        });
        ctl.send_to(&rosc::encoder::encode(&m).unwrap(), bound.control.unwrap())
            .unwrap();
    };
    send(1.0);
    let high = collect_vmc(&osc, Instant::now() + Duration::from_millis(800));
    send(0.0);
    std::thread::sleep(Duration::from_millis(50));
    let low = collect_vmc(&osc, Instant::now() + Duration::from_millis(800));
    // A malformed control message is counted, not fatal.
    ctl.send_to(b"junk", bound.control.unwrap()).unwrap();
    let after = collect_vmc(&osc, Instant::now() + Duration::from_millis(300));
    // The looping replay ends with the test.
    play_stop.store(true, std::sync::atomic::Ordering::Relaxed);
    player.join().unwrap().unwrap();
    daemon.stop();
    let mean = |f: &[(Instant, f32, Vec<f32>)]| {
        f.iter().map(|x| x.2[smile]).sum::<f32>() / f.len().max(1) as f32
    };
    let (h, l) = (mean(&high[20..]), mean(&low));
    eprintln!("mouthSmileLeft: {h:.3} at intensity 1, {l:.3} at intensity 0");
    assert!(h > l + 0.2);
    assert!(
        high.len() > 60 && low.len() > 60 && after.len() > 20,
        "output went on with a dead target"
    );
}

/// A target where nothing listens (the engine not started yet, or closed) is named and its
/// refused datagrams counted as send errors, while the other target's frames go on; when
/// something listens there again, that is said, and a second outage is named as well.
#[test]
fn a_target_where_nothing_listens_is_named_counted_and_named_again_after_it_came_back() {
    let _one = SERIAL.lock().unwrap_or_else(|e| e.into_inner());
    refusing_target(1);
    // Two synthesis threads, an actor on each: each thread's sender has its own socket to
    // the target, and an outage is still said once.
    refusing_target(2);
}

fn refusing_target(threads: usize) {
    let a = assets();
    let dir = tempfile::tempdir().unwrap();
    let (model, rig) = saved(a, dir.path());
    let good = UdpSocket::bind("127.0.0.1:0").unwrap();
    // A port nothing listens on (bound to learn a free one, then let go).
    let down = UdpSocket::bind("127.0.0.1:0")
        .unwrap()
        .local_addr()
        .unwrap()
        .port();
    let text = format!(
        "[input]\nbind = \"127.0.0.1:0\"\n[model]\npath = {:?}\n[rig]\npath = {:?}\n[control]\nlisten = \"\"\n[output]\ntargets = [\"{}\", \"127.0.0.1:{down}\"]\nrate_hz = 60.0\nmax_datagram = {}\n[log]\nstatus_interval_s = 0.0\n[realtime]\nthreads = {threads}\n{}",
        model.to_str().unwrap(),
        rig.to_str().unwrap(),
        good.local_addr().unwrap(),
        // Two actors' frames to one target: one bundle each, so they do not interleave.
        if threads > 1 { 9000 } else { 1472 },
        if threads > 1 {
            "[[actor]]\nname = \"ana\"\nstream_id = 1\n[[actor]]\nname = \"bob\"\nstream_id = 2\n"
        } else {
            ""
        }
    );
    let mut d = common::Served::start_text(&text, &[]);
    // Each thread's sender sends from a socket of its own.
    good.set_read_timeout(Some(Duration::from_millis(100)))
        .unwrap();
    let mut from = std::collections::HashSet::new();
    let mut buf = [0u8; 65_536];
    let until = Instant::now() + Duration::from_secs(2);
    while from.len() < threads && Instant::now() < until {
        if let Ok((_, src)) = good.recv_from(&mut buf) {
            from.insert(src);
        }
    }
    assert_eq!(from.len(), threads, "datagrams came from {from:?}");
    // The senders and synthesis threads by name, as `top -H` shows them.
    let names: Vec<String> = std::fs::read_dir(format!("/proc/{}/task", d.child.id()))
        .unwrap()
        .filter_map(|t| std::fs::read_to_string(t.ok()?.path().join("comm")).ok())
        .map(|n| n.trim().to_string())
        .filter(|n| n.starts_with("expressd-osc") || n.starts_with("expressd-synth"))
        .collect();
    let mut want: Vec<String> = ["expressd-osc", "expressd-synth"]
        .iter()
        .flat_map(|base| match threads {
            1 => vec![base.to_string()],
            n => (0..n).map(|t| format!("{base}{t}")).collect(),
        })
        .collect();
    let mut got = names.clone();
    got.sort();
    want.sort();
    assert_eq!(got, want);
    let refused = format!("target 127.0.0.1:{down} refuses datagrams: nothing listens there");
    let again = format!("target 127.0.0.1:{down} takes datagrams again");
    let shapes = a.rig.shapes.len();
    d.wait_line(|l| l.contains(&refused), Duration::from_secs(5))
        .unwrap_or_else(|| panic!("the refusing target is named: {}", d.log.join("\n")));
    let first = common::collect_vmc(&good, Instant::now() + Duration::from_secs(1), shapes);
    // Something listens there now (reading nothing: the kernel takes the datagrams).
    let back = UdpSocket::bind(("127.0.0.1", down)).unwrap();
    d.wait_line(|l| l.contains(&again), Duration::from_secs(5))
        .unwrap_or_else(|| panic!("its return is said: {}", d.log.join("\n")));
    back.set_read_timeout(Some(Duration::from_secs(1))).unwrap();
    assert!(
        back.recv(&mut buf).is_ok(),
        "the target has datagrams again"
    );
    drop(back);
    d.wait_line(|l| l.contains(&refused), Duration::from_secs(5))
        .unwrap_or_else(|| panic!("the second outage is named: {}", d.log.join("\n")));
    let second = common::collect_vmc(&good, Instant::now() + Duration::from_secs(1), shapes);
    let log = d.stop();
    assert!(
        first.len() >= 50 && second.len() >= 50,
        "the other target's frames go on: {} and {} in a second",
        first.len(),
        second.len()
    );
    assert_eq!(
        log.matches("refuses datagrams").count(),
        2,
        "{threads} thread(s): {log}"
    );
    assert_eq!(
        log.matches("takes datagrams again").count(),
        1,
        "{threads} thread(s): {log}"
    );
    assert!(common::stopped_count(&log, "send errors") > 0, "{log}");
}

/// The daemon as users run it: a process with a configuration file, SIGHUP mid-stream, input
/// stopped and restarted, an OSC target closed and reopened, SIGTERM at the end.
#[test]
fn the_daemon_process_reloads_on_sighup_and_survives_pauses_and_a_vanishing_target() {
    let _one = SERIAL.lock().unwrap_or_else(|e| e.into_inner());
    let a = assets();
    let dir = tempfile::tempdir().unwrap();
    let (model, rig) = saved(a, dir.path());
    let take = dir.path().join("t.c3d");
    expressd::formats::write_c3d_file(&take, &a.neutral).unwrap();
    let osc = UdpSocket::bind("127.0.0.1:0").unwrap();
    let outp = osc.local_addr().unwrap().port();
    let cfg_text = |emotion: &str| {
        format!(
            "[input]\nbind = \"127.0.0.1:0\"\n[model]\npath = {:?}\n[rig]\npath = {:?}\n[expression]\nemotion = \"{emotion}\"\n[control]\nlisten = \"\"\n[output]\ntargets = [\"127.0.0.1:{outp}\"]\nrate_hz = 60.0\n[log]\nstatus_interval_s = 0.0\n",
            model.to_str().unwrap(),
            rig.to_str().unwrap()
        )
    };
    // Started on port 0: the start line says where it listens.
    let mut daemon = common::Served::start_text(&cfg_text("happy"), &[]);
    let inp = daemon.input;
    let play = || {
        std::process::Command::new(env!("CARGO_BIN_EXE_expressd"))
            .arg("replay")
            .arg(&take)
            .args(["--to", &inp.to_string()])
            .stdout(std::process::Stdio::null())
            .spawn()
            .unwrap()
    };
    let brow = a
        .rig
        .shapes
        .iter()
        .position(|s| s == "browDownLeft")
        .unwrap();
    let smile = a
        .rig
        .shapes
        .iter()
        .position(|s| s == "mouthSmileLeft")
        .unwrap();
    let mut p = play();
    let happy = collect_vmc(&osc, Instant::now() + Duration::from_millis(1200));
    // SIGHUP mid-stream with a new emotion.
    daemon.reload(&cfg_text("angry"));
    let angry = collect_vmc(&osc, Instant::now() + Duration::from_millis(1000));
    p.wait().unwrap();
    // Input stops: output goes on (held, then neutral); then input restarts.
    let paused = collect_vmc(&osc, Instant::now() + Duration::from_millis(1200));
    // The target goes away and comes back on the same port.
    drop(osc);
    std::thread::sleep(Duration::from_millis(300));
    let osc = UdpSocket::bind(("127.0.0.1", outp)).unwrap();
    let mut p = play();
    let resumed = collect_vmc(&osc, Instant::now() + Duration::from_millis(1200));
    p.wait().unwrap();
    let text = daemon.stop();
    let mean = |f: &[(Instant, f32, Vec<f32>)], k: usize| {
        f.iter().map(|x| x.2[k]).sum::<f32>() / f.len().max(1) as f32
    };
    let late = &angry[angry.len() / 2..];
    eprintln!(
        "happy: smile {:.2} brow {:.2}; after SIGHUP to angry: smile {:.2} brow {:.2}; paused {} frames; resumed {} frames",
        mean(&happy, smile),
        mean(&happy, brow),
        mean(late, smile),
        mean(late, brow),
        paused.len(),
        resumed.len()
    );
    assert!(
        mean(late, brow) > mean(&happy, brow) + 0.2,
        "the reload switched the emotion"
    );
    let frames_in_window = |f: &[(Instant, f32, Vec<f32>)]| f.len();
    assert!(
        frames_in_window(&angry) >= 55,
        "no frames dropped around the reload: {}",
        angry.len()
    );
    assert!(paused.len() >= 65, "output goes on while input pauses");
    assert!(
        resumed.len() >= 65,
        "output reaches the target again after it comes back"
    );
    assert!(text.contains("stopped:"));
}

/// A rig for the facial capture's own 41 markers: neutral is its first complete frame, and one
/// shape, the jaw, is the displacement (in the head frame) where the chin is farthest from it.
fn facial_rig(take: &Take) -> Rig {
    use expressd::stabilise::Stabiliser;
    let stable = ["ForeHead_M", "ForeHead_L", "ForeHead_R", "NoseTop"];
    let pos = |l: &str| take.labels.iter().position(|x| x == l).unwrap();
    let f0 = (0..take.frames())
        .find(|&f| take.frame(f).iter().all(|v| v.is_finite()))
        .expect("a complete frame");
    let first = take.frame(f0);
    let idx: Vec<usize> = stable.iter().map(|l| pos(l)).collect();
    let reference = idx
        .iter()
        .map(|&i| [first[3 * i], first[3 * i + 1], first[3 * i + 2]])
        .collect();
    let mut st = Stabiliser::new(idx, reference);
    let chin = pos("Chin");
    let mut best = (0.0f32, f0);
    for f in 0..take.frames() {
        let fr = take.frame(f);
        if let (Some(t), true) = (st.fit(fr), fr[3 * chin].is_finite()) {
            let q = t.apply([fr[3 * chin], fr[3 * chin + 1], fr[3 * chin + 2]]);
            let d: f32 = (0..3).map(|a| (q[a] - first[3 * chin + a]).powi(2)).sum();
            if d > best.0 {
                best = (d, f);
            }
        }
    }
    let fm = take.frame(best.1);
    let t = st.fit(fm).unwrap();
    let mut basis = vec![0.0; 3 * take.markers()];
    for k in 0..take.markers() {
        if fm[3 * k].is_finite() {
            let q = t.apply([fm[3 * k], fm[3 * k + 1], fm[3 * k + 2]]);
            for a in 0..3 {
                basis[3 * k + a] = (q[a] - first[3 * k + a]) as f64;
            }
        }
    }
    let rig = Rig {
        format: "expressd-rig".into(),
        version: 1,
        units: "mm".into(),
        markers: take.labels.clone(),
        neutral: first.iter().map(|&v| v as f64).collect(),
        shapes: vec!["jawOpen".into()],
        basis: vec![basis],
        stable_markers: stable.iter().map(|s| s.to_string()).collect(),
    };
    rig.validate().unwrap();
    rig
}

#[test]
fn the_facial_capture_flows_through_the_daemon_at_120_hz() {
    let Some(p) = common::shared("facial/AnimFace_JawMoCap.c3d") else {
        return;
    };
    let _one = SERIAL.lock().unwrap_or_else(|e| e.into_inner());
    let mut take = expressd::formats::read_c3d_file(&p).unwrap().take;
    // The first 6 s (360 frames at 60 Hz).
    let frames = 360;
    take.data.truncate(frames * take.markers() * 3);
    let rig = facial_rig(&take);
    // The same frames solved offline at their own 60 Hz.
    let (want, held) = expressd::rig::solve::solve_take(&rig, &take, Default::default()).unwrap();
    assert_eq!(held, 0);
    let jaw: Vec<f32> = want.iter().map(|w| w[0] as f32).collect();
    let top = jaw.iter().cloned().fold(0.0, f32::max);
    assert!(top > 0.5, "the jaw opens in these 6 s (peak weight {top})");

    let osc = UdpSocket::bind("127.0.0.1:0").unwrap();
    let mut c = cfg(osc.local_addr().unwrap().port());
    c.control.listen = None;
    c.output.rate_hz = 120.0;
    // One input period plus jitter, so 120 Hz instants between 60 Hz frames interpolate.
    c.resample.delay = expressd::live::config::DelayMode::Fixed;
    c.resample.delay_ms = 25.0;
    // No expression model has these markers: expression is off, the face is solved as captured.
    let d = common::Daemon::start(c, Some((None, rig))).unwrap();
    let to = d.bound.input;
    let sender = std::thread::spawn(move || {
        let opts = ReplayOptions {
            to,
            ..Default::default()
        };
        replay(&take, &opts, &AtomicBool::new(false)).unwrap()
    });
    let got = collect_vmc_n(&osc, Instant::now() + Duration::from_secs_f64(6.8), 1);
    let sent = sender.join().unwrap();
    let s = d.stop();
    assert_eq!(sent, frames as u64);
    assert_eq!(s.frames_in, frames as u64);
    assert_eq!((s.ring_drops, s.late, s.bad), (0, 0, 0));
    // Output frames while the capture played: from the first moving weight to the last. A
    // machine that stalls the synthesis thread for more than four periods makes it skip to the
    // present; those ticks are counted, and the frames are matched by their tick time.
    let w: Vec<f32> = got.iter().map(|f| f.2[0]).collect();
    let on: Vec<usize> = (0..w.len()).filter(|&i| w[i] != 0.0).collect();
    let (a, b) = (on[0], *on.last().unwrap());
    let span = got[b].1 - got[a].1;
    let count = b - a + 1;
    let want_count = span as f64 * 120.0;
    eprintln!(
        "{count} frames over {span:.3} s; {} ticks skipped",
        s.skipped_ticks
    );
    assert!(
        (s.skipped_ticks as f64) < 0.05 * want_count,
        "the clock keeps up: {} ticks skipped",
        s.skipped_ticks
    );
    assert!(
        count as f64 <= want_count + 2.0
            && (count + s.skipped_ticks as usize) as f64 >= want_count - 2.0,
        "{count} frames over {span:.3} s ({} ticks skipped)",
        s.skipped_ticks
    );
    // The weights by tick (tick times are exact multiples of 1/120 s).
    let t0 = (got[0].1 as f64 * 120.0).round() as i64;
    let ticks = (got.last().unwrap().1 as f64 * 120.0).round() as i64 - t0 + 1;
    let mut by_tick: Vec<Option<f32>> = vec![None; ticks.max(0) as usize];
    for f in &got {
        let k = (f.1 as f64 * 120.0).round() as i64 - t0;
        by_tick[k as usize] = Some(f.2[0]);
    }
    // At the instants both share, the daemon's 120 Hz weights are the 60 Hz solve's; between
    // them, they lie between their neighbours. The lag is the resampling delay.
    let mut best = (f32::INFINITY, 0usize);
    for lag in 0..by_tick.len().saturating_sub(2 * frames - 3) {
        let mut err = 0.0f32;
        let mut missing = 0;
        for f in 0..frames - 1 {
            match by_tick[lag + 2 * f] {
                Some(v) => err = err.max((v - jaw[f]).abs()),
                None => missing += 1,
            }
        }
        if missing <= s.skipped_ticks as usize && err < best.0 {
            best = (err, lag);
        }
    }
    let lag = best.1;
    eprintln!(
        "facial capture through the daemon: {count} frames at 120 Hz over {span:.3} s, shared instants agree to {:.4}",
        best.0
    );
    assert!(
        best.0 < 0.02,
        "largest difference at shared instants {}",
        best.0
    );
    for f in 0..frames - 2 {
        let Some(&Some(mid)) = by_tick.get(lag + 2 * f + 1) else {
            continue;
        };
        let (lo, hi) = (jaw[f].min(jaw[f + 1]), jaw[f].max(jaw[f + 1]));
        assert!(
            mid >= lo - 0.02 && mid <= hi + 0.02,
            "frame {f}+1/2: {mid} outside {lo}..{hi}"
        );
    }
}

/// The synthesis thread of this process, by name: its `/proc` directory.
fn synth_thread_dir() -> Option<std::path::PathBuf> {
    // A thread of another test may end while this looks: skip what cannot be read.
    std::fs::read_dir("/proc/self/task")
        .ok()?
        .filter_map(|e| e.ok().map(|e| e.path()))
        .find(|p| {
            std::fs::read_to_string(p.join("comm")).is_ok_and(|c| c.trim() == "expressd-synth")
        })
}

/// The synthesis thread of this process, by name: its `/proc` status.
fn synth_thread_status() -> Option<String> {
    std::fs::read_to_string(synth_thread_dir()?.join("status")).ok()
}

/// Processor time the synthesis thread uses per second of wall time, over `over`.
fn synth_thread_busy(over: Duration) -> f64 {
    let on_cpu = |d: &std::path::Path| -> u64 {
        std::fs::read_to_string(d.join("schedstat"))
            .ok()
            .and_then(|s| s.split_whitespace().next()?.parse().ok())
            .unwrap_or(0)
    };
    // A new thread names itself once it runs: wait for it.
    let deadline = Instant::now() + Duration::from_secs(5);
    let d = loop {
        match synth_thread_dir() {
            Some(d) => break d,
            None if Instant::now() < deadline => std::thread::sleep(Duration::from_millis(5)),
            None => panic!("no thread named expressd-synth"),
        }
    };
    let (c0, t0) = (on_cpu(&d), Instant::now());
    std::thread::sleep(over);
    (on_cpu(&d) - c0) as f64 * 1e-9 / t0.elapsed().as_secs_f64()
}

#[test]
fn spin_wait_keeps_the_synthesis_thread_on_its_processor_and_the_output_on_time() {
    let _one = SERIAL.lock().unwrap_or_else(|e| e.into_inner());
    let a = assets();
    for wait in ["sleep", "spin"] {
        let osc = UdpSocket::bind("127.0.0.1:0").unwrap();
        let mut c = cfg(osc.local_addr().unwrap().port());
        c.output.rate_hz = 120.0;
        c.realtime.wait = if wait == "spin" {
            Wait::Spin
        } else {
            Wait::Sleep
        };
        if wait == "spin" {
            // Spinning is for a processor set aside for it.
            c.realtime.synth_cpu = Some(0);
        }
        let daemon =
            common::Daemon::start(c, Some((Some(a.model.clone()), a.rig.clone()))).unwrap();
        let to = daemon.bound.input;
        let take = a.neutral.clone();
        let stop = std::sync::Arc::new(AtomicBool::new(false));
        let st = stop.clone();
        let player = std::thread::spawn(move || {
            let opts = ReplayOptions {
                to,
                looping: true,
                ..Default::default()
            };
            replay(&take, &opts, &st).unwrap()
        });
        let meter = std::thread::spawn(|| synth_thread_busy(Duration::from_millis(1500)));
        let frames = collect_vmc(&osc, Instant::now() + Duration::from_secs(2));
        let busy = meter.join().unwrap();
        stop.store(true, std::sync::atomic::Ordering::Relaxed);
        player.join().unwrap();
        // Once frames stop for a second, the thread sleeps between ticks whatever the mode.
        std::thread::sleep(SPIN_QUIET + Duration::from_millis(300));
        let quiet = synth_thread_busy(Duration::from_millis(1000));
        let s = daemon.stop();
        eprintln!(
            "wait = {wait:?}: synthesis thread busy {:.0}% of the time; {} frames in 2 s at 120 Hz; {} ticks skipped; busy {:.0}% with no input",
            busy * 100.0,
            frames.len(),
            s.skipped_ticks,
            quiet * 100.0
        );
        assert!(
            quiet < 0.2,
            "{wait}: busy {quiet:.2} of the time with no input"
        );
        if wait == "spin" {
            assert!(busy > 0.5, "spinning: busy {busy:.2} of the time");
        } else {
            assert!(busy < 0.2, "sleeping: busy {busy:.2} of the time");
        }
        assert_eq!((s.ring_drops, s.bad), (0, 0));
        assert!(
            frames.len() as f64 + s.skipped_ticks as f64 >= 240.0 - 4.0 && frames.len() <= 244,
            "{} frames in 2 s",
            frames.len()
        );
        let times: Vec<f32> = frames.iter().map(|f| f.1).collect();
        assert!(
            times.windows(2).all(|w| w[1] > w[0]),
            "frame times increase"
        );
        assert!(frames
            .iter()
            .all(|f| f.2.len() == 52 && f.2.iter().all(|v| (0.0..=1.0).contains(v))));
    }
}

#[test]
fn realtime_settings_pin_the_synthesis_thread_and_hold_the_latency_request_while_running() {
    let _one = SERIAL.lock().unwrap_or_else(|e| e.into_inner());
    let a = assets();
    let osc = UdpSocket::bind("127.0.0.1:0").unwrap();
    let mut c = cfg(osc.local_addr().unwrap().port());
    // A processor this test may use (the first one it is allowed on).
    let mine = std::fs::read_to_string("/proc/thread-self/status").unwrap();
    let allowed = mine
        .lines()
        .find_map(|l| l.strip_prefix("Cpus_allowed_list:"))
        .unwrap()
        .trim()
        .to_string();
    let cpu: u32 = allowed
        .split(|ch: char| !ch.is_ascii_digit())
        .next()
        .unwrap()
        .parse()
        .unwrap();
    c.realtime.synth_cpu = Some(cpu);
    let writable = std::fs::OpenOptions::new()
        .write(true)
        .open(expressd::live::realtime::CPU_DMA_LATENCY)
        .is_ok();
    let before = expressd::live::realtime::current_cpu_latency();
    if writable {
        c.realtime.cpu_dma_latency_us = Some(123);
    } else {
        println!(
            "skipping the latency request part: {} is not writable here (needs root)",
            expressd::live::realtime::CPU_DMA_LATENCY
        );
    }
    let daemon = common::Daemon::start(c, Some((Some(a.model.clone()), a.rig.clone()))).unwrap();
    let t0 = Instant::now();
    let mut pinned = String::new();
    while t0.elapsed() < Duration::from_secs(2) {
        if let Some(s) = synth_thread_status() {
            pinned = s
                .lines()
                .find_map(|l| l.strip_prefix("Cpus_allowed_list:"))
                .unwrap_or("")
                .trim()
                .to_string();
            if pinned == cpu.to_string() {
                break;
            }
        }
        std::thread::sleep(Duration::from_millis(20));
    }
    assert_eq!(pinned, cpu.to_string(), "the synthesis thread's processors");
    if writable {
        let held = expressd::live::realtime::current_cpu_latency().unwrap();
        assert!(held <= 123, "latency limit while running: {held} us");
    }
    daemon.stop();
    if writable {
        assert_eq!(
            expressd::live::realtime::current_cpu_latency(),
            before,
            "the request is dropped when the daemon stops"
        );
    }
}

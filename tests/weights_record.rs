//! `[record] weights` through the real binary: the CSV holds what the target received, frame
//! for frame, and after `kill -9` it is whole up to the last second; the Live Link Face
//! layout has the app's header and the packets' values; several actors get a file each.

mod common;

use common::{Served, StageAssets};
use std::net::UdpSocket;
use std::time::{Duration, Instant};

fn base(a: &StageAssets) -> String {
    format!(
        "[input]\nbind = \"127.0.0.1:0\"\n[model]\npath = {:?}\n[rig]\npath = {:?}\n[control]\nlisten = \"\"\n[log]\nstatus_interval_s = 0.0\n",
        a.model.to_str().unwrap(),
        a.rig.to_str().unwrap(),
    )
}

/// Datagrams arriving on `sock` until `stop` is set (or 30 s).
fn datagrams(sock: UdpSocket, stop: std::sync::Arc<std::sync::atomic::AtomicBool>) -> Vec<Vec<u8>> {
    sock.set_read_timeout(Some(Duration::from_millis(20)))
        .unwrap();
    let (mut out, mut buf) = (Vec::new(), vec![0u8; 65_536]);
    let end = Instant::now() + Duration::from_secs(30);
    while !stop.load(std::sync::atomic::Ordering::Relaxed) && Instant::now() < end {
        if let Ok(n) = sock.recv(&mut buf) {
            out.push(buf[..n].to_vec());
        }
    }
    out
}

/// VMC frames: (T, names, values).
fn vmc(dgrams: &[Vec<u8>]) -> Vec<(f32, Vec<String>, Vec<f32>)> {
    let mut out = Vec::new();
    let (mut t, mut names, mut vals) = (0f32, Vec::new(), Vec::new());
    for d in dgrams {
        for m in common::osc_messages(d) {
            use rosc::OscType::{Float, String as S};
            match (m.addr.as_str(), m.args.as_slice()) {
                ("/VMC/Ext/T", [Float(v)]) => t = *v,
                ("/VMC/Ext/Blend/Val", [S(n), Float(v)]) => {
                    names.push(n.clone());
                    vals.push(*v);
                }
                ("/VMC/Ext/Blend/Apply", []) => {
                    out.push((t, std::mem::take(&mut names), std::mem::take(&mut vals)))
                }
                _ => {}
            }
        }
    }
    out
}

#[test]
fn the_weights_csv_is_what_was_sent_and_survives_kill_9() {
    let a = StageAssets::get();
    let dir = tempfile::tempdir().unwrap();
    let csv = dir.path().join("weights.csv");
    let osc = UdpSocket::bind("127.0.0.1:0").unwrap();
    let text = format!(
        "{}[output]\ntargets = [\"{}\"]\nmax_datagram = 9000\n[record]\nweights = {:?}\n",
        base(a),
        osc.local_addr().unwrap(),
        csv.to_str().unwrap()
    );
    let stop = std::sync::Arc::new(std::sync::atomic::AtomicBool::new(false));
    let reader = {
        let stop = stop.clone();
        std::thread::spawn(move || datagrams(osc, stop))
    };
    let mut d = Served::start_text(&text, &[]);
    let _replay = d.replay_loop(&a.take);
    d.wait_line(
        |l| l.contains("recording actor default's output weights to"),
        Duration::from_secs(10),
    )
    .unwrap_or_else(|| panic!("{}", d.log.join("\n")));
    std::thread::sleep(Duration::from_secs(3));
    d.signal("KILL");
    d.child.wait().unwrap();
    stop.store(true, std::sync::atomic::Ordering::Relaxed);
    let sent = vmc(&reader.join().unwrap());
    assert!(sent.len() > 150, "{} frames sent", sent.len());

    let body = std::fs::read_to_string(&csv).unwrap();
    // The kill can land inside the operating system's write of a flush, which the kernel stops
    // at a page boundary: then the file's last line is cut short, and only the last line.
    let (body, cut) = match body.rfind('\n') {
        Some(i) if i + 1 < body.len() => (&body[..=i], Some(&body[i + 1..])),
        _ => (&body[..], None),
    };
    let mut lines = body.lines();
    let header: Vec<&str> = lines.next().unwrap().split(',').collect();
    assert_eq!(&header[..3], ["time_s", "timecode", "actor"]);
    assert_eq!(
        header[3..],
        sent[0].1.iter().map(String::as_str).collect::<Vec<_>>()[..]
    );
    let by_t: std::collections::HashMap<u32, &Vec<f32>> =
        sent.iter().map(|(t, _, v)| (t.to_bits(), v)).collect();
    let mut rows = Vec::new();
    for l in lines {
        let f: Vec<&str> = l.split(',').collect();
        assert_eq!(f.len(), header.len(), "{l}");
        assert_eq!(f[2], "default");
        let tc: Vec<&str> = f[1].split([':', '.']).collect();
        assert!(
            tc.len() == 5 && tc.iter().all(|p| p.parse::<u32>().is_ok()),
            "timecode {}",
            f[1]
        );
        let t = f[0].parse::<f64>().unwrap() as f32;
        let vals: Vec<f32> = f[3..].iter().map(|v| v.parse().unwrap()).collect();
        if let Some(v) = by_t.get(&t.to_bits()) {
            assert_eq!(&vals, *v, "the recorded frame at {t} is not the one sent");
        }
        rows.push(t);
    }
    if let Some(cut) = cut {
        // What the cut line holds is the start of a row the recorder writes: whole fields,
        // the last perhaps partly, no more of them than the header has.
        let f: Vec<&str> = cut.split(',').collect();
        assert!(f.len() <= header.len(), "cut line {cut:?}");
        assert!(
            f[..f.len() - 1]
                .iter()
                .enumerate()
                .all(|(i, v)| (1..=2).contains(&i) || v.parse::<f64>().is_ok()),
            "cut line {cut:?}"
        );
    }
    // Every frame sent more than a second before the kill is in the file.
    let last = sent.last().unwrap().0;
    let kept: std::collections::HashSet<u32> = rows.iter().map(|t| t.to_bits()).collect();
    let missing: Vec<f32> = sent
        .iter()
        .map(|s| s.0)
        .filter(|t| *t <= last - 1.0 && !kept.contains(&t.to_bits()))
        .collect();
    assert!(missing.is_empty(), "sent but not recorded: {missing:?}");
    assert!(
        rows.len() as f32 >= (sent.len() as f32 - 60.0),
        "{} rows for {} frames",
        rows.len(),
        sent.len()
    );
}

#[test]
fn the_live_link_face_layout_has_the_apps_header_and_the_packets_values() {
    let a = StageAssets::get();
    let dir = tempfile::tempdir().unwrap();
    let csv = dir.path().join("take.csv");
    let llf = UdpSocket::bind("127.0.0.1:0").unwrap();
    let text = format!(
        "{}[output]\nprofile = \"livelink\"\ntargets = [\"{}\"]\n[record]\nweights = {:?}\nformat = \"livelinkface\"\n",
        base(a),
        llf.local_addr().unwrap(),
        csv.to_str().unwrap()
    );
    let stop = std::sync::Arc::new(std::sync::atomic::AtomicBool::new(false));
    let reader = {
        let stop = stop.clone();
        std::thread::spawn(move || datagrams(llf, stop))
    };
    let mut d = Served::start_text(&text, &[]);
    let replay = d.replay_loop(&a.take);
    std::thread::sleep(Duration::from_secs(3));
    drop(replay);
    d.drain();
    let log = d.stop();
    std::thread::sleep(Duration::from_millis(100));
    stop.store(true, std::sync::atomic::Ordering::Relaxed);
    let packets = reader.join().unwrap();
    // The app's header, written out.
    let want = "Timecode,BlendShapeCount,EyeBlinkLeft,EyeLookDownLeft,EyeLookInLeft,EyeLookOutLeft,EyeLookUpLeft,EyeSquintLeft,EyeWideLeft,EyeBlinkRight,EyeLookDownRight,EyeLookInRight,EyeLookOutRight,EyeLookUpRight,EyeSquintRight,EyeWideRight,JawForward,JawLeft,JawRight,JawOpen,MouthClose,MouthFunnel,MouthPucker,MouthLeft,MouthRight,MouthSmileLeft,MouthSmileRight,MouthFrownLeft,MouthFrownRight,MouthDimpleLeft,MouthDimpleRight,MouthStretchLeft,MouthStretchRight,MouthRollLower,MouthRollUpper,MouthShrugLower,MouthShrugUpper,MouthPressLeft,MouthPressRight,MouthLowerDownLeft,MouthLowerDownRight,MouthUpperUpLeft,MouthUpperUpRight,BrowDownLeft,BrowDownRight,BrowInnerUp,BrowOuterUpLeft,BrowOuterUpRight,CheekPuff,CheekSquintLeft,CheekSquintRight,NoseSneerLeft,NoseSneerRight,TongueOut,HeadYaw,HeadPitch,HeadRoll,LeftEyeYaw,LeftEyePitch,LeftEyeRoll,RightEyeYaw,RightEyePitch,RightEyeRoll";
    let body = std::fs::read_to_string(&csv).unwrap();
    let mut lines = body.lines();
    assert_eq!(lines.next().unwrap(), want);
    let rows: Vec<Vec<f32>> = lines
        .map(|l| {
            let f: Vec<&str> = l.split(',').collect();
            assert_eq!(f.len(), 63, "{l}");
            assert_eq!(f[1], "61");
            f[2..].iter().map(|v| v.parse().unwrap()).collect()
        })
        .collect();
    // Row k is packet k (both from the daemon's first frame): its 61 values, big-endian.
    assert!(
        rows.len() > 150 && rows.len() == packets.len(),
        "{} rows, {} packets",
        rows.len(),
        packets.len()
    );
    for (k, (r, p)) in rows.iter().zip(&packets).enumerate() {
        let v: Vec<f32> = p[p.len() - 244..]
            .chunks(4)
            .map(|c| f32::from_be_bytes(c.try_into().unwrap()))
            .collect();
        assert_eq!(r, &v, "row {k}");
    }
    assert!(rows.iter().any(|r| r[17] > 0.05), "the jaw never opens");
    let n: usize = log
        .lines()
        .find_map(|l| l.strip_prefix("expressd: recorded "))
        .and_then(|r| r.split(' ').next())
        .and_then(|n| n.parse().ok())
        .unwrap_or_else(|| panic!("no recorded line: {log}"));
    assert!(
        log.contains("output frames (0 dropped, 0 write errors)"),
        "{log}"
    );
    assert_eq!(n as usize, rows.len());
}

#[test]
fn several_actors_record_a_file_each() {
    // On one synthesis thread, and on two (each thread's sender hands frames over a ring of
    // its own).
    for threads in [1, 2] {
        several_actors_record(threads);
    }
}

fn several_actors_record(threads: usize) {
    let a = StageAssets::get();
    let dir = tempfile::tempdir().unwrap();
    let csv = dir.path().join("w.csv");
    let text = format!(
        "{}[output]\ntargets = [\"127.0.0.1:9\"]\n[record]\nweights = {:?}\n[realtime]\nthreads = {threads}\n[[actor]]\nname = \"ana\"\nstream_id = 1\n[[actor]]\nname = \"bob\"\nstream_id = 2\n",
        base(a),
        csv.to_str().unwrap()
    );
    let mut d = Served::start_text(&text, &[]);
    for who in ["ana", "bob"] {
        d.wait_line(
            |l| l.contains(&format!("recording actor {who}'s output weights to")),
            Duration::from_secs(10),
        )
        .unwrap_or_else(|| panic!("{}", d.log.join("\n")));
    }
    d.stop();
    for who in ["ana", "bob"] {
        let body = std::fs::read_to_string(dir.path().join(format!("w-{who}.csv"))).unwrap();
        let rows: Vec<&str> = body.lines().skip(1).collect();
        assert!(!rows.is_empty(), "{threads} thread(s), {who}: no rows");
        assert!(
            rows.iter().all(|r| r.split(',').nth(2) == Some(who)),
            "{threads} thread(s), {who}"
        );
    }
    assert!(!csv.exists());
}

/// Rows of a weights CSV by `time_s` (as f32 bits): the values.
fn rows_by_time(body: &str) -> std::collections::BTreeMap<u32, Vec<f32>> {
    body.lines()
        .skip(1)
        .map(|l| {
            let f: Vec<&str> = l.split(',').collect();
            let t = f[0].parse::<f64>().unwrap() as f32;
            (
                t.to_bits(),
                f[3..].iter().map(|v| v.parse().unwrap()).collect(),
            )
        })
        .collect()
}

#[test]
fn record_weights_keeps_what_a_vmc_sender_sent_through_kill_9() {
    let a = StageAssets::get();
    let dir = tempfile::tempdir().unwrap();
    let (theirs, ours) = (
        dir.path().join("recorder.csv"),
        dir.path().join("daemon.csv"),
    );
    // `expressd record --weights`, listening where the daemon sends VMC (split bundles at the
    // default max_datagram).
    let mut rec = std::process::Command::new(common::bin())
        .args([
            "record",
            "--weights",
            "--rate",
            "60",
            "--listen",
            "127.0.0.1:0",
            "-o",
        ])
        .arg(&theirs)
        .stderr(std::process::Stdio::piped())
        .spawn()
        .unwrap();
    let mut err = std::io::BufReader::new(rec.stderr.take().unwrap());
    let mut first = String::new();
    std::io::BufRead::read_line(&mut err, &mut first).unwrap();
    let at = first
        .split("sent to ")
        .nth(1)
        .and_then(|r| r.split(' ').next())
        .unwrap_or_else(|| panic!("not the recorder's first line: {first:?}"))
        .to_string();
    let text = format!(
        "{}[output]\ntargets = [\"{at}\"]\n[record]\nweights = {:?}\n",
        base(a),
        ours.to_str().unwrap()
    );
    let mut d = Served::start_text(&text, &[]);
    let _replay = d.replay_loop(&a.take);
    let t0 = Instant::now();
    while std::fs::metadata(&theirs).map_or(0, |m| m.len()) < 20_000 {
        assert!(
            t0.elapsed() < Duration::from_secs(15),
            "the recorder wrote nothing"
        );
        std::thread::sleep(Duration::from_millis(100));
    }
    std::thread::sleep(Duration::from_secs(2));
    rec.kill().unwrap();
    rec.wait().unwrap();
    d.drain();
    d.stop();
    let body = std::fs::read_to_string(&theirs).unwrap();
    assert!(body.ends_with('\n'), "a line cut short");
    let header = body.lines().next().unwrap();
    assert_eq!(
        header,
        std::fs::read_to_string(&ours)
            .unwrap()
            .lines()
            .next()
            .unwrap()
    );
    let (got, want) = (
        rows_by_time(&body),
        rows_by_time(&std::fs::read_to_string(&ours).unwrap()),
    );
    assert!(got.len() > 100, "{} rows", got.len());
    for (t, v) in &got {
        assert_eq!(
            want.get(t),
            Some(v),
            "the recorder's frame at {} differs from what was sent",
            f32::from_bits(*t)
        );
    }
    // Every frame sent from the recorder's first to a second before its last is there.
    let (lo, hi) = (
        f32::from_bits(*got.keys().next().unwrap()),
        f32::from_bits(*got.keys().last().unwrap()),
    );
    let missing: Vec<f32> = want
        .keys()
        .map(|t| f32::from_bits(*t))
        .filter(|t| *t >= lo && *t <= hi - 1.0 && !got.contains_key(&t.to_bits()))
        .collect();
    assert!(missing.is_empty(), "sent but not recorded: {missing:?}");
}

#[test]
fn record_weights_takes_live_link_face_packets_too() {
    let a = StageAssets::get();
    let dir = tempfile::tempdir().unwrap();
    let (theirs, ours) = (
        dir.path().join("recorder.csv"),
        dir.path().join("daemon.csv"),
    );
    let mut rec = std::process::Command::new(common::bin())
        .args([
            "record",
            "--weights",
            "--format",
            "livelinkface",
            "--rate",
            "60",
            "--listen",
            "127.0.0.1:0",
            "-o",
        ])
        .arg(&theirs)
        .stderr(std::process::Stdio::piped())
        .spawn()
        .unwrap();
    let mut err = std::io::BufReader::new(rec.stderr.take().unwrap());
    let mut first = String::new();
    std::io::BufRead::read_line(&mut err, &mut first).unwrap();
    let at = first
        .split("sent to ")
        .nth(1)
        .and_then(|r| r.split(' ').next())
        .unwrap()
        .to_string();
    let text = format!(
        "{}[output]\nprofile = \"livelink\"\ntargets = [\"{at}\"]\n[record]\nweights = {:?}\nformat = \"livelinkface\"\n",
        base(a),
        ours.to_str().unwrap()
    );
    let mut d = Served::start_text(&text, &[]);
    let replay = d.replay_loop(&a.take);
    std::thread::sleep(Duration::from_secs(3));
    drop(replay);
    d.drain();
    d.stop();
    // SIGTERM: a clean stop writes everything.
    let ok = std::process::Command::new("kill")
        .args(["-TERM", &rec.id().to_string()])
        .status()
        .unwrap();
    assert!(ok.success());
    assert!(rec.wait().unwrap().success());
    let values = |body: &str| -> Vec<Vec<f32>> {
        body.lines()
            .skip(1)
            .map(|l| l.split(',').skip(2).map(|v| v.parse().unwrap()).collect())
            .collect()
    };
    let (b1, b2) = (
        std::fs::read_to_string(&theirs).unwrap(),
        std::fs::read_to_string(&ours).unwrap(),
    );
    assert_eq!(b1.lines().next(), b2.lines().next(), "the app's header");
    let (got, want) = (values(&b1), values(&b2));
    // The recorder heard every packet the daemon sent: the same rows, in order.
    assert!(got.len() > 150, "{} rows", got.len());
    assert_eq!(got, want);
}

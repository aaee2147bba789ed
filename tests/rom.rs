//! A rig from a range of motion, through the binary: `rig rom`, `corpus --rom`, `record --cues`
//! while the take is replayed live, `rig fit --rom`, and what bad input gets.

use std::io::BufRead;
use std::path::Path;
use std::process::{Command, Stdio};
use std::time::Duration;

mod common;

fn expressd(dir: &Path, args: &[&str]) -> (Option<i32>, String, String) {
    common::run_in(dir, args)
}

/// `expressd` with the words of `line` as its arguments.
fn cli(dir: &Path, line: &str) -> (Option<i32>, String, String) {
    common::run_in(dir, &line.split_whitespace().collect::<Vec<_>>())
}

#[test]
fn a_cue_sheet_a_performed_rom_and_a_fit_through_the_binary() {
    let d = tempfile::tempdir().unwrap();
    let dir = d.path();
    std::fs::write(
        dir.join("shapes.txt"),
        "# the mouth and brows\njawOpen, mouthSmileLeft\nmouthSmileRight\nbrowInnerUp\nmouthPucker\n",
    )
    .unwrap();
    let (code, out, err) = cli(
        dir,
        "rig rom --shapes shapes.txt --hold 2 --rest 1.2 -o cues.csv",
    );
    assert_eq!(code, Some(0), "{out}{err}");
    assert!(out.contains("5 shapes held 2 s with 1.2 s rests"), "{out}");
    let cues =
        expressd::rig::rom::read_cues(&std::fs::read_to_string(dir.join("cues.csv")).unwrap())
            .unwrap();
    let names: Vec<&str> = cues.iter().map(|c| c.shape.as_str()).collect();
    assert_eq!(
        names,
        [
            "neutral",
            "jawOpen",
            "mouthSmileLeft",
            "mouthSmileRight",
            "browInnerUp",
            "mouthPucker"
        ]
    );
    assert!((cues[1].start_s - 4.2).abs() < 1e-9 && (cues[1].end_s - 6.2).abs() < 1e-9);
    assert!((cues[2].start_s - 7.4).abs() < 1e-9);

    // The performer misses one cue.
    let (code, out, err) = cli(
        dir,
        "corpus -o c --utterances 0 --rom --rom-cues cues.csv --skip-cue mouthSmileRight",
    );
    assert_eq!(code, Some(0), "{out}{err}");
    assert!(out.contains("range of motion of 5 cues"), "{out}");
    for f in [
        "rom/rom.c3d",
        "rom/cues.csv",
        "rom/rom.weights.csv",
        "rom/holds.csv",
        "rig.json",
    ] {
        assert!(dir.join("c").join(f).exists(), "{f}");
    }
    let (code, out, err) = cli(
        dir,
        "rig fit --rom c/rom/rom.c3d --cues cues.csv -o rom_rig.json",
    );
    assert_eq!(code, Some(0), "{out}{err}");
    eprintln!("{out}{err}");
    assert!(out.contains("found 4 of 5 cues"), "{out}");
    let line = |name: &str| {
        out.lines()
            .find(|l| l.starts_with(name))
            .unwrap_or_default()
            .to_string()
    };
    assert!(line("jawOpen").contains("CHIN"), "{out}");
    assert!(line("mouthSmileRight").contains("no movement"), "{out}");
    // Named once, with its time.
    let warned: Vec<&str> = err
        .lines()
        .filter(|l| l.contains("mouthSmileRight"))
        .collect();
    assert_eq!(warned.len(), 1, "{err}");
    assert!(
        warned[0].contains("cued 10.6-12.6 s") && warned[0].contains("not fitted"),
        "{err}"
    );
    let (code, out, _) = expressd(dir, &["inspect", "rom_rig.json"]);
    assert_eq!(code, Some(0));
    assert!(out.contains("5 shapes (4 move markers)"), "{out}");
    // The rig solves a take of the same face.
    let (code, out, err) = cli(dir, "solve --rig rom_rig.json c/rom/rom.c3d -o w.csv");
    assert_eq!(code, Some(0), "{out}{err}");
    let (shapes, w) =
        expressd::rig::fit::read_weights_csv(&std::fs::read_to_string(dir.join("w.csv")).unwrap())
            .unwrap();
    let jaw = shapes.iter().position(|s| s == "jawOpen").unwrap();
    let peak = w.iter().map(|r| r[jaw]).fold(0.0, f64::max);
    assert!(peak > 0.85, "jawOpen solved to at most {peak}");
}

#[test]
fn bad_rom_input_is_named() {
    let d = tempfile::tempdir().unwrap();
    let dir = d.path();
    std::fs::write(dir.join("few.txt"), "jawOpen\nbrowInnerUp\n").unwrap();
    assert_eq!(
        expressd(dir, &["rig", "rom", "--shapes", "few.txt", "-o", "few.csv"]).0,
        Some(0)
    );
    assert_eq!(expressd(dir, &["rig", "rom", "-o", "all.csv"]).0, Some(0));
    let (code, out, err) = cli(dir, "corpus -o c --utterances 0 --rom --rom-cues few.csv");
    assert_eq!(code, Some(0), "{out}{err}");

    // A take shorter than its cue sheet.
    let (code, _, err) = cli(dir, "rig fit --rom c/rom/rom.c3d --cues all.csv -o r.json");
    assert_eq!(code, Some(2), "{err}");
    assert!(
        err.contains("rom.c3d")
            && err.contains("all.csv")
            && err.contains("stops before the cue for"),
        "{err}"
    );
    assert!(!dir.join("r.json").exists());

    // A cue sheet naming an unknown shape.
    std::fs::write(
        dir.join("typo.csv"),
        "start_s,end_s,shape,weight\n0,3,neutral,0\n4,5.5,jawOpen,1\n6.5,8,mouthSmile_L,1\n",
    )
    .unwrap();
    let (code, _, err) = cli(dir, "rig fit --rom c/rom/rom.c3d --cues typo.csv -o r.json");
    assert_eq!(code, Some(2), "{err}");
    assert!(
        err.contains("typo.csv") && err.contains("line 4") && err.contains("mouthSmile_L"),
        "{err}"
    );
    assert!(err.contains("mouthSmileLeft"), "a hint: {err}");

    // A shape list naming an unknown shape; a hold that is no time.
    std::fs::write(dir.join("bad.txt"), "jawOpen\nsmile\n").unwrap();
    let (code, _, err) = expressd(dir, &["rig", "rom", "--shapes", "bad.txt", "-o", "x.csv"]);
    assert_eq!(code, Some(2), "{err}");
    assert!(
        err.contains("bad.txt") && err.contains("line 2") && err.contains("\"smile\""),
        "{err}"
    );
    let (code, _, err) = expressd(dir, &["rig", "rom", "--hold", "0", "-o", "x.csv"]);
    assert_eq!(code, Some(2), "{err}");
    assert!(err.contains("--hold"), "{err}");

    // A take in which the actor held nothing: every cue is named, and no rig is written.
    let (code, out, err) = cli(
        dir,
        "corpus -o idle --utterances 0 --rom --rom-cues few.csv --skip-cue jawOpen browInnerUp",
    );
    assert_eq!(code, Some(0), "{out}{err}");
    let (code, out, err) = cli(
        dir,
        "rig fit --rom idle/rom/rom.c3d --cues few.csv -o r.json",
    );
    assert_eq!(code, Some(2), "{out}{err}");
    assert!(
        err.contains("idle/rom/rom.c3d") && err.contains("no cue"),
        "{err}"
    );
    assert_eq!(err.matches("no movement").count(), 2, "{err}");
    assert!(!dir.join("r.json").exists());
}

#[test]
fn record_cues_the_actor_as_the_take_comes_and_the_recording_fits() {
    let d = tempfile::tempdir().unwrap();
    let dir = d.path();
    std::fs::write(dir.join("s.txt"), "jawOpen\nmouthSmileLeft\nbrowInnerUp\n").unwrap();
    assert_eq!(
        expressd(dir, &["rig", "rom", "--shapes", "s.txt", "-o", "cues.csv"]).0,
        Some(0)
    );
    let (code, out, err) = cli(dir, "corpus -o c --utterances 0 --rom --rom-cues cues.csv");
    assert_eq!(code, Some(0), "{out}{err}");

    let mut rec = Command::new(env!("CARGO_BIN_EXE_expressd"))
        .current_dir(dir)
        .args([
            "record",
            "--listen",
            "127.0.0.1:0",
            "-o",
            "live.c3d",
            "--cues",
            "cues.csv",
        ])
        .stdout(Stdio::piped())
        .stderr(Stdio::piped())
        .spawn()
        .unwrap();
    let mut err = std::io::BufReader::new(rec.stderr.take().unwrap());
    let mut first = String::new();
    err.read_line(&mut first).unwrap();
    let port: u16 = first
        .strip_prefix("expressd: recording 127.0.0.1:")
        .and_then(|r| r.split(' ').next())
        .and_then(|p| p.parse().ok())
        .unwrap_or_else(|| panic!("not the recorder's first line: {first:?}"));
    let (tx, rx) = crossbeam_channel::unbounded::<String>();
    let reader = std::thread::spawn(move || {
        for l in err.lines().map_while(Result::ok) {
            let _ = tx.send(l);
        }
    });
    let first_cue = rx.recv_timeout(Duration::from_secs(10)).unwrap();
    assert_eq!(first_cue, "cues: waiting for the first frame");
    let ok = Command::new(env!("CARGO_BIN_EXE_expressd"))
        .current_dir(dir)
        .args([
            "replay",
            "c/rom/rom.c3d",
            "--to",
            &format!("127.0.0.1:{port}"),
            "--speed",
            "4",
        ])
        .stdout(Stdio::null())
        .status()
        .unwrap();
    assert!(ok.success());
    let mut lines = Vec::new();
    loop {
        let l = rx
            .recv_timeout(Duration::from_secs(20))
            .expect("the cues stopped coming");
        let done = l.starts_with("cues: all 4 shown");
        lines.push(l);
        if done {
            break;
        }
    }
    Command::new("kill")
        .args(["-TERM", &rec.id().to_string()])
        .status()
        .unwrap();
    let out = rec.wait_with_output().unwrap();
    assert!(out.status.success());
    reader.join().unwrap();
    eprintln!("{}", lines.join("\n"));
    // In order, each at its time in the take.
    let want = [
        ("0.0 s", "cue 0: NEUTRAL"),
        ("1.0 s", "next: jawOpen in 3"),
        ("3.0 s", "next: jawOpen in 1"),
        ("4.0 s", "cue 1: HOLD jawOpen (1.5 s)"),
        ("5.5 s", "rest"),
        ("6.5 s", "cue 2: HOLD mouthSmileLeft (1.5 s)"),
        ("9.0 s", "cue 3: HOLD browInnerUp (1.5 s)"),
    ];
    let mut at = 0;
    for (t, text) in want {
        let k = lines[at..]
            .iter()
            .position(|l| l.trim_start().starts_with(t) && l.contains(text))
            .unwrap_or_else(|| panic!("no {t} {text:?} after line {at}: {lines:#?}"));
        at += k + 1;
    }
    // What was recorded is the take, and fits.
    let (code, out, err) = expressd(
        dir,
        &[
            "rig", "fit", "--rom", "live.c3d", "--cues", "cues.csv", "-o", "r.json",
        ],
    );
    assert_eq!(code, Some(0), "{out}{err}");
    assert!(out.contains("found 3 of 3 cues"), "{out}{err}");
}

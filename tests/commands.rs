//! The offline commands as a user meets them, through the real binary.

mod common;

use common::StageAssets;
use std::process::{Command, Stdio};
use std::time::Duration;

fn expressd() -> Command {
    Command::new(common::bin())
}

#[test]
fn corpus_refuses_a_folder_that_holds_files_unless_forced() {
    let dir = tempfile::tempdir().unwrap();
    let out = dir.path().join("c");
    let run = |force: bool| {
        let mut c = expressd();
        c.args(["corpus", "--utterances", "1", "-o"]).arg(&out);
        if force {
            c.arg("--force");
        }
        c.output().unwrap()
    };
    assert!(run(false).status.success(), "a new folder");
    let second = run(false);
    assert_eq!(second.status.code(), Some(2));
    let err = String::from_utf8_lossy(&second.stderr);
    assert!(
        err.contains("already holds files") && err.contains("--force"),
        "{err}"
    );
    assert!(run(true).status.success(), "--force writes over it");
    // An empty folder is fine.
    let empty = dir.path().join("e");
    std::fs::create_dir(&empty).unwrap();
    let ok = expressd()
        .args(["corpus", "--utterances", "1", "-o"])
        .arg(&empty)
        .output()
        .unwrap();
    assert!(ok.status.success());
}

#[test]
fn a_negative_intensity_is_a_value_that_is_refused_by_name() {
    let a = StageAssets::get();
    let dir = tempfile::tempdir().unwrap();
    let out = expressd()
        .args(["synth", "--model"])
        .arg(&a.model)
        .arg("--neutral")
        .arg(&a.take)
        .args(["--expression", "happy", "--intensity", "-0.2", "-o"])
        .arg(dir.path().join("o.c3d"))
        .output()
        .unwrap();
    let err = String::from_utf8_lossy(&out.stderr);
    assert_eq!(out.status.code(), Some(2), "{err}");
    assert!(err.contains("--intensity -0.2 is outside 0..1"), "{err}");
}

/// A command whose stdout closes before it writes (`| head -1`) ends without a panic: the
/// short commands as other Unix tools do, and the long-running ones (which ignore SIGPIPE, so
/// a peer that goes away is an error they report) with their work done and exit 0.
#[test]
fn a_closed_stdout_is_no_panic() {
    let a = StageAssets::get();
    let replay = vec![
        "replay".to_string(),
        a.take.display().to_string(),
        "--to".into(),
        "127.0.0.1:9".into(),
        "--speed".into(),
        "20".into(),
    ];
    for args in [
        vec!["inspect".to_string(), a.take.display().to_string()],
        vec![
            "inspect".into(),
            "--json".into(),
            a.model.display().to_string(),
        ],
        replay.clone(),
    ] {
        let mut child = expressd()
            .args(&args)
            .stdout(Stdio::piped())
            .stderr(Stdio::piped())
            .spawn()
            .unwrap();
        drop(child.stdout.take());
        let out = child.wait_with_output().unwrap();
        let err = String::from_utf8_lossy(&out.stderr);
        assert!(!err.contains("panicked"), "{args:?}: {err}");
        assert_ne!(out.status.code(), Some(101), "{args:?}: {err}");
        if args == replay {
            assert!(out.status.success(), "{args:?}: {err}");
        }
    }
}

/// `replay --format vicon` serves the take as a Vicon DataStream server, and a daemon
/// configured for Vicon input takes every frame of it.
#[test]
fn replay_serves_vicon_to_a_daemon_that_takes_every_frame() {
    let _one = common::serial();
    let a = StageAssets::get();
    let frames = a.neutral.frames() as u64;
    let (mut server, at) = common::vicon_server(&a.take, &[]);
    let osc = std::net::UdpSocket::bind("127.0.0.1:0").unwrap();
    let mut d = common::Served::start(
        a,
        &osc,
        0.25,
        &[("input", &format!("format = \"vicon\"\nserver = \"{at}\""))],
    );
    // While it streams, its frames are live: the status line measures their latency (a stream
    // timed wrongly is held as stalled and has none).
    let mut lines = Vec::new();
    while lines.len() < 8 {
        match d.wait_line(
            |l| l.contains("latency beyond delay"),
            Duration::from_secs(2),
        ) {
            Some(l) => lines.push(l),
            None => break,
        }
    }
    // From the second second on (status every 0.25 s): the frames are live (a window may
    // miss when other tests starve the server of the processor, so half of them suffice; a
    // stream timed wrongly is stalled in every one).
    assert!(lines.len() >= 8, "{}", d.log.join("\n"));
    let live = lines[4..8]
        .iter()
        .filter(|l| l.contains("latency beyond delay p50 0"))
        .count();
    assert!(live >= 2, "{}", lines[4..8].join("\n"));
    let status = server.0.wait().unwrap();
    let mut out = String::new();
    std::io::Read::read_to_string(server.0.stdout.as_mut().unwrap(), &mut out).unwrap();
    assert!(status.success(), "{out}");
    assert!(out.contains(&format!("sent {frames} frames")), "{out}");
    std::thread::sleep(Duration::from_millis(100));
    let log = d.stop();
    assert_eq!(
        common::stopped_count(&log, "frames in"),
        frames,
        "every frame of the take: {log}"
    );
}

/// `serve --check` opens every file the configuration names, and refuses what `serve` would.
#[test]
fn serve_check_refuses_the_map_files_serve_refuses() {
    let a = StageAssets::get();
    let dir = tempfile::tempdir().unwrap();
    let bad_line = dir.path().join("bad_line.csv");
    std::fs::write(&bad_line, "# subject,marker,label\nFace,only-two\n").unwrap();
    let unknown = dir.path().join("unknown.csv");
    std::fs::write(
        &unknown,
        format!("Face,F01,{}\nFace,F02,NOT_A_MARKER\n", a.markers[0]),
    )
    .unwrap();
    let nat_bad = dir.path().join("natnet.csv");
    std::fs::write(&nat_bad, "1,x,JAW\n").unwrap();
    let labels_empty = dir.path().join("labels.txt");
    std::fs::write(&labels_empty, "\n\n").unwrap();
    let missing = dir.path().join("missing.csv");
    let cases = [
        ("vicon_map", &missing, "missing.csv"),
        ("vicon_map", &bad_line, "line 2"),
        (
            "vicon_map",
            &unknown,
            "\"NOT_A_MARKER\" is not a rig marker",
        ),
        ("natnet_map", &nat_bad, "line 1"),
        ("labels", &labels_empty, "names no marker"),
    ];
    for (key, file, says) in cases {
        let cfg = dir.path().join("c.toml");
        std::fs::write(
            &cfg,
            common::stage_config(
                a,
                9,
                0.0,
                &[("input", &format!("{key} = {:?}", file.to_str().unwrap()))],
            ),
        )
        .unwrap();
        for check in [true, false] {
            let mut c = expressd();
            c.args(["serve", "--config"]).arg(&cfg);
            if check {
                c.arg("--check");
            }
            let out = common::output_within(&mut c, 30.0);
            let err = String::from_utf8_lossy(&out.stderr);
            assert_eq!(out.status.code(), Some(2), "{key} check={check}: {err}");
            assert!(
                err.contains(file.file_name().unwrap().to_str().unwrap()) && err.contains(says),
                "{key} check={check}: {err}"
            );
        }
    }
    // A good map passes.
    let good = dir.path().join("good.csv");
    std::fs::write(&good, format!("Face,F01,{}\n", a.markers[0])).unwrap();
    let cfg = dir.path().join("c.toml");
    std::fs::write(
        &cfg,
        common::stage_config(
            a,
            9,
            0.0,
            &[(
                "input",
                &format!("vicon_map = {:?}", good.to_str().unwrap()),
            )],
        ),
    )
    .unwrap();
    let out = expressd()
        .args(["serve", "--check", "--config"])
        .arg(&cfg)
        .output()
        .unwrap();
    assert!(
        out.status.success(),
        "{}",
        String::from_utf8_lossy(&out.stderr)
    );
}

/// A truncated take is refused by name (it moved the model's eigenvalues with exit 0); with
/// `--skip-bad` it is left out, saying so; an emotion folder with no takes is named.
#[test]
fn analyze_refuses_a_truncated_take_and_names_what_it_leaves_out() {
    let dir = tempfile::tempdir().unwrap();
    let corpus = dir.path().join("corpus");
    expressd::performer::write_corpus_with(&corpus, 4, 3, false, false).unwrap();
    let victim = corpus.join("happy/utt002.c3d");
    let bytes = std::fs::read(&victim).unwrap();
    std::fs::write(&victim, &bytes[..bytes.len() / 2]).unwrap();
    std::fs::create_dir(corpus.join("surprised")).unwrap();
    let model = dir.path().join("m.json");
    let run = |skip: bool| {
        let mut c = expressd();
        c.arg("analyze").arg(&corpus).arg("-o").arg(&model);
        if skip {
            c.arg("--skip-bad");
        }
        c.output().unwrap()
    };
    let out = run(false);
    let err = String::from_utf8_lossy(&out.stderr);
    assert_eq!(out.status.code(), Some(2), "{err}");
    assert!(
        err.contains("utt002.c3d") && err.contains("truncated") && err.contains("--skip-bad"),
        "{err}"
    );
    assert!(!model.exists(), "no model from a damaged corpus");
    let out = run(true);
    let err = String::from_utf8_lossy(&out.stderr);
    assert!(out.status.success(), "{err}");
    assert!(
        err.contains("left out") && err.contains("utt002.c3d"),
        "{err}"
    );
    assert!(
        err.contains("surprised") && err.contains("no .c3d takes"),
        "{err}"
    );
    let stdout = String::from_utf8_lossy(&out.stdout);
    assert!(
        stdout.contains("happy 3"),
        "three happy takes are left: {stdout}"
    );
}

fn inspect(file: &std::path::Path) -> (Option<i32>, String, String) {
    let out = expressd().arg("inspect").arg(file).output().unwrap();
    (
        out.status.code(),
        String::from_utf8_lossy(&out.stdout).into_owned(),
        String::from_utf8_lossy(&out.stderr).into_owned(),
    )
}

/// Festival/xlabel label files (CMU ARCTIC's) are read as alignments; files of no known kind
/// are named as such; a rig where a model belongs (and back) says which was expected.
#[test]
fn inspect_reads_xlabel_and_names_files_it_does_not_know() {
    let dir = tempfile::tempdir().unwrap();
    let lab = dir.path().join("arctic_a0001.lab");
    std::fs::write(
        &lab,
        "separator ;\nnfields 1\n#\n    0.16500 125 pau\n    0.24000 125 ao\n    0.30500 125 th\n",
    )
    .unwrap();
    let (code, out, err) = inspect(&lab);
    assert_eq!(code, Some(0), "{err}");
    assert!(out.contains("xlabel") && out.contains("pau ao th"), "{out}");
    let out = expressd()
        .args(["inspect", "--json"])
        .arg(&lab)
        .output()
        .unwrap();
    let v: serde_json::Value = serde_json::from_slice(&out.stdout).unwrap();
    assert_eq!(v["format"], "xlabel");
    assert_eq!(
        v["tiers"][0]["entries"][1],
        serde_json::json!([0.165, 0.24, "ao"])
    );

    let csv = dir.path().join("curve.csv");
    std::fs::write(&csv, "time_s,intensity\n0,0.2\n1.5,0.9\n").unwrap();
    let (code, _, err) = inspect(&csv);
    assert_eq!(code, Some(2), "{err}");
    assert!(
        err.contains("curve.csv") && err.contains("not a kind of file") && err.contains("CSV"),
        "{err}"
    );

    let bin = dir.path().join("packet.bin");
    std::fs::write(&bin, [7u8, 0, 0xff, 0xfe, 0x80, 0x81, 0x00, 0xc3, 0x28]).unwrap();
    let (code, _, err) = inspect(&bin);
    assert_eq!(code, Some(2), "{err}");
    assert!(
        err.contains("not a kind of file") && err.contains("tried C3D, Praat TextGrid"),
        "{err}"
    );

    let a = StageAssets::get();
    let out = expressd()
        .arg("plot")
        .arg(&a.rig)
        .arg("-o")
        .arg(dir.path().join("p.svg"))
        .output()
        .unwrap();
    let err = String::from_utf8_lossy(&out.stderr);
    assert_eq!(out.status.code(), Some(2), "{err}");
    assert!(
        err.contains("expected an expression model") && err.contains("this is a rig"),
        "{err}"
    );
    let out = expressd()
        .args(["solve", "--rig"])
        .arg(&a.model)
        .arg(&a.take)
        .arg("-o")
        .arg(dir.path().join("w.csv"))
        .output()
        .unwrap();
    let err = String::from_utf8_lossy(&out.stderr);
    assert_eq!(out.status.code(), Some(2), "{err}");
    assert!(
        err.contains("expected a rig") && err.contains("this is an expression model"),
        "{err}"
    );
}

/// `synth` reports what it wrote (the frame count of the file, the grown span in the take's
/// seconds) and says what a patch without a qualified candidate means.
#[test]
fn synth_reports_the_frames_it_writes() {
    let a = StageAssets::get();
    let dir = tempfile::tempdir().unwrap();
    let o = dir.path().join("h.c3d");
    let out = expressd()
        .args(["synth", "--model"])
        .arg(&a.model)
        .arg("--neutral")
        .arg(&a.take)
        .args(["--expression", "happy", "-o"])
        .arg(&o)
        .output()
        .unwrap();
    let text = String::from_utf8_lossy(&out.stdout);
    assert!(out.status.success(), "{text}");
    let t = expressd::formats::read_c3d_file(&o).unwrap().take;
    let n = &a.neutral;
    assert_eq!(t.frames(), n.frames());
    assert!(
        text.contains(&format!("({} frames at 120 Hz)", t.frames())),
        "{text}"
    );
    assert!(
        text.contains(&format!("over the take's {:.2} s", n.duration_s())),
        "{text}"
    );
    assert!(
        text.contains("joined within the tolerance"),
        "what a stuck patch means: {text}"
    );
}

/// The README's tour, exactly as written there (between its `<!-- tour -->` marks), run in an
/// empty folder with this build's `expressd` on the PATH: every line succeeds and leaves what
/// it says.
#[test]
fn the_readme_tour_runs_as_pasted() {
    let readme =
        std::fs::read_to_string(concat!(env!("CARGO_MANIFEST_DIR"), "/README.md")).unwrap();
    let tour = readme
        .split("<!-- tour -->")
        .nth(1)
        .and_then(|t| t.split("<!-- /tour -->").next())
        .expect("the README's tour marks");
    let script: String = tour
        .lines()
        .filter(|l| !l.starts_with("```"))
        .collect::<Vec<_>>()
        .join("\n");
    assert!(script.contains("expressd corpus") && script.contains("expressd rig fit"));
    let dir = tempfile::tempdir().unwrap();
    let bin_dir = common::bin().parent().unwrap().to_path_buf();
    let path = format!(
        "{}:{}",
        bin_dir.display(),
        std::env::var("PATH").unwrap_or_default()
    );
    let out = Command::new("sh")
        .args(["-e", "-c", &script])
        .current_dir(dir.path())
        .env("PATH", path)
        .output()
        .unwrap();
    let (o, e) = (
        String::from_utf8_lossy(&out.stdout),
        String::from_utf8_lossy(&out.stderr),
    );
    assert!(out.status.success(), "the tour stopped:\n{o}\n{e}");
    for f in [
        "corpus/rig.json",
        "model.json",
        "piees.svg",
        "curve.csv",
        "happy.c3d",
        "happy.weights.csv",
        "fitted.json",
    ] {
        assert!(dir.path().join(f).exists(), "{f} after the tour: {o}");
    }
    assert!(
        o.contains("PIEES model")
            && o.contains("wrote happy.c3d")
            && o.contains("fitted 52 shapes"),
        "{o}"
    );
    assert!(o.contains("sent "), "the replay line: {o}");
}

/// A face whose forehead markers have no telling names: analyze and rig fit choose the markers
/// that stay most rigid with each other (and say which); `--stable` takes globs and lists.
#[test]
fn stable_markers_are_found_by_geometry_when_no_label_names_them() {
    let dir = tempfile::tempdir().unwrap();
    let corpus = dir.path().join("corpus");
    expressd::performer::write_corpus_with(&corpus, 3, 5, false, true).unwrap();
    std::fs::remove_file(corpus.join("rig.json")).unwrap();
    // The same corpus with telling names, stabilised on the markers they name.
    let named = dir.path().join("named.json");
    let out = expressd()
        .arg("analyze")
        .arg(&corpus)
        .arg("-o")
        .arg(&named)
        .output()
        .unwrap();
    assert!(
        out.status.success(),
        "{}",
        String::from_utf8_lossy(&out.stderr)
    );
    // The eyelid markers the named run leaves out, by their new names.
    let mut ignore: Vec<String> = Vec::new();
    for e in ["neutral", "happy", "angry", "sad"] {
        for entry in std::fs::read_dir(corpus.join(e)).unwrap() {
            let p = entry.unwrap().path();
            if p.extension().is_some_and(|x| x == "c3d") {
                let mut t = expressd::formats::read_c3d_file(&p).unwrap().take;
                if ignore.is_empty() {
                    ignore = (0..t.labels.len())
                        .filter(|&k| t.labels[k].contains("LID"))
                        .map(|k| format!("F{k:03}"))
                        .collect();
                }
                t.labels = (0..t.labels.len()).map(|k| format!("F{k:03}")).collect();
                expressd::formats::write_c3d_file(&p, &t).unwrap();
            }
        }
    }
    let model = dir.path().join("m.json");
    let out = expressd()
        .arg("analyze")
        .arg(&corpus)
        .arg("-o")
        .arg(&model)
        .arg("--ignore")
        .args(&ignore)
        .output()
        .unwrap();
    let err = String::from_utf8_lossy(&out.stderr);
    assert!(out.status.success(), "{err}");
    assert!(err.contains("stay most rigid"), "{err}");
    let m = expressd::model::Model::load(&model).unwrap();
    assert!(m.stable_markers.len() >= 3);
    // The expression space found is as large as the one the named markers give: the variance
    // in its dimensions within 10% (on 3 sentences the split between the dimensions moves
    // more than the whole).
    let n = expressd::model::Model::load(&named).unwrap();
    let (vm, vn) = (
        m.eigenvalues.iter().sum::<f64>(),
        n.eigenvalues.iter().sum::<f64>(),
    );
    assert!(
        (vm - vn).abs() <= 0.1 * vn,
        "eigenvalues {:?} against {:?} with named markers",
        m.eigenvalues,
        n.eigenvalues
    );
    // rig fit chooses them the same way.
    let pair = format!(
        "{}:{}",
        corpus.join("neutral/utt001.c3d").display(),
        corpus.join("neutral/utt001.weights.csv").display()
    );
    let out = expressd()
        .args(["rig", "fit", &pair, "-o"])
        .arg(dir.path().join("rig.json"))
        .output()
        .unwrap();
    let err = String::from_utf8_lossy(&out.stderr);
    assert!(out.status.success(), "{err}");
    assert!(
        err.contains("note:") && err.contains("stay most rigid"),
        "{err}"
    );
    // Globs and comma lists name them too.
    let glob = format!("{},F00?", m.stable_markers[0]);
    let out = expressd()
        .arg("analyze")
        .arg(&corpus)
        .arg("-o")
        .arg(dir.path().join("m2.json"))
        .args(["--stable", &glob])
        .arg("--ignore")
        .args(&ignore)
        .output()
        .unwrap();
    let err = String::from_utf8_lossy(&out.stderr);
    let m2 = expressd::model::Model::load(&dir.path().join("m2.json"));
    assert!(out.status.success(), "{err}");
    let want = 10 + usize::from(!m.stable_markers[0].starts_with("F00"));
    assert_eq!(
        m2.unwrap().stable_markers.len(),
        want,
        "F000..F009 and the first chosen"
    );
    let out = expressd()
        .arg("analyze")
        .arg(&corpus)
        .arg("-o")
        .arg(dir.path().join("m3.json"))
        .args(["--stable", "NOSE*"])
        .output()
        .unwrap();
    assert_eq!(out.status.code(), Some(2));
    assert!(String::from_utf8_lossy(&out.stderr).contains("\"NOSE*\" matches no marker"));
}

/// `replay --format natnet` into a daemon with `[input] format = "natnet"`: every frame of the
/// take arrives, and its markers are the rig's.
#[test]
fn replay_sends_natnet_to_a_daemon_that_takes_every_frame() {
    let _one = common::serial();
    let a = StageAssets::get();
    let frames = a.neutral.frames() as u64;
    let osc = std::net::UdpSocket::bind("127.0.0.1:0").unwrap();
    let mut d = common::Served::start(a, &osc, 0.25, &[("input", "format = \"natnet\"")]);
    let out = expressd()
        .arg("replay")
        .arg(&a.take)
        .args([
            "--format",
            "natnet",
            "--speed",
            "2",
            "--to",
            &d.input.to_string(),
        ])
        .output()
        .unwrap();
    assert!(
        out.status.success(),
        "{}",
        String::from_utf8_lossy(&out.stderr)
    );
    let seen = d.wait_line(|l| l.contains("rig markers seen"), Duration::from_secs(2));
    let log = d.stop();
    assert_eq!(common::stopped_count(&log, "frames in"), frames, "{log}");
    let seen = seen.unwrap();
    assert!(!seen.contains("rig markers seen 0/"), "{seen}");
}

/// The help texts say what each command takes.
#[test]
fn help_texts_name_what_each_command_takes() {
    let help = |args: &[&str]| {
        let out = expressd().args(args).arg("--help").output().unwrap();
        assert!(out.status.success());
        String::from_utf8_lossy(&out.stdout).into_owned()
    };
    let h = help(&["inspect"]);
    assert!(
        h.contains("model") && h.contains("rig") && h.contains("xlabel"),
        "{h}"
    );
    let h = help(&["replay"]);
    assert!(
        h.contains("NatNet") && h.contains("Vicon DataStream"),
        "{h}"
    );
    let h = help(&["record"]);
    assert!(h.contains("MKF1 or NatNet"), "{h}");
    let h = help(&[]);
    assert!(
        h.contains(
            "learning a rig from a ROM take or from takes recorded with known blend-shape weights"
        ),
        "{h}"
    );
    let h = help(&["analyze"]);
    assert!(h.contains("globs") && h.contains("--skip-bad"), "{h}");
}

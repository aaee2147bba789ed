//! The documented configuration is the default one, and bad keys are refused.

use expressd::live::config::Config;
use std::path::Path;
use std::process::Command;

fn documented() -> String {
    std::fs::read_to_string(concat!(env!("CARGO_MANIFEST_DIR"), "/config/expressd.toml")).unwrap()
}

#[test]
fn the_documented_file_holds_exactly_the_defaults() {
    let c = Config::parse(&documented(), Path::new("config/expressd.toml")).unwrap();
    assert_eq!(c, Config::default());
}

#[test]
fn unknown_keys_and_bad_values_are_errors_naming_the_line() {
    let text = documented().replace("delay_ms = 10.0", "delay_ms = 10.0\ndelay_msec = 3");
    let e = Config::parse(&text, Path::new("x.toml"))
        .unwrap_err()
        .to_string();
    assert!(e.contains("x.toml") && e.contains("delay_msec"), "{e}");
    let text = documented().replace("profile = \"vmc\"", "profile = \"osc\"");
    let e = Config::parse(&text, Path::new("x.toml"))
        .unwrap_err()
        .to_string();
    assert!(e.contains("output.profile"), "{e}");
    let text = documented().replace("rate_hz = 60.0", "rate_hz = 50.0");
    assert!(Config::parse(&text, Path::new("x.toml"))
        .unwrap_err()
        .to_string()
        .contains("output.rate_hz"));
    for (from, to, key) in [
        (
            "cpu_dma_latency_us = -1",
            "cpu_dma_latency_us = -5",
            "realtime.cpu_dma_latency_us",
        ),
        ("synth_cpu = -1", "synth_cpu = 4096", "realtime.synth_cpu"),
        ("wait = \"sleep\"", "wait = \"busy\"", "realtime.wait"),
        // Spinning keeps a processor busy: only on one set aside for it.
        ("wait = \"sleep\"", "wait = \"spin\"", "realtime.synth_cpu"),
    ] {
        let e = Config::parse(&documented().replace(from, to), Path::new("x.toml"))
            .unwrap_err()
            .to_string();
        assert!(e.contains(key), "{e}");
    }
}

#[test]
fn values_are_typed_and_the_files_spellings_of_none_still_read() {
    use expressd::live::config::InputFormat;
    let parse =
        |from: &str, to: &str| Config::parse(&documented().replace(from, to), Path::new("x.toml"));
    // The documented file's "" and -1 are "none".
    let d = Config::default();
    assert_eq!(
        (
            d.input.labels.clone(),
            d.input.stream_id,
            d.realtime.synth_cpu
        ),
        (None, None, None)
    );
    // One value at a time, each read as what it is.
    let c = parse("stream_id = -1", "stream_id = 3").unwrap();
    assert_eq!(c.input.stream_id, Some(3));
    let c = parse("synth_cpu = -1", "synth_cpu = 1").unwrap();
    assert_eq!(c.realtime.synth_cpu, Some(1));
    let c = parse("labels = \"\"", "labels = \"/etc/expressd/labels.txt\"").unwrap();
    assert_eq!(
        c.input.labels.as_deref(),
        Some(Path::new("/etc/expressd/labels.txt"))
    );
    let c = parse("listen = \"127.0.0.1:39541\"", "listen = \"\"").unwrap();
    assert_eq!(c.control.listen, None);
    let c = parse("format = \"mkf1\"", "format = \"natnet\"").unwrap();
    assert_eq!(c.input.format, InputFormat::Natnet);
    let c = parse("bind = \"127.0.0.1:9763\"", "bind = \"0.0.0.0:9000\"").unwrap();
    assert_eq!(c.input.bind, "0.0.0.0:9000".parse().unwrap());
    // Wrong values are refused, naming the key.
    for (from, to, key) in [
        ("synth_cpu = -1", "synth_cpu = -2", "realtime.synth_cpu"),
        ("stream_id = -1", "stream_id = 1.5", "input.stream_id"),
        (
            "bind = \"127.0.0.1:9763\"",
            "bind = \"localhost\"",
            "input.bind",
        ),
        ("format = \"mkf1\"", "format = \"c3d\"", "input.format"),
        (
            "listen = \"127.0.0.1:39541\"",
            "listen = \"39541\"",
            "control.listen",
        ),
    ] {
        let e = parse(from, to).unwrap_err().to_string();
        assert!(e.contains(key), "{to}: {e}");
    }
}

#[test]
fn serve_check_validates_and_exits() {
    let dir = tempfile::tempdir().unwrap();
    expressd::performer::write_corpus_with(dir.path(), 3, 2, false, false).unwrap();
    let model = dir.path().join("m.json");
    expressd::analysis::analyze(dir.path(), &Default::default())
        .unwrap()
        .model
        .save(&model)
        .unwrap();
    let good = documented()
        .replace("[model]\n# PIEES model (from `expressd analyze`). Empty = the built-in model (synthetic performer).\npath = \"\"", &format!("[model]\npath = {:?}", model.to_str().unwrap()))
        .replace("[rig]\n# Rig file (SPEC section 5). Empty = the built-in rig (synthetic performer, ARKit's 52 shapes).\npath = \"\"", &format!("[rig]\npath = {:?}", dir.path().join("rig.json").to_str().unwrap()));
    let cfg = dir.path().join("expressd.toml");
    std::fs::write(&cfg, &good).unwrap();
    let out = Command::new(env!("CARGO_BIN_EXE_expressd"))
        .args(["serve", "--check", "--config"])
        .arg(&cfg)
        .output()
        .unwrap();
    assert!(
        out.status.success(),
        "{}",
        String::from_utf8_lossy(&out.stderr)
    );
    std::fs::write(
        &cfg,
        good.replace("emotion = \"happy\"", "emotion = \"bored\""),
    )
    .unwrap();
    let out = Command::new(env!("CARGO_BIN_EXE_expressd"))
        .args(["serve", "--check", "--config"])
        .arg(&cfg)
        .output()
        .unwrap();
    assert_eq!(out.status.code(), Some(2));
    assert!(String::from_utf8_lossy(&out.stderr).contains("bored"));
    std::fs::write(&cfg, good.replace("[log]", "[logging]")).unwrap();
    let out = Command::new(env!("CARGO_BIN_EXE_expressd"))
        .args(["serve", "--check", "--config"])
        .arg(&cfg)
        .output()
        .unwrap();
    assert_eq!(out.status.code(), Some(2));
    assert!(String::from_utf8_lossy(&out.stderr).contains("expressd.toml"));
}

#[test]
fn a_live_link_output_without_targets_goes_to_port_11111() {
    let parse = |t: &str| Config::parse(t, Path::new("x.toml")).unwrap();
    let port = |o: &expressd::live::config::Output| -> Vec<String> {
        o.targets.iter().map(|t| t.to_string()).collect()
    };
    assert_eq!(port(&parse("").output), ["127.0.0.1:39539"]);
    assert_eq!(
        port(&parse("[output]\nprofile = \"livelink\"\n").output),
        ["127.0.0.1:11111"]
    );
    let written = parse("[output]\nprofile = \"livelink\"\ntargets = [\"10.0.0.5:11111\"]\n");
    assert_eq!(port(&written.output), ["10.0.0.5:11111"]);
    let c = parse(
        "[[actor]]\nname = \"ana\"\n[[actor.output]]\ntargets = [\"127.0.0.1:9000\"]\n\
         [[actor.output]]\nprofile = \"livelink\"\n\
         [[actor]]\nname = \"bob\"\nstream_id = 2\n[[actor.output]]\nprofile = \"livelink\"\ntargets = [\"127.0.0.1:7\"]\n",
    );
    let outs: Vec<Vec<String>> = c
        .actors
        .iter()
        .flat_map(|a| a.output.iter().map(port))
        .collect();
    assert_eq!(
        outs,
        [
            vec!["127.0.0.1:9000"],
            vec!["127.0.0.1:11111"],
            vec!["127.0.0.1:7"]
        ]
    );
}

//! MIDI faders and pads (SPEC section 13) through the real binary: MIDI bytes written into a
//! socat pty standing in for `/dev/snd/midiC1D0` (running status, interleaved clock bytes,
//! SysEx, a stray byte, note on and off) move each actor's intensity and emotion as the map
//! says, one value at a time, read back on each actor's status line; soft takeover holds the
//! fader after OSC control moved the value until it crosses it; the device unplugged and
//! plugged back in is reopened.

mod common;

use common::{Served, StageAssets};
use std::io::Write;
use std::time::Duration;

/// Waits for the next status line of each actor and checks how each ends.
fn expect(d: &mut Served, after: &str, want: &[(&str, &str)]) {
    d.drain();
    for (who, end) in want {
        let line = d
            .wait_line(
                |l| l.starts_with(&format!("expressd: actor {who} ")) && l.ends_with(end),
                Duration::from_secs(3),
            )
            .unwrap_or_else(|| {
                panic!(
                    "after {after}: actor {who} does not reach {end:?}:\n{}",
                    d.log[d.log.len().saturating_sub(12)..].join("\n")
                )
            });
        assert!(line.contains("| expression"), "{line}");
    }
}

#[test]
fn midi_moves_the_actors_as_mapped_with_soft_takeover_and_survives_an_unplug() {
    if !common::tool("socat") {
        return;
    }
    let a = StageAssets::get();
    let dir = tempfile::tempdir().unwrap();
    let (dev, feed) = (dir.path().join("midi"), dir.path().join("feed"));
    let mut link = common::pty_pair(&dev, &feed);
    let map = dir.path().join("midi.map");
    std::fs::write(
        &map,
        "# a fader box and pads\ncc 1 7 = intensity\ncc 1 8 = bob\nnote 10 36 = expression sad\n",
    )
    .unwrap();
    let text = format!(
        "[input]\nbind = \"127.0.0.1:0\"\n[model]\npath = {:?}\n[rig]\npath = {:?}\n[control]\nlisten = \"127.0.0.1:0\"\n[output]\ntargets = [\"127.0.0.1:9\"]\n[log]\nstatus_interval_s = 0.3\n[monitor]\nlisten = \"127.0.0.1:0\"\n[midi]\ndevice = {:?}\nmap = {:?}\n\
         [[actor]]\nname = \"ana\"\nstream_id = 1\nexpression = \"happy\"\nintensity = 0.1\n\
         [[actor]]\nname = \"bob\"\nstream_id = 2\nexpression = \"angry\"\nintensity = 0.2\n",
        a.model.to_str().unwrap(),
        a.rig.to_str().unwrap(),
        dev.to_str().unwrap(),
        map.to_str().unwrap()
    );
    let mut d = Served::start_text(&text, &[]);
    d.wait_line(
        |l| l.contains("midi") && l.ends_with("open"),
        Duration::from_secs(10),
    )
    .expect("the daemon says the MIDI device is open");
    // The monitor shows the device's state too (the page's "midi open").
    let mon = common::monitor_addr(&mut d);
    let midi_state = |want: &str| {
        let t0 = std::time::Instant::now();
        loop {
            let (_, body) = common::http(mon, "GET", "/api/status", "", "");
            let v: serde_json::Value = serde_json::from_str(&body).unwrap();
            if v["surfaces"]["midi"] == want && v["surfaces"]["fader"] == "off" {
                break;
            }
            assert!(
                t0.elapsed() < Duration::from_secs(5),
                "midi not {want}: {v}"
            );
            std::thread::sleep(Duration::from_millis(50));
        }
    };
    midi_state("open");
    expect(
        &mut d,
        "start",
        &[("ana", "happy 0.10"), ("bob", "angry 0.20")],
    );
    let mut w = std::fs::OpenOptions::new().write(true).open(&feed).unwrap();
    let send = |w: &mut std::fs::File, bytes: &[u8]| {
        w.write_all(bytes).unwrap();
        w.flush().unwrap();
    };
    // Control change 7 on channel 1: every actor's intensity.
    send(&mut w, &[0xB0, 7, 64]);
    expect(
        &mut d,
        "cc 7 = 64",
        &[("ana", "happy 0.50"), ("bob", "angry 0.50")],
    );
    // Running status, a clock byte in the middle of the message.
    send(&mut w, &[7, 0xF8, 102]);
    expect(
        &mut d,
        "running status 7 102",
        &[("ana", "happy 0.80"), ("bob", "angry 0.80")],
    );
    // SysEx, a stray data byte (SysEx ended running status), then cc 8: bob alone.
    send(
        &mut w,
        &[0xF0, 0x7E, 0x7F, 0x09, 0x01, 0xF7, 5, 0xB0, 8, 25],
    );
    expect(
        &mut d,
        "sysex and cc 8 = 25",
        &[("ana", "happy 0.80"), ("bob", "angry 0.20")],
    );
    // A pad: note on, channel 10, note 36: every actor to sad; its note off does nothing.
    send(&mut w, &[0x99, 36, 100, 0x89, 36, 0]);
    d.drain();
    for who in ["ana", "bob"] {
        d.wait_line(
            |l| l.starts_with(&format!("expressd: actor {who} ")) && l.contains("| expression sad"),
            Duration::from_secs(3),
        )
        .unwrap_or_else(|| panic!("{who} did not turn sad: {}", d.log.join("\n")));
    }
    // OSC control sets 0.90; the fader, last at 0.80, moving to 0.50 does not jump it back;
    // moving across 0.90 takes it over.
    let m = rosc::OscPacket::Message(rosc::OscMessage {
        addr: "/expressd/ana/intensity".into(),
        args: vec![rosc::OscType::Float(0.9)],
    });
    let s = std::net::UdpSocket::bind("127.0.0.1:0").unwrap();
    s.send_to(
        &rosc::encoder::encode(&m).unwrap(),
        common::control_addr(&d),
    )
    .unwrap();
    d.drain();
    d.wait_line(
        |l| l.starts_with("expressd: actor ana ") && l.contains("| expression sad 0.90"),
        Duration::from_secs(3),
    )
    .unwrap_or_else(|| panic!("OSC did not set ana: {}", d.log.join("\n")));
    send(&mut w, &[0xB0, 7, 64]);
    // The fader's target (`intensity`) takes over where its first actor (ana) is: until it
    // crosses 0.90 it moves no one.
    send(&mut w, &[0xB0, 7, 70]);
    d.drain();
    for _ in 0..2 {
        for (who, end) in [("ana", "sad 0.90"), ("bob", "sad 0.20")] {
            let l = d
                .wait_line(
                    |l| l.starts_with(&format!("expressd: actor {who} ")),
                    Duration::from_secs(3),
                )
                .unwrap();
            assert!(l.ends_with(end), "the fader jumped {who}: {l}");
        }
    }
    // Crossing 0.90 takes it over.
    send(&mut w, &[0xB0, 7, 120]);
    expect(
        &mut d,
        "cc 7 = 120",
        &[("ana", "sad 0.94"), ("bob", "sad 0.94")],
    );

    // Unplugged and plugged back in: reopened, and the next value acts.
    drop(w);
    drop(link);
    d.wait_line(
        |l| l.contains("midi") && l.contains("unplugged"),
        Duration::from_secs(5),
    )
    .unwrap_or_else(|| panic!("{}", d.log.join("\n")));
    midi_state("unplugged");
    link = common::pty_pair(&dev, &feed);
    d.wait_line(
        |l| l.contains("midi") && l.contains("is back, open"),
        Duration::from_secs(10),
    )
    .unwrap_or_else(|| panic!("{}", d.log.join("\n")));
    midi_state("open");
    let mut w = std::fs::OpenOptions::new().write(true).open(&feed).unwrap();
    send(&mut w, &[0xB0, 7, 13]);
    expect(
        &mut d,
        "cc 7 = 13 after the replug",
        &[("ana", "sad 0.10"), ("bob", "sad 0.10")],
    );
    drop(link);
    let log = d.stop();
    // The stray data byte after the SysEx is counted where a user sees it.
    let stop = log
        .lines()
        .find(|l| l.starts_with("expressd: stopped:"))
        .unwrap();
    assert!(stop.contains("midi-stray 1"), "{stop}");
}

#[test]
fn a_bad_midi_map_is_refused_at_check_naming_the_line() {
    let a = StageAssets::get();
    let dir = tempfile::tempdir().unwrap();
    let map = dir.path().join("midi.map");
    let cfg = dir.path().join("expressd.toml");
    for (lines, want) in [
        (
            "cc 1 7 = intensity\ncc 1 8 = zed\n",
            "line 2: \"zed\" is no actor on the stage",
        ),
        ("cc 1 7 = mix joyful\n", "line 1: \"joyful\" is no emotion"),
        (
            "cc 1 300 = intensity\n",
            "line 1: \"300\" is not a number 0-127",
        ),
    ] {
        std::fs::write(&map, lines).unwrap();
        std::fs::write(
            &cfg,
            format!(
                "[model]\npath = {:?}\n[rig]\npath = {:?}\n[midi]\ndevice = \"/dev/snd/midiC9D9\"\nmap = {:?}\n",
                a.model.to_str().unwrap(),
                a.rig.to_str().unwrap(),
                map.to_str().unwrap()
            ),
        )
        .unwrap();
        let out = std::process::Command::new(common::bin())
            .args(["serve", "--check", "--config"])
            .arg(&cfg)
            .output()
            .unwrap();
        let err = String::from_utf8_lossy(&out.stderr);
        assert_eq!(out.status.code(), Some(2), "{lines}: {err}");
        assert!(
            err.contains("midi.map") && err.contains(want),
            "{lines}: {err}"
        );
    }
}

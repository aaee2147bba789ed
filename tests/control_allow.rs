//! OSC control takes only the senders `control.allow` lists (SPEC section 13): a refused
//! sender changes nothing and is counted and named; a control address other machines reach
//! with no list is refused at `--check` unless `allow = ["*"]` says so.

mod common;

use common::{Served, StageAssets};
use std::time::Duration;

fn intensity(to: std::net::SocketAddr, from: &str, v: f32) {
    let m = rosc::OscPacket::Message(rosc::OscMessage {
        addr: "/expressd/intensity".into(),
        args: vec![rosc::OscType::Float(v)],
    });
    let s = std::net::UdpSocket::bind(from).unwrap();
    s.send_to(&rosc::encoder::encode(&m).unwrap(), to).unwrap();
}

#[test]
fn a_sender_control_allow_does_not_list_changes_nothing_and_is_counted() {
    let a = StageAssets::get();
    // 127.0.0.2 is loopback too: the allowed tablet; 127.0.0.1 is the refused one.
    let text = format!(
        "[input]\nbind = \"127.0.0.1:0\"\n[model]\npath = {:?}\n[rig]\npath = {:?}\n[control]\nlisten = \"127.0.0.1:0\"\nallow = [\"127.0.0.2\"]\n[output]\ntargets = [\"127.0.0.1:9\"]\n[log]\nstatus_interval_s = 0.3\n[expression]\nintensity = 0.3\n",
        a.model.to_str().unwrap(),
        a.rig.to_str().unwrap(),
    );
    let mut d = Served::start_text(&text, &[]);
    let to = common::control_addr(&d);
    intensity(to, "127.0.0.1:0", 0.9);
    d.wait_line(
        |l| l.contains("control: ignoring 127.0.0.1:") && l.contains("control.allow does not list"),
        Duration::from_secs(3),
    )
    .unwrap_or_else(|| panic!("{}", d.log.join("\n")));
    d.drain();
    let s = d
        .wait_line(|l| l.starts_with("expressd: in "), Duration::from_secs(3))
        .unwrap();
    assert!(
        s.ends_with("0.30") && s.contains("control-refused 1"),
        "{s}"
    );
    intensity(to, "127.0.0.2:0", 0.7);
    d.drain();
    d.wait_line(
        |l| l.starts_with("expressd: in ") && l.ends_with("0.70"),
        Duration::from_secs(3),
    )
    .unwrap_or_else(|| panic!("the allowed sender did not move it: {}", d.log.join("\n")));
    // The second refused datagram is counted too, and not named again.
    intensity(to, "127.0.0.1:0", 0.1);
    d.drain();
    d.wait_line(
        |l| {
            l.starts_with("expressd: in ") && l.contains("control-refused 2") && l.ends_with("0.70")
        },
        Duration::from_secs(3),
    )
    .unwrap_or_else(|| panic!("{}", d.log.join("\n")));
    let log = d.stop();
    assert_eq!(log.matches("control: ignoring").count(), 1, "{log}");
}

#[test]
fn a_control_address_other_machines_reach_needs_an_allow_list() {
    let dir = tempfile::tempdir().unwrap();
    let cfg = dir.path().join("expressd.toml");
    for (allow, ok) in [
        ("", false),
        ("allow = [\"*\"]\n", true),
        ("allow = [\"192.168.1.20\"]\n", true),
        ("allow = [\"tablet\"]\n", false),
    ] {
        std::fs::write(
            &cfg,
            format!("[control]\nlisten = \"0.0.0.0:39541\"\n{allow}"),
        )
        .unwrap();
        let out = std::process::Command::new(common::bin())
            .args(["serve", "--check", "--config"])
            .arg(&cfg)
            .env("EXPRESSD_CACHE", dir.path().join("cache"))
            .output()
            .unwrap();
        let err = String::from_utf8_lossy(&out.stderr);
        assert_eq!(out.status.success(), ok, "{allow}: {err}");
        if !ok {
            assert_eq!(out.status.code(), Some(2));
            assert!(err.contains("control.allow"), "{err}");
        }
    }
}

//! VMC as receivers want it (SPEC section 7), through the real binary: each frame is T, the
//! shapes' values, the head and Apply last, in one bundle when `max_datagram` allows it (a
//! loopback target takes 9,000 bytes), split with Apply in the last datagram when it does not,
//! and `/VMC/Ext/OK ,i 1` opens one frame a second; `root_pose` adds the head as the model's root.

mod common;

use common::{Served, StageAssets};
use std::net::UdpSocket;
use std::time::{Duration, Instant};

/// Each datagram's messages (address and arguments) arriving until `until`.
fn messages(sock: &UdpSocket, until: Instant) -> Vec<Vec<rosc::OscMessage>> {
    sock.set_read_timeout(Some(Duration::from_millis(20)))
        .unwrap();
    let mut out = Vec::new();
    let mut buf = vec![0u8; 65_536];
    while Instant::now() < until {
        if let Ok(n) = sock.recv(&mut buf) {
            out.push(common::osc_messages(&buf[..n]));
        }
    }
    out
}

#[test]
fn vmc_frames_come_in_order_one_bundle_each_when_it_fits_with_ok_once_a_second() {
    let a = StageAssets::get();
    let shapes = a.shapes.len();
    for (max, per_frame) in [(9000usize, 1usize), (1472, 2)] {
        let osc = UdpSocket::bind("127.0.0.1:0").unwrap();
        let mut d = Served::start(
            a,
            &osc,
            0.0,
            &[("output", &format!("max_datagram = {max}\nrate_hz = 60.0"))],
        );
        let _replay = d.replay_loop(&a.take);
        // Wait for frames, then take 3 s of them.
        let t0 = Instant::now();
        while messages(&osc, Instant::now() + Duration::from_millis(50)).is_empty() {
            assert!(t0.elapsed() < Duration::from_secs(10), "no VMC output");
        }
        let dgrams = messages(&osc, Instant::now() + Duration::from_secs(3));
        d.drain();
        d.stop();
        // Frames, from the first datagram that starts one.
        let start = dgrams
            .iter()
            .position(|m| matches!(m[0].addr.as_str(), "/VMC/Ext/OK" | "/VMC/Ext/T"))
            .unwrap();
        let mut frames: Vec<Vec<String>> = Vec::new();
        let mut cur: Vec<String> = Vec::new();
        let mut datagrams_in_frame = 0;
        for m in &dgrams[start..] {
            datagrams_in_frame += 1;
            for msg in m {
                if msg.addr == "/VMC/Ext/OK" {
                    assert_eq!(msg.args, [rosc::OscType::Int(1)]);
                }
                cur.push(msg.addr.clone());
                if msg.addr == "/VMC/Ext/Blend/Apply" {
                    assert_eq!(
                        datagrams_in_frame, per_frame,
                        "max_datagram {max}: datagrams of a frame"
                    );
                    frames.push(std::mem::take(&mut cur));
                    datagrams_in_frame = 0;
                }
            }
        }
        assert!(frames.len() > 150, "{} frames in 3 s", frames.len());
        let mut with_ok = Vec::new();
        for (k, f) in frames.iter().enumerate() {
            let body = match f[0].as_str() {
                "/VMC/Ext/OK" => {
                    with_ok.push(k);
                    &f[1..]
                }
                _ => &f[..],
            };
            let mut want = vec!["/VMC/Ext/T".to_string()];
            want.extend((0..shapes).map(|_| "/VMC/Ext/Blend/Val".to_string()));
            want.extend(["/VMC/Ext/Bone/Pos".into(), "/VMC/Ext/Blend/Apply".into()]);
            assert_eq!(body, &want[..], "max_datagram {max}, frame {k}");
        }
        // Once a second at 60 Hz: every 60th frame.
        assert!(with_ok.len() >= 2, "OK at frames {with_ok:?}");
        for w in with_ok.windows(2) {
            assert_eq!(w[1] - w[0], 60, "OK at frames {with_ok:?}");
        }
    }
}

#[test]
fn root_pose_sends_the_head_as_the_models_root_too() {
    // `root_pose = true`: `/VMC/Ext/Root/Pos root` after the head bone, carrying the same pose;
    // without it (the default, above) no Root/Pos is sent.
    let a = StageAssets::get();
    let osc = UdpSocket::bind("127.0.0.1:0").unwrap();
    let mut d = Served::start(
        a,
        &osc,
        0.0,
        &[(
            "output",
            "max_datagram = 9000\nrate_hz = 60.0\nroot_pose = true",
        )],
    );
    let _replay = d.replay_loop(&a.take);
    let t0 = Instant::now();
    while messages(&osc, Instant::now() + Duration::from_millis(50)).is_empty() {
        assert!(t0.elapsed() < Duration::from_secs(10), "no VMC output");
    }
    let dgrams = messages(&osc, Instant::now() + Duration::from_secs(1));
    d.drain();
    d.stop();
    let mut moved = std::collections::HashSet::new();
    let mut frames = 0;
    for m in dgrams
        .iter()
        .filter(|m| m.iter().any(|x| x.addr == "/VMC/Ext/Blend/Apply"))
    {
        let addrs: Vec<&str> = m.iter().map(|x| x.addr.as_str()).collect();
        let bone = addrs
            .iter()
            .position(|a| *a == "/VMC/Ext/Bone/Pos")
            .unwrap();
        let root = addrs
            .iter()
            .position(|a| *a == "/VMC/Ext/Root/Pos")
            .unwrap();
        assert_eq!((root, addrs.len() - 1), (bone + 1, root + 1), "{addrs:?}");
        assert_eq!(m[root].args[0], rosc::OscType::String("root".into()));
        assert_eq!(m[bone].args[0], rosc::OscType::String("Head".into()));
        assert_eq!(
            m[root].args[1..],
            m[bone].args[1..],
            "the root is the head's pose"
        );
        assert_eq!(m[root].args.len(), 8);
        moved.insert(format!("{:?}", m[root].args));
        frames += 1;
    }
    assert!(frames > 40, "{frames} frames");
    assert!(
        moved.len() > 10,
        "the root's pose hardly moved: {}",
        moved.len()
    );
}

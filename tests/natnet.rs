//! The NatNet decoder on a real OptiTrack Motive session (NatNet 3.0, shared/data/natnet).

mod common;

use expressd::live::natnet::{decode_frame, decode_server_info, Version, NAT_FRAMEOFDATA};
use proptest::prelude::*;

/// UDP payloads of a pcapng capture, with their timestamps (seconds).
fn pcapng_udp(bytes: &[u8]) -> Vec<(f64, Vec<u8>)> {
    let mut out = Vec::new();
    let mut links: Vec<u16> = Vec::new();
    let mut at = 0;
    let u32le = |b: &[u8], i: usize| u32::from_le_bytes([b[i], b[i + 1], b[i + 2], b[i + 3]]);
    while at + 12 <= bytes.len() {
        let kind = u32le(bytes, at);
        let len = u32le(bytes, at + 4) as usize;
        if len < 12 || at + len > bytes.len() {
            break;
        }
        let body = &bytes[at + 8..at + len - 4];
        match kind {
            1 => links.push(u16::from_le_bytes([body[0], body[1]])),
            6 => {
                let iface = u32le(body, 0) as usize;
                let ts = ((u32le(body, 4) as u64) << 32 | u32le(body, 8) as u64) as f64 * 1e-6;
                let cap = u32le(body, 12) as usize;
                let pkt = &body[20..20 + cap];
                let l3 = match links.get(iface) {
                    Some(1) => {
                        let mut off = 12;
                        let mut et = u16::from_be_bytes([pkt[off], pkt[off + 1]]);
                        while et == 0x8100 {
                            off += 4;
                            et = u16::from_be_bytes([pkt[off], pkt[off + 1]]);
                        }
                        (et == 0x0800).then(|| &pkt[off + 2..])
                    }
                    Some(113) => Some(&pkt[16..]),
                    Some(276) => Some(&pkt[20..]),
                    Some(0) => Some(&pkt[4..]),
                    _ => None,
                };
                if let Some(ip) = l3 {
                    if ip.len() > 20 && ip[0] >> 4 == 4 && ip[9] == 17 {
                        let ihl = (ip[0] & 15) as usize * 4;
                        let udp = &ip[ihl..];
                        let ulen = u16::from_be_bytes([udp[4], udp[5]]) as usize;
                        out.push((ts, udp[8..ulen.min(udp.len())].to_vec()));
                    }
                }
            }
            _ => {}
        }
        at += len;
    }
    out
}

#[test]
fn the_real_capture_decodes_frame_for_frame() {
    let Some(dir) = common::shared("natnet") else {
        return;
    };
    let want = common::json(&dir.join("EXPECTED.json"));
    let dgrams = pcapng_udp(&std::fs::read(dir.join("traffic.pcapng")).unwrap());
    assert_eq!(dgrams.len() as u64, want["udp_datagrams"].as_u64().unwrap());
    // The version comes from the server's own info message, as a client would learn it.
    let info = dgrams
        .iter()
        .find_map(|(_, d)| decode_server_info(d).ok())
        .expect("a server-info message");
    assert_eq!(info.app, "Motive");
    let v = info.version();
    assert_eq!(v, Version(3, 0));
    let frames: Vec<_> = dgrams
        .iter()
        .filter(|(_, d)| d.len() >= 2 && u16::from_le_bytes([d[0], d[1]]) == NAT_FRAMEOFDATA)
        .map(|(t, d)| {
            (
                *t,
                decode_frame(d, v).unwrap_or_else(|e| panic!("frame does not decode: {e}")),
            )
        })
        .collect();
    assert_eq!(
        frames.len() as u64,
        want["frame_of_data_count"].as_u64().unwrap()
    );
    assert_eq!(
        frames[0].1.frame as u64,
        want["first_frame_number"].as_u64().unwrap()
    );
    assert_eq!(
        frames.last().unwrap().1.frame as u64,
        want["last_frame_number"].as_u64().unwrap()
    );
    let span = frames.last().unwrap().0 - frames[0].0;
    assert!(
        (span - want["capture_span_s"].as_f64().unwrap()).abs() < 1e-3,
        "{span}"
    );
    for w in frames.windows(2) {
        assert_eq!(w[1].1.frame, w[0].1.frame + 1, "frames are consecutive");
    }
    let f = &frames[0].1;
    let first = &want["first_frame"];
    assert_eq!(f.marker_sets.len(), 0);
    let rb = &first["rigid_bodies"][0];
    assert_eq!(f.rigid_bodies.len(), 1);
    assert_eq!(f.rigid_bodies[0].id as i64, rb["id"].as_i64().unwrap());
    assert_eq!(f.rigid_bodies[0].tracked, rb["tracked"].as_bool().unwrap());
    for k in 0..3 {
        assert!((f.rigid_bodies[0].pos[k] as f64 - rb["pos"][k].as_f64().unwrap()).abs() < 1e-7);
    }
    for k in 0..4 {
        assert!(
            (f.rigid_bodies[0].quat[k] as f64 - rb["quat_xyzw"][k].as_f64().unwrap()).abs() < 1e-7
        );
    }
    let lm = first["labeled_markers"].as_array().unwrap();
    assert_eq!(f.labeled_markers.len(), lm.len());
    for (g, w) in f.labeled_markers.iter().zip(lm) {
        assert_eq!(g.model_id as u64, w["model_id"].as_u64().unwrap());
        assert_eq!(g.marker_id as u64, w["marker_id"].as_u64().unwrap());
        assert_eq!(g.params as i64, w["params"].as_i64().unwrap());
        assert_eq!(g.occluded(), w["occluded"].as_bool().unwrap());
        for k in 0..3 {
            assert!((g.pos[k] as f64 - w["xyz_m"][k].as_f64().unwrap()).abs() < 1e-7);
        }
    }
    // The single-packet file is the same first frame.
    let single = decode_frame(
        &std::fs::read(dir.join("mocapframe_packet_v3.bin")).unwrap(),
        v,
    )
    .unwrap();
    assert_eq!(&single, f);
    let rate = (frames.len() - 1) as f64 / span;
    eprintln!(
        "NatNet: {} FrameOfData decoded, frames {}..{}, {rate:.2} Hz",
        frames.len(),
        frames[0].1.frame,
        frames.last().unwrap().1.frame
    );
}

#[test]
fn occluded_flag_and_truncation() {
    let Some(dir) = common::shared("natnet") else {
        return;
    };
    let mut d = std::fs::read(dir.join("mocapframe_packet_v3.bin")).unwrap();
    let v = Version(3, 0);
    let f = decode_frame(&d, v).unwrap();
    assert!(!f.labeled_markers[0].occluded());
    // Set bit 0 of the first labeled marker's params (found by its known id and position).
    let at = d.windows(4).position(|w| w == [1, 0, 2, 0]).unwrap() + 4 + 12 + 4;
    d[at] |= 1;
    assert!(decode_frame(&d, v).unwrap().labeled_markers[0].occluded());
    for cut in 0..d.len() - 1 {
        assert!(decode_frame(&d[..cut], v).is_err());
    }
}

proptest! {
    #![proptest_config(ProptestConfig { cases: 2000, ..ProptestConfig::default() })]
    #[test]
    fn no_bytes_make_it_panic(bytes in proptest::collection::vec(any::<u8>(), 0..600), minor in 0u8..2, major in 2u8..5) {
        let _ = decode_frame(&bytes, Version(major, minor));
        let _ = decode_server_info(&bytes);
        let mut framed = vec![7, 0];
        framed.extend_from_slice(&(bytes.len() as u16).to_le_bytes());
        framed.extend_from_slice(&bytes);
        let _ = decode_frame(&framed, Version(major, minor));
    }
}

mod live {
    use super::*;
    use expressd::live::config::Config;
    use std::net::UdpSocket;
    use std::time::{Duration, Instant};

    fn count_vmc_frames(sock: &UdpSocket, until: Instant) -> (usize, Vec<f32>) {
        sock.set_read_timeout(Some(Duration::from_millis(20)))
            .unwrap();
        let mut buf = vec![0u8; 65536];
        let (mut frames, mut last) = (0, Vec::new());
        let mut cur = Vec::new();
        while Instant::now() < until {
            let Ok(n) = sock.recv(&mut buf) else { continue };
            for m in super::common::osc_messages(&buf[..n]) {
                if m.addr == "/VMC/Ext/Blend/Val" {
                    if let Some(rosc::OscType::Float(v)) = m.args.get(1) {
                        cur.push(*v);
                    }
                } else if m.addr == "/VMC/Ext/Blend/Apply" {
                    frames += 1;
                    last = std::mem::take(&mut cur);
                }
            }
        }
        (frames, last)
    }

    #[test]
    fn the_real_capture_replayed_at_its_spacing_comes_out_at_120_hz() {
        let Some(dir) = common::shared("natnet") else {
            return;
        };
        let dgrams = pcapng_udp(&std::fs::read(dir.join("traffic.pcapng")).unwrap());
        let corpus = tempfile::tempdir().unwrap();
        expressd::performer::write_corpus_with(corpus.path(), 3, 2, false, false).unwrap();
        let rig = expressd::rig::Rig::load(&corpus.path().join("rig.json")).unwrap();
        let osc = UdpSocket::bind("127.0.0.1:0").unwrap();
        let mut cfg = Config::default();
        cfg.input.bind = "127.0.0.1:0".parse().unwrap();
        cfg.input.format = expressd::live::config::InputFormat::Natnet;
        cfg.input.up_axis = expressd::live::config::UpAxis::Y;
        cfg.control.listen = None;
        cfg.output.targets = vec![osc.local_addr().unwrap()];
        cfg.output.rate_hz = 120.0;
        // No face rig fits a rigid body's six markers: expression and weights stay neutral,
        // and the stream still flows through resampling and out.
        let d = common::Daemon::start(cfg, Some((None, rig))).unwrap();
        let input = d.bound.input;
        let t0 = dgrams[0].0;
        let sender = std::thread::spawn(move || {
            let s = UdpSocket::bind("127.0.0.1:0").unwrap();
            let start = Instant::now();
            for (t, d) in &dgrams {
                let due = Duration::from_secs_f64(t - t0);
                if let Some(wait) = due.checked_sub(start.elapsed()) {
                    std::thread::sleep(wait);
                }
                s.send_to(d, input).unwrap();
            }
            start.elapsed().as_secs_f64()
        });
        let (frames, _) = count_vmc_frames(&osc, Instant::now() + Duration::from_secs_f64(4.4));
        let span = sender.join().unwrap();
        let s = d.stop();
        eprintln!("NatNet capture replayed over {span:.2} s: {} frames in, {frames} VMC frames out, {} dropped", s.frames_in, s.ring_drops);
        assert_eq!(s.frames_in, 518);
        assert_eq!(s.ring_drops, 0);
        assert_eq!(s.late, 0);
        assert!((frames as f64 - 4.4 * 120.0).abs() < 8.0, "{frames} frames");
    }

    #[test]
    fn a_performer_take_sent_as_natnet_drives_the_face() {
        let corpus = tempfile::tempdir().unwrap();
        expressd::performer::write_corpus_with(corpus.path(), 6, 3, false, false).unwrap();
        let rig = expressd::rig::Rig::load(&corpus.path().join("rig.json")).unwrap();
        let model = expressd::analysis::analyze(corpus.path(), &Default::default())
            .unwrap()
            .model;
        let take = expressd::formats::read_c3d_file(&corpus.path().join("neutral/utt002.c3d"))
            .unwrap()
            .take;
        let osc = UdpSocket::bind("127.0.0.1:0").unwrap();
        let mut cfg = Config::default();
        cfg.input.bind = "127.0.0.1:0".parse().unwrap();
        cfg.input.format = expressd::live::config::InputFormat::Natnet;
        cfg.control.listen = None;
        cfg.output.targets = vec![osc.local_addr().unwrap()];
        let d = common::Daemon::start(cfg, Some((Some(model), rig.clone()))).unwrap();
        let input = d.bound.input;
        let t = take.clone();
        let sender = std::thread::spawn(move || {
            let opts = expressd::live::replay::ReplayOptions {
                to: input,
                natnet: true,
                ..Default::default()
            };
            expressd::live::replay::replay(&t, &opts, &std::sync::atomic::AtomicBool::new(false))
                .unwrap()
        });
        let (frames, last) = count_vmc_frames(
            &osc,
            Instant::now() + Duration::from_secs_f64(take.duration_s() - 0.1),
        );
        let sent = sender.join().unwrap();
        let s = d.stop();
        assert_eq!(s.frames_in, sent);
        assert!(frames > 100);
        let smile = rig
            .shapes
            .iter()
            .position(|x| x == "mouthSmileLeft")
            .unwrap();
        assert!(
            last[smile] > 0.2,
            "happy at full intensity smiles: {}",
            last[smile]
        );
    }
}

#[test]
fn an_independent_decoder_agrees_on_every_frame() {
    let Some(dir) = common::shared("natnet") else {
        return;
    };
    if !common::python_has("natnet") {
        return;
    }
    let pcap = dir.join("traffic.pcapng");
    let out = std::process::Command::new("python3")
        .arg(concat!(
            env!("CARGO_MANIFEST_DIR"),
            "/tools/natnet_decode.py"
        ))
        .arg(&pcap)
        .args(["3", "0"])
        .output()
        .unwrap();
    assert!(
        out.status.success(),
        "{}",
        String::from_utf8_lossy(&out.stderr)
    );
    let theirs: serde_json::Value = serde_json::from_slice(&out.stdout).unwrap();
    let theirs = theirs.as_array().unwrap();
    let ours: Vec<_> = pcapng_udp(&std::fs::read(&pcap).unwrap())
        .into_iter()
        .filter(|(_, d)| d.len() >= 2 && u16::from_le_bytes([d[0], d[1]]) == NAT_FRAMEOFDATA)
        .map(|(_, d)| decode_frame(&d, Version(3, 0)).unwrap())
        .collect();
    assert_eq!(ours.len(), theirs.len());
    let close = |a: f32, b: &serde_json::Value| (a as f64 - b.as_f64().unwrap()).abs() < 1e-9;
    for (o, t) in ours.iter().zip(theirs) {
        assert_eq!(o.frame as i64, t["frame"].as_i64().unwrap());
        let rb = t["rigid_bodies"].as_array().unwrap();
        assert_eq!(o.rigid_bodies.len(), rb.len());
        for (a, b) in o.rigid_bodies.iter().zip(rb) {
            assert_eq!(a.id as i64, b["id"].as_i64().unwrap());
            assert_eq!(a.tracked, b["tracked"].as_bool().unwrap());
            assert!(
                (0..3).all(|k| close(a.pos[k], &b["pos"][k]))
                    && (0..4).all(|k| close(a.quat[k], &b["rot"][k]))
            );
        }
        let lm = t["labeled_markers"].as_array().unwrap();
        assert_eq!(o.labeled_markers.len(), lm.len(), "frame {}", o.frame);
        for (a, b) in o.labeled_markers.iter().zip(lm) {
            assert_eq!(
                ((a.model_id as u64) << 16) | a.marker_id as u64,
                b["id"].as_u64().unwrap()
            );
            assert_eq!(a.params as u16 as u64, b["param"].as_u64().unwrap());
            assert!((0..3).all(|k| close(a.pos[k], &b["pos"][k])));
            assert!(close(a.residual, &b["residual"]));
        }
        assert_eq!(o.other_markers.len(), t["other"].as_array().unwrap().len());
        let stamps: Vec<u64> = t["stamps"]
            .as_array()
            .unwrap()
            .iter()
            .map(|v| v.as_u64().unwrap())
            .collect();
        assert_eq!(o.clocks.to_vec(), stamps, "frame {}", o.frame);
    }
    eprintln!(
        "the PyPI natnet decoder agrees with expressd on all {} frames",
        ours.len()
    );
}

/// The real session's server-info message gives the clock its frames' stamps count in, and
/// with it Motive's own capture-to-send time (cameras' mid-exposure to transmit): 5.4 ms, as
/// OptiTrack states for its cameras (5.56 ms to 180 Hz).
#[test]
fn the_real_server_gives_its_clock_and_its_frames_motives_latency() {
    let Some(dir) = common::shared("natnet") else {
        return;
    };
    let info =
        decode_server_info(&std::fs::read(dir.join("serverinfo_packet_v3.bin")).unwrap()).unwrap();
    assert_eq!(info.clock_hz, Some(3_312_787));
    let mut ms: Vec<f64> = pcapng_udp(&std::fs::read(dir.join("traffic.pcapng")).unwrap())
        .into_iter()
        .filter(|(_, d)| d.len() >= 2 && u16::from_le_bytes([d[0], d[1]]) == NAT_FRAMEOFDATA)
        .map(|(_, d)| {
            let f = decode_frame(&d, Version(3, 0)).unwrap();
            expressd::live::natnet::capture_latency_s(&f, 3_312_787).unwrap() * 1e3
        })
        .collect();
    ms.sort_by(f64::total_cmp);
    let (p50, lo, hi) = (ms[ms.len() / 2], ms[0], ms[ms.len() - 1]);
    eprintln!(
        "Motive's capture-to-send over {} frames: p50 {p50:.3} ms ({lo:.3} to {hi:.3})",
        ms.len()
    );
    assert!(
        (5.35..5.45).contains(&p50) && lo > 5.0 && hi < 6.0,
        "{p50} {lo} {hi}"
    );
}

#[test]
fn natnet_multicast_is_joined_on_the_chosen_interface() {
    use expressd::live::config::Config;
    use std::net::{Ipv4Addr, SocketAddrV4};
    use std::time::Duration;
    let corpus = tempfile::tempdir().unwrap();
    expressd::performer::write_corpus_with(corpus.path(), 2, 2, false, false).unwrap();
    let rig = expressd::rig::Rig::load(&corpus.path().join("rig.json")).unwrap();
    let take = expressd::formats::read_c3d_file(&corpus.path().join("neutral/utt001.c3d"))
        .unwrap()
        .take;
    let group = Ipv4Addr::new(239, 255, 42, 99);
    let mut cfg = Config::default();
    cfg.input.bind = "0.0.0.0:0".parse().unwrap();
    cfg.input.format = expressd::live::config::InputFormat::Natnet;
    cfg.input.multicast = Some(group);
    cfg.input.interface = Ipv4Addr::LOCALHOST;
    cfg.control.listen = None;
    cfg.output.targets = vec!["127.0.0.1:9".parse().unwrap()];
    let d = match common::Daemon::start(cfg, Some((None, rig))) {
        Ok(d) => d,
        Err(e) => {
            common::skip(&format!(
                "this machine cannot join multicast on loopback ({e})"
            ));
            return;
        }
    };
    // A sender on the loopback interface, as Motive multicasts on its interface.
    let s = socket2::Socket::new(socket2::Domain::IPV4, socket2::Type::DGRAM, None).unwrap();
    s.set_multicast_if_v4(&Ipv4Addr::LOCALHOST).unwrap();
    s.set_multicast_loop_v4(true).unwrap();
    let dest = socket2::SockAddr::from(SocketAddrV4::new(group, d.bound.input.port()));
    let mut buf = Vec::new();
    for f in 0..120 {
        expressd::live::natnet::encode_frame_v3(
            f as i32,
            f as f64 / 120.0,
            (0, 0),
            None,
            take.frame(f),
            &mut buf,
        );
        s.send_to(&buf, &dest).unwrap();
        std::thread::sleep(Duration::from_millis(8));
    }
    std::thread::sleep(Duration::from_millis(100));
    let sum = d.stop();
    assert_eq!(sum.frames_in, 120, "every multicast frame received");
}

//! The Vicon DataStream decoder against the golden session in shared/data/vicon (produced by an
//! independent fake server written from VICON.md and decoded by Vicon's own SDK 1.12 client).

mod common;

use expressd::live::vicon::{ids, parse_transcript, Decoder, ViconError};
use proptest::prelude::*;

#[test]
fn the_golden_transcript_decodes_as_its_readme_says() {
    let Some(p) = common::shared("vicon/golden_transcript.hex") else {
        return;
    };
    let packets = parse_transcript(&std::fs::read_to_string(p).unwrap());
    assert_eq!(packets.len(), 8);
    let mut d = Decoder::new();
    let mut frames = Vec::new();
    for (from_server, bytes) in &packets {
        if *from_server {
            if let Some(f) = d.feed(bytes).unwrap() {
                frames.push(f);
            }
        }
    }
    let offered = d.offered.clone().unwrap();
    assert_eq!(
        offered.into_iter().collect::<Vec<_>>(),
        vec![1, 2, 5, 6, ids::CONTENTS]
    );
    assert_eq!(frames.len(), 2);
    // SDK frame numbers 1001 and 1002 are ids 1000 and 1001.
    assert_eq!((frames[0].frame_id, frames[1].frame_id), (1000, 1001));
    for f in &frames {
        assert_eq!(f.rate_hz, Some(120.0));
        assert!(!f.y_up);
        assert_eq!(f.subjects.len(), 1);
        assert_eq!(f.subjects[0].name, "Face");
        let names: Vec<&str> = f.subjects[0].markers.iter().map(|m| m.0.as_str()).collect();
        assert_eq!(names, ["FH_L", "LIP_UP"]);
    }
    // First frame: no LabeledRecons yet, so both occluded. Second: FH_L placed, LIP_UP occluded.
    assert!(frames[0].subjects[0].markers.iter().all(|m| m.1.is_none()));
    assert_eq!(
        frames[1].subjects[0].markers[0].1,
        Some([701.0, 510.5, -1.25])
    );
    assert_eq!(frames[1].subjects[0].markers[1].1, None);
    // The client's packets are well-formed too.
    for (from_server, bytes) in &packets {
        if !*from_server {
            assert!(expressd::live::vicon::split_packet(bytes).is_ok());
        }
    }
}

#[test]
fn bad_packets_are_errors_not_panics() {
    let mut d = Decoder::new();
    assert_eq!(
        d.feed(&[0x01, 0x00, 0x2c, 0x1a, 0, 0, 0, 0]).unwrap_err(),
        ViconError::Magic(0x1a2c0001)
    );
    let huge = [0x01, 0x00, 0x2b, 0x1a, 0xff, 0xff, 0xff, 0x7f];
    assert!(matches!(d.feed(&huge), Err(ViconError::TooLong(_))));
    // Zero frame period.
    let mut p = vec![0x01, 0x00, 0x2b, 0x1a];
    let mut body = Vec::new();
    for (t, payload) in [
        (ids::CONTENTS, vec![0u8; 8]),
        (ids::STREAM_INFO, vec![0u8; 8]),
        (ids::FRAME_INFO, vec![1, 0, 0, 0]),
        (9999, vec![1, 2, 3]),
    ] {
        body.extend_from_slice(&t.to_le_bytes());
        body.extend_from_slice(&(payload.len() as u32).to_le_bytes());
        body.extend_from_slice(&payload);
    }
    body.extend_from_slice(&[7, 7, 7]); // trailing bytes: skipped
    p.extend_from_slice(&(body.len() as u32).to_le_bytes());
    p.extend_from_slice(&body);
    assert_eq!(d.feed(&p).unwrap_err(), ViconError::ZeroPeriod);
}

proptest! {
    #![proptest_config(ProptestConfig { cases: 2000, ..ProptestConfig::default() })]
    #[test]
    fn no_bytes_make_it_panic(body in proptest::collection::vec(any::<u8>(), 0..400), flips in proptest::collection::vec((0usize..400, any::<u8>()), 0..8)) {
        let mut d = Decoder::new();
        let _ = d.feed(&body);
        let mut p = vec![0x01, 0x00, 0x2b, 0x1a];
        p.extend_from_slice(&(body.len() as u32).to_le_bytes());
        p.extend_from_slice(&body);
        let _ = d.feed(&p);
        if let Some(golden) = common::shared("vicon/golden_transcript.hex") {
            let packets = parse_transcript(&std::fs::read_to_string(golden).unwrap());
            for (_, bytes) in packets {
                let mut b = bytes.clone();
                for &(i, x) in &flips {
                    if !b.is_empty() {
                        let k = i % b.len();
                        b[k] ^= x;
                    }
                }
                let _ = d.feed(&b);
                let _ = d.feed(&b[..b.len() / 2]);
            }
        }
    }
}

mod served {
    use expressd::live::vicon::{client_request, packet_len, Decoder, REQUEST_SET};
    use expressd::live::vicon_server::{serve, ServerOptions};
    use std::io::{Read, Write};
    use std::net::{TcpListener, TcpStream};
    use std::sync::atomic::AtomicBool;
    use std::sync::Arc;
    use std::time::{Duration, Instant};

    fn take() -> expressd::formats::Take {
        let dir = tempfile::tempdir().unwrap();
        expressd::performer::write_corpus_with(dir.path(), 2, 8, false, false).unwrap();
        expressd::formats::read_c3d_file(&dir.path().join("happy/utt002.c3d"))
            .unwrap()
            .take
    }

    /// A DataStream client on our decoder: connect, request, read frames.
    fn read_frames(addr: std::net::SocketAddr, want: usize) -> Vec<expressd::live::vicon::Frame> {
        let mut s = TcpStream::connect(addr).unwrap();
        s.set_read_timeout(Some(Duration::from_secs(3))).unwrap();
        let mut dec = Decoder::new();
        let mut buf = Vec::new();
        let mut tmp = vec![0u8; 1 << 16];
        let mut frames = Vec::new();
        let mut requested = false;
        let t0 = Instant::now();
        while frames.len() < want && t0.elapsed() < Duration::from_secs(20) {
            let Ok(n) = s.read(&mut tmp) else { break };
            if n == 0 {
                break;
            }
            buf.extend_from_slice(&tmp[..n]);
            while let Ok(Some(len)) = packet_len(&buf) {
                let p: Vec<u8> = buf.drain(..len).collect();
                if let Some(f) = dec.feed(&p).unwrap() {
                    frames.push(f);
                }
                if !requested && dec.offered.is_some() {
                    let wants = REQUEST_SET
                        .iter()
                        .copied()
                        .filter(|t| dec.offered.as_ref().unwrap().contains(t))
                        .collect();
                    s.write_all(&client_request(&wants)).unwrap();
                    requested = true;
                }
            }
        }
        frames
    }

    #[test]
    fn a_served_take_arrives_with_every_frame_and_position() {
        let t = take();
        let l = TcpListener::bind("127.0.0.1:0").unwrap();
        let addr = l.local_addr().unwrap();
        let tk = t.clone();
        let stop = Arc::new(AtomicBool::new(false));
        let st = stop.clone();
        let opts = ServerOptions {
            speed: 4.0,
            statics_every: 50,
            rename: Some((200, 3, "RENAMED".into())),
            ..Default::default()
        };
        let server = std::thread::spawn(move || serve(l, &tk, &opts, &st).unwrap());
        let frames = read_frames(addr, t.frames());
        let _ = server.join();
        assert_eq!(frames.len(), t.frames());
        for (k, f) in frames.iter().enumerate() {
            assert_eq!(f.frame_id as usize, k);
            assert_eq!(f.rate_hz, Some(120.0));
            let s = &f.subjects[0];
            assert_eq!(s.markers.len(), t.markers());
            for (m, (name, pos)) in s.markers.iter().enumerate() {
                let want = if m == 3 && k >= 200 {
                    "RENAMED"
                } else {
                    t.labels[m].as_str()
                };
                assert_eq!(
                    name, want,
                    "frame {k} marker {m}: the SubjectInfo change is seen from its frame on"
                );
                match (pos, t.point(k, m)) {
                    (Some(p), Some(q)) => assert!((0..3).all(|a| p[a] == q[a] as f64)),
                    (None, None) => {}
                    other => panic!("frame {k} marker {m}: {other:?}"),
                }
            }
        }
    }

    #[test]
    fn the_daemon_reads_vicon_and_reconnects_after_a_server_restart() {
        use expressd::live::config::Config;
        let t = take();
        let dir = tempfile::tempdir().unwrap();
        expressd::performer::write_corpus_with(dir.path(), 2, 8, false, false).unwrap();
        let rig = expressd::rig::Rig::load(&dir.path().join("rig.json")).unwrap();
        let l = TcpListener::bind("127.0.0.1:0").unwrap();
        let addr = l.local_addr().unwrap();
        let osc = std::net::UdpSocket::bind("127.0.0.1:0").unwrap();
        let mut cfg = Config::default();
        cfg.input.bind = "127.0.0.1:0".parse().unwrap();
        cfg.input.format = expressd::live::config::InputFormat::Vicon;
        cfg.input.server = Some(addr.to_string());
        cfg.control.listen = None;
        cfg.output.targets = vec![osc.local_addr().unwrap()];
        let d = super::common::Daemon::start(cfg, Some((None, rig))).unwrap();
        // The server goes away after 100 frames and comes back: the daemon reconnects.
        let tk = t.clone();
        let server = std::thread::spawn(move || {
            let stop = AtomicBool::new(false);
            let first = ServerOptions {
                drop_after: Some(100),
                ..Default::default()
            };
            let a = expressd::live::vicon_server::serve_client(
                l.accept().unwrap().0,
                &tk,
                &first,
                &stop,
                0,
            )
            .unwrap();
            std::thread::sleep(Duration::from_millis(300));
            let b = expressd::live::vicon_server::serve_client(
                l.accept().unwrap().0,
                &tk,
                &ServerOptions::default(),
                &stop,
                a,
            )
            .unwrap();
            a + b
        });
        let sent = server.join().unwrap();
        std::thread::sleep(Duration::from_millis(100));
        let s = d.stop();
        eprintln!(
            "Vicon: {sent} frames served across a restart, {} received by the daemon, {} late",
            s.frames_in, s.late
        );
        assert_eq!(sent as usize, t.frames());
        assert_eq!(s.frames_in, sent);
        assert!(s.frames_out > 100);
    }

    /// `replay --format vicon --loop` goes on serving after a client that reset its
    /// connection (a daemon stopped with frames unread): the next client gets frames.
    #[test]
    fn the_server_serves_the_next_client_after_one_that_reset_its_connection() {
        let dir = tempfile::tempdir().unwrap();
        let path = dir.path().join("t.c3d");
        expressd::formats::write_c3d_file(&path, &take()).unwrap();
        let (mut server, at) = super::common::vicon_server(&path, &["--loop"]);
        let addr: std::net::SocketAddr = at.parse().unwrap();
        for round in 0..3 {
            let mut s = TcpStream::connect(addr)
                .unwrap_or_else(|e| panic!("client {round}: {e} (the server is gone)"));
            s.set_read_timeout(Some(Duration::from_secs(5))).unwrap();
            let (mut dec, mut buf, mut tmp) = (Decoder::new(), Vec::new(), vec![0u8; 1 << 16]);
            let (mut frames, mut requested) = (0, false);
            while frames < 5 {
                let n = s.read(&mut tmp).unwrap();
                assert!(n > 0, "client {round}: the server closed the connection");
                buf.extend_from_slice(&tmp[..n]);
                while let Ok(Some(len)) = packet_len(&buf) {
                    let p: Vec<u8> = buf.drain(..len).collect();
                    if dec.feed(&p).unwrap().is_some() {
                        frames += 1;
                    }
                    if !requested && dec.offered.is_some() {
                        s.write_all(&client_request(&REQUEST_SET.iter().copied().collect()))
                            .unwrap();
                        requested = true;
                    }
                }
            }
            // Frames keep coming while the client reads none: closing with them unread
            // resets the connection.
            std::thread::sleep(Duration::from_millis(100));
            drop(s);
        }
        assert!(
            server.0.try_wait().unwrap().is_none(),
            "the server still runs after three clients"
        );
    }

    #[test]
    fn a_wrong_port_is_named() {
        // Something that is not a Vicon server answers.
        let l = TcpListener::bind("127.0.0.1:0").unwrap();
        let addr = l.local_addr().unwrap();
        let answer = std::thread::spawn(move || {
            let (mut s, _) = l.accept().unwrap();
            let _ = s.write_all(b"HTTP/1.1 400 Bad Request\r\n\r\n");
            // Held open until the client has read the answer and closed its end.
            let _ = s.read(&mut [0u8; 16]);
        });
        let mut s = TcpStream::connect(addr).unwrap();
        let mut b = vec![0u8; 64];
        let n = s.read(&mut b).unwrap();
        let e = packet_len(&b[..n]).unwrap_err().to_string();
        assert!(e.contains("not a Vicon DataStream server"), "{e}");
        drop(s);
        answer.join().unwrap();
    }
}

mod passive {
    use expressd::live::config::Config;
    use expressd::live::vicon_server::{frame_packet, OFFERED};
    use std::net::{Ipv4Addr, SocketAddrV4};
    use std::time::Duration;

    /// Sends a take as DataStream datagrams: the first 20 frames before any statics (a late
    /// joiner's view), then statics every 60 frames. Returns the daemon's frames in.
    fn run(multicast: bool) -> Option<(u64, u64)> {
        let dir = tempfile::tempdir().unwrap();
        expressd::performer::write_corpus_with(dir.path(), 2, 4, false, false).unwrap();
        let rig = expressd::rig::Rig::load(&dir.path().join("rig.json")).unwrap();
        let take = expressd::formats::read_c3d_file(&dir.path().join("sad/utt001.c3d"))
            .unwrap()
            .take;
        let group = Ipv4Addr::new(239, 0, 0, 1);
        let mut cfg = Config::default();
        cfg.input.format = expressd::live::config::InputFormat::Vicon;
        cfg.input.server = None;
        if multicast {
            cfg.input.bind = "0.0.0.0:0".parse().unwrap();
            cfg.input.multicast = Some(group);
            cfg.input.interface = Ipv4Addr::LOCALHOST;
        } else {
            cfg.input.bind = "127.0.0.1:0".parse().unwrap();
        }
        cfg.control.listen = None;
        cfg.output.targets = vec!["127.0.0.1:9".parse().unwrap()];
        let d = match super::common::Daemon::start(cfg, Some((None, rig))) {
            Ok(d) => d,
            Err(e) => {
                super::common::skip(&e.to_string());
                return None;
            }
        };
        let s = socket2::Socket::new(socket2::Domain::IPV4, socket2::Type::DGRAM, None).unwrap();
        s.set_multicast_if_v4(&Ipv4Addr::LOCALHOST).unwrap();
        s.set_multicast_loop_v4(true).unwrap();
        let dest = socket2::SockAddr::from(SocketAddrV4::new(
            if multicast {
                group
            } else {
                Ipv4Addr::LOCALHOST
            },
            d.bound.input.port(),
        ));
        let wants = OFFERED.iter().copied().collect();
        for f in 0..take.frames() {
            let statics = f >= 20 && (f - 20) % 60 == 0;
            let p = frame_packet(
                &wants,
                f as u32,
                120.0,
                "Face",
                &take.labels,
                take.frame(f),
                statics,
                None,
                None,
            );
            s.send_to(&p, &dest).unwrap();
            std::thread::sleep(Duration::from_micros(2500));
        }
        std::thread::sleep(Duration::from_millis(100));
        let sum = d.stop();
        Some((sum.frames_in, take.frames() as u64))
    }

    #[test]
    fn unicast_datagrams_decode_after_the_subject_table_arrives() {
        let (got, sent) = run(false).unwrap();
        assert_eq!(
            got,
            sent - 20,
            "frames before the first SubjectInfo wait; every one after counts"
        );
    }

    #[test]
    fn true_multicast_on_loopback() {
        if let Some((got, sent)) = run(true) {
            assert_eq!(got, sent - 20);
        }
    }
}

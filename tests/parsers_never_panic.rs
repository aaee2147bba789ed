//! Every parser on hostile input: random bytes, truncations and bit flips of real files.
//! Never a panic; an error always names what is wrong.

mod common;

use expressd::formats::{c3d, htk, textgrid, Take};
use proptest::prelude::*;

fn sample_c3d() -> Vec<u8> {
    let labels = (0..12).map(|i| format!("LIP{i}")).collect();
    let mut t = Take::new(labels, 120.0, 40);
    for (i, v) in t.data.iter_mut().enumerate() {
        *v = (i % 97) as f32 * 1.5;
    }
    c3d::write(&t)
}

fn real_files() -> Vec<Vec<u8>> {
    let mut v = vec![sample_c3d()];
    if let Some(root) = common::shared("") {
        for f in [
            "c3d/Eb015pi.c3d",
            "c3d/Eb015vr.c3d",
            "c3d/Eb015si.c3d",
            "c3d/TESTBPI.c3d",
            "c3d/Optotrak.c3d",
        ] {
            v.push(std::fs::read(root.join(f)).unwrap());
        }
    }
    v
}

fn real_texts() -> Vec<Vec<u8>> {
    let mut v = Vec::new();
    if let Some(root) = common::shared("align") {
        for e in std::fs::read_dir(root).unwrap() {
            let p = e.unwrap().path();
            if p.extension().is_some_and(|x| x != "json") {
                v.push(std::fs::read(p).unwrap());
            }
        }
    }
    v.push(b"0 1000000 sil\n1000000 2500000 AA1\n".to_vec());
    v
}

fn check_c3d(bytes: &[u8]) {
    match c3d::read(bytes) {
        Ok(c) => assert_eq!(c.take.data.len(), c.info.frames * c.info.labels.len() * 3),
        Err(e) => assert!(!e.what.is_empty()),
    }
}

fn check_text(bytes: &[u8]) {
    if let Err(e) = expressd::formats::parse_alignment(bytes) {
        assert!(!e.what.is_empty());
    }
    if let Ok(s) = std::str::from_utf8(bytes) {
        let _ = textgrid::parse_str(s);
        let _ = htk::parse_mlf_str(s);
        let _ = htk::parse_lab_str(s);
    }
}

proptest! {
    #![proptest_config(ProptestConfig { cases: 400, ..ProptestConfig::default() })]

    #[test]
    fn c3d_random_bytes(bytes in proptest::collection::vec(any::<u8>(), 0..4096)) {
        check_c3d(&bytes);
    }

    #[test]
    fn c3d_random_header_on_real_body(head in proptest::collection::vec(any::<u8>(), 512), which in 0usize..6) {
        let files = real_files();
        let mut b = files[which % files.len()].clone();
        b[..512].copy_from_slice(&head);
        check_c3d(&b);
    }

    #[test]
    fn c3d_truncated(which in 0usize..6, cut in 0.0f64..1.0) {
        let files = real_files();
        let b = &files[which % files.len()];
        check_c3d(&b[..(b.len() as f64 * cut) as usize]);
    }

    #[test]
    fn c3d_bit_flips(which in 0usize..6, flips in proptest::collection::vec((0.0f64..1.0, 0u8..8), 1..16)) {
        let files = real_files();
        let mut b = files[which % files.len()].clone();
        // Most structure lives in the first blocks: aim half the flips there.
        for (k, (pos, bit)) in flips.iter().enumerate() {
            let span = if k % 2 == 0 { b.len().min(2048) } else { b.len() };
            let i = ((span as f64 * pos) as usize).min(b.len() - 1);
            b[i] ^= 1 << bit;
        }
        check_c3d(&b);
    }

    #[test]
    fn text_random_bytes(bytes in proptest::collection::vec(any::<u8>(), 0..2048)) {
        check_text(&bytes);
    }

    #[test]
    fn text_random_ascii(s in "[ -~\n\"<>\\[\\]!]{0,400}") {
        check_text(s.as_bytes());
        let mut with_head = b"File type = \"ooTextFile\"\nObject class = \"TextGrid\"\n".to_vec();
        with_head.extend_from_slice(s.as_bytes());
        check_text(&with_head);
        let mut mlf = b"#!MLF!#\n".to_vec();
        mlf.extend_from_slice(s.as_bytes());
        check_text(&mlf);
    }

    #[test]
    fn text_truncated_and_flipped(which in 0usize..8, cut in 0.0f64..1.0, flips in proptest::collection::vec((0.0f64..1.0, 0u8..8), 0..6)) {
        let files = real_texts();
        let mut b = files[which % files.len()].clone();
        b.truncate((b.len() as f64 * cut) as usize);
        let n = b.len();
        if n > 0 {
            for (pos, bit) in flips {
                b[((n as f64 * pos) as usize).min(n - 1)] ^= 1 << bit;
            }
        }
        check_text(&b);
    }

    #[test]
    fn curve_random_text(s in "[0-9.,eE+\\-\n #xy]{0,300}") {
        // Any text: a curve that keeps within its points and its direction, or an error
        // naming a line.
        match expressd::live::response::Curve::parse(&s) {
            Err(e) => prop_assert!(e.to_string().contains("line") || e.to_string().contains("two points"), "{}", e),
            Ok(c) => {
                let (lo, hi) = (c.eval(f64::NEG_INFINITY), c.eval(f64::INFINITY));
                let mut last = lo;
                for k in -10..=110 {
                    let v = c.eval(k as f64 / 100.0);
                    prop_assert!(v.is_finite());
                    prop_assert!((v - last) * (hi - lo) >= -1e-9 * (1.0 + v.abs()));
                    last = v;
                }
            }
        }
    }

    #[test]
    fn cue_sheets_parse_forward_in_time_or_name_a_line(s in "(start_s,end_s,shape,weight\n)?([0-9.]{1,4},[0-9.]{1,4},(neutral|jawOpen|mouthSmileLeft|browInnerUp|jawOpn|),[0-9.]{1,3}\n){0,6}") {
        match expressd::rig::rom::read_cues(&s) {
            Err(e) => prop_assert!(e.to_string().contains("line") || e.to_string().contains("end of file"), "{}", e),
            Ok(c) => {
                prop_assert_eq!(c[0].shape.as_str(), "neutral");
                for w in c.windows(2) {
                    prop_assert!(w[1].start_s >= w[0].end_s && w[1].end_s > w[1].start_s);
                }
                prop_assert_eq!(expressd::rig::rom::read_cues(&expressd::rig::rom::write_cues(&c)).unwrap().len(), c.len());
            }
        }
        let _ = expressd::rig::rom::shape_list(&s);
    }

    #[test]
    fn live_link_face_packets_decode_or_say_why(cut in 0.0f64..1.2, flips in proptest::collection::vec((0.0f64..1.0, 0u8..8), 0..6), subject in "[A-Za-z0-9 ]{0,20}") {
        use expressd::live::livelink;
        let names: Vec<String> = expressd::shapes::ARKIT.iter().map(|s| s.to_string()).collect();
        let mut e = livelink::Encoder::new(&livelink::device_id(&subject), &subject, &names, 60.0);
        let w: Vec<f32> = (0..52).map(|k| k as f32 / 52.0).collect();
        let mut p = e.encode(9, &w, None).to_vec();
        prop_assert_eq!(livelink::decode(&p).unwrap().subject, subject.as_str());
        let n = p.len();
        for (at, bit) in &flips {
            p[((*at * n as f64) as usize).min(n - 1)] ^= 1 << bit;
        }
        p.truncate(((cut * n as f64) as usize).min(n));
        match livelink::decode(&p) {
            Ok(q) => {
                prop_assert_eq!(p[0], livelink::VERSION);
                prop_assert!(q.values.iter().all(|v| v.is_finite()));
            }
            Err((_, what)) => prop_assert!(!what.is_empty()),
        }
    }

    #[test]
    fn live_link_face_sends_any_finite_weights(w in proptest::collection::vec(proptest::num::f32::ANY.prop_filter("finite", |v| v.is_finite()), 52)) {
        // A packet read in may carry any finite weight (1e38, -3e38); sending those on gives a
        // packet that reads back with the same weights and finite eye angles.
        use expressd::live::livelink;
        let names: Vec<String> = expressd::shapes::ARKIT.iter().map(|s| s.to_string()).collect();
        let mut e = livelink::Encoder::new(&livelink::device_id("a"), "a", &names, 60.0);
        let r = livelink::decode(e.encode(9, &w, None)).map(|r| r.values);
        prop_assert!(r.is_ok(), "{:?} from {:?}", r, w);
        prop_assert_eq!(&r.unwrap()[..expressd::shapes::COUNT], &w[..]);
    }

    #[test]
    fn written_cue_sheets_read_back(hold in 0.1f64..5.0, rest in 0.1f64..5.0, n in 1usize..52) {
        let shapes: Vec<String> = expressd::shapes::ARKIT[..n].iter().map(|s| s.to_string()).collect();
        let (cues, _) = expressd::rig::rom::cue_sheet(&shapes, hold, rest);
        let back = expressd::rig::rom::read_cues(&expressd::rig::rom::write_cues(&cues)).unwrap();
        prop_assert_eq!(back.len(), n + 1);
        for (a, b) in back.iter().zip(&cues) {
            prop_assert_eq!(&a.shape, &b.shape);
            prop_assert!((a.start_s - b.start_s).abs() < 1e-3 && (a.end_s - b.end_s).abs() < 1e-3);
        }
    }

    #[test]
    fn curve_monotone_points_pass_through_their_points(steps in proptest::collection::vec((0.01f64..1.0, 0.0f64..1.0), 2..12)) {
        let (mut x, mut y) = (0.0, 0.0);
        let mut text = String::from("x,y\n0,0\n");
        let mut pts = vec![(0.0, 0.0)];
        for (dx, dy) in steps {
            x += dx;
            y += dy;
            text += &format!("{x},{y}\n");
            pts.push((x, y));
        }
        let c = expressd::live::response::Curve::parse(&text).unwrap();
        for (px, py) in pts {
            prop_assert!((c.eval(px) - py).abs() < 1e-9 * (1.0 + py));
        }
    }

    #[test]
    fn midi_messages_come_back_through_running_status_and_real_time_bytes(
        msgs in proptest::collection::vec((0u8..16, 0u8..128, 0u8..128), 1..40),
        clocks in proptest::collection::vec(0usize..3, 40),
    ) {
        // Control changes, the status byte sent only when the channel changes (running
        // status), with clock bytes (0xF8) dropped in anywhere.
        let mut bytes = Vec::new();
        let mut last = None;
        for (k, (ch, num, val)) in msgs.iter().enumerate() {
            let status = 0xB0 | ch;
            if last != Some(status) {
                bytes.push(status);
                last = Some(status);
            }
            bytes.push(*num);
            bytes.extend(std::iter::repeat_n(0xF8, clocks[k % clocks.len()]));
            bytes.push(*val);
        }
        let mut p = expressd::live::midi::Parser::new();
        let got: Vec<_> = bytes.iter().filter_map(|&b| p.push(b)).collect();
        let want: Vec<_> = msgs.iter().map(|&(c, n, v)| expressd::live::midi::Event::Cc(c + 1, n, v)).collect();
        prop_assert_eq!(got, want);
    }

    #[test]
    fn midi_random_bytes_and_maps(bytes in proptest::collection::vec(any::<u8>(), 0..512), s in "[a-z0-9 =*#\n]{0,200}") {
        let mut p = expressd::live::midi::Parser::new();
        for b in bytes {
            let _ = p.push(b);
        }
        if let Err(e) = expressd::live::midi::parse_map(&s) {
            prop_assert!(e.to_string().contains("line "), "{}", e);
        }
    }
}

#[test]
fn c3d_errors_say_what_is_wrong() {
    let e = c3d::read(&[0u8; 100]).unwrap_err();
    assert!(
        e.to_string()
            .contains("shorter than the 512-byte C3D header"),
        "{e}"
    );
    let mut b = sample_c3d();
    b[0] = 0;
    assert!(c3d::read(&b)
        .unwrap_err()
        .to_string()
        .contains("parameter section pointer"));
    let mut b = sample_c3d();
    b[512 + 3] = 7;
    assert!(c3d::read(&b)
        .unwrap_err()
        .to_string()
        .contains("unknown processor type 7"));
}

#[test]
fn truncated_c3d_reads_what_is_there_and_says_so() {
    let b = sample_c3d();
    let full = c3d::read(&b).unwrap();
    let cut = &b[..full.info.data_start + full.info.frame_bytes() * 10 + 5];
    let c = c3d::read(cut).unwrap();
    assert_eq!(c.info.frames, 10);
    assert_eq!(c.info.frames_declared, 40);
    assert!(c.info.warnings[0].contains("declares 40 frames but holds 10"));
}

#[test]
fn utf16_little_and_big_endian_textgrids_read_alike() {
    let src = "File type = \"ooTextFile\"\nObject class = \"TextGrid\"\n0\n1\n<exists>\n1\n\"IntervalTier\"\n\"phones\"\n0\n1\n1\n0\n1\n\"ə\"\n";
    let mut le = vec![0xFF, 0xFE];
    let mut be = vec![0xFE, 0xFF];
    for u in src.encode_utf16() {
        le.extend_from_slice(&u.to_le_bytes());
        be.extend_from_slice(&u.to_be_bytes());
    }
    let (_, a) = expressd::formats::parse_alignment(&le).unwrap();
    let (_, b) = expressd::formats::parse_alignment(&be).unwrap();
    assert_eq!(a, b);
    assert_eq!(a.tiers[0].entries[0].label, "ə");
    assert!(expressd::formats::parse_alignment(&le[..le.len() - 1])
        .unwrap_err()
        .to_string()
        .contains("odd number of bytes"));
}

/// Found by the c3d fuzz target: a file whose POINT:USED is 0 (analog only) made the point
/// decoder split frames into chunks of zero.
#[test]
fn a_c3d_with_no_points_reads_as_an_empty_take() {
    let bytes = c3d::write(&Take::new(Vec::new(), 120.0, 10));
    if let Ok(c) = c3d::read(&bytes) {
        assert_eq!(c.take.markers(), 0);
    }
    for cut in (0..bytes.len()).step_by(7) {
        let _ = c3d::read(&bytes[..cut]);
    }
}

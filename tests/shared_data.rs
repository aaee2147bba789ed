//! The readers against real files written by others, and values read by independent tools
//! (py-c3d, ezc3d, praatIO) in `shared/data/*/EXPECTED.json`.

#![allow(clippy::needless_range_loop)]

mod common;

use expressd::formats::{c3d, TierKind};
use serde_json::Value;

fn close(a: f64, b: f64, tol: f64) -> bool {
    (a - b).abs() <= tol * (1.0 + b.abs())
}

#[test]
fn every_c3d_matches_expected() {
    let Some(root) = common::shared("") else {
        return;
    };
    let expected = common::json(&root.join("c3d/EXPECTED.json"));
    let mut checked = 0;
    for (name, want) in expected.as_object().unwrap() {
        let path = root.join(name);
        let bytes = std::fs::read(&path).unwrap();
        let got = c3d::read(&bytes).unwrap_or_else(|e| panic!("{name}: {e}"));
        let info = &got.info;
        let p = &want["pyc3d"];
        assert_eq!(
            info.processor.name().to_uppercase(),
            p["proc"].as_str().unwrap(),
            "{name} processor"
        );
        assert_eq!(
            info.labels.len() as u64,
            p["point_used"].as_u64().unwrap(),
            "{name} points"
        );
        assert!(
            close(info.rate_hz, p["point_rate"].as_f64().unwrap(), 1e-9),
            "{name} rate"
        );
        assert!(
            close(info.scale as f64, p["point_scale"].as_f64().unwrap(), 1e-6),
            "{name} scale"
        );
        assert_eq!(
            info.first_frame as u64,
            p["first_frame"].as_u64().unwrap(),
            "{name} first frame"
        );
        assert_eq!(
            (info.first_frame as usize + info.frames_declared - 1) as u64,
            p["last_frame"].as_u64().unwrap(),
            "{name} last frame"
        );
        assert_eq!(
            info.frames as u64,
            p["frames_read"].as_u64().unwrap(),
            "{name} frames read"
        );
        assert_eq!(
            info.analog_channels as u64,
            p["analog_used"].as_u64().unwrap(),
            "{name} analog"
        );
        assert!(
            close(
                info.analog_rate_hz,
                p["analog_rate"].as_f64().unwrap(),
                1e-9
            ),
            "{name} analog rate"
        );
        let labels: Vec<&str> = p["labels_first6"]
            .as_array()
            .unwrap()
            .iter()
            .map(|v| v.as_str().unwrap())
            .collect();
        assert_eq!(
            &info.labels[..labels.len()],
            labels.as_slice(),
            "{name} labels"
        );
        if info.frames < info.frames_declared {
            assert!(info
                .warnings
                .iter()
                .any(|w| w.contains("truncated") && w.contains(&info.frames.to_string())));
        }
        // First-frame coordinates in the file's units, and residual/camera words.
        let f0 = c3d::frame_in_file_units(&bytes, info, 0);
        let rc = p["frame0_residual_camera_first3"].as_array().unwrap();
        for (m, xyz) in p["frame0_points_xyz_first3"]
            .as_array()
            .unwrap()
            .iter()
            .enumerate()
        {
            let valid = rc[m][0].as_f64().unwrap() >= 0.0;
            let want: Vec<f64> = xyz
                .as_array()
                .unwrap()
                .iter()
                .map(|v| v.as_f64().unwrap())
                .collect();
            match f0[m] {
                Some(g) if valid => {
                    for k in 0..3 {
                        assert!(
                            close(g[k] as f64, want[k], 1e-5),
                            "{name} frame0 marker {m}: {g:?} vs {want:?}"
                        );
                    }
                    let (res, cam) = c3d::residual_camera(&bytes, info, 0, m).unwrap();
                    assert!(
                        close(res as f64, rc[m][0].as_f64().unwrap(), 1e-6),
                        "{name} residual {m}"
                    );
                    assert_eq!(cam as f64, rc[m][1].as_f64().unwrap(), "{name} cameras {m}");
                }
                None if !valid => {}
                g => panic!(
                    "{name} marker {m}: validity differs ({g:?}, residual {})",
                    rc[m][0]
                ),
            }
        }
        // Last frame read, first marker.
        let last = c3d::frame_in_file_units(&bytes, info, info.frames - 1);
        let want_last: Vec<f64> = p["last_frame_points_xyz_first1"][0]
            .as_array()
            .unwrap()
            .iter()
            .map(|v| v.as_f64().unwrap())
            .collect();
        let g = last[0].expect("last frame, first marker is present");
        for k in 0..3 {
            assert!(
                close(g[k] as f64, want_last[k], 1e-5),
                "{name} last frame: {g:?} vs {want_last:?}"
            );
        }
        // The take is in mm with the same values (all these files are in mm).
        assert_eq!(info.units, "mm");
        if let Some(p0) = got.take.point(0, 0) {
            assert!(close(p0[0] as f64, f0[0].unwrap()[0] as f64, 1e-6));
        }
        // ezc3d agrees where it can read the file.
        if let Some(e) = want.get("ezc3d").filter(|e| e.get("n_points").is_some()) {
            assert_eq!(
                e["n_points"].as_u64().unwrap(),
                info.labels.len() as u64,
                "{name} ezc3d points"
            );
            assert_eq!(
                e["n_frames"].as_u64().unwrap(),
                info.frames as u64,
                "{name} ezc3d frames read"
            );
            for (m, xyz) in e["frame0_points_xyz_first3"]
                .as_array()
                .unwrap()
                .iter()
                .enumerate()
            {
                if let Some(g) = f0[m] {
                    for k in 0..3 {
                        let w = xyz[k].as_f64().unwrap();
                        assert!(
                            (g[k] as f64 - w).abs() < 1e-4 * (1.0 + w.abs()),
                            "{name} ezc3d frame0 {m}"
                        );
                    }
                }
            }
        }
        checked += 1;
    }
    assert_eq!(checked, 10);
}

#[test]
fn six_encodings_of_eb015_decode_to_the_same_take() {
    let Some(root) = common::shared("c3d") else {
        return;
    };
    let takes: Vec<_> = ["pi", "pr", "si", "sr", "vi", "vr"]
        .iter()
        .map(|k| expressd::formats::read_c3d_file(&root.join(format!("Eb015{k}.c3d"))).unwrap())
        .collect();
    let reference = &takes[0].take;
    for t in &takes[1..] {
        assert_eq!(t.take.labels, reference.labels);
        assert_eq!(t.take.frames(), 450);
        let mut worst = 0f32;
        for (a, b) in t.take.data.iter().zip(&reference.data) {
            assert_eq!(a.is_nan(), b.is_nan());
            if a.is_finite() {
                worst = worst.max((a - b).abs());
            }
        }
        // Integer storage resolves 1/12 mm; the float files hold the same numbers.
        assert!(worst < 1e-3, "largest difference {worst} mm");
    }
    // TESTBPI: the same trial with its parameter section at block 11.
    let b = expressd::formats::read_c3d_file(&root.join("TESTBPI.c3d")).unwrap();
    assert_eq!(b.take.data.len(), reference.data.len());
    assert!(b
        .take
        .data
        .iter()
        .zip(&reference.data)
        .all(|(a, r)| a.to_bits() == r.to_bits() || (a.is_nan() && r.is_nan())));
}

#[test]
fn c3dio_agrees_where_it_reads() {
    let Some(root) = common::shared("") else {
        return;
    };
    for name in [
        "c3d/Eb015pi.c3d",
        "c3d/Eb015pr.c3d",
        "c3d/Eb015si.c3d",
        "c3d/Eb015vr.c3d",
        "c3d/Qualisys.c3d",
        "facial/AnimFace_JawMoCap.c3d",
    ] {
        let bytes = std::fs::read(root.join(name)).unwrap();
        let ours = c3d::read(&bytes).unwrap().take;
        let theirs = c3dio::C3d::from_bytes(&bytes).unwrap();
        assert_eq!(theirs.points.points.cols(), ours.labels.len(), "{name}");
        assert_eq!(theirs.points.points.rows(), ours.frames(), "{name}");
        for f in [0, ours.frames() / 2, ours.frames() - 1] {
            for m in 0..ours.markers() {
                let tp = theirs.points.points.get(f, m).unwrap();
                if let Some(p) = ours.point(f, m) {
                    for k in 0..3 {
                        assert!((p[k] - tp.point[k]).abs() < 1e-3, "{name} f{f} m{m}");
                    }
                }
            }
        }
    }
}

#[test]
fn facial_capture_reads() {
    let Some(path) = common::shared("facial/AnimFace_JawMoCap.c3d") else {
        return;
    };
    let c = expressd::formats::read_c3d_file(&path).unwrap();
    assert_eq!(c.take.markers(), 41);
    assert_eq!(c.take.frames(), 1590);
    assert_eq!(c.take.rate_hz, 60.0);
    assert_eq!(c.take.labels[0], "ForeHead_M");
}

#[test]
fn every_alignment_matches_expected() {
    let Some(root) = common::shared("align") else {
        return;
    };
    let expected = common::json(&root.join("EXPECTED.json"));
    for (name, want) in expected.as_object().unwrap() {
        let bytes = std::fs::read(root.join(name)).unwrap();
        let (_, a) =
            expressd::formats::parse_alignment(&bytes).unwrap_or_else(|e| panic!("{name}: {e}"));
        let check = |entries: &[expressd::formats::Segment], want: &Value, point: bool| {
            let want = want.as_array().unwrap();
            assert_eq!(entries.len(), want.len(), "{name}: entry count");
            for (s, w) in entries.iter().zip(want) {
                let w = w.as_array().unwrap();
                if point {
                    assert!(
                        close(s.start, w[0].as_f64().unwrap(), 1e-9),
                        "{name}: {s:?} vs {w:?}"
                    );
                    assert_eq!(s.label, w[1].as_str().unwrap());
                } else {
                    assert!(
                        close(s.start, w[0].as_f64().unwrap(), 1e-9),
                        "{name}: {s:?} vs {w:?}"
                    );
                    assert!(
                        close(s.end, w[1].as_f64().unwrap(), 1e-9),
                        "{name}: {s:?} vs {w:?}"
                    );
                    assert_eq!(s.label, w[2].as_str().unwrap(), "{name}");
                }
            }
        };
        if let Some(segs) = want.get("segments") {
            check(&a.tiers[0].entries, segs, false);
            continue;
        }
        assert!(
            close(a.xmin, want["xmin"].as_f64().unwrap(), 1e-12),
            "{name} xmin"
        );
        assert!(
            close(a.xmax, want["xmax"].as_f64().unwrap(), 1e-12),
            "{name} xmax"
        );
        let tiers = want["tiers"].as_object().unwrap();
        assert_eq!(a.tiers.len(), tiers.len(), "{name}: tier count");
        for (tname, tw) in tiers {
            let t = a
                .tier(tname)
                .unwrap_or_else(|| panic!("{name}: tier {tname} missing"));
            let point = tw["kind"] == "point";
            assert_eq!(t.kind == TierKind::Point, point, "{name} {tname} kind");
            check(&t.entries, &tw["entries"], point);
        }
    }
}

//! `expressd inspect` through the real binary.

mod common;

use std::process::Command;

fn expressd() -> Command {
    Command::new(env!("CARGO_BIN_EXE_expressd"))
}

#[test]
fn json_for_a_written_c3d_has_the_spec_fields() {
    let dir = tempfile::tempdir().unwrap();
    let p = dir.path().join("t.c3d");
    let mut t = expressd::formats::Take::new(vec!["JAW".into(), "CHIN".into()], 120.0, 5);
    t.data
        .iter_mut()
        .enumerate()
        .for_each(|(i, v)| *v = i as f32);
    t.data[3..6].fill(f32::NAN);
    expressd::formats::write_c3d_file(&p, &t).unwrap();
    let out = expressd()
        .args(["inspect", "--json"])
        .arg(&p)
        .output()
        .unwrap();
    assert!(out.status.success());
    let v: serde_json::Value = serde_json::from_slice(&out.stdout).unwrap();
    assert_eq!(v["rate_hz"], 120.0);
    assert_eq!(v["first_frame"], 1);
    assert_eq!(v["frames"], 5);
    assert_eq!(v["markers"], serde_json::json!(["JAW", "CHIN"]));
    assert_eq!(v["units"], "mm");
    assert_eq!(v["analog_channels"], 0);
    assert_eq!(v["processor"], "intel");
    assert_eq!(v["storage"], "float");
    assert_eq!(v["frame0"], serde_json::json!([[0.0, 1.0, 2.0], null]));
}

#[test]
fn bad_files_exit_2_naming_the_file() {
    let dir = tempfile::tempdir().unwrap();
    let cases: [(&str, &[u8]); 4] = [
        ("short.c3d", b"not a c3d"),
        (
            "garbage.TextGrid",
            b"File type = \"ooTextFile\"\nObject class = \"TextGrid\"\nxmin = zero\n",
        ),
        ("bad.lab", b"0 100 sil\n900 200 zz\n"),
        ("utf16odd.TextGrid", &[0xFF, 0xFE, 0x41]),
    ];
    for (name, bytes) in cases {
        let p = dir.path().join(name);
        std::fs::write(&p, bytes).unwrap();
        let out = expressd().arg("inspect").arg(&p).output().unwrap();
        assert_eq!(out.status.code(), Some(2), "{name}");
        let err = String::from_utf8_lossy(&out.stderr);
        assert!(err.contains(name), "{name}: {err}");
        assert!(!err.contains("panicked"), "{name}: {err}");
    }
    let out = expressd()
        .args(["inspect", "/nonexistent/take.c3d"])
        .output()
        .unwrap();
    assert_eq!(out.status.code(), Some(2));
    assert!(String::from_utf8_lossy(&out.stderr).contains("/nonexistent/take.c3d"));
}

#[test]
fn truncated_real_file_warns_with_frame_counts() {
    let Some(p) = common::shared("c3d/Optotrak.c3d") else {
        return;
    };
    let out = expressd()
        .args(["inspect", "--json"])
        .arg(&p)
        .output()
        .unwrap();
    assert!(out.status.success());
    let err = String::from_utf8_lossy(&out.stderr);
    assert!(err.contains("declares 1149 frames but holds 29"), "{err}");
    let v: serde_json::Value = serde_json::from_slice(&out.stdout).unwrap();
    assert_eq!(v["frames"], 29);
}

#[test]
fn utf16_textgrid_inspects() {
    let Some(p) = common::shared("align/praatio_mary.long.utf16.TextGrid") else {
        return;
    };
    let out = expressd()
        .args(["inspect", "--json"])
        .arg(&p)
        .output()
        .unwrap();
    assert!(out.status.success());
    let v: serde_json::Value = serde_json::from_slice(&out.stdout).unwrap();
    assert_eq!(v["tiers"][2]["kind"], "point");
    assert_eq!(v["tiers"][1]["entries"][1][2], "mary");
}

/// A POINT:LABELS record whose offset to the next parameter is wrong (as some OptiTrack
/// exports write it) is read as its own length says, with a warning naming the repair.
#[test]
fn a_wrong_parameter_offset_is_repaired_with_a_warning() {
    let dir = tempfile::tempdir().unwrap();
    let p = dir.path().join("t.c3d");
    let labels: Vec<String> = ["FH1", "FH2", "JAW", "CHIN"]
        .iter()
        .map(|s| s.to_string())
        .collect();
    let mut t = expressd::formats::Take::new(labels.clone(), 120.0, 10);
    t.data
        .iter_mut()
        .enumerate()
        .for_each(|(i, v)| *v = i as f32);
    expressd::formats::write_c3d_file(&p, &t).unwrap();
    let good = expressd::formats::read_c3d_file(&p).unwrap();
    assert!(good.info.warnings.is_empty());
    let mut bytes = std::fs::read(&p).unwrap();
    let at = bytes
        .windows(8)
        .position(|w| w[0] == 6 && &w[2..8] == b"LABELS")
        .expect("a LABELS record");
    let off_at = at + 8;
    for wrong in [3i16, 30_000] {
        let mut b = bytes.clone();
        let o = i16::from_le_bytes([b[off_at], b[off_at + 1]]);
        b[off_at..off_at + 2].copy_from_slice(&(o + wrong).to_le_bytes());
        let bad = dir.path().join(format!("bad{wrong}.c3d"));
        std::fs::write(&bad, &b).unwrap();
        let r = expressd::formats::read_c3d_file(&bad).unwrap();
        assert_eq!(r.take, good.take, "offset +{wrong}: read as the good file");
        assert!(
            r.info
                .warnings
                .iter()
                .any(|w| w.contains("parameter LABELS") && w.contains("offset")),
            "{:?}",
            r.info.warnings
        );
        let out = expressd().args(["inspect"]).arg(&bad).output().unwrap();
        let err = String::from_utf8_lossy(&out.stderr);
        assert!(out.status.success(), "{err}");
        assert!(
            err.contains("LABELS") && err.contains("offset"),
            "inspect says so: {err}"
        );
    }
    bytes.clear();
}

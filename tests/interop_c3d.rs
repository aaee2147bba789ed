//! C3D files written by expressd, read back by expressd and by the independent readers py-c3d
//! and ezc3d (`tools/c3d_readback.py`). With `EXPRESSD_REQUIRE_INTEROP=1` (as CI sets) a missing
//! Python reader is a failure, not a skip.

mod common;

use expressd::formats::{c3d, Take};
use std::process::Command;

fn long_take() -> Take {
    let labels: Vec<String> = (0..102).map(|i| format!("FACE_{i:03}")).collect();
    let frames = 70_000;
    let mut t = Take::new(labels, 120.0, frames);
    let mut s = 0x2545F4914F6CDD1Du64;
    for f in 0..frames {
        for m in 0..102 {
            s ^= s << 13;
            s ^= s >> 7;
            s ^= s << 17;
            let i = (f * 102 + m) * 3;
            // An occlusion run on a few markers, as a capture has.
            if m % 17 == 3 && (f / 240) % 9 == 4 {
                continue;
            }
            let t_s = f as f32 / 120.0;
            t.data[i] = (m as f32 * 3.1 - 150.0) + (t_s * (1.0 + m as f32 * 0.01)).sin() * 4.0;
            t.data[i + 1] = 1500.0
                + (m as f32 * 0.7).cos() * 60.0
                + ((s >> 40) as f32 / 16_777_216.0 - 0.5) * 0.4;
            t.data[i + 2] = 80.0 + (t_s * 2.0 + m as f32).cos() * 2.5;
        }
    }
    t
}

#[test]
fn seventy_thousand_frames_read_back_identically_everywhere() {
    let take = long_take();
    let dir = tempfile::tempdir().unwrap();
    let path = dir.path().join("long.c3d");
    expressd::formats::write_c3d_file(&path, &take).unwrap();

    let back = expressd::formats::read_c3d_file(&path).unwrap();
    assert_eq!(back.info.frames_declared, 70_000);
    assert_eq!(back.take.labels, take.labels);
    assert!(back
        .take
        .data
        .iter()
        .zip(&take.data)
        .all(|(a, b)| a.to_bits() == b.to_bits() || (a.is_nan() && b.is_nan())));

    if !common::python_has("c3d, ezc3d") {
        return;
    }
    let values = dir.path().join("long.f32");
    let bytes: Vec<u8> = take.data.iter().flat_map(|v| v.to_le_bytes()).collect();
    std::fs::write(&values, bytes).unwrap();
    let meta = dir.path().join("long.json");
    let m = serde_json::json!({"labels": take.labels, "rate_hz": take.rate_hz, "first_frame": 1, "frames": take.frames()});
    std::fs::write(&meta, m.to_string()).unwrap();
    let script = concat!(env!("CARGO_MANIFEST_DIR"), "/tools/c3d_readback.py");
    let out = Command::new("python3")
        .arg(script)
        .arg(&path)
        .arg(&values)
        .arg(&meta)
        .output()
        .unwrap();
    eprintln!(
        "{}{}",
        String::from_utf8_lossy(&out.stdout),
        String::from_utf8_lossy(&out.stderr)
    );
    assert!(out.status.success(), "independent readers disagree");
}

#[test]
fn short_take_header_is_what_readers_expect() {
    let mut t = Take::new(vec!["A".into(), "B".into()], 60.0, 3);
    t.data
        .iter_mut()
        .enumerate()
        .for_each(|(i, v)| *v = i as f32);
    let b = c3d::write(&t);
    assert_eq!(b.len() % 512, 0);
    let info = c3d::read_info(&b).unwrap();
    assert_eq!((info.first_frame, info.frames, info.rate_hz), (1, 3, 60.0));
}

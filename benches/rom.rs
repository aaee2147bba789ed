//! A rig from a range of motion: `rig fit --rom` on a 4-minute ROM take (all 52 ARKit shapes,
//! held 3 s with 1.6 s rests, 102 markers at 120 Hz), on one thread. Target (issue: any actor):
//! under 60 s on one core.
//!
//! Run: `cargo bench --bench rom`.

use expressd::performer::Performer;
use expressd::rig::rom::{cue_sheet, fit_rom};
use std::time::Instant;

fn main() {
    if std::env::args().any(|a| a == "--list") {
        println!("rom_fit_4_minutes: bench");
        return;
    }
    let all: Vec<String> = expressd::shapes::ARKIT
        .iter()
        .map(|s| s.to_string())
        .collect();
    let (cues, len) = cue_sheet(&all, 3.0, 1.6);
    let t = Instant::now();
    let p = Performer::new(1).perform_rom(&cues, len, &[]);
    let dir = tempfile::tempdir().expect("temp dir");
    let path = dir.path().join("rom.c3d");
    expressd::formats::write_c3d_file(&path, &p.take).expect("write");
    println!(
        "rom take: {:.1} min, {} frames, performed and written in {:.1} s",
        p.take.duration_s() / 60.0,
        p.take.frames(),
        t.elapsed().as_secs_f64()
    );
    let t = Instant::now();
    let take = expressd::formats::read_c3d_file(&path).expect("read").take;
    let rep = fit_rom(&take, &cues, None).expect("fit");
    let secs = t.elapsed().as_secs_f64();
    println!(
        "rig fit --rom: {secs:.2} s for a {:.1}-minute ROM take (read, stabilise, find, fit; one thread); found {} of {} cues",
        take.duration_s() / 60.0,
        rep.cues.len() - 1 - rep.missing().count(),
        rep.cues.len() - 1
    );
}

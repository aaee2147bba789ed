//! The rig: solver accuracy on performer takes, optimality, missing markers, fitting, naming,
//! bad input.

use expressd::formats::Take;
use expressd::rig::fit::{fit_rig, read_weights_csv, TrainingTake};
use expressd::rig::solve::{solve_take, Solver, SolverParams};
use expressd::rig::Rig;
use std::path::{Path, PathBuf};
use std::process::Command;
use std::sync::OnceLock;

fn corpus() -> &'static tempfile::TempDir {
    static C: OnceLock<tempfile::TempDir> = OnceLock::new();
    C.get_or_init(|| {
        let d = tempfile::tempdir().unwrap();
        expressd::performer::write_corpus(d.path(), 6, 77, false).unwrap();
        d
    })
}

fn load(emotion: &str, utt: &str) -> (Take, Vec<Vec<f64>>) {
    let stem = corpus().path().join(emotion).join(utt);
    let take = expressd::formats::read_c3d_file(&stem.with_extension("c3d"))
        .unwrap()
        .take;
    let (_, w) =
        read_weights_csv(&std::fs::read_to_string(stem.with_extension("weights.csv")).unwrap())
            .unwrap();
    (take, w)
}

fn rig() -> Rig {
    Rig::load(&corpus().path().join("rig.json")).unwrap()
}

/// Mean absolute error over the shapes that move in the ground truth, and per shape.
fn errors(gt: &[Vec<f64>], got: &[Vec<f64>], acc: &mut [(f64, f64)]) {
    for k in 0..gt[0].len() {
        let mean = gt.iter().map(|r| r[k]).sum::<f64>() / gt.len() as f64;
        let sd = (gt.iter().map(|r| (r[k] - mean).powi(2)).sum::<f64>() / gt.len() as f64).sqrt();
        if sd < 0.02 && mean < 0.02 {
            continue;
        }
        for (g, w) in gt.iter().zip(got) {
            acc[k].0 += (w[k] - g[k]).abs();
            acc[k].1 += 1.0;
        }
    }
}

fn summary(acc: &[(f64, f64)]) -> (f64, Vec<(String, f64)>) {
    let (s, n) = acc.iter().fold((0.0, 0.0), |a, x| (a.0 + x.0, a.1 + x.1));
    let mut worst: Vec<(String, f64)> = acc
        .iter()
        .enumerate()
        .filter(|(_, x)| x.1 > 0.0)
        .map(|(k, x)| (expressd::shapes::ARKIT[k].to_string(), x.0 / x.1))
        .collect();
    worst.sort_by(|a, b| b.1.total_cmp(&a.1));
    worst.truncate(5);
    (s / n, worst)
}

#[test]
fn weights_match_the_performers_within_target() {
    let rig = rig();
    let mut acc = vec![(0.0, 0.0); 52];
    for e in ["neutral", "happy", "angry", "sad"] {
        for u in ["utt001", "utt002", "utt003", "utt004", "utt005", "utt006"] {
            let (take, gt) = load(e, u);
            let (w, held) = solve_take(&rig, &take, SolverParams::default()).unwrap();
            assert_eq!(held, 0);
            errors(&gt, &w, &mut acc);
        }
    }
    let (mean, worst) = summary(&acc);
    eprintln!("mean absolute weight error over moving shapes: {mean:.4}; worst {worst:?}");
    assert!(mean < 0.05, "mean absolute error {mean}");
}

/// The whole ARKit range of motion performed by the corpus's performer, with `skip` missed.
fn rom(skip: &[&str]) -> expressd::performer::rom::RomPerformance {
    rom_by(77, skip)
}

fn rom_by(seed: u64, skip: &[&str]) -> expressd::performer::rom::RomPerformance {
    let all: Vec<String> = expressd::shapes::ARKIT
        .iter()
        .map(|s| s.to_string())
        .collect();
    let (cues, len) = expressd::rig::rom::cue_sheet(&all, 1.5, 1.0);
    let skip: Vec<String> = skip.iter().map(|s| s.to_string()).collect();
    expressd::performer::Performer::new(seed).perform_rom(&cues, len, &skip)
}

fn rom_cues() -> Vec<expressd::rig::rom::Cue> {
    let all: Vec<String> = expressd::shapes::ARKIT
        .iter()
        .map(|s| s.to_string())
        .collect();
    expressd::rig::rom::cue_sheet(&all, 1.5, 1.0).0
}

fn speech_error(rig: &Rig) -> (f64, Vec<(String, f64)>) {
    let mut acc = vec![(0.0, 0.0); 52];
    for e in ["neutral", "happy", "angry", "sad"] {
        for u in ["utt001", "utt002", "utt003", "utt004", "utt005", "utt006"] {
            let (take, gt) = load(e, u);
            let (w, _) = solve_take(rig, &take, SolverParams::default()).unwrap();
            errors(&gt, &w, &mut acc);
        }
    }
    summary(&acc)
}

#[test]
fn a_rig_from_the_performers_range_of_motion_solves_speech_nearly_as_well_as_its_own() {
    use expressd::rig::rom::{fit_rom, Found};
    let own = rig();
    // Performances by three seeds (the same face: the rig is the face's, not the seed's).
    for seed in [77, 3, 8] {
        let p = rom_by(seed, &[]);
        // The performer was late, early, short and leaky: the fit must cope with all of it.
        assert!(p.holds.iter().any(|h| h.offset_s.abs() > 0.6));
        assert!(p.holds.iter().any(|h| h.offset_s < 0.0));
        assert!(p
            .holds
            .iter()
            .all(|h| !h.leaks.is_empty() || h.shape == "tongueOut"));
        let rep = fit_rom(&p.take, &rom_cues(), None).unwrap();
        // Every cue whose shape moves a marker by more than 1 mm is found, near where it was held.
        for c in &rep.cues[1..] {
            let k = own.shapes.iter().position(|s| *s == c.cue.shape).unwrap();
            let largest = own.basis[k]
                .chunks_exact(3)
                .map(|d| (d[0] * d[0] + d[1] * d[1] + d[2] * d[2]).sqrt())
                .fold(0.0, f64::max);
            let truth = p.holds.iter().find(|h| h.shape == c.cue.shape).unwrap();
            match &c.found {
                Found::Hold { offset_s, .. } => {
                    assert!(
                        (offset_s - truth.offset_s).abs() < 0.5,
                        "seed {seed}: {}: found {offset_s:+.2} s, held {:+.2} s",
                        c.cue.shape,
                        truth.offset_s
                    );
                }
                Found::Nothing => assert!(
                    largest <= 1.0,
                    "seed {seed}: {} moves a marker {largest:.2} mm but was not found",
                    c.cue.shape
                ),
            }
        }
    }
    let rep = fit_rom(&rom(&[]).take, &rom_cues(), None).unwrap();
    let (base, _) = speech_error(&own);
    let (got, worst) = speech_error(&rep.rig);
    eprintln!(
        "speech solved with the ROM rig: mean absolute weight error over moving shapes {got:.4} (the performer's own linearised rig: {base:.4}); worst {worst:?}"
    );
    assert!(got <= base + 0.015, "ROM rig {got:.4} vs own {base:.4}");
}

#[test]
fn a_cue_the_actor_skipped_is_reported_not_fitted_to_noise() {
    use expressd::rig::rom::{fit_rom, Found};
    let p = rom(&["mouthSmileLeft", "browInnerUp"]);
    let rep = fit_rom(&p.take, &rom_cues(), None).unwrap();
    for name in ["mouthSmileLeft", "browInnerUp"] {
        let c = rep.cues.iter().find(|c| c.cue.shape == name).unwrap();
        assert_eq!(c.found, Found::Nothing, "{name}");
        let k = rep.rig.shapes.iter().position(|s| s == name).unwrap();
        assert!(rep.rig.basis[k].iter().all(|&v| v == 0.0), "{name} fitted");
    }
    // Its neighbours are still found, each in its own place.
    for name in [
        "mouthSmileRight",
        "mouthFrownLeft",
        "browDownRight",
        "browOuterUpLeft",
    ] {
        let c = rep.cues.iter().find(|c| c.cue.shape == name).unwrap();
        assert!(matches!(c.found, Found::Hold { .. }), "{name} not found");
    }
}

#[test]
fn kkt_conditions_hold_on_every_frame() {
    let rig = rig();
    let (take, _) = load("angry", "utt003");
    let mut s = Solver::new(&rig, &take.labels, SolverParams::default()).unwrap();
    let mut worst = 0.0f64;
    for f in 0..take.frames() {
        s.solve_frame(take.frame(f));
        worst = worst.max(s.kkt_violation());
        assert!(s.weights().iter().all(|w| (0.0..=1.0).contains(w)));
    }
    eprintln!(
        "largest KKT violation over {} frames: {worst:.2e}; {} factorisations",
        take.frames(),
        s.refactors()
    );
    assert!(worst < 1e-5, "KKT violated by {worst}");
    assert!((s.refactors() as usize) < take.frames() * 4);
}

/// The exact minimiser of a small bounded problem by enumerating every assignment of each
/// variable to lower bound, upper bound or free.
fn brute_force(h: &[Vec<f64>], g: &[f64]) -> Vec<f64> {
    let n = g.len();
    let mut best = (f64::INFINITY, vec![0.0; n]);
    for code in 0..3usize.pow(n as u32) {
        let mut st = vec![0u8; n];
        let mut c = code;
        for s in st.iter_mut() {
            *s = (c % 3) as u8;
            c /= 3;
        }
        let mut w: Vec<f64> = st.iter().map(|&s| if s == 2 { 1.0 } else { 0.0 }).collect();
        let free: Vec<usize> = (0..n).filter(|&i| st[i] == 0).collect();
        if !free.is_empty() {
            let a = nalgebra::DMatrix::from_fn(free.len(), free.len(), |r, c| h[free[r]][free[c]]);
            let b = nalgebra::DVector::from_fn(free.len(), |r, _| {
                g[free[r]]
                    - (0..n)
                        .filter(|&j| st[j] == 2)
                        .map(|j| h[free[r]][j])
                        .sum::<f64>()
            });
            let Some(x) = a.lu().solve(&b) else { continue };
            for (k, &i) in free.iter().enumerate() {
                w[i] = x[k];
            }
        }
        if w.iter().any(|v| !(-1e-12..=1.0 + 1e-12).contains(v)) {
            continue;
        }
        let f: f64 = 0.5
            * (0..n)
                .map(|i| (0..n).map(|j| w[i] * h[i][j] * w[j]).sum::<f64>())
                .sum::<f64>()
            - (0..n).map(|i| g[i] * w[i]).sum::<f64>();
        if f < best.0 {
            best = (f, w);
        }
    }
    best.1
}

#[test]
fn random_problems_agree_with_brute_force() {
    let mut s = 99u64;
    let mut r = || {
        s = s
            .wrapping_mul(6364136223846793005)
            .wrapping_add(1442695040888963407);
        (s >> 11) as f64 / (1u64 << 53) as f64 - 0.5
    };
    for case in 0..60 {
        let (n, m) = (6, 5);
        let markers: Vec<String> = (0..m).map(|i| format!("M{i}")).collect();
        let basis: Vec<Vec<f64>> = (0..n)
            .map(|_| (0..3 * m).map(|_| r() * 8.0).collect())
            .collect();
        let rig = Rig {
            format: "expressd-rig".into(),
            version: 1,
            units: "mm".into(),
            markers: markers.clone(),
            neutral: vec![0.0; 3 * m],
            shapes: (0..n).map(|k| format!("S{k}")).collect(),
            basis: basis.clone(),
            stable_markers: markers[..3].to_vec(),
        };
        let p = SolverParams {
            lambda: 0.5,
            mu: 0.3,
            max_iter: 200,
        };
        let mut solver = Solver::new(&rig, &markers, p).unwrap();
        let mut prev = vec![0.0; n];
        for _frame in 0..4 {
            // Displacements that push some weights past their bounds.
            let w_true: Vec<f64> = (0..n).map(|_| r() * 3.0 + 0.5).collect();
            let d: Vec<f64> = (0..3 * m)
                .map(|i| (0..n).map(|k| basis[k][i] * w_true[k]).sum::<f64>() + r())
                .collect();
            solver.solve_face(&d);
            let h: Vec<Vec<f64>> = (0..n)
                .map(|i| {
                    (0..n)
                        .map(|j| {
                            (0..3 * m)
                                .map(|row| basis[i][row] * basis[j][row])
                                .sum::<f64>()
                                + if i == j { p.lambda + p.mu } else { 0.0 }
                        })
                        .collect()
                })
                .collect();
            let g: Vec<f64> = (0..n)
                .map(|i| (0..3 * m).map(|row| basis[i][row] * d[row]).sum::<f64>() + p.mu * prev[i])
                .collect();
            let want = brute_force(&h, &g);
            for (a, b) in solver.weights().iter().zip(&want) {
                assert!(
                    (a - b).abs() < 1e-7,
                    "case {case}: {:?} vs {want:?}",
                    solver.weights()
                );
            }
            assert!(solver.kkt_violation() < 1e-8);
            prev = want;
        }
    }
}

#[test]
fn missing_markers_degrade_gracefully_and_regions_hold() {
    let rig = rig();
    let (take, gt) = load("happy", "utt002");
    let (clean, _) = solve_take(&rig, &take, SolverParams::default()).unwrap();
    // 10% of marker samples lost at random.
    let mut holed = take.clone();
    let mut s = 5u64;
    for f in 0..holed.frames() {
        for m in 0..holed.markers() {
            s = s.wrapping_mul(6364136223846793005).wrapping_add(1);
            if (s >> 33) % 10 == 0 && !rig.stable_markers.contains(&holed.labels[m]) {
                holed.frame_mut(f)[3 * m..3 * m + 3].fill(f32::NAN);
            }
        }
    }
    let (w10, _) = solve_take(&rig, &holed, SolverParams::default()).unwrap();
    let (mut a, mut b) = (vec![(0.0, 0.0); 52], vec![(0.0, 0.0); 52]);
    errors(&gt, &clean, &mut a);
    errors(&gt, &w10, &mut b);
    let (e0, e10) = (summary(&a).0, summary(&b).0);
    eprintln!("mean absolute weight error: {e0:.4} with every marker, {e10:.4} with 10% missing at random");
    assert!(e10 < 1.5 * e0 + 0.01, "{e10} vs {e0}");

    // Every lip marker lost for half a second: the lip-only shapes hold.
    let lips: Vec<usize> = (0..take.markers())
        .filter(|&m| take.labels[m].contains("LIP"))
        .collect();
    let mut gap = take.clone();
    let (g0, g1) = (100, 160);
    for f in g0..g1 {
        for &m in &lips {
            gap.frame_mut(f)[3 * m..3 * m + 3].fill(f32::NAN);
        }
    }
    let lip_rows: Vec<usize> = lips
        .iter()
        .map(|&m| {
            rig.markers
                .iter()
                .position(|l| *l == take.labels[m])
                .unwrap()
        })
        .collect();
    let lip_only: Vec<usize> = (0..rig.shapes.len())
        .filter(|&k| {
            let b = &rig.basis[k];
            let total: f64 = b.iter().map(|v| v * v).sum();
            let on_lips: f64 = lip_rows
                .iter()
                .flat_map(|&r| &b[3 * r..3 * r + 3])
                .map(|v| v * v)
                .sum();
            total > 0.0 && on_lips / total > 0.99
        })
        .collect();
    assert!(!lip_only.is_empty());
    let (wg, _) = solve_take(&rig, &gap, SolverParams::default()).unwrap();
    for &k in &lip_only {
        let max_step = (g0..g1)
            .map(|f| (wg[f][k] - wg[f - 1][k]).abs())
            .fold(0.0, f64::max);
        assert!(
            max_step < 0.01,
            "{} jumps by {max_step} while its markers are missing",
            rig.shapes[k]
        );
    }
    eprintln!(
        "lip-only shapes held while every lip marker was missing: {:?}",
        lip_only.iter().map(|&k| &rig.shapes[k]).collect::<Vec<_>>()
    );
}

#[test]
fn a_rig_fitted_from_takes_with_weights_solves_held_out_takes() {
    let mut train = Vec::new();
    for e in ["neutral", "happy", "angry", "sad"] {
        for u in ["utt001", "utt002", "utt003", "utt004"] {
            let (take, weights) = load(e, u);
            train.push(TrainingTake {
                take,
                shapes: expressd::shapes::ARKIT
                    .iter()
                    .map(|s| s.to_string())
                    .collect(),
                weights,
            });
        }
    }
    let rep = fit_rig(&train, None).unwrap();
    eprintln!(
        "rig fit: {:.3} mm rms residual over {} frames; worst marker {} {:.3} mm",
        rep.rms_mm, rep.frames, rep.worst_marker.0, rep.worst_marker.1
    );
    assert!(rep.rms_mm < 1.0);
    let mut acc = vec![(0.0, 0.0); 52];
    for e in ["happy", "sad"] {
        for u in ["utt005", "utt006"] {
            let (take, gt) = load(e, u);
            let (w, _) = solve_take(&rep.rig, &take, SolverParams::default()).unwrap();
            errors(&gt, &w, &mut acc);
        }
    }
    let (mean, worst) = summary(&acc);
    eprintln!("fitted rig on held-out takes: mean absolute error {mean:.4}; worst {worst:?}");
    assert!(mean < 0.05);
}

fn expressd(args: &[&str]) -> (Option<i32>, String, String) {
    let o = Command::new(env!("CARGO_BIN_EXE_expressd"))
        .args(args)
        .output()
        .unwrap();
    (
        o.status.code(),
        String::from_utf8_lossy(&o.stdout).into_owned(),
        String::from_utf8_lossy(&o.stderr).into_owned(),
    )
}

fn p(path: &Path) -> &str {
    path.to_str().unwrap()
}

#[test]
fn solve_names_columns_and_refuses_bad_input() {
    let dir = corpus().path();
    let out = tempfile::tempdir().unwrap();
    let rig = dir.join("rig.json");
    let take = dir.join("sad/utt001.c3d");
    let csv = out.path().join("w.csv");
    for (preset, first, jaw) in [
        ("arkit", "eyeBlinkLeft", "jawLeft"),
        ("unreal", "EyeBlinkLeft", "JawLeft"),
        ("raw", "eyeBlink_L", "jawLeft"),
    ] {
        let (code, _, err) = expressd(&[
            "solve",
            "--rig",
            p(&rig),
            p(&take),
            "-o",
            p(&csv),
            "--naming",
            preset,
        ]);
        assert_eq!(code, Some(0), "{err}");
        let head = std::fs::read_to_string(&csv)
            .unwrap()
            .lines()
            .next()
            .unwrap()
            .to_string();
        let cols: Vec<&str> = head.split(',').collect();
        assert_eq!(cols[2], first);
        assert!(cols.contains(&jaw), "{head}");
    }
    let ren = out.path().join("rename.csv");
    std::fs::write(&ren, "jawOpen,Jaw_Open_Custom\n").unwrap();
    let (code, _, err) = expressd(&[
        "solve",
        "--rig",
        p(&rig),
        p(&take),
        "-o",
        p(&csv),
        "--rename",
        p(&ren),
    ]);
    assert_eq!(code, Some(0), "{err}");
    assert!(std::fs::read_to_string(&csv)
        .unwrap()
        .lines()
        .next()
        .unwrap()
        .contains("Jaw_Open_Custom"));
    std::fs::write(&ren, "jawOpne,Jaw\n").unwrap();
    let (code, _, err) = expressd(&[
        "solve",
        "--rig",
        p(&rig),
        p(&take),
        "-o",
        p(&csv),
        "--rename",
        p(&ren),
    ]);
    assert_eq!(code, Some(2), "{err}");
    assert!(
        err.contains("rename.csv") && err.contains("jawOpne"),
        "{err}"
    );

    // A take without the rig's markers.
    let facial = PathBuf::from(env!("CARGO_MANIFEST_DIR"))
        .join("../shared/data/facial/AnimFace_JawMoCap.c3d");
    let other = if facial.exists() {
        facial
    } else {
        let mut t = expressd::formats::read_c3d_file(&take).unwrap().take;
        t.labels[0] = "X".into();
        let q = out.path().join("other.c3d");
        expressd::formats::write_c3d_file(&q, &t).unwrap();
        q
    };
    let (code, _, err) = expressd(&["solve", "--rig", p(&rig), p(&other), "-o", p(&csv)]);
    assert_eq!(code, Some(2), "{err}");
    assert!(
        err.contains(other.file_name().unwrap().to_str().unwrap()) && err.contains("lacks"),
        "{err}"
    );

    // Non-finite values in a rig.
    let text = std::fs::read_to_string(&rig).unwrap();
    let mut v: serde_json::Value = serde_json::from_str(&text).unwrap();
    v["basis"][17][40] = serde_json::json!("NaN");
    let bad = out.path().join("bad_rig.json");
    std::fs::write(&bad, v.to_string()).unwrap();
    let (code, _, err) = expressd(&["solve", "--rig", p(&bad), p(&take), "-o", p(&csv)]);
    assert_eq!(code, Some(2), "{err}");
    assert!(err.contains("bad_rig.json"), "{err}");
    let rig_obj: Rig = serde_json::from_str(&text).unwrap();
    let mut r2 = rig_obj.clone();
    r2.basis[17][40] = f64::INFINITY;
    assert!(r2
        .validate()
        .unwrap_err()
        .to_string()
        .contains("basis[17] (jawOpen)"));
    let mut r3 = rig_obj;
    r3.stable_markers = vec!["NOPE".into()];
    assert!(r3.validate().is_err());
}

#[test]
fn synth_writes_weights_with_a_rig() {
    let dir = corpus().path();
    let out = tempfile::tempdir().unwrap();
    let a = expressd::analysis::analyze(dir, &Default::default()).unwrap();
    let model = out.path().join("m.json");
    a.model.save(&model).unwrap();
    let w = out.path().join("w.csv");
    let (code, _, err) = expressd(&[
        "synth",
        "--model",
        p(&model),
        "--neutral",
        p(&dir.join("neutral/utt002.c3d")),
        "--expression",
        "happy",
        "-o",
        p(&out.path().join("o.c3d")),
        "--rig",
        p(&dir.join("rig.json")),
        "--weights",
        p(&w),
    ]);
    assert_eq!(code, Some(0), "{err}");
    let (shapes, rows) = read_weights_csv(&std::fs::read_to_string(&w).unwrap()).unwrap();
    assert_eq!(shapes.len(), 52);
    let smile = shapes.iter().position(|s| s == "mouthSmileLeft").unwrap();
    let mean = rows.iter().map(|r| r[smile]).sum::<f64>() / rows.len() as f64;
    assert!(mean > 0.2, "synthesized happy smiles at {mean}");
}

//! The analysis stage on performer corpora and on broken ones.

use expressd::analysis::{analyze, empca, Options};
use expressd::performer::write_corpus;
use nalgebra::DMatrix;
use std::path::Path;
use std::process::Command;
use std::sync::OnceLock;

/// One corpus and its analysis, shared by the tests that only read them.
fn corpus() -> &'static (tempfile::TempDir, expressd::analysis::Analysis) {
    static C: OnceLock<(tempfile::TempDir, expressd::analysis::Analysis)> = OnceLock::new();
    C.get_or_init(|| {
        let dir = tempfile::tempdir().unwrap();
        write_corpus(dir.path(), 12, 21, false).unwrap();
        let a = analyze(
            dir.path(),
            &Options {
                keep_piems: true,
                ..Default::default()
            },
        )
        .unwrap();
        (dir, a)
    })
}

fn read_expression_csv(path: &Path) -> (Vec<String>, Vec<Vec<f32>>) {
    let text = std::fs::read_to_string(path).unwrap();
    let mut lines = text.lines();
    let header: Vec<String> = lines
        .next()
        .unwrap()
        .split(',')
        .skip(2)
        .map(String::from)
        .collect();
    let rows = lines
        .map(|l| l.split(',').skip(2).map(|v| v.parse().unwrap()).collect())
        .collect();
    (header, rows)
}

#[test]
fn em_pca_agrees_with_a_full_eigendecomposition_on_performer_piems() {
    let (_, a) = corpus();
    let d = a.model.markers.len() * 3;
    // The complete PIEMS frames: the same covariance for both methods.
    let cols: Vec<&[f32]> = a
        .pairs
        .iter()
        .flat_map(|p| p.piems.chunks_exact(d))
        .filter(|f| f.iter().all(|v| v.is_finite()))
        .collect();
    assert!(cols.len() > 5000, "{} complete frames", cols.len());
    let y = DMatrix::from_fn(d, cols.len(), |i, j| cols[j][i] as f64);
    let pca = empca::em_pca(y.clone(), empca::Options::default(), |_, _| {}).unwrap();
    let (v, ev) = empca::full_eigen(&y, 3).unwrap();
    let angle = empca::max_principal_angle(&pca.basis, &v).to_degrees();
    eprintln!("performer PIEMS: principal angle {angle:.2e} degrees, eigenvalues {:?} vs {:?}, {} iterations", pca.eigenvalues, ev, pca.iterations);
    assert!(angle < 0.1, "largest principal angle {angle} degrees");
    for (x, y) in pca.eigenvalues.iter().zip(&ev) {
        assert!(((x - y) / y).abs() < 1e-6, "eigenvalue {x} vs {y}");
    }
    // Each basis vector individually, not just the subspace.
    for k in 0..3 {
        let dot = pca.basis.column(k).dot(&v.column(k)).abs();
        assert!(dot > 1.0 - 1e-8, "basis vector {k}: |cos| = {dot}");
    }
}

#[test]
fn warped_takes_line_up_with_neutral() {
    let (dir, a) = corpus();
    for p in &a.pairs {
        // Phone boundaries: each expressive phone lands on its neutral phone's frames (its end on
        // the neutral end, its middle on the neutral middle; a pause the neutral take lacks is
        // squeezed out, so a start may land on the previous phone's end).
        let n = expressd::formats::read_alignment_file(
            &dir.path()
                .join("neutral")
                .join(format!("{}.TextGrid", p.utterance)),
        )
        .unwrap();
        let e = expressd::formats::read_alignment_file(
            &dir.path()
                .join(&p.emotion)
                .join(format!("{}.TextGrid", p.utterance)),
        )
        .unwrap();
        let np = expressd::analysis::align::speech_phones(&n.tier("phones").unwrap().entries);
        let ep = expressd::analysis::align::speech_phones(&e.tier("phones").unwrap().entries);
        assert_eq!(
            p.matched.0,
            np.len(),
            "{} {}: the performer speaks the same phones",
            p.emotion,
            p.utterance
        );
        for (k, (x, y)) in np.iter().zip(&ep).enumerate() {
            assert!(
                (p.map.map(x.end) - y.end).abs() < 1e-9,
                "{} {} phone {k}",
                p.emotion,
                p.utterance
            );
            let mid = p.map.map(0.5 * (x.start + x.end));
            assert!(
                (mid - 0.5 * (y.start + y.end)).abs() < 1e-9,
                "{} {} phone {k}",
                p.emotion,
                p.utterance
            );
            let s = p.map.map(x.start);
            assert!((s - y.start).abs() < 1e-9 || (k > 0 && (s - ep[k - 1].end).abs() < 1e-9));
        }
    }
    // And the motion lines up: the jaw's PIEMS stays small where the unwarped difference is large.
    let chin = a.model.markers.iter().position(|l| l == "CHIN_C").unwrap();
    let mut warped = 0.0;
    let mut count = 0.0;
    for p in a.pairs.iter().filter(|p| p.emotion == "sad") {
        let d = a.model.markers.len() * 3;
        for f in p.piems.chunks_exact(d) {
            if f[3 * chin + 1].is_finite() {
                warped += (f[3 * chin + 1] as f64).powi(2);
                count += 1.0;
            }
        }
    }
    let warped_rms = (warped / count).sqrt();
    assert!(
        warped_rms < 6.0,
        "chin PIEMS rms {warped_rms} mm: the warp does not line the jaw up"
    );
}

#[test]
fn piems_match_the_ground_truth() {
    let (dir, a) = corpus();
    let m = &a.model;
    let d = m.markers.len() * 3;
    let (mut res, mut tot, mut explained, mut gt_energy) = (0.0f64, 0.0f64, 0.0f64, 0.0f64);
    let mut all_gt: Vec<Vec<f64>> = Vec::new();
    let mut all_piems: Vec<Vec<f64>> = Vec::new();
    for p in &a.pairs {
        let (header, rows) = read_expression_csv(
            &dir.path()
                .join(&p.emotion)
                .join(format!("{}.expression.csv", p.utterance)),
        );
        assert!(rows.len() >= p.start + p.frames);
        let cols: Vec<usize> = m
            .markers
            .iter()
            .flat_map(|l| {
                ["x", "y", "z"].map(|ax| {
                    header
                        .iter()
                        .position(|h| *h == format!("{l}_{ax}"))
                        .unwrap()
                })
            })
            .collect();
        for (f, row) in rows[p.start..p.start + p.frames].iter().enumerate() {
            let piems = &p.piems[f * d..(f + 1) * d];
            if piems.iter().any(|v| !v.is_finite()) {
                continue;
            }
            all_gt.push(cols.iter().map(|&c| row[c] as f64).collect());
            all_piems.push(piems.iter().map(|&v| v as f64).collect());
        }
    }
    let n = all_gt.len() as f64;
    let col_mean: Vec<f64> = (0..d)
        .map(|i| all_gt.iter().map(|g| g[i]).sum::<f64>() / n)
        .collect();
    for (g, p) in all_gt.iter().zip(&all_piems) {
        for i in 0..d {
            res += (p[i] - g[i]).powi(2);
            tot += (g[i] - col_mean[i]).powi(2);
        }
        // Share of the ground truth's expression variance that the PIEES basis holds.
        let centred: Vec<f64> = (0..d).map(|i| g[i] - m.mean[i]).collect();
        gt_energy += centred.iter().map(|v| v * v).sum::<f64>();
        for b in &m.basis {
            let c: f64 = b.iter().zip(&centred).map(|(x, y)| x * y).sum();
            explained += c * c;
        }
    }
    let r2 = 1.0 - res / tot;
    let held = explained / gt_energy;
    eprintln!("PIEMS vs ground truth: R^2 = {r2:.4} over {} frames x {d} coordinates; the PIEES holds {:.1}% of the ground truth's expression variance; the model explains {:.1}% of PIEMS variance", all_gt.len(), 100.0 * held, 100.0 * m.variance_explained);
    assert!(r2 >= 0.9, "R^2 {r2}");
    assert!(
        held > 0.8,
        "the PIEES holds only {held} of the ground truth's variance"
    );
}

#[test]
fn model_summarises_and_plots() {
    let (dir, a) = corpus();
    let path = dir.path().join("model.json");
    a.model.save(&path).unwrap();
    let back = expressd::model::Model::load(&path).unwrap();
    assert_eq!(back.emotions.len(), 3);
    assert!(back.ignored_markers.iter().all(|l| l.contains("LID")));
    assert_eq!(back.ignored_markers.len(), 10);
    for t in back.emotions.values().flat_map(|e| &e.takes) {
        assert!(!t.coords.is_empty());
    }
    let out = Command::new(env!("CARGO_BIN_EXE_expressd"))
        .args(["inspect", "--json"])
        .arg(&path)
        .output()
        .unwrap();
    assert!(out.status.success());
    let v: serde_json::Value = serde_json::from_slice(&out.stdout).unwrap();
    assert_eq!(v["kind"], "model");
    assert_eq!(v["emotions"]["sad"]["takes"], 12);
    let svg = dir.path().join("piees.svg");
    let out = Command::new(env!("CARGO_BIN_EXE_expressd"))
        .arg("plot")
        .arg(&path)
        .arg("-o")
        .arg(&svg)
        .output()
        .unwrap();
    assert!(
        out.status.success(),
        "{}",
        String::from_utf8_lossy(&out.stderr)
    );
    let text = std::fs::read_to_string(&svg).unwrap();
    for e in [
        "happy (12 takes)",
        "angry (12 takes)",
        "sad (12 takes)",
        "c1",
        "c3",
    ] {
        assert!(text.contains(e), "plot lacks {e}");
    }
    assert!(
        text.matches("<polyline").count() >= 3 * 36,
        "one line per take per panel"
    );
}

fn run_analyze(dir: &Path) -> (i32, String) {
    let out = Command::new(env!("CARGO_BIN_EXE_expressd"))
        .arg("analyze")
        .arg(dir)
        .arg("-o")
        .arg(dir.join("m.json"))
        .output()
        .unwrap();
    (
        out.status.code().unwrap_or(-1),
        String::from_utf8_lossy(&out.stderr).into_owned(),
    )
}

#[test]
fn bad_corpora_are_refused_naming_the_file() {
    let base = tempfile::tempdir().unwrap();
    write_corpus(base.path(), 3, 8, false).unwrap();
    let fresh = |name: &str| {
        let d = base.path().join(name);
        copy_dir(base.path(), &d);
        d
    };

    let d = fresh("no_neutral");
    std::fs::remove_dir_all(d.join("neutral")).unwrap();
    let (code, err) = run_analyze(&d);
    assert_eq!(code, 2, "{err}");
    assert!(
        err.contains("no_neutral") && err.contains("neutral/"),
        "{err}"
    );

    let d = fresh("missing_utt");
    std::fs::remove_file(d.join("neutral/utt003.c3d")).unwrap();
    let (code, err) = run_analyze(&d);
    assert_eq!(code, 2, "{err}");
    assert!(
        err.contains("utt003.c3d") && err.contains("no neutral take"),
        "{err}"
    );

    let d = fresh("markers");
    let mut t = expressd::formats::read_c3d_file(&d.join("angry/utt002.c3d"))
        .unwrap()
        .take;
    t.labels[5] = "RENAMED".into();
    expressd::formats::write_c3d_file(&d.join("angry/utt002.c3d"), &t).unwrap();
    let (code, err) = run_analyze(&d);
    assert_eq!(code, 2, "{err}");
    assert!(
        err.contains("angry/utt002.c3d") && err.contains("RENAMED"),
        "{err}"
    );

    let d = fresh("phones");
    // Another sentence's phones, from a take no longer than this one (a longer one's would
    // run past this take's frames, which is refused before the phones are compared).
    let frames = |e: &str, k: usize| {
        expressd::formats::read_c3d_file(&d.join(format!("{e}/utt{k:03}.c3d")))
            .map(|c| c.take.frames())
            .unwrap_or(usize::MAX)
    };
    let here = frames("sad", 2);
    let (de, dk) = ["sad", "neutral", "happy", "angry"]
        .iter()
        .flat_map(|e| (1..=3).map(move |k| (*e, k)))
        .find(|&(e, k)| k != 2 && frames(e, k) <= here)
        .expect("a shorter take of another sentence");
    std::fs::copy(
        d.join(format!("{de}/utt{dk:03}.TextGrid")),
        d.join("sad/utt002.TextGrid"),
    )
    .unwrap();
    let (code, err) = run_analyze(&d);
    assert_eq!(code, 2, "{err}");
    assert!(
        err.contains("sad/utt002.TextGrid")
            && err.contains("neutral/utt002.TextGrid")
            && err.contains("do not correspond"),
        "{err}"
    );
    // The longer one's phones run past the take: refused, naming both.
    let d = fresh("past");
    let (le, lk) = ["sad", "neutral", "happy", "angry"]
        .iter()
        .flat_map(|e| (1..=3).map(move |k| (*e, k)))
        .find(|&(e, k)| k != 2 && frames(e, k) != usize::MAX && frames(e, k) > here + 2)
        .expect("a longer take of another sentence");
    std::fs::copy(
        d.join(format!("{le}/utt{lk:03}.TextGrid")),
        d.join("sad/utt002.TextGrid"),
    )
    .unwrap();
    let (code, err) = run_analyze(&d);
    assert_eq!(code, 2, "{err}");
    assert!(
        err.contains("sad/utt002.TextGrid")
            && err.contains("sad/utt002.c3d")
            && err.contains("run to"),
        "{err}"
    );

    // An all-NaN marker in one take works; the marker is simply missing there.
    let d = fresh("nan_marker");
    let mut t = expressd::formats::read_c3d_file(&d.join("happy/utt001.c3d"))
        .unwrap()
        .take;
    let k = t.marker_index("CHEEK_L2").unwrap();
    for f in 0..t.frames() {
        t.frame_mut(f)[3 * k..3 * k + 3].fill(f32::NAN);
    }
    expressd::formats::write_c3d_file(&d.join("happy/utt001.c3d"), &t).unwrap();
    let (code, err) = run_analyze(&d);
    assert_eq!(code, 0, "{err}");
    // ... and one missing everywhere is left out of the model, with a warning.
    let d = fresh("nan_everywhere");
    for e in ["neutral", "happy", "angry", "sad"] {
        for u in ["utt001", "utt002", "utt003"] {
            let p = d.join(e).join(format!("{u}.c3d"));
            let mut t = expressd::formats::read_c3d_file(&p).unwrap().take;
            let k = t.marker_index("CHIN_LO").unwrap();
            for f in 0..t.frames() {
                t.frame_mut(f)[3 * k..3 * k + 3].fill(f32::NAN);
            }
            expressd::formats::write_c3d_file(&p, &t).unwrap();
        }
    }
    let (code, err) = run_analyze(&d);
    assert_eq!(code, 0, "{err}");
    assert!(err.contains("CHIN_LO") && err.contains("left out"), "{err}");
    let m = expressd::model::Model::load(&d.join("m.json")).unwrap();
    assert!(!m.markers.contains(&"CHIN_LO".to_string()));

    // A UTF-16 TextGrid works.
    let d = fresh("utf16");
    let tg = d.join("angry/utt001.TextGrid");
    let text = std::fs::read_to_string(&tg).unwrap();
    let mut bytes = vec![0xFE, 0xFF];
    for u in text.encode_utf16() {
        bytes.extend_from_slice(&u.to_be_bytes());
    }
    std::fs::write(&tg, bytes).unwrap();
    let (code, err) = run_analyze(&d);
    assert_eq!(code, 0, "{err}");

    // A broken TextGrid names itself.
    let d = fresh("broken_tg");
    std::fs::write(
        d.join("happy/utt002.TextGrid"),
        "File type = \"ooTextFile\"\nObject class = \"TextGrid\"\nxmin = 0\n",
    )
    .unwrap();
    let (code, err) = run_analyze(&d);
    assert_eq!(code, 2, "{err}");
    assert!(err.contains("happy/utt002.TextGrid"), "{err}");
}

fn copy_dir(from: &Path, to: &Path) {
    std::fs::create_dir_all(to).unwrap();
    for e in std::fs::read_dir(from).unwrap() {
        let e = e.unwrap();
        let p = e.path();
        let name = e.file_name();
        if p.is_dir() {
            if ["neutral", "happy", "angry", "sad"].contains(&name.to_str().unwrap()) {
                copy_dir(&p, &to.join(&name));
            }
        } else {
            std::fs::copy(&p, to.join(&name)).unwrap();
        }
    }
}

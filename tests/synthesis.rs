//! The synthesis stage on performer models.

use expressd::analysis::{analyze, Options};
use expressd::formats::Take;
use expressd::model::Model;
use expressd::performer::write_corpus;
use expressd::synthesis::{synthesize, Intensity, PatchParams, PatchSampler, SynthOptions};
use std::process::Command;
use std::sync::OnceLock;

fn setup() -> &'static (tempfile::TempDir, Model) {
    static S: OnceLock<(tempfile::TempDir, Model)> = OnceLock::new();
    S.get_or_init(|| {
        let dir = tempfile::tempdir().unwrap();
        write_corpus(dir.path(), 40, 31, false).unwrap();
        let a = analyze(dir.path(), &Options::default()).unwrap();
        a.model.save(&dir.path().join("model.json")).unwrap();
        (dir, a.model)
    })
}

fn neutral(name: &str) -> Take {
    let (dir, _) = setup();
    expressd::formats::read_c3d_file(&dir.path().join("neutral").join(format!("{name}.c3d")))
        .unwrap()
        .take
}

fn same_bits(a: &Take, b: &Take) -> bool {
    a.data.len() == b.data.len()
        && a.data
            .iter()
            .zip(&b.data)
            .all(|(x, y)| x.to_bits() == y.to_bits())
}

#[test]
fn the_same_seed_gives_the_same_take_bit_for_bit() {
    let (_, model) = setup();
    let n = neutral("utt004");
    let run = |seed| {
        synthesize(
            model,
            &n,
            &Intensity::constant("angry", 1.0),
            &SynthOptions {
                seed,
                ..Default::default()
            },
        )
        .unwrap()
        .take
    };
    let (a, b, c) = (run(9), run(9), run(10));
    assert!(same_bits(&a, &b));
    assert!(!same_bits(&a, &c));
}

/// Third differences (jerk per frame^3) of a trajectory, tagged seam or inside.
fn jerks(
    sampler: &mut PatchSampler,
    frames: usize,
    dims: usize,
) -> (Vec<f64>, Vec<f64>, Vec<Vec<f64>>, Vec<usize>) {
    let mut out = vec![0.0; dims];
    let mut traj = Vec::with_capacity(frames);
    let mut seam = Vec::with_capacity(frames);
    let mut src = Vec::with_capacity(frames);
    for _ in 0..frames {
        let (s, in_overlap) = sampler.upcoming();
        sampler.next_frame(&mut out);
        traj.push(out.clone());
        seam.push(in_overlap);
        src.push(s);
    }
    let (mut at_seam, mut inside) = (Vec::new(), Vec::new());
    for t in 0..frames - 3 {
        let j: f64 = (0..dims)
            .map(|k| {
                (traj[t + 3][k] - 3.0 * traj[t + 2][k] + 3.0 * traj[t + 1][k] - traj[t][k]).powi(2)
            })
            .sum::<f64>()
            .sqrt();
        // A window touching an overlap frame, or the step into or out of one, is at a seam.
        if seam[t..t + 4].iter().any(|&s| s) {
            at_seam.push(j);
        } else {
            inside.push(j);
        }
    }
    (at_seam, inside, traj, src)
}

fn p99(mut v: Vec<f64>) -> f64 {
    v.sort_by(|a, b| a.total_cmp(b));
    v[(v.len() * 99) / 100]
}

#[test]
fn seams_are_as_smooth_as_the_inside_of_patches() {
    let (_, model) = setup();
    let mut report = Vec::new();
    for e in ["happy", "angry", "sad"] {
        let takes: Vec<Vec<Vec<f64>>> = model.emotions[e]
            .takes
            .iter()
            .map(|t| t.coords.clone())
            .collect();
        let mut s = PatchSampler::new(&takes, model.dims, PatchParams::default(), 3).unwrap();
        let (seam, inside, traj, _) = jerks(&mut s, 30_000, model.dims);
        let ratio = p99(seam.clone()) / p99(inside.clone());
        // The same on markers: displacement of the most-moving marker coordinate.
        let m3 = model.markers.len() * 3;
        let energy: Vec<f64> = (0..m3)
            .map(|i| {
                model
                    .basis
                    .iter()
                    .zip(&model.eigenvalues)
                    .map(|(b, l)| b[i] * b[i] * l)
                    .sum()
            })
            .collect();
        let i = (0..m3)
            .max_by(|&a, &b| energy[a].total_cmp(&energy[b]))
            .unwrap();
        let mk: Vec<f64> = traj
            .iter()
            .map(|c| {
                model.mean[i]
                    + (0..model.dims)
                        .map(|k| model.basis[k][i] * c[k])
                        .sum::<f64>()
            })
            .collect();
        let (mut ms, mut mi) = (Vec::new(), Vec::new());
        let mut s2 = PatchSampler::new(&takes, model.dims, PatchParams::default(), 3).unwrap();
        let mut tmp = vec![0.0; model.dims];
        let flags: Vec<bool> = (0..30_000)
            .map(|_| {
                let f = s2.upcoming().1;
                s2.next_frame(&mut tmp);
                f
            })
            .collect();
        for t in 0..mk.len() - 3 {
            let j = (mk[t + 3] - 3.0 * mk[t + 2] + 3.0 * mk[t + 1] - mk[t]).abs();
            if flags[t..t + 4].iter().any(|&f| f) {
                ms.push(j)
            } else {
                mi.push(j)
            }
        }
        let mratio = p99(ms) / p99(mi);
        report.push(format!(
            "{e}: jerk p99 seam/inside = {ratio:.2} (eigen-space), {mratio:.2} (marker {})",
            model.markers[i / 3]
        ));
        let st = s.stats();
        report.push(format!("{e}: stuck {} of {} patches", st.stuck, st.patches));
        assert!(ratio <= 1.5, "{e}: seam jerk p99 is {ratio} x the inside's");
        assert!(
            mratio <= 1.5,
            "{e}: marker seam jerk p99 is {mratio} x the inside's"
        );
    }
    eprintln!("{}", report.join("\n"));
}

#[test]
fn it_is_the_same_emotion_not_a_copy() {
    let (_, model) = setup();
    let mut report = Vec::new();
    for e in ["happy", "angry", "sad"] {
        let takes: Vec<Vec<Vec<f64>>> = model.emotions[e]
            .takes
            .iter()
            .map(|t| t.coords.clone())
            .collect();
        let source: Vec<&Vec<f64>> = takes.iter().flatten().collect();
        let mut s = PatchSampler::new(&takes, model.dims, PatchParams::default(), 11).unwrap();
        let frames = 40 * source.len();
        let (_, _, traj, src) = jerks(&mut s, frames, model.dims);
        for k in 0..model.dims {
            let stat = |v: &mut dyn Iterator<Item = f64>| {
                let x: Vec<f64> = v.collect();
                let m = x.iter().sum::<f64>() / x.len() as f64;
                (
                    m,
                    (x.iter().map(|a| (a - m).powi(2)).sum::<f64>() / x.len() as f64).sqrt(),
                )
            };
            let (ms, ss) = stat(&mut source.iter().map(|c| c[k]));
            let (my, sy) = stat(&mut traj.iter().map(|c| c[k]));
            // Means within 20% (of the mean, or of the spread where the mean is near zero).
            assert!(
                (my - ms).abs() <= 0.2 * ms.abs().max(ss),
                "{e} dim {k}: mean {my} vs source {ms}"
            );
            assert!(
                (sy - ss).abs() <= 0.2 * ss,
                "{e} dim {k}: std {sy} vs source {ss}"
            );
            // Spectra alike: power in four bands of the first difference's spectrum (windows never
            // straddle a seam between source takes).
            let per_take: Vec<Vec<f64>> = takes
                .iter()
                .map(|t| t.iter().map(|c| c[k]).collect())
                .collect();
            let a = band_powers(&per_take);
            let b = band_powers(&[traj.iter().map(|c| c[k]).collect::<Vec<_>>()]);
            for (pa, pb) in a.iter().zip(&b) {
                assert!(
                    pb / pa > 0.5 && pb / pa < 2.0,
                    "{e} dim {k}: band power {pb} vs source {pa}"
                );
            }
        }
        // Verbatim runs: consecutive output frames from consecutive source frames.
        let mut longest = 1;
        let mut run = 1;
        for w in src.windows(2) {
            if w[1] == w[0] + 1 {
                run += 1;
                longest = longest.max(run);
            } else {
                run = 1;
            }
        }
        let longest_take = takes.iter().map(|t| t.len()).max().unwrap();
        let mut seen = vec![false; source.len()];
        for &i in &src {
            seen[i] = true;
        }
        let coverage = seen.iter().filter(|&&x| x).count() as f64 / source.len() as f64;
        let st = s.stats();
        report.push(format!(
            "{e}: {} source frames, longest verbatim run {longest} frames ({:.2} s; longest take {longest_take}), coverage {:.1}% after {frames} frames, stuck {:.2}% of {} patches",
            source.len(),
            longest as f64 / model.rate_hz,
            100.0 * coverage,
            100.0 * st.stuck as f64 / st.patches as f64,
            st.patches
        ));
        assert!(longest < longest_take, "{e}: a whole take copied verbatim");
        assert!(coverage > 0.5, "{e}: visits only {coverage} of the source");
    }
    eprintln!("{}", report.join("\n"));
}

/// Power of signals' first differences in four frequency bands (0-7.5, 7.5-15, 15-30, 30-60 Hz
/// at 120 Hz), by averaged periodograms of 128-frame windows within each signal.
fn band_powers(signals: &[Vec<f64>]) -> [f64; 4] {
    let n = 128;
    let mut p = [0.0; 4];
    let mut segs = 0;
    for x in signals {
        let d: Vec<f64> = x.windows(2).map(|w| w[1] - w[0]).collect();
        for seg in d.chunks_exact(n) {
            if segs >= 400 {
                break;
            }
            segs += 1;
            for k in 1..n / 2 {
                let (mut re, mut im) = (0.0, 0.0);
                for (t, v) in seg.iter().enumerate() {
                    let w = std::f64::consts::TAU * (k * t) as f64 / n as f64;
                    re += v * w.cos();
                    im -= v * w.sin();
                }
                let band = match k {
                    0..=7 => 0,
                    8..=15 => 1,
                    16..=31 => 2,
                    _ => 3,
                };
                p[band] += re * re + im * im;
            }
        }
    }
    p.map(|v| v / segs.max(1) as f64)
}

#[test]
fn intensity_zero_one_and_a_curve() {
    let (_, model) = setup();
    let n = neutral("utt002");
    let opts = SynthOptions::default();
    let zero = synthesize(model, &n, &Intensity::constant("sad", 0.0), &opts)
        .unwrap()
        .take;
    assert!(
        same_bits(&zero, &n),
        "intensity 0 must give back the neutral take exactly"
    );
    let full = synthesize(model, &n, &Intensity::constant("sad", 1.0), &opts).unwrap();
    // Full intensity moves the face by about what sad PIEMS do.
    let mut moved = 0.0;
    let mut cnt = 0.0;
    for (a, b) in full.take.data.iter().zip(&n.data) {
        if a.is_finite() {
            moved += ((a - b) as f64).powi(2);
            cnt += 1.0;
        }
    }
    let rms = (moved / cnt).sqrt();
    assert!(
        rms > 0.4,
        "full sad expression moves markers by only {rms} mm rms"
    );
    let brow = n.marker_index("BROW_L1").unwrap();
    let lift: f64 = (0..n.frames())
        .map(|f| (full.take.frame(f)[3 * brow + 2] - n.frame(f)[3 * brow + 2]) as f64)
        .sum::<f64>()
        / n.frames() as f64;
    assert!(
        lift.abs() > 2.0,
        "sad raises the inner brow, here by {lift} mm on average"
    );
    let curve =
        Intensity::parse_csv("time_s,intensity\n0,0\n1.0,1\n1.5,0.25\n3,0.6\n", "sad").unwrap();
    let part = synthesize(model, &n, &curve, &opts).unwrap().take;
    let c = &curve.curves[0].1;
    for f in 0..n.frames() {
        let w = c.at(f as f64 / n.rate_hz) as f32;
        for i in 0..n.markers() * 3 {
            let (x, p, q) = (n.frame(f)[i], part.frame(f)[i], full.take.frame(f)[i]);
            if x.is_finite() {
                assert!(
                    (p - x - w * (q - x)).abs() < 1e-3,
                    "frame {f}: curve {w} not followed"
                );
            }
        }
    }
}

#[test]
fn a_take_longer_than_the_corpus_works() {
    let (_, model) = setup();
    let corpus_frames = model.frames("happy");
    let parts: Vec<Take> = (1..=40).map(|i| neutral(&format!("utt{i:03}"))).collect();
    let mut long = parts[0].clone();
    while long.frames() < 2 * corpus_frames {
        for p in &parts {
            long.data.extend_from_slice(&p.data);
        }
    }
    let r = synthesize(
        model,
        &long,
        &Intensity::constant("happy", 1.0),
        &SynthOptions::default(),
    )
    .unwrap();
    assert_eq!(r.take.frames(), long.frames());
    assert!(
        r.take
            .data
            .iter()
            .zip(&long.data)
            .filter(|(a, b)| a.is_finite() && (*a - *b).abs() > 0.5)
            .count()
            > long.data.len() / 10
    );
    assert!(r.stats[0].1.frames as usize >= long.frames());
}

#[test]
fn lower_rates_are_low_passed_and_decimated() {
    let (_, model) = setup();
    let n = neutral("utt003");
    for rate in [60.0, 30.0] {
        let r = synthesize(
            model,
            &n,
            &Intensity::constant("angry", 1.0),
            &SynthOptions {
                rate_hz: Some(rate),
                ..Default::default()
            },
        )
        .unwrap();
        assert_eq!(r.take.rate_hz, rate);
        assert_eq!(
            r.take.frames(),
            n.frames().div_ceil((120.0 / rate) as usize)
        );
    }
    assert!(synthesize(
        model,
        &n,
        &Intensity::constant("angry", 1.0),
        &SynthOptions {
            rate_hz: Some(50.0),
            ..Default::default()
        }
    )
    .is_err());
}

#[test]
fn bad_input_exits_2_with_a_clear_message() {
    let (dir, _) = setup();
    let model = dir.path().join("model.json");
    let neutral = dir.path().join("neutral/utt001.c3d");
    let out = dir.path().join("out.c3d");
    let run = |args: &[&str]| {
        let o = Command::new(env!("CARGO_BIN_EXE_expressd"))
            .arg("synth")
            .arg("--model")
            .arg(&model)
            .arg("-o")
            .arg(&out)
            .args(args)
            .output()
            .unwrap();
        (
            o.status.code(),
            String::from_utf8_lossy(&o.stderr).into_owned(),
        )
    };
    let n = neutral.to_str().unwrap();
    let (code, err) = run(&["--neutral", n, "--expression", "bored"]);
    assert_eq!(code, Some(2), "{err}");
    assert!(err.contains("bored") && err.contains("happy"), "{err}");

    let mut t = expressd::formats::read_c3d_file(&neutral).unwrap().take;
    t.labels[20] = "SOMETHING_ELSE".into();
    let other = dir.path().join("other.c3d");
    expressd::formats::write_c3d_file(&other, &t).unwrap();
    let (code, err) = run(&[
        "--neutral",
        other.to_str().unwrap(),
        "--expression",
        "happy",
    ]);
    assert_eq!(code, Some(2), "{err}");
    assert!(
        err.contains("other.c3d") && err.contains("lacks 1 of the model's markers"),
        "{err}"
    );

    let curve = dir.path().join("bad.csv");
    std::fs::write(&curve, "time_s,intensity\n0,0.2\n1,1.7\n").unwrap();
    let (code, err) = run(&[
        "--neutral",
        n,
        "--expression",
        "happy",
        "--intensity",
        curve.to_str().unwrap(),
    ]);
    assert_eq!(code, Some(2), "{err}");
    assert!(
        err.contains("bad.csv") && err.contains("line 3") && err.contains("outside 0..1"),
        "{err}"
    );

    std::fs::write(&curve, "time_s,intensity\n0,0.2\n2,0.5\n1,0.7\n").unwrap();
    let (code, err) = run(&[
        "--neutral",
        n,
        "--expression",
        "happy",
        "--intensity",
        curve.to_str().unwrap(),
    ]);
    assert_eq!(code, Some(2), "{err}");
    assert!(
        err.contains("bad.csv") && err.contains("line 4") && err.contains("increase"),
        "{err}"
    );

    let (code, err) = run(&[
        "--neutral",
        n,
        "--expression",
        "happy",
        "--intensity",
        "0.5",
    ]);
    assert_eq!(code, Some(0), "{err}");
}

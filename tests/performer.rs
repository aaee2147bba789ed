//! Tests that would catch an unrealistic or dishonest performer.

use expressd::formats::Take;
use expressd::geometry::kabsch;
use expressd::performer::face::{Face, MARKERS};
use expressd::performer::{utterances, write_corpus, Performance, Performer, RATE_HZ};
use expressd::shapes::COUNT;

fn idx(face: &Face, label: &str) -> usize {
    face.labels().iter().position(|l| l == label).unwrap()
}

/// Noise-free head-frame markers of a performance.
fn clean(face: &Face, p: &Performance) -> Vec<Vec<f32>> {
    let mut out = vec![0f32; MARKERS * 3];
    p.weights
        .iter()
        .map(|w| {
            face.deform(w, &mut out);
            out.clone()
        })
        .collect()
}

fn marker(frames: &[Vec<f32>], m: usize) -> Vec<[f32; 3]> {
    frames
        .iter()
        .map(|f| [f[3 * m], f[3 * m + 1], f[3 * m + 2]])
        .collect()
}

fn dist(a: [f32; 3], b: [f32; 3]) -> f32 {
    ((a[0] - b[0]).powi(2) + (a[1] - b[1]).powi(2) + (a[2] - b[2]).powi(2)).sqrt()
}

#[test]
fn jaw_and_lips_move_within_human_ranges() {
    // Ranges: jaw lowering in conversational speech reaches about 10-20 mm at the incisors and
    // rarely 25 mm (Ostry & Munhall 1994, J. Acoust. Soc. Am. 95; Westbury 1994, X-ray
    // Microbeam Speech Production Database); the chin, farther from the hinge, moves a little
    // more. Lower-lip peak speeds in normal speech are about 100-300 mm/s (Gracco 1988,
    // J. Speech Hear. Res. 31; Kuehn & Moll 1976, J. Phonetics 4).
    let perf = Performer::new(7);
    let face = &perf.face;
    let chin = idx(face, "CHIN_C");
    let lip = idx(face, "LLIP_O_C");
    let rest = face.rest();
    let r_chin = [rest[3 * chin], rest[3 * chin + 1], rest[3 * chin + 2]];
    for u in utterances(6, 7) {
        for emotion in ["neutral", "angry", "sad"] {
            let p = perf.perform(&u, emotion).unwrap();
            let frames = clean(face, &p);
            let max_jaw = marker(&frames, chin)
                .iter()
                .map(|&c| dist(c, r_chin))
                .fold(0.0, f32::max);
            assert!(
                (6.0..30.0).contains(&max_jaw),
                "{} {emotion}: chin moved at most {max_jaw} mm",
                u.name
            );
            let l = marker(&frames, lip);
            let peak = l
                .windows(2)
                .map(|w| dist(w[0], w[1]) * RATE_HZ as f32)
                .fold(0.0, f32::max);
            eprintln!(
                "{} {emotion}: chin {max_jaw:.1} mm, lower lip peak {peak:.0} mm/s",
                u.name
            );
            assert!(
                (50.0..400.0).contains(&peak),
                "{} {emotion}: lower lip peak speed {peak} mm/s",
                u.name
            );
        }
    }
}

#[test]
fn the_same_utterance_lasts_differently_per_emotion() {
    let perf = Performer::new(11);
    for u in utterances(8, 11) {
        let d: Vec<f64> = ["neutral", "happy", "angry", "sad"]
            .iter()
            .map(|e| perf.perform(&u, e).unwrap().duration_s())
            .collect();
        assert!(
            d[3] > d[0] * 1.1,
            "{}: sad {} vs neutral {}",
            u.name,
            d[3],
            d[0]
        );
        assert!(d[2] < d[3], "{}: angry {} vs sad {}", u.name, d[2], d[3]);
        assert!(
            (d[1] - d[0]).abs() > 1.0 / RATE_HZ,
            "{}: happy and neutral last the same",
            u.name
        );
        // Same phones, in the same order (pauses aside).
        let ph = |p: &Performance| {
            p.phones
                .iter()
                .filter(|x| !x.label.is_empty())
                .map(|x| x.label.clone())
                .collect::<Vec<_>>()
        };
        let n = perf.perform(&u, "neutral").unwrap();
        let s = perf.perform(&u, "sad").unwrap();
        assert_eq!(ph(&n), ph(&s));
    }
}

#[test]
fn expression_is_motion_not_a_constant_offset() {
    let perf = Performer::new(5);
    let u = &utterances(3, 5)[2];
    let neutral = perf.perform(u, "neutral").unwrap();
    for e in ["happy", "angry", "sad"] {
        let p = perf.perform(u, e).unwrap();
        let truth = p.expression_truth(&perf.face, &neutral).unwrap();
        let frames = neutral.take.frames();
        // The marker the expression moves most, and how much its displacement varies in time.
        let mut best = (0, 0.0f64);
        for m in 0..MARKERS {
            let mean: f64 =
                (0..frames).map(|f| magnitude(&truth, f, m)).sum::<f64>() / frames as f64;
            if mean > best.1 {
                best = (m, mean);
            }
        }
        let (m, mean) = best;
        assert!(mean > 2.0, "{e}: expression too weak ({mean} mm)");
        let xs: Vec<f64> = (0..frames)
            .map(|f| truth[(f * MARKERS + m) * 3 + 1] as f64)
            .collect();
        let mu = xs.iter().sum::<f64>() / frames as f64;
        let sd = (xs.iter().map(|x| (x - mu).powi(2)).sum::<f64>() / frames as f64).sqrt();
        assert!(
            sd > 0.15 * mu.abs().max(1.0),
            "{e}: marker {m} y displacement {mu:.2} +- {sd:.2} mm is nearly constant"
        );
    }
}

fn magnitude(truth: &[f32], f: usize, m: usize) -> f64 {
    let i = (f * MARKERS + m) * 3;
    ((truth[i] as f64).powi(2) + (truth[i + 1] as f64).powi(2) + (truth[i + 2] as f64).powi(2))
        .sqrt()
}

#[test]
fn coarticulation_is_visible() {
    // K has weak lip dominance: rounded neighbours (UW) round it, spread ones (IY) spread it.
    let perf = Performer::new(3);
    let face = &perf.face;
    let say = |vowel: &str| {
        let words = vec![vec![vowel, "K", vowel]];
        let p = perf
            .perform_phones("coart", &["x".into()], &words, "neutral")
            .unwrap();
        let k = p.phones.iter().find(|x| x.label == "K").unwrap();
        let f = (((k.start + k.end) / 2.0) * RATE_HZ).round() as usize;
        let mut out = vec![0f32; MARKERS * 3];
        face.deform(&p.weights[f], &mut out);
        let (l, r) = (idx(face, "LIP_CORNER_L"), idx(face, "LIP_CORNER_R"));
        let width = out[3 * l] - out[3 * r];
        let protrusion = out[3 * idx(face, "ULIP_O_C") + 2];
        (width, protrusion)
    };
    let (w_u, p_u) = say("UW1");
    let (w_i, p_i) = say("IY1");
    assert!(
        w_i - w_u > 4.0,
        "mouth width at K: {w_u} (UW context) vs {w_i} (IY context)"
    );
    assert!(
        p_u - p_i > 2.0,
        "lip protrusion at K: {p_u} (UW) vs {p_i} (IY)"
    );
}

#[test]
fn takes_have_occlusions_and_noise() {
    let perf = Performer::new(2);
    let mut occluded = 0.0;
    let mut n = 0.0;
    for u in utterances(10, 2) {
        let p = perf.perform(&u, "happy").unwrap();
        occluded += p.take.occluded_fraction();
        n += 1.0;
    }
    let frac = occluded / n;
    assert!((0.0005..0.05).contains(&frac), "occluded fraction {frac}");
}

/// Median and 99th-percentile per-frame RMS (mm) of `model` frames fitted rigidly onto a take.
fn fit_residuals(take: &Take, model: &[Vec<f32>], skip: &[(usize, usize)]) -> (f64, f64) {
    let mut rms = Vec::new();
    for (f, m) in model.iter().enumerate() {
        let to: Vec<[f32; 3]> = (0..MARKERS)
            .map(|k| {
                if skip.contains(&(f, k)) {
                    [f32::NAN; 3]
                } else {
                    take.point(f, k).unwrap_or([f32::NAN; 3])
                }
            })
            .collect();
        let from: Vec<[f32; 3]> = (0..MARKERS)
            .map(|k| [m[3 * k], m[3 * k + 1], m[3 * k + 2]])
            .collect();
        let fit = kabsch(&from, &to, None).unwrap();
        let (mut s, mut c) = (0.0, 0);
        for k in 0..MARKERS {
            if to[k][0].is_finite() {
                let q = fit.apply(from[k]);
                s += (dist(q, to[k]) as f64).powi(2);
                c += 1;
            }
        }
        rms.push((s / c as f64).sqrt());
    }
    rms.sort_by(|a, b| a.total_cmp(b));
    (rms[rms.len() / 2], rms[rms.len() * 99 / 100])
}

#[test]
fn ground_truth_on_disk_is_honest() {
    let dir = tempfile::tempdir().unwrap();
    write_corpus(dir.path(), 3, 9, false).unwrap();
    let perf = Performer::new(9);
    let face = &perf.face;
    let rig: serde_json::Value =
        serde_json::from_slice(&std::fs::read(dir.path().join("rig.json")).unwrap()).unwrap();
    let neutral: Vec<f32> = rig["neutral"]
        .as_array()
        .unwrap()
        .iter()
        .map(|v| v.as_f64().unwrap() as f32)
        .collect();
    let basis: Vec<Vec<f32>> = rig["basis"]
        .as_array()
        .unwrap()
        .iter()
        .map(|b| {
            b.as_array()
                .unwrap()
                .iter()
                .map(|v| v.as_f64().unwrap() as f32)
                .collect()
        })
        .collect();
    assert_eq!(basis.len(), COUNT);
    let mut report = Vec::new();
    for e in ["neutral", "angry"] {
        let stem = dir.path().join(e).join("utt002");
        let take = expressd::formats::read_c3d_file(&stem.with_extension("c3d"))
            .unwrap()
            .take;
        let csv = std::fs::read_to_string(stem.with_extension("weights.csv")).unwrap();
        let mut lines = csv.lines();
        let header: Vec<&str> = lines.next().unwrap().split(',').collect();
        assert_eq!(&header[..3], &["frame", "time_s", "eyeBlinkLeft"]);
        assert_eq!(header.len(), 2 + COUNT);
        let weights: Vec<[f32; COUNT]> = lines
            .map(|l| {
                let v: Vec<f32> = l.split(',').skip(2).map(|x| x.parse().unwrap()).collect();
                v.try_into().unwrap()
            })
            .collect();
        assert_eq!(weights.len(), take.frames());
        // Spikes are capture errors, not the face: leave them out of the comparison.
        let p = perf.perform(&utterances(3, 9)[1], e).unwrap();
        let skip: Vec<(usize, usize)> =
            p.artifacts.spikes.iter().map(|&(f, m, _)| (f, m)).collect();
        let mut out = vec![0f32; MARKERS * 3];
        let nonlinear: Vec<Vec<f32>> = weights
            .iter()
            .map(|w| {
                face.deform(w, &mut out);
                out.clone()
            })
            .collect();
        let linear: Vec<Vec<f32>> = weights
            .iter()
            .map(|w| {
                let mut v = neutral.clone();
                for (k, b) in basis.iter().enumerate() {
                    for (x, d) in v.iter_mut().zip(b) {
                        *x += w[k] * d;
                    }
                }
                v
            })
            .collect();
        let (med, p99) = fit_residuals(&take, &nonlinear, &skip);
        let (lmed, lp99) = fit_residuals(&take, &linear, &skip);
        report.push(format!("{e}: nonlinear face median {med:.3} p99 {p99:.3} mm; linear rig median {lmed:.3} p99 {lp99:.3} mm"));
        // Noise is 0.2 mm per axis, about 0.35 mm in 3-D.
        assert!(
            med < 0.42 && p99 < 0.55,
            "{e}: regenerated markers are off by {med} (p99 {p99}) mm"
        );
        assert!(
            lmed > med,
            "{e}: the linear rig should not reproduce the face as well as the face itself"
        );
    }
    eprintln!("{}", report.join("\n"));
    // Layout and files readable by expressd's own readers.
    for e in ["neutral", "happy", "angry", "sad"] {
        let tg = dir.path().join(e).join("utt001.TextGrid");
        let (_, a) = expressd::formats::parse_alignment(&std::fs::read(&tg).unwrap()).unwrap();
        assert!(a.tier("words").is_some() && a.tier("phones").is_some());
        let expr = dir.path().join(e).join("utt001.expression.csv");
        assert_eq!(expr.exists(), e != "neutral");
    }
    let n_frames = expressd::formats::read_c3d_file(&dir.path().join("neutral/utt001.c3d"))
        .unwrap()
        .take
        .frames();
    let expr = std::fs::read_to_string(dir.path().join("sad/utt001.expression.csv")).unwrap();
    assert_eq!(expr.lines().count(), n_frames + 1);
    assert_eq!(
        expr.lines().next().unwrap().split(',').count(),
        2 + 3 * MARKERS
    );
}

#[test]
fn the_same_seed_writes_the_same_corpus() {
    let (a, b, c) = (
        tempfile::tempdir().unwrap(),
        tempfile::tempdir().unwrap(),
        tempfile::tempdir().unwrap(),
    );
    write_corpus(a.path(), 2, 4, false).unwrap();
    write_corpus(b.path(), 2, 4, false).unwrap();
    write_corpus(c.path(), 2, 5, false).unwrap();
    for f in [
        "happy/utt002.c3d",
        "sad/utt001.TextGrid",
        "angry/utt001.weights.csv",
        "happy/utt001.expression.csv",
        "rig.json",
    ] {
        let x = std::fs::read(a.path().join(f)).unwrap();
        assert_eq!(
            x,
            std::fs::read(b.path().join(f)).unwrap(),
            "{f} differs for the same seed"
        );
        if f != "rig.json" {
            assert_ne!(
                x,
                std::fs::read(c.path().join(f)).unwrap(),
                "{f} is the same for another seed"
            );
        }
    }
}

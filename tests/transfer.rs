//! Expression that transfers: the built-in weight-space model applied to the performer captured
//! with other marker layouts, each with a rig fitted from its own range of motion.

use expressd::formats::Take;
use expressd::model::Model;
use expressd::rig::fit::read_weights_csv;
use expressd::rig::Rig;
use expressd::synthesis::offline::synthesize_weights;
use expressd::synthesis::{Intensity, SynthOptions};
use std::path::Path;

const UTTS: [&str; 6] = ["utt001", "utt002", "utt003", "utt004", "utt005", "utt006"];

fn take(dir: &Path, e: &str, u: &str) -> Take {
    expressd::formats::read_c3d_file(&dir.join(e).join(format!("{u}.c3d")))
        .unwrap()
        .take
}

fn truth(dir: &Path, e: &str, u: &str) -> (Vec<String>, Vec<Vec<f64>>) {
    read_weights_csv(
        &std::fs::read_to_string(dir.join(e).join(format!("{u}.weights.csv"))).unwrap(),
    )
    .unwrap()
}

/// The performer in `layout` (a corpus and its ROM), and the rig fitted from the ROM.
fn stage(layout: &str, seed: u64) -> (tempfile::TempDir, Rig) {
    let d = tempfile::tempdir().unwrap();
    let p = expressd::performer::Performer::with_layout(seed, layout).unwrap();
    expressd::performer::write_corpus_by(d.path(), UTTS.len(), &p, false, true).unwrap();
    let all: Vec<String> = expressd::shapes::ARKIT
        .iter()
        .map(|s| s.to_string())
        .collect();
    let (cues, len) = expressd::rig::rom::cue_sheet(&all, 1.5, 1.0);
    let rom = p.perform_rom(&cues, len, &[]);
    let rig = expressd::rig::rom::fit_rom(&rom.take, &cues, None)
        .unwrap()
        .rig;
    (d, rig)
}

fn mean_offsets(rows: &[Vec<f64>], n: usize) -> Vec<f64> {
    let mut m = vec![0.0; n];
    for r in rows {
        for (k, v) in r.iter().enumerate() {
            m[k] += v;
        }
    }
    m.iter_mut().for_each(|v| *v /= rows.len().max(1) as f64);
    m
}

fn pearson(a: &[f64], b: &[f64]) -> f64 {
    let n = a.len() as f64;
    let (ma, mb) = (a.iter().sum::<f64>() / n, b.iter().sum::<f64>() / n);
    let cov: f64 = a.iter().zip(b).map(|(x, y)| (x - ma) * (y - mb)).sum();
    let va: f64 = a.iter().map(|x| (x - ma).powi(2)).sum();
    let vb: f64 = b.iter().map(|y| (y - mb).powi(2)).sum();
    cov / (va * vb).sqrt()
}

fn norm(v: &[f64]) -> f64 {
    v.iter().map(|x| x * x).sum::<f64>().sqrt()
}

/// Per emotion: (r, magnitude ratio) of the expression the model adds against the ground
/// truth's expressive-minus-neutral weights over the model's shapes, and r against the same
/// offsets as this layout's own rig solves them from its expressive and neutral takes.
fn transfer(model: &Model, dir: &Path, rig: &Rig) -> Vec<(String, f64, f64, f64)> {
    let n = rig.shapes.len();
    let (names, _) = truth(dir, "neutral", "utt001");
    let mut neutral_rows = Vec::new();
    for u in UTTS {
        neutral_rows.extend(truth(dir, "neutral", u).1);
    }
    let neutral_mean = mean_offsets(&neutral_rows, names.len());
    let solved = |e: &str| {
        let mut rows = Vec::new();
        for u in UTTS {
            rows.extend(
                expressd::rig::solve::solve_take(rig, &take(dir, e, u), Default::default())
                    .unwrap()
                    .0,
            );
        }
        mean_offsets(&rows, n)
    };
    let solved_neutral = solved("neutral");
    let mut out = Vec::new();
    for e in ["angry", "happy", "sad"] {
        let mut added = Vec::new();
        let mut expressive = Vec::new();
        for u in UTTS {
            let t = take(dir, "neutral", u);
            let opts = SynthOptions {
                seed: 3,
                ..Default::default()
            };
            let on =
                synthesize_weights(model, rig, &t, &Intensity::constant(e, 1.0), &opts).unwrap();
            let off =
                synthesize_weights(model, rig, &t, &Intensity::constant(e, 0.0), &opts).unwrap();
            assert!(on.missing.is_empty(), "{:?}", on.missing);
            for (a, b) in on.weights.iter().zip(&off.weights) {
                added.push(a.iter().zip(b).map(|(x, y)| x - y).collect::<Vec<f64>>());
            }
            expressive.extend(truth(dir, e, u).1);
        }
        let added = mean_offsets(&added, n);
        let gt = mean_offsets(&expressive, names.len());
        let seen = solved(e);
        // Over the shapes the model carries, by name.
        let (mut a, mut b, mut c) = (Vec::new(), Vec::new(), Vec::new());
        for s in &model.shapes {
            let (Some(r), Some(g)) = (
                rig.shapes.iter().position(|x| x == s),
                names.iter().position(|x| x == s),
            ) else {
                continue;
            };
            a.push(added[r]);
            b.push(gt[g] - neutral_mean[g]);
            c.push(seen[r] - solved_neutral[r]);
        }
        let r = pearson(&a, &b);
        let ratio = norm(&a) / norm(&b);
        out.push((e.to_string(), r, ratio, pearson(&a, &c)));
    }
    out
}

#[test]
fn the_built_in_weight_space_model_transfers_to_faces_with_other_markers() {
    let model = expressd::live::builtin::weights_model(false).unwrap();
    assert!(model.is_weights());
    for layout in ["head32", "animface"] {
        let (dir, rig) = stage(layout, 9);
        assert!(
            rig.markers.len() < 50,
            "{layout}: {} markers",
            rig.markers.len()
        );
        for (e, r, ratio, own) in transfer(&model, dir.path(), &rig) {
            eprintln!(
                "{layout} ({} markers, rig from its ROM): {e}: the expression's per-shape mean offsets against the truth: r = {r:.3}, magnitude {:.0}%; against this rig's solve of the expressive takes: r = {own:.3}",
                rig.markers.len(),
                100.0 * ratio
            );
            assert!(
                own >= 0.8,
                "{layout} {e}: r = {own:.3} against its own solve"
            );
            assert!(r >= 0.9, "{layout} {e}: r = {r:.3}");
            assert!(
                (0.75..=1.25).contains(&ratio),
                "{layout} {e}: magnitude {ratio:.2}"
            );
        }
    }
}

#[test]
fn marker_and_weight_space_models_give_the_same_output_at_intensity_zero() {
    let (markers, rig) = expressd::live::builtin::assets(false).unwrap();
    let weights = expressd::live::builtin::weights_model(false).unwrap();
    let d = tempfile::tempdir().unwrap();
    expressd::performer::write_corpus(d.path(), 2, 4, false).unwrap();
    for u in ["utt001", "utt002"] {
        let t = take(d.path(), "neutral", u);
        let zero = Intensity::constant("happy", 0.0);
        let m =
            expressd::synthesis::synthesize(&markers, &t, &zero, &SynthOptions::default()).unwrap();
        let (from_markers, _) =
            expressd::rig::solve::solve_take(&rig, &m.take, Default::default()).unwrap();
        let w = synthesize_weights(&weights, &rig, &t, &zero, &SynthOptions::default()).unwrap();
        assert_eq!(from_markers.len(), w.weights.len());
        assert_eq!(from_markers, w.weights, "{u}");
        // And with expression on, both add some.
        let one = Intensity::constant("happy", 1.0);
        let w1 = synthesize_weights(&weights, &rig, &t, &one, &SynthOptions::default()).unwrap();
        let moved = w1
            .weights
            .iter()
            .zip(&w.weights)
            .flat_map(|(a, b)| a.iter().zip(b))
            .filter(|(a, b)| (*a - *b).abs() > 0.01)
            .count();
        assert!(moved > 0);
    }
}

mod common;

fn expressd(dir: &Path, args: &[&str]) -> String {
    let (code, out, err) = common::run_in(dir, args);
    assert_eq!(code, Some(0), "{args:?}: {out}{err}");
    format!("{out}{err}")
}

/// `expressd` with the words of `line` as its arguments, which must succeed.
fn cli(dir: &Path, line: &str) -> String {
    expressd(dir, &line.split_whitespace().collect::<Vec<_>>())
}

#[test]
fn the_real_facial_capture_gets_expression_in_weight_space_through_serve() {
    let Some(capture) = common::shared("facial/AnimFace_JawMoCap.c3d") else {
        return;
    };
    let d = tempfile::tempdir().unwrap();
    let dir = d.path();
    // A rig for the capture's markers: the performer wearing them performs a ROM.
    cli(dir, "corpus -o c --layout animface --utterances 0 --rom");
    let fit = cli(
        dir,
        "rig fit --rom c/rom/rom.c3d --cues c/rom/cues.csv -o rig.json",
    );
    assert!(fit.contains("cues in c/rom/rom.c3d"), "{fit}");
    let rig = Rig::load(&dir.join("rig.json")).unwrap();
    let labels = expressd::formats::read_c3d_file(&capture)
        .unwrap()
        .take
        .labels;
    assert!(
        rig.marker_map(&labels).is_ok(),
        "every rig marker is in the capture"
    );

    let osc = std::net::UdpSocket::bind("127.0.0.1:0").unwrap();
    let text = format!(
        "[input]\nbind = \"127.0.0.1:0\"\n[rig]\npath = {:?}\n[control]\nlisten = \"\"\n[output]\ntargets = [\"127.0.0.1:{}\"]\nrate_hz = 120\n[expression]\nemotion = \"happy\"\nintensity = 1.0\n[log]\nstatus_interval_s = 0.5\n[monitor]\nlisten = \"\"\n",
        dir.join("rig.json").to_str().unwrap(),
        osc.local_addr().unwrap().port()
    );
    std::fs::write(dir.join("expressd.toml"), &text).unwrap();
    let check = expressd(dir, &["serve", "--config", "expressd.toml", "--check"]);
    assert!(
        check.contains("model built-in, rig ") && check.contains("expression in weight space"),
        "{check}"
    );
    let mut served = common::Served::start_text(&text, &[]);
    let start = served
        .log
        .iter()
        .find(|l| l.starts_with("expressd: listening"))
        .cloned()
        .unwrap_or_default();
    assert!(
        start.contains("expression in weight space: happy 1.00"),
        "{start}"
    );
    let _replay = served.replay_loop(&capture);
    let shapes = rig.shapes.len();
    // Wait for the stream, then 3 s of output.
    served
        .wait_line(
            |l| l.starts_with("expressd: in ") && !l.starts_with("expressd: in 0/s"),
            std::time::Duration::from_secs(20),
        )
        .unwrap_or_else(|| panic!("no status line: {}", served.log.join("\n")));
    // What queued before now is not counted.
    osc.set_nonblocking(true).unwrap();
    let mut buf = vec![0u8; 65_536];
    while osc.recv(&mut buf).is_ok() {}
    osc.set_nonblocking(false).unwrap();
    let t0 = std::time::Instant::now();
    let frames = common::collect_vmc(&osc, t0 + std::time::Duration::from_secs(3), shapes);
    let secs = t0.elapsed().as_secs_f64();
    let log = served.stop();
    eprintln!("{} frames in {secs:.2} s", frames.len());
    assert!(
        frames.len() as f64 >= 0.9 * 120.0 * 3.0,
        "{} frames in 3 s at 120 Hz",
        frames.len()
    );
    assert!(frames.iter().flatten().all(|w| (0.0..=1.0).contains(w)));
    // The expression is on: the smile moves, though the capture's actor does not smile.
    let smile = rig
        .shapes
        .iter()
        .position(|s| s == "mouthSmileLeft")
        .unwrap();
    let top = frames.iter().map(|f| f[smile]).fold(0.0, f32::max);
    assert!(top > 0.1, "mouthSmileLeft reached only {top}");
    assert!(
        !log.contains("of them the rig's"),
        "a rig marker unmatched: {log}"
    );
}

#[test]
fn a_model_the_rig_cannot_carry_is_named() {
    let d = tempfile::tempdir().unwrap();
    let dir = d.path();
    // A rig of four shapes, from a short ROM; a weight-space model of 42.
    std::fs::write(
        dir.join("few.txt"),
        "jawOpen\nmouthSmileLeft\nmouthSmileRight\nbrowInnerUp\n",
    )
    .unwrap();
    expressd(dir, &["rig", "rom", "--shapes", "few.txt", "-o", "few.csv"]);
    cli(dir, "corpus -o c --utterances 3 --rom --rom-cues few.csv");
    cli(
        dir,
        "rig fit --rom c/rom/rom.c3d --cues few.csv -o few.json",
    );
    expressd(dir, &["analyze", "c", "--space", "weights", "-o", "w.json"]);
    expressd(dir, &["analyze", "c", "-o", "m.json"]);
    // Both kinds of model are read by inspect and plot.
    let i = expressd(dir, &["inspect", "w.json"]);
    assert!(i.contains("shapes (weight space)"), "{i}");
    let j: serde_json::Value =
        serde_json::from_str(&expressd(dir, &["inspect", "--json", "w.json"])).unwrap();
    assert_eq!(j["space"], "weights");
    assert_eq!(j["shapes"].as_array().map(|a| a.len()), Some(42));
    let j: serde_json::Value =
        serde_json::from_str(&expressd(dir, &["inspect", "--json", "m.json"])).unwrap();
    assert_eq!(j["space"], "markers");
    expressd(dir, &["plot", "w.json", "-o", "w.svg"]);
    assert!(std::fs::read_to_string(dir.join("w.svg"))
        .unwrap()
        .contains("<svg"));
    let out = cli(dir, "synth --model w.json --neutral c/neutral/utt001.c3d --expression happy --rig few.json --weights out.csv");
    let named: Vec<&str> = out
        .lines()
        .filter(|l| l.contains("of the model's shapes"))
        .collect();
    assert_eq!(named.len(), 1, "{out}");
    assert!(
        named[0].contains("lacks 38 of the model's shapes") && named[0].contains("mouthFrownLeft"),
        "{out}"
    );
    let (shapes, w) =
        read_weights_csv(&std::fs::read_to_string(dir.join("out.csv")).unwrap()).unwrap();
    assert_eq!(
        shapes,
        [
            "jawOpen",
            "mouthSmileLeft",
            "mouthSmileRight",
            "browInnerUp"
        ]
    );
    let smile = w.iter().map(|r| r[1]).fold(0.0, f64::max);
    assert!(
        smile > 0.1,
        "the shapes the rig has carry the expression: smile {smile}"
    );

    // Live: named once at start, the rest used.
    let osc = std::net::UdpSocket::bind("127.0.0.1:0").unwrap();
    let cfg = |model: &str, rig: &str| {
        format!(
            "[input]\nbind = \"127.0.0.1:0\"\n[model]\npath = {:?}\n[rig]\npath = {:?}\n[control]\nlisten = \"\"\n[output]\ntargets = [\"127.0.0.1:{}\"]\n[monitor]\nlisten = \"\"\n",
            dir.join(model).to_str().unwrap(),
            dir.join(rig).to_str().unwrap(),
            osc.local_addr().unwrap().port()
        )
    };
    let served = common::Served::start_text(&cfg("w.json", "few.json"), &[]);
    let log = served.stop();
    assert_eq!(
        log.matches("of the weight-space model's shapes").count(),
        1,
        "{log}"
    );
    assert!(
        log.contains(
            "expression in weight space (38 of the model's shapes not in the rig, left out)"
        ),
        "{log}"
    );

    // A marker-space model on a rig without its markers: refused, by name, with exit 2.
    cli(dir, "corpus -o a --layout animface --utterances 0 --rom");
    cli(
        dir,
        "rig fit --rom a/rom/rom.c3d --cues a/rom/cues.csv -o animface.json",
    );
    std::fs::write(dir.join("bad.toml"), cfg("m.json", "animface.json")).unwrap();
    let o = std::process::Command::new(env!("CARGO_BIN_EXE_expressd"))
        .current_dir(dir)
        .args(["serve", "--config", "bad.toml", "--check"])
        .output()
        .unwrap();
    let err = String::from_utf8_lossy(&o.stderr);
    assert_eq!(o.status.code(), Some(2), "{err}");
    assert!(
        err.contains("m.json")
            && err.contains("a marker-space model, but the rig lacks")
            && err.contains("--space weights"),
        "{err}"
    );
}

//! Per-shape response and names per target (SPEC section 14), through the real binary: one
//! actor sends its raw weights to one target and, to another, VRM 1.0 names with a gain of 2
//! on the smile, a curve on jawOpen and a One Euro filter on the eyes. Frame by frame, the
//! second target receives exactly what this file computes from the first (its own One Euro
//! filter, cubic Hermite and VRM table), and malformed tables are refused at `--check`,
//! naming the line.

mod common;

use common::{Served, StageAssets};
use std::net::UdpSocket;
use std::time::{Duration, Instant};

/// Every VMC frame (its time and values by name) arriving on `sock` until `until`.
fn frames(sock: UdpSocket, until: Instant) -> Vec<(f32, Vec<(String, f32)>)> {
    sock.set_read_timeout(Some(Duration::from_millis(20)))
        .unwrap();
    let mut out = Vec::new();
    let (mut t, mut cur) = (0f32, Vec::new());
    let mut buf = vec![0u8; 65_536];
    while Instant::now() < until {
        let Ok(n) = sock.recv(&mut buf) else { continue };
        for m in common::osc_messages(&buf[..n]) {
            use rosc::OscType::{Float, String as S};
            match (m.addr.as_str(), m.args.as_slice()) {
                ("/VMC/Ext/T", [Float(v)]) => t = *v,
                ("/VMC/Ext/Blend/Val", [S(n), Float(v)]) => cur.push((n.clone(), *v)),
                ("/VMC/Ext/Blend/Apply", []) => out.push((t, std::mem::take(&mut cur))),
                _ => {}
            }
        }
    }
    out
}

/// The One Euro filter as Casiez, Roussel and Vogel give it (CHI 2012).
struct Euro {
    min: f64,
    beta: f64,
    dcut: f64,
    x: Option<(f64, f64)>,
}

impl Euro {
    fn step(&mut self, v: f64, dt: f64) -> f64 {
        let alpha = |fc: f64| 1.0 / (1.0 + 1.0 / (2.0 * std::f64::consts::PI * fc) / dt);
        let (x, dx) = match self.x {
            None => (v, 0.0),
            Some((xp, dxp)) => {
                let dx = dxp + alpha(self.dcut) * ((v - xp) / dt - dxp);
                let fc = self.min + self.beta * dx.abs();
                (xp + alpha(fc) * (v - xp), dx)
            }
        };
        self.x = Some((x, dx));
        x
    }
}

/// The curve of the configuration below, (0,0) (0.5,0.25) (1,1), as a cubic Hermite with
/// Fritsch and Carlson's tangents worked out by hand: secants 0.5 and 1.5, tangents 0.5, 1.0
/// (their mean), 1.5 (both within the limit, so none is cut).
fn jaw_curve(x: f64) -> f64 {
    let (xs, ys, ms) = ([0.0, 0.5, 1.0], [0.0, 0.25, 1.0], [0.5, 1.0, 1.5]);
    let x = x.clamp(0.0, 1.0);
    let k = if x < 0.5 { 0 } else { 1 };
    let h = xs[k + 1] - xs[k];
    let t = (x - xs[k]) / h;
    let (h00, h10, h01, h11) = (
        2.0 * t * t * t - 3.0 * t * t + 1.0,
        t * t * t - 2.0 * t * t + t,
        -2.0 * t * t * t + 3.0 * t * t,
        t * t * t - t * t,
    );
    h00 * ys[k] + h10 * h * ms[k] + h01 * ys[k + 1] + h11 * h * ms[k + 1]
}

fn base(a: &StageAssets) -> String {
    format!(
        "[input]\nbind = \"127.0.0.1:0\"\n[model]\npath = {:?}\n[rig]\npath = {:?}\n[control]\nlisten = \"\"\n[log]\nstatus_interval_s = 0.0\n",
        a.model.to_str().unwrap(),
        a.rig.to_str().unwrap(),
    )
}

#[test]
fn a_target_gets_names_gain_curve_and_smoothing_exactly_as_computed_offline() {
    let a = StageAssets::get();
    let dir = tempfile::tempdir().unwrap();
    let curve = dir.path().join("jaw.csv");
    std::fs::write(&curve, "x,y\n0,0\n0.5,0.25\n1,1\n").unwrap();
    let raw = UdpSocket::bind("127.0.0.1:0").unwrap();
    let shaped = UdpSocket::bind("127.0.0.1:0").unwrap();
    let text = format!(
        "{}[[actor]]\nname = \"ana\"\nexpression = \"happy\"\nintensity = 0.7\n\
         [[actor.output]]\ntargets = [\"{}\"]\nmax_datagram = 9000\n\
         [[actor.output]]\ntargets = [\"{}\"]\nmax_datagram = 9000\nnames = \"vrm1\"\n\
         [[actor.output.response]]\nshapes = \"mouthSmile*\"\ngain = 2.0\n\
         [[actor.output.response]]\nshapes = \"jawOpen\"\ncurve = {:?}\n\
         [[actor.output.filter]]\nshapes = \"eye*\"\nmin_cutoff_hz = 1.0\nbeta = 0.5\n",
        base(a),
        raw.local_addr().unwrap(),
        shaped.local_addr().unwrap(),
        curve.to_str().unwrap(),
    );
    // The readers start first: the filter's state runs from the daemon's first frame.
    let until = Instant::now() + Duration::from_secs(12);
    let (r1, r2) = (
        std::thread::spawn(move || frames(raw, until)),
        std::thread::spawn(move || frames(shaped, until)),
    );
    let mut d = Served::start_text(&text, &[]);
    let replay = d.replay_loop(&a.take);
    std::thread::sleep(until.saturating_duration_since(Instant::now()) - Duration::from_secs(1));
    drop(replay);
    let (raw, shaped) = (r1.join().unwrap(), r2.join().unwrap());
    d.drain();
    d.stop();
    assert!(raw.len() > 200, "{} raw frames", raw.len());
    // Every frame from the first (an odd tick at 60 Hz out of 120: tick 1, or a later one when
    // the synthesis thread started late on a loaded machine), none missing.
    let first = (raw[0].0 as f64 * 120.0).round();
    assert!(
        first % 2.0 == 1.0 && raw[0].0 < 0.1 && (raw[0].0 as f64 - first / 120.0).abs() < 1e-6,
        "first frame at {}",
        raw[0].0
    );
    for w in raw.windows(2) {
        assert!(
            ((w[1].0 - w[0].0) - 1.0 / 60.0).abs() < 1e-4,
            "{} then {}",
            w[0].0,
            w[1].0
        );
    }
    // Both targets got the same frames (the readers stop together, a frame apart at most).
    assert!(
        raw.len().abs_diff(shaped.len()) <= 1,
        "{} and {}",
        raw.len(),
        shaped.len()
    );
    let names: Vec<&str> = shaped[0].1.iter().map(|(n, _)| n.as_str()).collect();
    assert_eq!(
        names,
        [
            "happy",
            "angry",
            "sad",
            "relaxed",
            "aa",
            "ih",
            "ou",
            "ee",
            "oh",
            "blink",
            "blinkLeft",
            "blinkRight"
        ]
    );
    let mut eyes: std::collections::BTreeMap<String, Euro> = Default::default();
    let mut worst = 0f64;
    let mut smiled = 0;
    let mut moved = [0f64; 3];
    let n = raw.len().min(shaped.len());
    assert!(n > 200);
    for ((t, w), (ts, s)) in raw[..n].iter().zip(&shaped[..n]) {
        assert_eq!(t, ts);
        let mut v: std::collections::BTreeMap<&str, f64> =
            w.iter().map(|(n, x)| (n.as_str(), *x as f64)).collect();
        for (name, x) in v.iter_mut() {
            let before = *x;
            if name.starts_with("eye") {
                let f = eyes.entry(name.to_string()).or_insert(Euro {
                    min: 1.0,
                    beta: 0.5,
                    dcut: 1.0,
                    x: None,
                });
                *x = f.step(*x, 1.0 / 60.0);
            }
            if name.starts_with("mouthSmile") {
                *x = (2.0 * *x).clamp(0.0, 1.0);
            }
            if *name == "jawOpen" {
                *x = jaw_curve(*x).clamp(0.0, 1.0);
            }
            // How much each rule moved its shapes (a rule that changes nothing proves nothing).
            let k = ["eye", "mouthSmile", "jawOpen"]
                .iter()
                .position(|p| name.starts_with(p));
            if let Some(k) = k {
                moved[k] = moved[k].max((*x - before).abs());
            }
        }
        let mean = |a: &str, b: &str| (v[a] + v[b]) / 2.0;
        let want = [
            mean("mouthSmileLeft", "mouthSmileRight"),
            mean("browDownLeft", "browDownRight"),
            mean("mouthFrownLeft", "mouthFrownRight"),
            mean("eyeSquintLeft", "eyeSquintRight"),
            v["jawOpen"],
            mean("mouthStretchLeft", "mouthStretchRight"),
            v["mouthPucker"],
            mean("mouthLowerDownLeft", "mouthLowerDownRight"),
            v["mouthFunnel"],
            mean("eyeBlinkLeft", "eyeBlinkRight"),
            v["eyeBlinkLeft"],
            v["eyeBlinkRight"],
        ];
        for ((name, got), want) in s.iter().zip(want) {
            let e = (*got as f64 - want).abs();
            worst = worst.max(e);
            assert!(e < 2e-6, "{name} at t = {t}: {got} sent, {want} computed");
        }
        if want[0] > 0.05 {
            smiled += 1;
        }
    }
    assert!(
        smiled > n / 4,
        "the smile shows in only {smiled} of {n} frames"
    );
    eprintln!("{n} frames, worst difference {worst:.2e}; the rules moved eyes, smile, jaw by up to {moved:.3?}");
    assert!(
        moved.iter().all(|&m| m > 0.01),
        "a rule that does nothing: {moved:?}"
    );
}

#[test]
fn malformed_tables_are_refused_at_check_naming_the_line() {
    let a = StageAssets::get();
    let dir = tempfile::tempdir().unwrap();
    let bent = dir.path().join("bent.csv");
    std::fs::write(&bent, "0,0\n0.5,0.6\n0.7,0.4\n1,1\n").unwrap();
    let cfg = dir.path().join("expressd.toml");
    let head = format!("{}[output]\ntargets = [\"127.0.0.1:9\"]\n", base(a));
    let lines = head.lines().count();
    for (extra, line, what) in [
        (
            "[[output.response]]\nshapes = \"mouthSmil3*\"\ngain = 2.0\n",
            lines + 2,
            "\"mouthSmil3*\" is no shape of the rig",
        ),
        (
            &format!(
                "[[output.response]]\nshapes = \"jawOpen\"\ncurve = {:?}\n",
                bent.to_str().unwrap()
            ),
            lines + 2,
            "line 3: the curve is not monotone",
        ),
        (
            "[[output.filter]]\nshapes = \"eye*\"\nmin_cutoff_hz = -1.0\n",
            lines + 3,
            "min_cutoff_hz = -1 must be above 0 Hz",
        ),
        (
            "[[output.filter]]\nshapes = \"eye*\"\nmin_cutoff_hz = 1.0\nbeta = -0.5\n",
            lines + 4,
            "beta = -0.5 must be 0 or more",
        ),
        (
            "[output.names]\njawOpne = \"aa\"\n",
            lines + 2,
            "\"jawOpne\" is no shape of the rig",
        ),
        (
            "[output.names]\npreset = \"vrm2\"\n",
            lines + 2,
            "\"vrm2\" is none of arkit, unreal, raw, vrm0, vrm1",
        ),
    ] {
        std::fs::write(&cfg, format!("{head}{extra}")).unwrap();
        let out = std::process::Command::new(common::bin())
            .args(["serve", "--check", "--config"])
            .arg(&cfg)
            .output()
            .unwrap();
        let err = String::from_utf8_lossy(&out.stderr);
        assert_eq!(out.status.code(), Some(2), "{extra}: {err}");
        assert!(
            err.contains(&format!("line {line}")) && err.contains(what),
            "{extra}: {err}"
        );
    }
    // And the good ones pass.
    std::fs::write(
        &cfg,
        format!(
            "{head}names = \"vrm0\"\n[[output.filter]]\nshapes = \"eye*\"\nmin_cutoff_hz = 1.0\n"
        ),
    )
    .unwrap();
    let out = std::process::Command::new(common::bin())
        .args(["serve", "--check", "--config"])
        .arg(&cfg)
        .output()
        .unwrap();
    assert!(
        out.status.success(),
        "{}",
        String::from_utf8_lossy(&out.stderr)
    );
}

#[test]
fn the_shared_output_response_changes_on_every_sighup() {
    // `[[output.response]]` pins jawOpen to 0.5; a reload pins it to 0.25; another takes the
    // table away and jawOpen moves with the speech again. Each reload is said (not as needing a
    // restart), and the frames after it carry the new response.
    let a = StageAssets::get();
    let osc = UdpSocket::bind("127.0.0.1:0").unwrap();
    let port = osc.local_addr().unwrap().port();
    let text = |pin: Option<f64>| {
        let mut t = common::stage_config(a, port, 0.0, &[]);
        if let Some(v) = pin {
            t +=
                &format!("\n[[output.response]]\nshapes = \"jawOpen\"\nmin = {v:?}\nmax = {v:?}\n");
        }
        t
    };
    let jaw = a.shape("jawOpen");
    let shapes = a.shapes.len();
    let mut d = Served::start_text(&text(Some(0.5)), &[]);
    let _replay = d.replay_loop(&a.take);
    let frames = |osc: &UdpSocket| {
        // Past the frames already on their way, then a second of them.
        let _ = common::collect_vmc(osc, Instant::now() + Duration::from_millis(150), shapes);
        let f = common::collect_vmc(osc, Instant::now() + Duration::from_secs(1), shapes);
        assert!(f.len() > 40, "{} frames", f.len());
        f.iter().map(|w| w[jaw]).collect::<Vec<f32>>()
    };
    let t0 = Instant::now();
    while common::collect_vmc(&osc, Instant::now() + Duration::from_millis(50), shapes).is_empty() {
        assert!(t0.elapsed() < Duration::from_secs(10), "no VMC output");
    }
    assert!(frames(&osc).iter().all(|&v| v == 0.5));
    for (k, pin) in [Some(0.25), None, Some(0.5)].into_iter().enumerate() {
        let l = d.reload(&text(pin));
        assert!(l.contains("outputs"), "SIGHUP {}: {l}", k + 1);
        let jaws = frames(&osc);
        match pin {
            Some(v) => assert!(
                jaws.iter().all(|&j| j == v as f32),
                "SIGHUP {}: jawOpen not {v}: {jaws:?}",
                k + 1
            ),
            None => {
                let (lo, hi) = jaws
                    .iter()
                    .fold((f32::MAX, f32::MIN), |(l, h), &j| (l.min(j), h.max(j)));
                assert!(hi - lo > 0.05, "jawOpen does not move: {lo}..{hi}");
            }
        }
    }
    let log = d.stop();
    assert!(!log.contains("needs a restart"), "{log}");
}

//! `expressd synth`.

use super::{naming, solve_file, write_weights, Report};
use std::path::PathBuf;

#[derive(clap::Args)]
pub struct Args {
    /// Model file (from `expressd analyze`).
    #[arg(long)]
    pub model: PathBuf,
    /// Neutral take (C3D).
    #[arg(long)]
    pub neutral: PathBuf,
    /// Emotion to add (also the emotion of a curve file's `intensity` column).
    #[arg(long)]
    pub expression: String,
    /// Intensity: a number 0..1, or a curve file (CSV, `time_s,intensity` or one column per emotion).
    #[arg(long, default_value = "1", allow_negative_numbers = true)]
    pub intensity: String,
    /// Seed of the samplers.
    #[arg(long, default_value_t = 1)]
    pub seed: u64,
    /// Output rate, Hz (default: the take's; lower rates are low-passed, then decimated).
    #[arg(long)]
    pub rate: Option<f64>,
    /// Output C3D.
    #[arg(short, long)]
    pub output: PathBuf,
    /// Rig for `--weights`.
    #[arg(long, requires = "weights")]
    pub rig: Option<PathBuf>,
    /// Also write the synthesized take's blend-shape weights (CSV).
    #[arg(long, requires = "rig")]
    pub weights: Option<PathBuf>,
    /// Naming of the weight columns: arkit, unreal or raw.
    #[arg(long, default_value = "arkit")]
    pub naming: String,
}

pub fn run(a: Args) -> expressd::Result<Report> {
    let Args {
        model,
        neutral,
        expression,
        intensity,
        seed,
        rate,
        output,
        rig,
        weights,
        naming: preset,
    } = a;
    let mut report = Report::default();
    use expressd::synthesis::{synthesize, Intensity, SynthOptions};
    let m = expressd::model::Model::load(&model)?;
    let take = expressd::formats::read_c3d_file(&neutral)?.take;
    if let Err(missing) = expressd::synthesis::offline::marker_map(&m, &take.labels) {
        return Err(expressd::Error::input(
            &neutral,
            "POINT:LABELS",
            format!(
                "lacks {} of the model's markers: {missing:?}",
                missing.len()
            ),
        ));
    }
    let curve = match intensity.trim().parse::<f64>() {
        Ok(v) if (0.0..=1.0).contains(&v) => Intensity::constant(&expression, v),
        Ok(v) => {
            return Err(expressd::Error::Usage(format!(
                "--intensity {v} is outside 0..1"
            )))
        }
        Err(_) => {
            let p = PathBuf::from(&intensity);
            let text = std::fs::read_to_string(&p).map_err(|e| expressd::Error::read(&p, e))?;
            Intensity::parse_csv(&text, &expression).map_err(|e| e.in_file(&p))?
        }
    };
    for (e, _) in &curve.curves {
        if !m.emotions.contains_key(e) {
            return Err(expressd::Error::Usage(format!(
                "{} has no emotion {e:?} (it has {:?})",
                model.display(),
                m.emotions.keys().collect::<Vec<_>>()
            )));
        }
    }
    let r = synthesize(
        &m,
        &take,
        &curve,
        &SynthOptions {
            seed,
            rate_hz: rate,
            ..Default::default()
        },
    )?;
    expressd::formats::write_c3d_file(&output, &r.take)?;
    for (e, s) in &r.stats {
        let stuck = if s.stuck == 0 {
            "every patch had candidates that joined within the tolerance".to_string()
        } else {
            format!(
                "{} of them ({:.1}%) had no candidate that joined within the tolerance and took the nearest one (a larger corpus gives more to choose from)",
                s.stuck,
                100.0 * s.stuck as f64 / s.patches.max(1) as f64
            )
        };
        report.out.push(format!(
            "{e}: expression grown over the take's {:.2} s in {} patches; {stuck}",
            (s.frames.max(1) - 1) as f64 / m.rate_hz,
            s.patches,
        ));
    }
    if r.unfitted > 0 {
        report.err.push(format!(
            "warning: {} frames had too few stable markers to place the expression; left neutral",
            r.unfitted
        ));
    }
    report.out.push(format!(
        "wrote {} ({} frames at {} Hz)",
        output.display(),
        r.take.frames(),
        r.take.rate_hz
    ));
    if let (Some(rig_path), Some(wpath)) = (rig, weights) {
        let (rig, w, held) = solve_file(&rig_path, &output, &r.take)?;
        let names = naming(&preset, None, &rig.shapes)?;
        write_weights(&wpath, &names, &w, r.take.rate_hz, r.take.first_frame)?;
        if held > 0 {
            report.err.push(format!("warning: {held} frames had too few stable markers; weights held from the frame before"));
        }
        report.out.push(format!(
            "wrote {} ({} shapes)",
            wpath.display(),
            names.len()
        ));
    }
    Ok(report)
}

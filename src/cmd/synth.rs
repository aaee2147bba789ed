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
    /// Output C3D (marker-space models).
    #[arg(short, long)]
    pub output: Option<PathBuf>,
    /// Rig for `--weights` (a weight-space model: the rig that solves the neutral take).
    #[arg(long, requires = "weights")]
    pub rig: Option<PathBuf>,
    /// Write the blend-shape weights (CSV): of the synthesized take, or with a weight-space
    /// model, the neutral take's solved weights plus the expression.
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
    use expressd::synthesis::{synthesize, SynthOptions};
    let m = expressd::model::Model::load(&model)?;
    let take = expressd::formats::read_c3d_file(&neutral)?.take;
    let output = match (&output, m.is_weights(), &weights) {
        (Some(_), true, _) => {
            return Err(expressd::Error::Usage(format!(
                "{} is a weight-space model: it adds expression to blend-shape weights, not markers; give --rig RIG --weights OUT.csv instead of -o",
                model.display()
            )))
        }
        (None, true, None) => {
            return Err(expressd::Error::Usage(format!(
                "{} is a weight-space model: give --rig RIG --weights OUT.csv",
                model.display()
            )))
        }
        (None, false, _) => {
            return Err(expressd::Error::Usage(
                "give -o OUT.c3d (the expressive take)".into(),
            ))
        }
        (o, _, _) => o.clone(),
    };
    if m.is_weights() {
        return synth_weights(
            &m,
            &model,
            &neutral,
            &take,
            &expression,
            &intensity,
            seed,
            rate,
            rig,
            weights,
            &preset,
        );
    }
    let output = output.unwrap_or_default();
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
    let curve = curve_for(&m, &model, &expression, &intensity)?;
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
    patch_lines(&m, &r.stats, &mut report);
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

/// The intensity argument (a number or a curve file), checked against the model's emotions.
fn curve_for(
    m: &expressd::model::Model,
    model: &std::path::Path,
    expression: &str,
    intensity: &str,
) -> expressd::Result<expressd::synthesis::Intensity> {
    use expressd::synthesis::Intensity;
    let curve = match intensity.trim().parse::<f64>() {
        Ok(v) if (0.0..=1.0).contains(&v) => Intensity::constant(expression, v),
        Ok(v) => {
            return Err(expressd::Error::Usage(format!(
                "--intensity {v} is outside 0..1"
            )))
        }
        Err(_) => {
            let p = PathBuf::from(intensity);
            let text = std::fs::read_to_string(&p).map_err(|e| expressd::Error::read(&p, e))?;
            Intensity::parse_csv(&text, expression).map_err(|e| e.in_file(&p))?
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
    Ok(curve)
}

fn patch_lines(
    m: &expressd::model::Model,
    stats: &[(String, expressd::synthesis::patch::PatchStats)],
    report: &mut Report,
) {
    for (e, s) in stats {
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
}

/// `synth` with a weight-space model: the neutral take solved with the rig, the expression
/// added to its weights.
#[allow(clippy::too_many_arguments)]
fn synth_weights(
    m: &expressd::model::Model,
    model: &std::path::Path,
    neutral: &std::path::Path,
    take: &expressd::formats::Take,
    expression: &str,
    intensity: &str,
    seed: u64,
    rate: Option<f64>,
    rig: Option<PathBuf>,
    weights: Option<PathBuf>,
    preset: &str,
) -> expressd::Result<Report> {
    let mut report = Report::default();
    let (Some(rig_path), Some(wpath)) = (rig, weights) else {
        return Err(expressd::Error::Usage(
            "a weight-space model needs --rig RIG --weights OUT.csv".into(),
        ));
    };
    let rig = expressd::rig::Rig::load(&rig_path)?;
    if let Err(missing) = rig.marker_map(&take.labels) {
        return Err(expressd::Error::input(
            neutral,
            "POINT:LABELS",
            format!("lacks {} of the rig's markers: {missing:?}", missing.len()),
        ));
    }
    let curve = curve_for(m, model, expression, intensity)?;
    let r = expressd::synthesis::offline::synthesize_weights(
        m,
        &rig,
        take,
        &curve,
        &expressd::synthesis::SynthOptions {
            seed,
            rate_hz: rate,
            ..Default::default()
        },
    )?;
    if !r.missing.is_empty() {
        report.err.push(format!(
            "warning: {} lacks {} of the model's shapes ({}): their expression is left out",
            rig_path.display(),
            r.missing.len(),
            r.missing.join(", ")
        ));
    }
    if r.held > 0 {
        report.err.push(format!(
            "warning: {} frames had too few stable markers; weights held from the frame before",
            r.held
        ));
    }
    patch_lines(m, &r.stats, &mut report);
    let names = naming(preset, None, &r.shapes)?;
    write_weights(&wpath, &names, &r.weights, r.rate_hz, take.first_frame)?;
    report.out.push(format!(
        "wrote {} ({} shapes, {} frames at {} Hz; expression in weight space)",
        wpath.display(),
        names.len(),
        r.weights.len(),
        r.rate_hz
    ));
    Ok(report)
}

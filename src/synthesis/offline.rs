//! `expressd synth`: a neutral speech take plus synthesized, moving expression.
//!
//! Synthesis runs at the model's rate (120 Hz, as the paper does); a lower output rate is
//! low-passed, then decimated. The expression is added in the stabilised face frame and carried
//! back into each frame's head pose: `out = in + R_head * displacement`, so intensity 0 returns
//! the input exactly.

use super::engine::Engine;
use super::intensity::Intensity;
use super::patch::{PatchParams, PatchStats};
use crate::error::{Error, Result};
use crate::filter::lowpass_track;
use crate::formats::Take;
use crate::model::Model;
use crate::stabilise::Stabiliser;

/// Settings of an offline synthesis.
#[derive(Debug, Clone)]
pub struct SynthOptions {
    /// Seed of the samplers.
    pub seed: u64,
    /// Output rate, Hz (`None` = the take's own rate).
    pub rate_hz: Option<f64>,
    /// Patch parameters.
    pub params: PatchParams,
    /// Keep each emotion's coordinates at the synthesis rate (for checks).
    pub keep_coords: bool,
}

impl Default for SynthOptions {
    fn default() -> Self {
        SynthOptions {
            seed: 1,
            rate_hz: None,
            params: PatchParams::default(),
            keep_coords: false,
        }
    }
}

/// What a synthesis produced.
#[derive(Debug, Clone)]
pub struct SynthResult {
    /// The expressive take (all of the input's markers, at the output rate).
    pub take: Take,
    /// Head pose per output frame (face frame -> world), `None` where the head was not found.
    pub poses: Vec<Option<crate::geometry::Rigid>>,
    /// Per-emotion sampler counters.
    pub stats: Vec<(String, PatchStats)>,
    /// Frames left neutral because their head could not be fitted.
    pub unfitted: usize,
    /// Per emotion, coordinates at the synthesis rate (with `keep_coords`).
    pub coords: Vec<(String, Vec<Vec<f64>>)>,
}

/// Indices in `take` of the model's markers; an error naming the missing ones.
pub fn marker_map(
    model: &Model,
    labels: &[String],
) -> std::result::Result<Vec<usize>, Vec<String>> {
    crate::formats::take::index_labels(&model.markers, labels)
}

/// The stabiliser for takes with these labels: the model's stable markers, referenced to its
/// neutral pose.
pub fn stabiliser_for(model: &Model, labels: &[String]) -> Result<Stabiliser> {
    let mut idx = Vec::new();
    let mut reference = Vec::new();
    for l in &model.stable_markers {
        if let (Some(k), Some(t)) = (
            model.markers.iter().position(|m| m == l),
            labels.iter().position(|m| m == l),
        ) {
            idx.push(t);
            reference.push([
                model.neutral_pose[3 * k] as f32,
                model.neutral_pose[3 * k + 1] as f32,
                model.neutral_pose[3 * k + 2] as f32,
            ]);
        }
    }
    if idx.len() < 3 {
        return Err(Error::Usage(format!(
            "the model's stable markers {:?} leave fewer than three to fit heads with",
            model.stable_markers
        )));
    }
    Ok(Stabiliser::new(idx, reference))
}

/// Adds synthesized expression to a neutral take.
pub fn synthesize(
    model: &Model,
    neutral: &Take,
    intensity: &Intensity,
    opts: &SynthOptions,
) -> Result<SynthResult> {
    if model.is_weights() {
        return Err(Error::Usage(
            "a weight-space model adds expression to blend-shape weights, not to markers: give a rig and a weights file (synth --rig RIG --weights OUT.csv)".into(),
        ));
    }
    let idx = marker_map(model, &neutral.labels).map_err(|missing| {
        Error::Usage(format!("the take lacks the model's markers {missing:?}"))
    })?;
    let emotions: Vec<String> = intensity.curves.iter().map(|(e, _)| e.clone()).collect();
    let mut engine = Engine::new(model, &emotions, opts.params, opts.seed)?;
    let mut st = stabiliser_for(model, &neutral.labels)?;

    // The output grid and the neutral take on it.
    let in_rate = neutral.rate_hz;
    let out_rate = opts.rate_hz.unwrap_or(in_rate);
    if out_rate.is_nan() || out_rate <= 0.0 || out_rate > in_rate + 1e-9 {
        return Err(Error::Usage(format!(
            "output rate {out_rate} Hz must be positive and at most the take's {in_rate} Hz"
        )));
    }
    let step = in_rate / out_rate;
    if (step - step.round()).abs() > 1e-9 {
        return Err(Error::Usage(format!(
            "output rate {out_rate} Hz must divide the take's rate {in_rate} Hz"
        )));
    }
    let step = step.round() as usize;
    let base = if step == 1 {
        neutral.clone()
    } else {
        decimate(neutral, step, out_rate)
    };
    let frames = base.frames();
    let m3 = model.width();
    let (track, any, coords, syn_frames) = expression_track(
        model,
        &mut engine,
        intensity,
        neutral.duration_s(),
        out_rate,
        opts,
    );
    let syn_rate = model.rate_hz;

    let mut out = base.clone();
    let mut poses = Vec::with_capacity(frames);
    let mut unfitted = 0;
    let mut disp = vec![0f32; m3];
    for f in 0..frames {
        let ts = f as f64 / out_rate * syn_rate;
        let i0 = (ts.floor() as usize).min(syn_frames - 1);
        let i1 = (i0 + 1).min(syn_frames - 1);
        let a = (ts - i0 as f64) as f32;
        if !(any[i0] || any[i1]) {
            poses.push(st.fit(base.frame(f)).map(|t| t.inverse()));
            continue;
        }
        for i in 0..m3 {
            let (x, y) = (track[i0 * m3 + i], track[i1 * m3 + i]);
            disp[i] = if a == 0.0 { x } else { x + a * (y - x) };
        }
        let Some(to_face) = st.fit(base.frame(f)) else {
            unfitted += 1;
            poses.push(None);
            continue;
        };
        let pose = to_face.inverse();
        let frame = out.frame_mut(f);
        for (k, &m) in idx.iter().enumerate() {
            if !frame[3 * m].is_finite() {
                continue;
            }
            let d = nalgebra::Vector3::new(
                disp[3 * k] as f64,
                disp[3 * k + 1] as f64,
                disp[3 * k + 2] as f64,
            );
            let w = pose.r * d;
            frame[3 * m] += w.x as f32;
            frame[3 * m + 1] += w.y as f32;
            frame[3 * m + 2] += w.z as f32;
        }
        poses.push(Some(pose));
    }
    Ok(SynthResult {
        take: out,
        poses,
        stats: engine.stats(),
        unfitted,
        coords,
    })
}

/// Expression over `duration` s at the model's rate, low-passed for a lower `out_rate`: the
/// track (`width` values per frame), whether any intensity is on per frame, the coordinates
/// (with `keep_coords`), and the frame count.
#[allow(clippy::type_complexity)]
fn expression_track(
    model: &Model,
    engine: &mut Engine,
    intensity: &Intensity,
    duration: f64,
    out_rate: f64,
    opts: &SynthOptions,
) -> (Vec<f32>, Vec<bool>, Vec<(String, Vec<Vec<f64>>)>, usize) {
    let m3 = model.width();
    let syn_rate = model.rate_hz;
    let syn_frames = (duration * syn_rate).ceil() as usize + 1;
    let emotions: Vec<String> = intensity.curves.iter().map(|(e, _)| e.clone()).collect();
    let mut track = vec![0f32; syn_frames * m3];
    let mut weights = vec![0f32; emotions.len()];
    let mut any = vec![false; syn_frames];
    let mut coords: Vec<(String, Vec<Vec<f64>>)> =
        emotions.iter().map(|e| (e.clone(), Vec::new())).collect();
    for f in 0..syn_frames {
        let t = f as f64 / syn_rate;
        for (k, (_, c)) in intensity.curves.iter().enumerate() {
            weights[k] = c.at(t) as f32;
        }
        any[f] = weights.iter().any(|&w| w != 0.0);
        let d = engine.step(&weights);
        track[f * m3..(f + 1) * m3].copy_from_slice(d);
        if opts.keep_coords {
            let dims = engine.dims();
            for (k, (_, list)) in coords.iter_mut().enumerate() {
                list.push(engine.last_coords()[k * dims..(k + 1) * dims].to_vec());
            }
        }
    }
    // Below the synthesis rate, low-pass the expression before sampling it (the paper: 120 Hz
    // synthesis, then down to video rate).
    if out_rate < syn_rate - 1e-9 {
        let mut col = vec![0f64; syn_frames];
        for i in 0..m3 {
            for f in 0..syn_frames {
                col[f] = track[f * m3 + i] as f64;
            }
            lowpass_track(&mut col, 0.4 * out_rate, syn_rate);
            for f in 0..syn_frames {
                track[f * m3 + i] = col[f] as f32;
            }
        }
    }
    (track, any, coords, syn_frames)
}

/// What a weight-space synthesis produced.
#[derive(Debug, Clone)]
pub struct WeightsResult {
    /// The rig's shapes, the columns of `weights`.
    pub shapes: Vec<String>,
    /// Per output frame, the neutral take's solved weights plus the expression, in [0, 1].
    pub weights: Vec<Vec<f64>>,
    /// Output rate, Hz.
    pub rate_hz: f64,
    /// Per-emotion sampler counters.
    pub stats: Vec<(String, PatchStats)>,
    /// Model shapes the rig lacks (their expression is left out).
    pub missing: Vec<String>,
    /// Frames whose weights were held because the head could not be fitted.
    pub held: usize,
}

/// Adds a weight-space model's expression to the weights `rig` solves from a neutral take
/// (SPEC section 11): `clamp(w + sum_e I_e (mean + B^T c_e), 0, 1)` per shape the rig has.
pub fn synthesize_weights(
    model: &Model,
    rig: &crate::rig::Rig,
    neutral: &Take,
    intensity: &Intensity,
    opts: &SynthOptions,
) -> Result<WeightsResult> {
    if !model.is_weights() {
        return Err(Error::Usage(
            "synthesize_weights needs a weight-space model".into(),
        ));
    }
    let (solved, held) = crate::rig::solve::solve_take(rig, neutral, Default::default())
        .map_err(|missing| Error::Usage(format!("the take lacks the rig's markers {missing:?}")))?;
    let emotions: Vec<String> = intensity.curves.iter().map(|(e, _)| e.clone()).collect();
    let mut engine = Engine::new(model, &emotions, opts.params, opts.seed)?;
    let in_rate = neutral.rate_hz;
    let out_rate = opts.rate_hz.unwrap_or(in_rate);
    let step = in_rate / out_rate;
    if !(out_rate > 0.0 && out_rate <= in_rate + 1e-9) || (step - step.round()).abs() > 1e-9 {
        return Err(Error::Usage(format!(
            "output rate {out_rate} Hz must be positive and divide the take's rate {in_rate} Hz"
        )));
    }
    let step = step.round() as usize;
    let n = rig.shapes.len();
    // The neutral weights on the output grid (low-passed first below the take's rate).
    let mut base = solved;
    if step > 1 {
        let mut col = vec![0f64; base.len()];
        for k in 0..n {
            for (f, c) in col.iter_mut().enumerate() {
                *c = base[f][k];
            }
            lowpass_track(&mut col, 0.4 * out_rate, in_rate);
            for (f, c) in col.iter().enumerate() {
                base[f][k] = *c;
            }
        }
        base = base.into_iter().step_by(step).collect();
    }
    let map: Vec<Option<usize>> = model
        .shapes
        .iter()
        .map(|s| rig.shapes.iter().position(|r| r == s))
        .collect();
    let missing: Vec<String> = model
        .shapes
        .iter()
        .zip(&map)
        .filter(|(_, m)| m.is_none())
        .map(|(s, _)| s.clone())
        .collect();
    let (track, _, _, syn_frames) = expression_track(
        model,
        &mut engine,
        intensity,
        neutral.duration_s(),
        out_rate,
        opts,
    );
    let w = model.width();
    let syn_rate = model.rate_hz;
    let mut weights = base;
    for (f, row) in weights.iter_mut().enumerate() {
        let ts = f as f64 / out_rate * syn_rate;
        let i0 = (ts.floor() as usize).min(syn_frames - 1);
        let i1 = (i0 + 1).min(syn_frames - 1);
        let a = (ts - i0 as f64) as f32;
        for (k, m) in map.iter().enumerate() {
            let Some(r) = *m else { continue };
            let (x, y) = (track[i0 * w + k], track[i1 * w + k]);
            let d = if a == 0.0 { x } else { x + a * (y - x) };
            row[r] = (row[r] + d as f64).clamp(0.0, 1.0);
        }
    }
    Ok(WeightsResult {
        shapes: rig.shapes.clone(),
        weights,
        rate_hz: out_rate,
        stats: engine.stats(),
        missing,
        held,
    })
}

/// Low-passes each marker (zero phase) and keeps every `step`-th frame.
fn decimate(take: &Take, step: usize, out_rate: f64) -> Take {
    let mut smooth = take.clone();
    crate::stabilise::smooth_take(&mut smooth, 0.4 * out_rate);
    let frames = take.frames().div_ceil(step);
    let mut out = Take::new(take.labels.clone(), out_rate, frames);
    out.first_frame = take.first_frame;
    for f in 0..frames {
        out.frame_mut(f).copy_from_slice(smooth.frame(f * step));
    }
    out
}

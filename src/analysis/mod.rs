//! The analysis stage (the paper's section 4): from a corpus of the same utterances spoken
//! neutral and with emotions to a phoneme-independent expression eigen-space (PIEES).
//!
//! 1. Load `CORPUS/<emotion>/<utt>.c3d` with its TextGrid or HTK labels; match utterances by
//!    name and check that marker sets and rates agree.
//! 2. Stabilise every frame's head by a rigid fit of the stable markers onto a reference (the
//!    corpus rig's neutral when there is one), drop single-frame spikes, fill gaps of up to
//!    `max_gap_s` (longer gaps stay missing), and low-pass the 0.2 mm capture noise.
//! 3. Match each expressive take's phones to its neutral take's by label (sequence alignment
//!    that skips silences and tolerates small differences) and warp it, phone by phone, onto the
//!    neutral take's frames.
//! 4. PIEMS = warped expressive - neutral (eyelid markers ignored) over the spoken span of each
//!    take (first phone to last phone: leading and trailing silences carry no phonemes to align);
//!    EM-PCA over all of them gives the basis; each take's PIEMS projected onto it is that
//!    take's trajectory.

pub mod align;
pub mod empca;

use crate::error::{Error, Result};
use crate::formats::{self, alignment, Take};
use crate::model::{EmotionTakes, Model, TakeCoords, FORMAT};
use crate::rig::Rig;
use crate::stabilise::{fill_gaps, remove_spikes, smooth_take, stabilise_take, Stabiliser};
use align::{match_phones, speech_phones, Phone, TimeMap};
use nalgebra::DMatrix;
use std::collections::BTreeMap;
use std::path::{Path, PathBuf};
use std::time::Instant;

/// Fewest matched phones, as a fraction of the longer sequence, for two takes to correspond.
pub const MIN_PHONE_MATCH: f64 = 0.8;

/// Settings of `expressd analyze`.
#[derive(Debug, Clone)]
pub struct Options {
    /// Eigen-space dimensions (the paper used 3).
    pub dims: usize,
    /// TextGrid tier holding phones.
    pub tier: String,
    /// Markers to leave out; `None` = the eyelid markers (labels containing "LID").
    pub ignore: Option<Vec<String>>,
    /// Stable markers; `None` = the corpus rig's, else labels that name rigid places.
    pub stable: Option<Vec<String>>,
    /// Longest gap filled by interpolation, seconds.
    pub max_gap_s: f64,
    /// Single-frame jumps larger than this are spikes, mm.
    pub spike_mm: f32,
    /// Zero-phase low-pass cut-off for marker noise, Hz (0 = none). Facial motion in speech
    /// lies below about 10 Hz; 0.2 mm of white capture noise is most of what lies above.
    pub smooth_hz: f64,
    /// EM-PCA settings (dims is taken from `dims`).
    pub pca: empca::Options,
    /// Show progress bars.
    pub progress: bool,
    /// Keep each pair's PIEMS in the result (for checks; costs memory).
    pub keep_piems: bool,
    /// Leave out a take that is damaged (a truncated file, an alignment past its frames)
    /// with a warning, instead of refusing the corpus.
    pub skip_bad: bool,
    /// Weight space (SPEC section 11): solve every take with this rig (the corpus's `rig.json`
    /// when `None` is given inside `Some`) and analyse the weights instead of the markers.
    pub weights: Option<Option<PathBuf>>,
}

impl Default for Options {
    fn default() -> Self {
        Options {
            dims: 3,
            tier: "phones".into(),
            ignore: None,
            stable: None,
            max_gap_s: 0.1,
            spike_mm: 4.0,
            smooth_hz: 15.0,
            pca: empca::Options::default(),
            progress: false,
            keep_piems: false,
            skip_bad: false,
            weights: None,
        }
    }
}

/// One loaded take.
#[derive(Debug, Clone)]
pub struct CorpusTake {
    /// The C3D file.
    pub path: PathBuf,
    /// The alignment file.
    pub align_path: PathBuf,
    /// Stabilised, cleaned markers (reference order).
    pub take: Take,
    /// Speech phones (silences dropped).
    pub phones: Vec<Phone>,
}

/// An expressive take warped onto its neutral take.
#[derive(Debug, Clone)]
pub struct Pair {
    /// Emotion.
    pub emotion: String,
    /// Utterance.
    pub utterance: String,
    /// Neutral time -> expressive time.
    pub map: TimeMap,
    /// Phones matched, and the lengths of the two sequences.
    pub matched: (usize, usize, usize),
    /// First neutral frame of the PIEMS (the first phone's; leading silence is left out).
    pub start: usize,
    /// PIEMS frames (neutral frames from `start`, up to the last phone's end).
    pub frames: usize,
    /// PIEMS, frames x model markers x 3, NaN = missing (only with `keep_piems`).
    pub piems: Vec<f32>,
}

/// What the analysis did, for the summary line and the closing report.
#[derive(Debug, Clone, Default)]
pub struct Summary {
    /// Takes per emotion (neutral included).
    pub takes: BTreeMap<String, usize>,
    /// PIEMS frames per emotion.
    pub frames: BTreeMap<String, usize>,
    /// EM-PCA iterations and whether it converged.
    pub iterations: usize,
    /// Whether EM-PCA reached its tolerance.
    pub converged: bool,
    /// Single-frame spikes removed.
    pub spikes: usize,
    /// Samples filled by interpolation.
    pub filled: usize,
    /// Seconds spent loading, warping, and in EM-PCA.
    pub seconds: (f64, f64, f64),
    /// Notes for the user (markers dropped, ...).
    pub warnings: Vec<String>,
}

/// The analysis result.
#[derive(Debug, Clone)]
pub struct Analysis {
    /// The model.
    pub model: Model,
    /// The warped pairs.
    pub pairs: Vec<Pair>,
    /// The summary.
    pub summary: Summary,
    /// Reference positions of the stable markers (face frame).
    pub stable_reference: Vec<[f32; 3]>,
}

fn bar(show: bool, len: u64, prefix: &'static str) -> indicatif::ProgressBar {
    let b = if show {
        indicatif::ProgressBar::new(len)
    } else {
        indicatif::ProgressBar::hidden()
    };
    b.set_style(
        indicatif::ProgressStyle::with_template("{prefix:>9} [{bar:30}] {pos}/{len} {msg}")
            .unwrap_or_else(|_| indicatif::ProgressStyle::default_bar())
            .progress_chars("=> "),
    );
    b.set_prefix(prefix);
    b
}

fn takes_in(folder: &Path) -> Result<Vec<PathBuf>> {
    let mut v: Vec<PathBuf> = std::fs::read_dir(folder)
        .map_err(|e| Error::read(folder, e))?
        .filter_map(|e| e.ok().map(|e| e.path()))
        .filter(|p| p.extension().is_some_and(|x| x.eq_ignore_ascii_case("c3d")))
        .collect();
    v.sort();
    Ok(v)
}

fn alignment_for(c3d: &Path) -> Option<PathBuf> {
    ["TextGrid", "textgrid", "TEXTGRID", "lab", "LAB"]
        .iter()
        .map(|e| c3d.with_extension(e))
        .find(|p| p.exists())
}

fn stem(p: &Path) -> String {
    p.file_stem()
        .map(|s| s.to_string_lossy().into_owned())
        .unwrap_or_default()
}

/// A damaged take: with `skip_bad`, noted as left out (the caller goes on without it);
/// otherwise the error that refuses the corpus.
fn leave_out(
    opts: &Options,
    summary: &mut Summary,
    path: &Path,
    why: &str,
    e: Error,
) -> Result<()> {
    if !opts.skip_bad {
        return Err(e);
    }
    summary
        .warnings
        .push(format!("left out {}: {why}", path.display()));
    Ok(())
}

/// Runs the analysis on a corpus folder.
pub fn analyze(dir: &Path, opts: &Options) -> Result<Analysis> {
    let t0 = Instant::now();
    let mut summary = Summary::default();
    if !dir.is_dir() {
        return Err(Error::input(
            dir,
            "",
            "is not a folder (a corpus holds neutral/ and one folder per emotion)",
        ));
    }
    let neutral_dir = dir.join("neutral");
    if !neutral_dir.is_dir() {
        return Err(Error::input(
            dir,
            "",
            "has no neutral/ folder: the corpus needs neutral takes to subtract",
        ));
    }
    let mut emotions: Vec<String> = std::fs::read_dir(dir)
        .map_err(|e| Error::read(dir, e))?
        .filter_map(|e| e.ok())
        .filter(|e| e.path().is_dir())
        .map(|e| e.file_name().to_string_lossy().into_owned())
        // rom/ holds a range of motion (SPEC section 12), not an emotion.
        .filter(|n| n != "neutral" && n != "rom" && !n.starts_with('.'))
        .collect();
    emotions.sort();
    if emotions.is_empty() {
        return Err(Error::input(
            dir,
            "",
            "has no emotion folders beside neutral/",
        ));
    }
    let neutral_paths = takes_in(&neutral_dir)?;
    if neutral_paths.is_empty() {
        return Err(Error::input(&neutral_dir, "", "holds no .c3d takes"));
    }
    let mut all: Vec<(String, PathBuf)> = neutral_paths
        .iter()
        .map(|p| ("neutral".to_string(), p.clone()))
        .collect();
    for e in &emotions {
        let takes = takes_in(&dir.join(e))?;
        if takes.is_empty() {
            summary.warnings.push(format!(
                "{} holds no .c3d takes: emotion {e:?} is left out of the model",
                dir.join(e).display()
            ));
        }
        for p in takes {
            all.push((e.clone(), p));
        }
    }

    // --- Load and check.
    let load_bar = bar(opts.progress, all.len() as u64, "loading");
    let mut raw: Vec<(String, PathBuf, PathBuf, Take, Vec<Phone>)> = Vec::with_capacity(all.len());
    let mut reference_labels: Option<(Vec<String>, PathBuf, f64)> = None;
    for (emotion, path) in &all {
        load_bar.set_message(format!("{emotion}/{}", stem(path)));
        let c3d = formats::read_c3d_file(path)?;
        // A damaged take would warp and subtract wrongly and corrupt the whole model: refuse
        // it (or, with skip_bad, leave it out and say so).
        let damaged = c3d
            .info
            .warnings
            .iter()
            .find(|w| w.starts_with("truncated"))
            .cloned();
        let mut take = c3d.take;
        if let Some(w) = damaged {
            let e = Error::input(
                path,
                "",
                format!("{w}; a damaged take would corrupt the model (--skip-bad leaves it out)"),
            );
            leave_out(opts, &mut summary, path, &w, e)?;
            load_bar.inc(1);
            continue;
        }
        let ap = alignment_for(path).ok_or_else(|| {
            Error::input(
                path,
                "",
                format!(
                    "no phoneme alignment beside it ({0}.TextGrid or {0}.lab)",
                    stem(path)
                ),
            )
        })?;
        let bytes = std::fs::read(&ap).map_err(|e| Error::read(&ap, e))?;
        let (fmt, al) = crate::formats::parse_alignment(&bytes).map_err(|e| e.in_file(&ap))?;
        let tier = if matches!(
            fmt,
            alignment::AlignmentFormat::HtkLab
                | alignment::AlignmentFormat::HtkMlf
                | alignment::AlignmentFormat::Xlabel
        ) {
            al.tiers.first()
        } else {
            al.tier(&opts.tier)
        };
        let tier = tier.ok_or_else(|| {
            let names: Vec<&str> = al.tiers.iter().map(|t| t.name.as_str()).collect();
            Error::input(
                &ap,
                "",
                format!(
                    "no tier {:?} (tiers: {names:?}); choose one with --tier",
                    opts.tier
                ),
            )
        })?;
        let phones = speech_phones(&tier.entries);
        if phones.is_empty() {
            return Err(Error::input(
                &ap,
                format!("tier {:?}", tier.name),
                "holds no phones (only silences)",
            ));
        }
        let last = phones.last().map_or(0.0, |p| p.end);
        let frames = take.frames();
        if last * take.rate_hz > frames as f64 + 1.0 {
            let w = format!(
                "its phones run to {last:.3} s (frame {:.0}) but {} holds {frames} frames ({:.3} s)",
                last * take.rate_hz,
                path.display(),
                frames as f64 / take.rate_hz
            );
            let e = Error::input(
                &ap,
                format!("tier {:?}", tier.name),
                format!("{w} (--skip-bad leaves the take out)"),
            );
            leave_out(opts, &mut summary, path, &w, e)?;
            load_bar.inc(1);
            continue;
        }
        match &reference_labels {
            None => reference_labels = Some((take.labels.clone(), path.clone(), take.rate_hz)),
            Some((labels, rpath, rate)) => {
                if (take.rate_hz - rate).abs() > 1e-6 {
                    return Err(Error::input(
                        path,
                        "POINT:RATE",
                        format!(
                            "{} Hz, but {} is at {rate} Hz (resample the corpus to one rate)",
                            take.rate_hz,
                            rpath.display()
                        ),
                    ));
                }
                if &take.labels != labels {
                    take = reorder(take, labels).map_err(|(missing, extra)| {
                        Error::input(
                            path,
                            "POINT:LABELS",
                            format!(
                                "marker set differs from {}: missing {missing:?}, extra {extra:?}",
                                rpath.display()
                            ),
                        )
                    })?;
                }
            }
        }
        raw.push((emotion.clone(), path.clone(), ap, take, phones));
        load_bar.inc(1);
    }
    load_bar.finish_and_clear();
    let (labels, first_path, rate) =
        reference_labels.ok_or_else(|| Error::Usage("empty corpus".into()))?;
    // Weight space: the rig that solves every take, and the shapes in place of markers.
    let weight_rig = match &opts.weights {
        None => None,
        Some(path) => {
            let path = path.clone().unwrap_or_else(|| dir.join("rig.json"));
            let rig = Rig::load(&path)?;
            if let Err(missing) = rig.marker_map(&labels) {
                return Err(Error::input(
                    &first_path,
                    "POINT:LABELS",
                    format!(
                        "lacks the rig's markers {missing:?} ({}): solve with a rig of this corpus's face",
                        path.display()
                    ),
                ));
            }
            Some(rig)
        }
    };
    let marker_labels = labels;
    let labels: Vec<String> = match &weight_rig {
        Some(r) => r.shapes.clone(),
        None => marker_labels.clone(),
    };

    // --- Stable markers and their reference (marker space: weights need none).
    let (stable, stable_idx, reference) = if weight_rig.is_some() {
        (Vec::new(), Vec::new(), Vec::new())
    } else {
        let rig = load_rig_reference(&dir.join("rig.json"), &mut summary.warnings);
        let stable: Vec<String> = match (&opts.stable, &rig) {
            (Some(s), _) => {
                crate::stabilise::expand_stable(s, &marker_labels).map_err(Error::Usage)?
            }
            (None, Some((sl, _))) if sl.iter().all(|l| marker_labels.contains(l)) => sl.clone(),
            _ => {
                let takes: Vec<&Take> = raw.iter().map(|r| &r.3).collect();
                let (chosen, note) = crate::stabilise::choose_stable(&marker_labels, &takes);
                summary.warnings.extend(note);
                chosen
            }
        };
        let stable_idx: Vec<usize> = stable
            .iter()
            .map(|l| {
                marker_labels
                    .iter()
                    .position(|x| x == l)
                    .ok_or_else(|| Error::Usage(format!("stable marker {l:?} is not in the takes")))
            })
            .collect::<Result<_>>()?;
        if stable_idx.len() < 3 {
            return Err(Error::Usage(format!(
                "cannot stabilise heads: {} stable markers found (need 3; name them with --stable LABEL ...)",
                stable_idx.len()
            )));
        }
        let reference: Vec<[f32; 3]> = match &rig {
            Some((rl, pos)) if *rl == stable => pos.clone(),
            _ => first_visible(&raw[0].3, &stable_idx).ok_or_else(|| {
                Error::input(
                    &first_path,
                    "",
                    "no frame shows all stable markers, so there is no head reference",
                )
            })?,
        };
        (stable, stable_idx, reference)
    };
    let ignored: Vec<String> = match &opts.ignore {
        Some(v) => {
            for l in v {
                if !labels.contains(l) {
                    return Err(Error::Usage(if weight_rig.is_some() {
                        format!("--ignore {l:?}: no such shape in the rig")
                    } else {
                        format!("--ignore {l:?}: no such marker in the corpus")
                    }));
                }
            }
            v.clone()
        }
        // Blinks and gaze come and go with no regard to emotion: left out, as the lids are.
        None if weight_rig.is_some() => labels
            .iter()
            .filter(|l| l.contains("Blink") || l.contains("eyeLook"))
            .cloned()
            .collect(),
        None => labels
            .iter()
            .filter(|l| l.to_ascii_uppercase().contains("LID"))
            .cloned()
            .collect(),
    };

    // --- Stabilise and clean every take.
    let max_gap = (opts.max_gap_s * rate).round() as usize;
    let mut neutral: BTreeMap<String, CorpusTake> = BTreeMap::new();
    let mut expressive: BTreeMap<String, BTreeMap<String, CorpusTake>> = BTreeMap::new();
    for (emotion, path, ap, mut take, phones) in raw {
        if let Some(rig) = &weight_rig {
            take = weights_take(rig, &take);
        } else {
            let mut st = Stabiliser::new(stable_idx.clone(), reference.clone());
            stabilise_take(&mut take, &mut st);
            summary.spikes += remove_spikes(&mut take, opts.spike_mm);
            summary.filled += fill_gaps(&mut take, max_gap);
        }
        smooth_take(&mut take, opts.smooth_hz);
        *summary.takes.entry(emotion.clone()).or_default() += 1;
        let ct = CorpusTake {
            path: path.clone(),
            align_path: ap,
            take,
            phones,
        };
        if emotion == "neutral" {
            neutral.insert(stem(&path), ct);
        } else {
            expressive
                .entry(emotion)
                .or_default()
                .insert(stem(&path), ct);
        }
    }
    let t_load = t0.elapsed().as_secs_f64();

    // --- Warp and subtract.
    let t1 = Instant::now();
    let mut model_idx: Vec<usize> = (0..labels.len())
        .filter(|&i| !ignored.contains(&labels[i]))
        .collect();
    let npairs: usize = expressive.values().map(|m| m.len()).sum();
    let warp_bar = bar(opts.progress, npairs as u64, "warping");
    let mut pairs = Vec::with_capacity(npairs);
    let mut columns: Vec<Vec<f32>> = Vec::with_capacity(npairs);
    for (emotion, takes) in &expressive {
        for (utt, e) in takes {
            warp_bar.set_message(format!("{emotion}/{utt}"));
            let n = neutral.get(utt).ok_or_else(|| {
                Error::input(
                    &e.path,
                    "",
                    format!(
                        "no neutral take for utterance {utt:?} (expected {})",
                        neutral_dir.join(format!("{utt}.c3d")).display()
                    ),
                )
            })?;
            let matches = match_phones(&n.phones, &e.phones);
            let longer = n.phones.len().max(e.phones.len());
            if (matches.len() as f64) < MIN_PHONE_MATCH * longer as f64 {
                let show = |p: &[Phone]| {
                    p.iter()
                        .take(12)
                        .map(|x| x.key.as_str())
                        .collect::<Vec<_>>()
                        .join(" ")
                };
                return Err(Error::input(
                    &e.align_path,
                    "",
                    format!(
                        "its phones do not correspond to {}: {} of {longer} match (neutral: {} ...; this: {} ...)",
                        n.align_path.display(),
                        matches.len(),
                        show(&n.phones),
                        show(&e.phones)
                    ),
                ));
            }
            let map = TimeMap::new(
                &n.phones,
                &e.phones,
                &matches,
                n.take.duration_s(),
                e.take.duration_s(),
            );
            let piems = subtract(&n.take, &e.take, &map, &model_idx);
            // Only the spoken span is phoneme-aligned: leading and trailing silences are left out.
            let (start, end) = spoken_span(&n.phones, rate, n.take.frames());
            let width = model_idx.len() * 3;
            let piems = piems[start * width..end * width].to_vec();
            *summary.frames.entry(emotion.clone()).or_default() += end - start;
            pairs.push(Pair {
                emotion: emotion.clone(),
                utterance: utt.clone(),
                map,
                matched: (matches.len(), n.phones.len(), e.phones.len()),
                start,
                frames: end - start,
                piems: Vec::new(),
            });
            columns.push(piems);
            warp_bar.inc(1);
        }
    }
    warp_bar.finish_and_clear();

    // Markers never seen in any PIEMS carry no statistics: leave them out, and say so.
    let m_all = model_idx.len();
    let seen: Vec<bool> = (0..m_all)
        .map(|k| {
            columns
                .iter()
                .any(|c| c.chunks_exact(m_all * 3).any(|f| f[3 * k].is_finite()))
        })
        .collect();
    let mut ignored = ignored;
    if seen.iter().any(|s| !s) {
        let dropped: Vec<String> = (0..m_all)
            .filter(|&k| !seen[k])
            .map(|k| labels[model_idx[k]].clone())
            .collect();
        summary.warnings.push(format!(
            "markers never seen in both takes of any pair, left out of the model: {dropped:?}"
        ));
        for c in columns.iter_mut() {
            *c = c
                .chunks_exact(m_all * 3)
                .flat_map(|f| {
                    (0..m_all)
                        .filter(|&k| seen[k])
                        .flat_map(move |k| [f[3 * k], f[3 * k + 1], f[3 * k + 2]])
                })
                .collect();
        }
        ignored.extend(dropped);
        model_idx.retain(|&i| !ignored.contains(&labels[i]));
    }
    let m = model_idx.len();
    let d = 3 * m;
    let n_total: usize = pairs.iter().map(|p| p.frames).sum();
    if m == 0 || n_total <= opts.dims {
        return Err(Error::input(
            dir,
            "",
            format!(
                "too little data for {} dimensions: {m} markers, {n_total} frames",
                opts.dims
            ),
        ));
    }
    let mut y = DMatrix::<f64>::zeros(d, n_total);
    let mut col = 0;
    for c in &columns {
        for f in c.chunks_exact(d) {
            for (i, v) in f.iter().enumerate() {
                y[(i, col)] = if v.is_finite() { *v as f64 } else { f64::NAN };
            }
            col += 1;
        }
    }
    if opts.keep_piems {
        for (p, c) in pairs.iter_mut().zip(columns) {
            p.piems = c;
        }
    } else {
        drop(columns);
    }
    let t_warp = t1.elapsed().as_secs_f64();

    // --- EM-PCA.
    let t2 = Instant::now();
    let pca_bar = if opts.progress {
        indicatif::ProgressBar::new_spinner()
    } else {
        indicatif::ProgressBar::hidden()
    };
    pca_bar.set_style(
        indicatif::ProgressStyle::with_template("{prefix:>9} {spinner} {msg}")
            .unwrap_or_else(|_| indicatif::ProgressStyle::default_spinner()),
    );
    pca_bar.set_prefix("EM-PCA");
    let pca_opts = empca::Options {
        dims: opts.dims,
        ..opts.pca
    };
    let pca = empca::em_pca(y, pca_opts, |it, change| {
        pca_bar.set_message(format!("iteration {it}, subspace moved {change:.2e} rad"));
        pca_bar.tick();
    })
    .map_err(|e| Error::input(dir, "PIEMS", e.to_string()))?;
    pca_bar.finish_and_clear();
    summary.iterations = pca.iterations;
    summary.converged = pca.converged;
    if !pca.converged {
        summary.warnings.push(format!(
            "EM-PCA stopped at its cap of {} iterations (last step moved {:.2e} rad)",
            pca.iterations, pca.last_change_rad
        ));
    }
    let t_pca = t2.elapsed().as_secs_f64();
    summary.seconds = (t_load, t_warp, t_pca);

    // --- The model.
    let markers: Vec<String> = model_idx.iter().map(|&i| labels[i].clone()).collect();
    let mut neutral_sum = vec![0f64; d];
    let mut neutral_cnt = vec![0usize; d];
    for n in neutral.values() {
        for f in 0..n.take.frames() {
            let fr = n.take.frame(f);
            for (k, &i) in model_idx.iter().enumerate() {
                for a in 0..3 {
                    let v = fr[3 * i + a];
                    if v.is_finite() {
                        neutral_sum[3 * k + a] += v as f64;
                        neutral_cnt[3 * k + a] += 1;
                    }
                }
            }
        }
    }
    let neutral_pose: Vec<f64> = neutral_sum
        .iter()
        .zip(&neutral_cnt)
        .map(|(s, &c)| if c > 0 { s / c as f64 } else { 0.0 })
        .collect();
    let mut emotions_out: BTreeMap<String, EmotionTakes> = BTreeMap::new();
    let mut col = 0;
    for p in &pairs {
        let coords: Vec<Vec<f64>> = (col..col + p.frames)
            .map(|j| pca.coords.column(j).iter().copied().collect())
            .collect();
        col += p.frames;
        emotions_out
            .entry(p.emotion.clone())
            .or_insert_with(|| EmotionTakes { takes: Vec::new() })
            .takes
            .push(TakeCoords {
                utterance: p.utterance.clone(),
                coords,
            });
    }
    let explained: f64 = pca.eigenvalues.iter().sum();
    // In weight space each shape rode as the first coordinate of a marker (the other two zero),
    // so that the same warp and subtraction serve both spaces: keep that coordinate alone.
    let first_of = |v: Vec<f64>| -> Vec<f64> {
        if weight_rig.is_some() {
            v.into_iter().step_by(3).collect()
        } else {
            v
        }
    };
    let (space, shapes, markers) = if weight_rig.is_some() {
        (crate::model::WEIGHTS, markers, Vec::new())
    } else {
        (crate::model::MARKERS, Vec::new(), markers)
    };
    let model = Model {
        format: FORMAT.into(),
        version: 1,
        space: space.into(),
        shapes,
        rate_hz: rate,
        units: if weight_rig.is_some() { "weight" } else { "mm" }.into(),
        markers,
        ignored_markers: ignored,
        dims: opts.dims,
        mean: first_of(pca.mean.iter().copied().collect()),
        basis: (0..opts.dims)
            .map(|k| first_of(pca.basis.column(k).iter().copied().collect()))
            .collect(),
        eigenvalues: pca.eigenvalues.clone(),
        total_variance: pca.total_variance,
        variance_explained: if pca.total_variance > 0.0 {
            explained / pca.total_variance
        } else {
            0.0
        },
        neutral_pose: first_of(neutral_pose),
        stable_markers: stable,
        emotions: emotions_out,
    };
    model
        .validate()
        .map_err(|e| Error::Other(format!("analysis produced an invalid model: {e}")))?;
    Ok(Analysis {
        model,
        pairs,
        summary,
        stable_reference: reference,
    })
}

/// A take's weights solved with `rig`, as a take whose "markers" are the rig's shapes, each
/// weight the first coordinate (the others zero), so warping and subtraction treat both spaces
/// alike.
fn weights_take(rig: &Rig, take: &Take) -> Take {
    let mut out = Take::new(rig.shapes.clone(), take.rate_hz, take.frames());
    out.first_frame = take.first_frame;
    let mut solver = match crate::rig::solve::Solver::new(rig, &take.labels, Default::default()) {
        Ok(s) => s,
        // Checked against the corpus's labels before.
        Err(_) => return out,
    };
    for f in 0..take.frames() {
        solver.solve_frame(take.frame(f));
        let row = out.frame_mut(f);
        for (k, w) in solver.weights().iter().enumerate() {
            row[3 * k] = *w as f32;
            row[3 * k + 1] = 0.0;
            row[3 * k + 2] = 0.0;
        }
    }
    out
}

/// Neutral frames from the first phone's start to the last phone's end.
fn spoken_span(phones: &[Phone], rate: f64, frames: usize) -> (usize, usize) {
    let first = phones.first().map_or(0.0, |p| p.start);
    let last = phones.last().map_or(0.0, |p| p.end);
    let start = ((first * rate).floor() as usize).min(frames);
    let end = ((last * rate).ceil() as usize).clamp(start, frames);
    (start, end)
}

/// Puts a take's markers into `labels` order; `Err((missing, extra))` when the sets differ.
fn reorder(take: Take, labels: &[String]) -> std::result::Result<Take, (Vec<String>, Vec<String>)> {
    let missing: Vec<String> = labels
        .iter()
        .filter(|l| !take.labels.contains(l))
        .cloned()
        .collect();
    let extra: Vec<String> = take
        .labels
        .iter()
        .filter(|l| !labels.contains(l))
        .cloned()
        .collect();
    if !missing.is_empty() || !extra.is_empty() {
        return Err((missing, extra));
    }
    let idx: Vec<usize> = labels
        .iter()
        .map(|l| take.marker_index(l).unwrap_or(0))
        .collect();
    let mut out = Take::new(labels.to_vec(), take.rate_hz, take.frames());
    out.first_frame = take.first_frame;
    for f in 0..take.frames() {
        let src = take.frame(f);
        let dst = out.frame_mut(f);
        for (k, &i) in idx.iter().enumerate() {
            dst[3 * k..3 * k + 3].copy_from_slice(&src[3 * i..3 * i + 3]);
        }
    }
    Ok(out)
}

fn first_visible(take: &Take, idx: &[usize]) -> Option<Vec<[f32; 3]>> {
    (0..take.frames()).find_map(|f| {
        idx.iter()
            .map(|&m| take.point(f, m))
            .collect::<Option<Vec<_>>>()
    })
}

/// The rig beside a corpus, if any: its stable markers and their neutral positions by label. A
/// rig.json that cannot be read is named in `warnings`, and the stable markers and their
/// reference then come from the takes.
fn load_rig_reference(
    path: &Path,
    warnings: &mut Vec<String>,
) -> Option<(Vec<String>, Vec<[f32; 3]>)> {
    if !path.exists() {
        return None;
    }
    let rig = match crate::rig::Rig::load(path) {
        Ok(r) => r,
        Err(e) => {
            warnings.push(format!(
                "{e}; the stable markers and their reference come from the takes instead"
            ));
            return None;
        }
    };
    let by_label: Vec<[f32; 3]> = rig
        .stable_markers
        .iter()
        .map(|l| {
            let i = rig.markers.iter().position(|m| m == l)?;
            let p = &rig.neutral[3 * i..3 * i + 3];
            Some([p[0] as f32, p[1] as f32, p[2] as f32])
        })
        .collect::<Option<_>>()?;
    Some((rig.stable_markers, by_label))
}

/// Frames either side of a squeezed-out pause over which PIEMS are bridged.
const SQUEEZE_BRIDGE_FRAMES: usize = 4;

/// PIEMS of one pair on the neutral take's frames: the expressive take sampled at the mapped
/// instants (linear between frames) minus the neutral take; NaN where either is missing.
///
/// Where the expressive take pauses between two words the neutral take runs together, the warp
/// skips the pause and the warped articulation jumps (the mouth had moved during the pause);
/// that jump is speech, not expression, so the PIEMS are bridged linearly over a few frames
/// either side of it.
pub fn subtract(neutral: &Take, expr: &Take, map: &TimeMap, markers: &[usize]) -> Vec<f32> {
    let rate = neutral.rate_hz;
    let frames = neutral.frames();
    let ef = expr.frames();
    let mut out = vec![f32::NAN; frames * markers.len() * 3];
    if ef == 0 {
        return out;
    }
    for f in 0..frames {
        let te = map.map(f as f64 / rate) * expr.rate_hz;
        let te = te.clamp(0.0, (ef - 1) as f64);
        let i0 = te.floor() as usize;
        let a = (te - i0 as f64) as f32;
        let i1 = (i0 + 1).min(ef - 1);
        let nf = neutral.frame(f);
        let (e0, e1) = (expr.frame(i0), expr.frame(i1));
        let o = &mut out[f * markers.len() * 3..(f + 1) * markers.len() * 3];
        for (k, &m) in markers.iter().enumerate() {
            for ax in 0..3 {
                let i = 3 * m + ax;
                let e = if a < 1e-6 {
                    e0[i]
                } else {
                    e0[i] + a * (e1[i] - e0[i])
                };
                o[3 * k + ax] = e - nf[i];
            }
        }
    }
    let width = markers.len() * 3;
    for t in map.squeezes() {
        let c = (t * rate).round() as usize;
        let (a, b) = (
            c.saturating_sub(SQUEEZE_BRIDGE_FRAMES),
            (c + SQUEEZE_BRIDGE_FRAMES).min(frames.saturating_sub(1)),
        );
        if b <= a + 1 {
            continue;
        }
        for i in 0..width {
            let (va, vb) = (out[a * width + i], out[b * width + i]);
            if !(va.is_finite() && vb.is_finite()) {
                continue;
            }
            for f in a + 1..b {
                let u = (f - a) as f32 / (b - a) as f32;
                out[f * width + i] = va + u * (vb - va);
            }
        }
    }
    out
}

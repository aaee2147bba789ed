//! The synthetic performer: a procedural face that speaks, emotes and is captured like the
//! paper's actress (102 markers, 120 Hz, VICON-like noise), with the ground truth beside it.
//!
//! No public capture of the same sentences spoken neutral, happy, angry and sad exists, so
//! expressd makes one. Its face is nonlinear (see [`face`]), its speech coarticulated with
//! per-emotion timing (see [`speech`]), its expressions move (see [`emotion`]), and the stage
//! adds head motion, noise, occlusions and spikes (see [`capture`]).

pub mod capture;
pub mod emotion;
pub mod face;
pub mod layout;
pub mod rand;
pub mod rom;
pub mod speech;

use crate::error::{Error, Result};
use crate::formats::{textgrid, Alignment, Segment, Take, Tier, TierKind};
use crate::geometry::Rigid;
use crate::shapes::{idx as S, ARKIT, COUNT};
use capture::{Artifacts, HeadMotion, NOISE_MM};
use emotion::{style, ExpressionTrack, EMOTIONS};
use face::{Face, Region};
use rand::Rand;
use speech::{Articulation, TimedPhone, Viseme, SIL};
use std::path::Path;

/// Capture rate, Hz (the paper's VICON system ran at 120 Hz).
pub const RATE_HZ: f64 = 120.0;

/// A sentence to speak.
#[derive(Debug, Clone, PartialEq)]
pub struct Utterance {
    /// File stem, e.g. `utt001`.
    pub name: String,
    /// Words (all in the lexicon).
    pub words: Vec<String>,
}

/// The first `n` utterances of the performer's script: the Harvard sentences, then random
/// sentences from the lexicon (seeded) once those run out.
pub fn utterances(n: usize, seed: u64) -> Vec<Utterance> {
    let mut r = Rand::derive(seed, &["script"]);
    (0..n)
        .map(|i| {
            let words: Vec<String> = if i < speech::SENTENCES.len() {
                speech::SENTENCES[i]
                    .split_whitespace()
                    .map(String::from)
                    .collect()
            } else {
                let len = 5 + r.below(5);
                (0..len)
                    .map(|_| {
                        speech::LEXICON[r.below(speech::LEXICON.len())]
                            .word
                            .to_string()
                    })
                    .collect()
            };
            Utterance {
                name: format!("utt{:03}", i + 1),
                words,
            }
        })
        .collect()
}

/// One captured take with everything that made it.
#[derive(Debug, Clone)]
pub struct Performance {
    /// Utterance name.
    pub utterance: String,
    /// Emotion name.
    pub emotion: String,
    /// The capture (world frame, mm, noise, NaN occlusions).
    pub take: Take,
    /// Timed phones, silences included (label [`SIL`]).
    pub phones: Vec<TimedPhone>,
    /// Timed words.
    pub words: Vec<Segment>,
    /// The control weights that drove the face, per frame.
    pub weights: Vec<[f32; COUNT]>,
    /// Head pose (head frame -> world), per frame.
    pub poses: Vec<Rigid>,
    /// Occlusions and spikes that were added.
    pub artifacts: Artifacts,
    visemes: Vec<Viseme>,
    track: ExpressionTrack,
}

/// The performer: a face and a seed.
#[derive(Debug, Clone)]
pub struct Performer {
    /// The face.
    pub face: Face,
    /// Seed for everything random.
    pub seed: u64,
}

impl Performer {
    /// A performer with the given seed.
    pub fn new(seed: u64) -> Self {
        Performer {
            face: Face::new(),
            seed,
        }
    }

    /// The same performer captured with another marker layout ([`layout::LAYOUTS`]).
    pub fn with_layout(seed: u64, layout: &str) -> Result<Self> {
        let face = layout::face(layout).ok_or_else(|| {
            Error::Usage(format!(
                "unknown layout {layout:?} (the performer knows {:?})",
                layout::LAYOUTS
            ))
        })?;
        Ok(Performer { face, seed })
    }

    /// Speaks an utterance with an emotion (one of [`EMOTIONS`]).
    pub fn perform(&self, utt: &Utterance, emotion: &str) -> Result<Performance> {
        let words: Vec<Vec<&'static str>> = utt
            .words
            .iter()
            .map(|w| {
                speech::pronounce(w).ok_or_else(|| {
                    Error::Usage(format!("word {w:?} is not in the performer's lexicon"))
                })
            })
            .collect::<Result<_>>()?;
        self.perform_phones(&utt.name, &utt.words, &words, emotion)
    }

    /// Speaks a given pronunciation per word (for custom material and tests).
    pub fn perform_phones(
        &self,
        name: &str,
        word_text: &[String],
        words: &[Vec<&str>],
        emotion: &str,
    ) -> Result<Performance> {
        let st = style(emotion).ok_or_else(|| {
            Error::Usage(format!(
                "unknown emotion {emotion:?} (the performer knows {EMOTIONS:?})"
            ))
        })?;
        let mut rt = Rand::derive(self.seed, &[name, emotion, "timing"]);
        let (phones, word_segs, duration) =
            time_phones(word_text, words, &st.articulation, &mut rt);
        let visemes: Vec<Viseme> = phones.iter().map(|p| speech::viseme(&p.label)).collect();
        let mut re = Rand::derive(self.seed, &[name, emotion, "expression"]);
        let track = ExpressionTrack::new(st, &phones, duration, &mut re);
        let frames = (duration * RATE_HZ).ceil() as usize;
        let mut rc = Rand::derive(self.seed, &[name, emotion, "capture"]);
        let head = HeadMotion::new(&mut rc);

        let mut p = Performance {
            utterance: name.to_string(),
            emotion: emotion.to_string(),
            take: Take::new(self.face.labels(), RATE_HZ, frames),
            phones,
            words: word_segs,
            weights: Vec::with_capacity(frames),
            poses: Vec::with_capacity(frames),
            artifacts: Artifacts::default(),
            visemes,
            track,
        };
        let mut hint = 0;
        let filmed = self.film(frames, &mut rc, &head, |t| p.controls(t, true, &mut hint));
        (p.take, p.weights, p.poses, p.artifacts) = filmed;
        Ok(p)
    }

    /// Films a face driven by `controls(t)` for `frames` frames: head motion, marker noise,
    /// occlusions and spikes as a VICON-like stage adds them.
    pub(crate) fn film(
        &self,
        frames: usize,
        rc: &mut Rand,
        head: &HeadMotion,
        mut controls: impl FnMut(f64) -> [f32; COUNT],
    ) -> (Take, Vec<[f32; COUNT]>, Vec<Rigid>, Artifacts) {
        let mut take = Take::new(self.face.labels(), RATE_HZ, frames);
        let mut weights = Vec::with_capacity(frames);
        let mut poses = Vec::with_capacity(frames);
        let markers = self.face.markers.len();
        let mut local = vec![0f32; markers * 3];
        for f in 0..frames {
            let t = f as f64 / RATE_HZ;
            let w = controls(t);
            self.face.deform(&w, &mut local);
            let pose = head_pose(head, t, &w);
            let out = take.frame_mut(f);
            for m in 0..markers {
                let q = pose.apply([local[3 * m], local[3 * m + 1], local[3 * m + 2]]);
                for k in 0..3 {
                    out[3 * m + k] = q[k] + (NOISE_MM * rc.normal()) as f32;
                }
            }
            weights.push(w);
            poses.push(pose);
        }
        let face = &self.face;
        let artifacts = Artifacts::draw(rc, frames, RATE_HZ, markers, |m| {
            match face.markers[m].region {
                Region::UpperLipInner | Region::LowerLipInner => 4.0,
                Region::UpperLid | Region::LowerLid => 3.0,
                Region::Corner | Region::Jaw => 1.5,
                Region::Skull => 0.3,
                _ => 1.0,
            }
        });
        for &(m, start, len) in &artifacts.occlusions {
            for f in start..start + len {
                take.frame_mut(f)[3 * m..3 * m + 3].fill(f32::NAN);
            }
        }
        for &(f, m, d) in &artifacts.spikes {
            let v = &mut take.frame_mut(f)[3 * m..3 * m + 3];
            for k in 0..3 {
                v[k] += d[k];
            }
        }
        (take, weights, poses, artifacts)
    }

    /// The corpus's linearised rig (SPEC section 5): rest pose and one displacement per ARKit
    /// shape at weight 1, in the head frame.
    pub fn rig_json(&self) -> serde_json::Value {
        serde_json::json!({
            "format": "expressd-rig",
            "version": 1,
            "units": "mm",
            "markers": self.face.labels(),
            "neutral": self.face.rest(),
            "shapes": ARKIT.to_vec(),
            "basis": self.face.linear_basis(),
            "stable_markers": self.face.stable_labels(),
        })
    }
}

fn head_pose(head: &HeadMotion, t: f64, w: &[f32; COUNT]) -> Rigid {
    head.pose(t, w[S::JAW_OPEN] as f64)
}

impl Performance {
    /// Control weights at time `t`: `full` = what the actress did (speech shaped by the emotion,
    /// plus the expression and blinks); otherwise the same speech with neutral articulation and
    /// no expression (blinks kept), the baseline for the expression's ground truth.
    pub fn controls(&self, t: f64, full: bool, hint: &mut usize) -> [f32; COUNT] {
        let mut w = [0f32; COUNT];
        let neutral_art = Articulation {
            jaw: 1.0,
            precision: 1.0,
            ..self.track.style().articulation
        };
        let art = if full {
            self.track.style().articulation
        } else {
            neutral_art
        };
        speech::controls_at(&self.phones, &self.visemes, &art, t, hint, &mut w);
        if full {
            let mut e = [0f32; COUNT];
            self.track.add_expression(t, &mut e);
            let smile = self.track.smile(&e);
            let k = self.track.style().smile_interaction * smile;
            // A smile flattens rounding and widens the mouth's visemes.
            w[S::MOUTH_PUCKER] *= 1.0 - k;
            w[S::MOUTH_FUNNEL] *= 1.0 - k;
            w[S::MOUTH_STRETCH_L] += 0.3 * k;
            w[S::MOUTH_STRETCH_R] += 0.3 * k;
            for c in 0..COUNT {
                w[c] += e[c];
            }
        }
        let b = self.track.blink(t);
        w[S::EYE_BLINK_L] = (w[S::EYE_BLINK_L] + b).min(1.0);
        w[S::EYE_BLINK_R] = (w[S::EYE_BLINK_R] + b).min(1.0);
        for v in w.iter_mut() {
            *v = v.clamp(0.0, 1.0);
        }
        w
    }

    /// Duration, seconds.
    pub fn duration_s(&self) -> f64 {
        self.take.duration_s()
    }

    /// The alignment as Montreal Forced Aligner writes it: tiers "words" and "phones", silences empty.
    pub fn alignment(&self) -> Alignment {
        let xmax = self.phones.last().map_or(0.0, |p| p.end);
        Alignment {
            xmin: 0.0,
            xmax,
            tiers: vec![
                Tier {
                    name: "words".into(),
                    kind: TierKind::Interval,
                    entries: self.words.clone(),
                },
                Tier {
                    name: "phones".into(),
                    kind: TierKind::Interval,
                    entries: self
                        .phones
                        .iter()
                        .map(|p| Segment {
                            start: p.start,
                            end: p.end,
                            label: p.label.clone(),
                        })
                        .collect(),
                },
            ],
        }
    }

    /// Maps a time of `neutral` onto this take's timeline, phone by phone (piecewise linear
    /// through the boundaries of the non-silent phones, which correspond one to one).
    pub fn warp_from(&self, neutral: &Performance) -> Result<Vec<(f64, f64)>> {
        let a: Vec<&TimedPhone> = neutral.phones.iter().filter(|p| p.label != SIL).collect();
        let b: Vec<&TimedPhone> = self.phones.iter().filter(|p| p.label != SIL).collect();
        if a.len() != b.len() || a.iter().zip(&b).any(|(x, y)| x.label != y.label) {
            return Err(Error::Other(format!(
                "{}/{} and neutral/{} do not speak the same phones",
                self.emotion, self.utterance, neutral.utterance
            )));
        }
        let mut anchors = vec![(0.0, 0.0)];
        for (x, y) in a.iter().zip(&b) {
            anchors.push((x.start, y.start));
            anchors.push((x.end, y.end));
        }
        anchors.push((
            neutral.duration_s().max(anchors.last().unwrap().0),
            self.duration_s().max(anchors.last().unwrap().1),
        ));
        anchors.dedup_by(|p, q| p.0 <= q.0);
        Ok(anchors)
    }

    /// The expression-only displacement (mm, head frame) on `neutral`'s frames: what this take's
    /// face did minus what the same speech, neutrally articulated, would have done, at the
    /// corresponding instants. `neutral frames x markers x 3`.
    pub fn expression_truth(&self, face: &Face, neutral: &Performance) -> Result<Vec<f32>> {
        let anchors = self.warp_from(neutral)?;
        let frames = neutral.take.frames();
        let m3 = face.markers.len() * 3;
        let mut out = vec![0f32; frames * m3];
        let (mut a, mut b) = (vec![0f32; m3], vec![0f32; m3]);
        let (mut h1, mut h2, mut seg) = (0, 0, 0);
        for f in 0..frames {
            let tn = f as f64 / RATE_HZ;
            while seg + 2 < anchors.len() && anchors[seg + 1].0 <= tn {
                seg += 1;
            }
            let (p, q) = (anchors[seg], anchors[(seg + 1).min(anchors.len() - 1)]);
            let te = if q.0 > p.0 {
                p.1 + (tn - p.0) / (q.0 - p.0) * (q.1 - p.1)
            } else {
                p.1
            };
            face.deform(&self.controls(te, true, &mut h1), &mut a);
            face.deform(&self.controls(te, false, &mut h2), &mut b);
            for (o, (x, y)) in out[f * m3..(f + 1) * m3].iter_mut().zip(a.iter().zip(&b)) {
                *o = x - y;
            }
        }
        Ok(out)
    }
}

/// Lays out an utterance in time: leading silence, phones with jittered durations, pauses
/// between some words, trailing silence.
fn time_phones(
    text: &[String],
    words: &[Vec<&str>],
    art: &Articulation,
    r: &mut Rand,
) -> (Vec<TimedPhone>, Vec<Segment>, f64) {
    let mut phones = Vec::new();
    let mut segs = Vec::new();
    let tempo = art.tempo * r.range(0.95, 1.05);
    let mut t = r.range(0.25, 0.45) * tempo;
    phones.push(TimedPhone {
        label: SIL.into(),
        start: 0.0,
        end: t,
        word: None,
    });
    segs.push(Segment {
        start: 0.0,
        end: t,
        label: String::new(),
    });
    for (wi, w) in words.iter().enumerate() {
        if wi > 0 && r.f64() < art.pause_prob {
            let d = art.pause_s * r.range(0.6, 1.4);
            phones.push(TimedPhone {
                label: SIL.into(),
                start: t,
                end: t + d,
                word: None,
            });
            segs.push(Segment {
                start: t,
                end: t + d,
                label: String::new(),
            });
            t += d;
        }
        let w_start = t;
        for ph in w {
            let mut d = speech::base_duration(ph) * tempo * (0.18 * r.normal()).exp();
            if speech::vowel_stress(ph) == Some(1) {
                d *= art.stressed_lengthening;
            }
            let d = d.max(0.03);
            phones.push(TimedPhone {
                label: ph.to_string(),
                start: t,
                end: t + d,
                word: Some(wi),
            });
            t += d;
        }
        segs.push(Segment {
            start: w_start,
            end: t,
            label: text.get(wi).cloned().unwrap_or_default(),
        });
    }
    let end = t + r.range(0.3, 0.5) * tempo;
    // The take ends on a whole frame; the last silence runs to it.
    let end = (end * RATE_HZ).ceil() / RATE_HZ;
    phones.push(TimedPhone {
        label: SIL.into(),
        start: t,
        end,
        word: None,
    });
    segs.push(Segment {
        start: t,
        end,
        label: String::new(),
    });
    (phones, segs, end)
}

/// Writes a CSV of per-frame values at the performer's rate (see [`crate::formats::csv`]).
pub fn write_frames_csv(
    path: &Path,
    columns: &[String],
    rows: usize,
    values: impl Fn(usize, &mut Vec<f32>),
) -> Result<()> {
    crate::formats::csv::write_frames(path, columns, rows, RATE_HZ, 1, |f, row| {
        let mut v = Vec::new();
        values(f, &mut v);
        row.extend(v.iter().map(|&x| x as f64));
    })
}

/// What `expressd corpus` wrote.
#[derive(Debug, Clone, Default)]
pub struct CorpusSummary {
    /// Takes written.
    pub takes: usize,
    /// Seconds of capture per emotion.
    pub seconds: Vec<(String, f64)>,
    /// Frames written.
    pub frames: usize,
}

/// Writes a corpus (SPEC section 3): per emotion, C3D + TextGrid + `.weights.csv` per
/// utterance, `.expression.csv` for the expressive ones, and `rig.json`.
pub fn write_corpus(dir: &Path, n: usize, seed: u64, progress: bool) -> Result<CorpusSummary> {
    write_corpus_with(dir, n, seed, progress, true)
}

/// [`write_corpus`], optionally without the per-frame ground truth CSVs (C3D, TextGrid and
/// `rig.json` only; for benchmarks that only analyse).
pub fn write_corpus_with(
    dir: &Path,
    n: usize,
    seed: u64,
    progress: bool,
    ground_truth: bool,
) -> Result<CorpusSummary> {
    write_corpus_by(dir, n, &Performer::new(seed), progress, ground_truth)
}

/// [`write_corpus_with`] by a given performer (another marker layout).
pub fn write_corpus_by(
    dir: &Path,
    n: usize,
    performer: &Performer,
    progress: bool,
    ground_truth: bool,
) -> Result<CorpusSummary> {
    let seed = performer.seed;
    let utts = utterances(n, seed);
    for e in EMOTIONS {
        std::fs::create_dir_all(dir.join(e)).map_err(|err| Error::write(&dir.join(e), err))?;
    }
    let bar = if progress {
        indicatif::ProgressBar::new((n * EMOTIONS.len()) as u64)
    } else {
        indicatif::ProgressBar::hidden()
    };
    bar.set_style(
        indicatif::ProgressStyle::with_template("{prefix:>8} [{bar:30}] {pos}/{len} takes {msg}")
            .unwrap_or_else(|_| indicatif::ProgressStyle::default_bar())
            .progress_chars("=> "),
    );
    bar.set_prefix("corpus");
    let mut summary = CorpusSummary {
        seconds: EMOTIONS.iter().map(|e| (e.to_string(), 0.0)).collect(),
        ..Default::default()
    };
    let shape_cols: Vec<String> = ARKIT.iter().map(|s| s.to_string()).collect();
    let labels = performer.face.labels();
    let disp_cols: Vec<String> = labels
        .iter()
        .flat_map(|l| [format!("{l}_x"), format!("{l}_y"), format!("{l}_z")])
        .collect();
    for u in &utts {
        let neutral = performer.perform(u, "neutral")?;
        for (ei, e) in EMOTIONS.iter().enumerate() {
            bar.set_message(format!("{e}/{}", u.name));
            let p = if ei == 0 {
                neutral.clone()
            } else {
                performer.perform(u, e)?
            };
            let stem = dir.join(e).join(&u.name);
            crate::formats::write_c3d_file(&stem.with_extension("c3d"), &p.take)?;
            let tg = stem.with_extension("TextGrid");
            std::fs::write(&tg, textgrid::write_long(&p.alignment()))
                .map_err(|err| Error::write(&tg, err))?;
            if ground_truth {
                write_frames_csv(
                    &stem.with_extension("weights.csv"),
                    &shape_cols,
                    p.weights.len(),
                    |f, row| row.extend_from_slice(&p.weights[f]),
                )?;
            }
            if ei > 0 && ground_truth {
                let truth = p.expression_truth(&performer.face, &neutral)?;
                let m3 = performer.face.markers.len() * 3;
                write_frames_csv(
                    &stem.with_extension("expression.csv"),
                    &disp_cols,
                    neutral.take.frames(),
                    |f, row| row.extend_from_slice(&truth[f * m3..(f + 1) * m3]),
                )?;
            }
            summary.takes += 1;
            summary.frames += p.take.frames();
            summary.seconds[ei].1 += p.duration_s();
            bar.inc(1);
        }
    }
    bar.finish_and_clear();
    write_rig(dir, performer)?;
    Ok(summary)
}

/// Writes the performer's linearised rig, `dir/rig.json`.
pub fn write_rig(dir: &Path, performer: &Performer) -> Result<()> {
    std::fs::create_dir_all(dir).map_err(|err| Error::write(dir, err))?;
    let rig = dir.join("rig.json");
    let text =
        serde_json::to_string(&performer.rig_json()).map_err(|e| Error::Other(e.to_string()))?;
    std::fs::write(&rig, text).map_err(|e| Error::write(&rig, e))
}

//! A rig from a range-of-motion take (SPEC section 12): the actor holds each shape in turn, cued
//! by a cue sheet, and [`fit_rom`] finds each hold in the take and takes its displacement from
//! the neutral hold as that shape's basis.
//!
//! The actor is not a metronome: a hold may come up to a second early or late, be held shorter
//! than asked, carry a blink or some of a neighbouring shape. So the holds are found, not
//! assumed: the face's *sustained* movement (the largest marker displacement from the neutral
//! pose, smoothed over 0.1 s and eroded over 0.4 s so that blinks drop out) is cut into events,
//! and events are matched to cues in order by the time they come (a dynamic programme that may
//! leave a cue without an event, or an event without a cue). A cue with no event near it is
//! reported and its shape left at zero, never fitted to noise.

use super::{Rig, FORMAT};
use crate::error::{Error, ParseError, Result};
use crate::formats::Take;
use crate::shapes::ARKIT;
use crate::stabilise::{fill_gaps, remove_spikes, stabilise_take, Stabiliser};

/// The cue sheet's header line.
pub const HEADER: &str = "start_s,end_s,shape,weight";
/// The first row's shape: the actor's neutral face.
pub const NEUTRAL: &str = "neutral";
/// How far (s) a hold may come before or after its cue and still be found.
pub const TIMING_S: f64 = 1.0;
/// Default seconds of neutral at the start of a cue sheet.
pub const NEUTRAL_S: f64 = 3.0;

/// One row of a cue sheet.
#[derive(Debug, Clone, PartialEq)]
pub struct Cue {
    /// Start of the hold, s from the start of the take.
    pub start_s: f64,
    /// End of the hold, s.
    pub end_s: f64,
    /// Shape name ([`NEUTRAL`] for the neutral hold).
    pub shape: String,
    /// Weight asked for (1 for a ROM).
    pub weight: f64,
}

/// A cue sheet: the neutral hold, then per shape `rest` s of rest and a `hold` s hold at weight 1,
/// and a last rest. Returns the cues and the sheet's whole length (s).
pub fn cue_sheet(shapes: &[String], hold: f64, rest: f64) -> (Vec<Cue>, f64) {
    let mut cues = vec![Cue {
        start_s: 0.0,
        end_s: NEUTRAL_S,
        shape: NEUTRAL.into(),
        weight: 0.0,
    }];
    let mut t = NEUTRAL_S;
    // Times to the millisecond, so the sheet reads as written.
    let ms = |x: f64| (x * 1000.0).round() / 1000.0;
    for s in shapes {
        let start = ms(t + rest);
        cues.push(Cue {
            start_s: start,
            end_s: ms(start + hold),
            shape: s.clone(),
            weight: 1.0,
        });
        t = ms(start + hold);
    }
    (cues, ms(t + rest))
}

/// The sheet as CSV.
pub fn write_cues(cues: &[Cue]) -> String {
    let mut s = String::from(HEADER);
    s.push('\n');
    for c in cues {
        s.push_str(&format!(
            "{},{},{},{}\n",
            c.start_s, c.end_s, c.shape, c.weight
        ));
    }
    s
}

/// Shape names from `--shapes`: `arkit` (all 52), or a file's names (one per line or comma
/// separated, `#` comments), each one of ARKit's.
pub fn shape_list(text: &str) -> std::result::Result<Vec<String>, ParseError> {
    let mut out: Vec<String> = Vec::new();
    for (i, line) in text.lines().enumerate() {
        let line = line.split('#').next().unwrap_or("");
        for name in line.split(',').map(str::trim).filter(|s| !s.is_empty()) {
            let Some(k) = crate::shapes::index(name) else {
                return Err(ParseError::new(
                    format!("line {}", i + 1),
                    format!("{name:?} is not an ARKit shape{}", hint(name)),
                ));
            };
            if out.iter().any(|o| o == ARKIT[k]) {
                return Err(ParseError::new(
                    format!("line {}", i + 1),
                    format!("{name:?} is listed twice"),
                ));
            }
            out.push(ARKIT[k].to_string());
        }
    }
    if out.is_empty() {
        return Err(ParseError::new("line 1", "no shape names"));
    }
    Ok(out)
}

fn hint(name: &str) -> String {
    // The ARKit name fewest edits away (letters compared without case or separators).
    let norm = |s: &str| -> Vec<char> {
        s.chars()
            .filter(|c| c.is_ascii_alphanumeric())
            .map(|c| c.to_ascii_lowercase())
            .collect()
    };
    let (a, n) = (norm(name), name.len().max(1));
    let dist = |b: &[char]| {
        let mut row: Vec<usize> = (0..=b.len()).collect();
        for (i, x) in a.iter().enumerate() {
            let mut prev = row[0];
            row[0] = i + 1;
            for (j, y) in b.iter().enumerate() {
                let cur = row[j + 1];
                row[j + 1] = (prev + usize::from(x != y)).min(row[j] + 1).min(cur + 1);
                prev = cur;
            }
        }
        row[b.len()]
    };
    ARKIT
        .iter()
        .map(|s| (dist(&norm(s)), *s))
        .min()
        .filter(|(d, _)| *d * 2 <= n)
        .map(|(_, s)| format!(" (did you mean {s:?}?)"))
        .unwrap_or_default()
}

/// Reads a cue sheet: the header, a first `neutral` row, then holds in time order, each naming
/// an ARKit shape once, with a weight in (0, 1].
pub fn read_cues(text: &str) -> std::result::Result<Vec<Cue>, ParseError> {
    let mut lines = text
        .lines()
        .enumerate()
        .filter(|(_, l)| !l.trim().is_empty() && !l.trim_start().starts_with('#'));
    let (_, head) = lines
        .next()
        .ok_or_else(|| ParseError::new("line 1", "empty file"))?;
    if head.trim().replace(' ', "") != HEADER {
        return Err(ParseError::new(
            "line 1",
            format!("header must be {HEADER}; found {head:?}"),
        ));
    }
    let mut cues: Vec<Cue> = Vec::new();
    let mut seen: Vec<(String, usize)> = Vec::new();
    for (i, l) in lines {
        let at = format!("line {}", i + 1);
        let v: Vec<&str> = l.split(',').map(str::trim).collect();
        if v.len() != 4 {
            return Err(ParseError::new(
                at,
                format!("{} fields; a cue is start_s,end_s,shape,weight", v.len()),
            ));
        }
        let num = |s: &str, what: &str| {
            s.parse::<f64>()
                .ok()
                .filter(|x| x.is_finite())
                .ok_or_else(|| ParseError::new(&at, format!("{what} {s:?} is not a number")))
        };
        let (start_s, end_s, weight) = (
            num(v[0], "start_s")?,
            num(v[1], "end_s")?,
            num(v[3], "weight")?,
        );
        if !(start_s >= 0.0 && end_s > start_s) {
            return Err(ParseError::new(
                at,
                format!("the hold {start_s}..{end_s} s must start at 0 or later and end after it starts"),
            ));
        }
        let shape = if cues.is_empty() {
            if v[2] != NEUTRAL {
                return Err(ParseError::new(
                    at,
                    format!(
                        "the first cue must be {NEUTRAL:?} (the face at rest), not {:?}",
                        v[2]
                    ),
                ));
            }
            NEUTRAL.to_string()
        } else {
            let Some(k) = crate::shapes::index(v[2]) else {
                return Err(ParseError::new(
                    at,
                    format!("{:?} is not an ARKit shape{}", v[2], hint(v[2])),
                ));
            };
            if !(weight > 0.0 && weight <= 1.0) {
                return Err(ParseError::new(
                    at,
                    format!("weight {weight} of {} must be in (0, 1]", v[2]),
                ));
            }
            if let Some((_, line)) = seen.iter().find(|(s, _)| s == ARKIT[k]) {
                return Err(ParseError::new(
                    at,
                    format!("{} is cued twice (first on line {line})", ARKIT[k]),
                ));
            }
            seen.push((ARKIT[k].to_string(), i + 1));
            ARKIT[k].to_string()
        };
        if let Some(prev) = cues.last() {
            if start_s < prev.end_s {
                return Err(ParseError::new(
                    at,
                    format!(
                        "{shape} starts at {start_s} s, before the cue before it ends ({} s)",
                        prev.end_s
                    ),
                ));
            }
        }
        cues.push(Cue {
            start_s,
            end_s,
            shape,
            weight,
        });
    }
    if cues.len() < 2 {
        return Err(ParseError::new(
            "end of file",
            "no shape cues after the neutral row",
        ));
    }
    Ok(cues)
}

/// How one cue was found.
#[derive(Debug, Clone, PartialEq)]
pub enum Found {
    /// Its hold was found.
    Hold {
        /// When the actor reached half the hold's movement, s.
        onset_s: f64,
        /// Seconds from the cue's start to the onset (positive: late).
        offset_s: f64,
        /// Seconds the hold stayed at 70% of its peak or more.
        held_s: f64,
        /// The largest marker displacement of the fitted shape, mm, and that marker.
        peak_mm: f64,
        /// Marker with the largest displacement.
        marker: String,
        /// How clearly: the peak over the neutral hold's largest sustained movement (its noise).
        clarity: f64,
    },
    /// No sustained movement within [`TIMING_S`] of the cue: the shape is left at zero.
    Nothing,
}

/// One cue's outcome.
#[derive(Debug, Clone, PartialEq)]
pub struct CueReport {
    /// The cue.
    pub cue: Cue,
    /// What was found.
    pub found: Found,
}

/// A fitted ROM rig and how each shape was found.
#[derive(Debug, Clone)]
pub struct RomReport {
    /// The rig (the cued shapes, in ARKit order; shapes not found have a zero basis).
    pub rig: Rig,
    /// Per cue (sheet order).
    pub cues: Vec<CueReport>,
    /// Movement threshold used, mm.
    pub threshold_mm: f64,
    /// Notes for the user (stable markers chosen, markers never seen, ...).
    pub notes: Vec<String>,
}

impl RomReport {
    /// Cues with nothing found.
    pub fn missing(&self) -> impl Iterator<Item = &CueReport> {
        self.cues.iter().filter(|c| c.found == Found::Nothing)
    }
}

/// Smallest sustained movement (mm) counted as a hold, whatever the noise.
pub const MIN_MOVEMENT_MM: f64 = 0.4;

/// Fits a rig from a ROM take and its cue sheet. `stable`: stable marker labels (or globs), or
/// `None` to find them by label or rigidity.
pub fn fit_rom(take: &Take, cues: &[Cue], stable: Option<&[String]>) -> Result<RomReport> {
    let bad = |what: String| Err(Error::Usage(what));
    let Some(neutral_cue) = cues.first().filter(|c| c.shape == NEUTRAL) else {
        return bad("the cue sheet must start with the neutral hold".into());
    };
    let last = cues.last().map_or(0.0, |c| c.end_s);
    let dur = take.duration_s();
    if dur + 1e-9 < last {
        let first_out = cues
            .iter()
            .find(|c| c.end_s > dur)
            .map(|c| format!("{} at {:.1} s", c.shape, c.start_s))
            .unwrap_or_default();
        return bad(format!(
            "the take is {dur:.1} s long but its cue sheet runs to {last:.1} s: the take stops before the cue for {first_out}"
        ));
    }
    let rate = take.rate_hz;
    let labels = take.labels.clone();
    let (m, frames) = (take.markers(), take.frames());
    let mut notes = Vec::new();
    let (_, st_idx) = crate::stabilise::pick_stable(stable, &labels, &[take], &mut notes)
        .map_err(Error::Usage)?;
    // Clean and stabilise, as analysis does.
    let mut tk = take.clone();
    let spikes = remove_spikes(&mut tk, 4.0);
    fill_gaps(&mut tk, (0.1 * rate).round() as usize);
    if spikes > 0 {
        notes.push(format!("{spikes} single-frame spikes removed"));
    }
    let reference = (0..frames)
        .find_map(|f| {
            st_idx
                .iter()
                .map(|&i| tk.point(f, i))
                .collect::<Option<Vec<_>>>()
        })
        .ok_or_else(|| Error::Usage("no frame of the take shows every stable marker".into()))?;
    let mut st = Stabiliser::new(st_idx.clone(), reference);
    stabilise_take(&mut tk, &mut st);

    // The neutral face: per coordinate, the median over the neutral hold.
    let frame_of = |t: f64| ((t * rate).round().max(0.0) as usize).min(frames);
    let (n0, n1) = (frame_of(neutral_cue.start_s), frame_of(neutral_cue.end_s));
    let mut neutral = vec![0f64; 3 * m];
    let mut col = Vec::with_capacity(n1.saturating_sub(n0));
    for mk in 0..m {
        col.clear();
        col.extend((n0..n1).filter_map(|f| tk.point(f, mk)));
        if col.is_empty() {
            return bad(format!(
                "marker {} is not seen during the neutral hold ({:.1}-{:.1} s)",
                labels[mk], neutral_cue.start_s, neutral_cue.end_s
            ));
        }
        for ax in 0..3 {
            let mut v: Vec<f64> = col.iter().map(|p| p[ax] as f64).collect();
            neutral[3 * mk + ax] = median(&mut v);
        }
    }

    // Movement: per frame, the largest marker displacement from neutral, after a 0.1 s moving
    // average of each coordinate.
    let win = ((0.1 * rate).round() as usize).max(1);
    let mut disp = vec![f32::NAN; frames * 3 * m];
    for f in 0..frames {
        for mk in 0..m {
            if let Some(p) = tk.point(f, mk) {
                for ax in 0..3 {
                    disp[(f * m + mk) * 3 + ax] = (p[ax] as f64 - neutral[3 * mk + ax]) as f32;
                }
            }
        }
    }
    let mut moving = vec![0f64; frames];
    {
        let mut acc = vec![0f64; 3 * m];
        let mut cnt = vec![0u32; 3 * m];
        let half = win / 2;
        // Sliding window [f - half, f + half].
        let add = |f: usize, sign: f64, acc: &mut [f64], cnt: &mut [u32]| {
            for i in 0..3 * m {
                let v = disp[f * 3 * m + i];
                if v.is_finite() {
                    acc[i] += sign * v as f64;
                    if sign > 0.0 {
                        cnt[i] += 1;
                    } else {
                        cnt[i] -= 1;
                    }
                }
            }
        };
        for f in 0..(half + 1).min(frames) {
            add(f, 1.0, &mut acc, &mut cnt);
        }
        for (f, mv) in moving.iter_mut().enumerate() {
            let mut best = 0f64;
            for mk in 0..m {
                let mut s = 0.0;
                for ax in 0..3 {
                    let i = 3 * mk + ax;
                    if cnt[i] == 0 {
                        s = f64::NAN;
                        break;
                    }
                    let a = acc[i] / cnt[i] as f64;
                    s += a * a;
                }
                if s.is_finite() {
                    best = best.max(s.sqrt());
                }
            }
            *mv = best;
            if f + half + 1 < frames {
                add(f + half + 1, 1.0, &mut acc, &mut cnt);
            }
            if f >= half {
                add(f - half, -1.0, &mut acc, &mut cnt);
            }
        }
    }
    // Sustained movement: the smallest over 0.4 s around each frame (a blink is shorter).
    let er = ((0.2 * rate).round() as usize).max(1);
    let sustained: Vec<f64> = (0..frames)
        .map(|f| {
            moving[f.saturating_sub(er)..(f + er + 1).min(frames)]
                .iter()
                .copied()
                .fold(f64::INFINITY, f64::min)
        })
        .collect();
    // The noise floor: the neutral hold's sustained movement (its 95th percentile).
    let floor = {
        let mut v: Vec<f64> = sustained[n0.min(frames)..n1.max(n0 + 1).min(frames)].to_vec();
        v.sort_by(f64::total_cmp);
        v.get(v.len() * 95 / 100).copied().unwrap_or(0.0)
    };
    let threshold = (2.0 * floor).max(MIN_MOVEMENT_MM);

    // Events: runs above the threshold, cut where the movement dips below 60% of the peaks
    // either side (one hold into the next).
    let mut events: Vec<(usize, usize)> = Vec::new();
    let mut f = n1;
    while f < frames {
        if sustained[f] <= threshold {
            f += 1;
            continue;
        }
        let s0 = f;
        while f < frames && sustained[f] > threshold {
            f += 1;
        }
        split_run(&sustained, s0, f, &mut events);
    }
    // A hold lasts; a twitch does not.
    events.retain(|e| e.1 - e.0 >= (0.25 * rate) as usize);
    // A blink or a twitch inside a hold cuts it in two: join pieces close in time that hold the
    // same pattern.
    let pattern = |e: &(usize, usize)| {
        let peak = sustained[e.0..e.1].iter().copied().fold(0.0, f64::max);
        let mut v = vec![0f64; 3 * m];
        for g in (e.0..e.1).filter(|&g| sustained[g] >= 0.7 * peak) {
            for (i, x) in v.iter_mut().enumerate() {
                let d = disp[g * 3 * m + i];
                if d.is_finite() {
                    *x += d as f64;
                }
            }
        }
        let n = v.iter().map(|x| x * x).sum::<f64>().sqrt().max(1e-12);
        v.iter_mut().for_each(|x| *x /= n);
        v
    };
    let join = (0.4 * rate) as usize;
    let mut joined: Vec<(usize, usize)> = Vec::with_capacity(events.len());
    for e in events {
        if let Some(last) = joined.last_mut() {
            if e.0 - last.1 <= join {
                let (a, b) = (pattern(last), pattern(&e));
                if a.iter().zip(&b).map(|(x, y)| x * y).sum::<f64>() > 0.9 {
                    last.1 = e.1;
                    continue;
                }
            }
        }
        joined.push(e);
    }
    let events = joined;
    let centre = |e: &(usize, usize)| {
        // The centre of the part at or above 70% of the event's peak.
        let peak = sustained[e.0..e.1].iter().copied().fold(0.0, f64::max);
        let on: Vec<usize> = (e.0..e.1).filter(|&g| sustained[g] >= 0.7 * peak).collect();
        (on[0] + on[on.len() - 1]) as f64 / 2.0 / rate
    };
    let shape_cues: Vec<&Cue> = cues[1..].iter().collect();
    let mut events = events;
    let mut tried = vec![false; shape_cues.len()];
    let min_len = (0.25 * rate) as usize;
    let matched = loop {
        let centres: Vec<f64> = events.iter().map(centre).collect();
        let mut matched = match_events(&shape_cues, &centres, 0.0);
        // Once more, with the actor's usual lateness taken out.
        let mut offs: Vec<f64> = matched
            .iter()
            .enumerate()
            .filter_map(|(k, e)| e.map(|e| centres[e] - mid(shape_cues[k])))
            .collect();
        if !offs.is_empty() {
            let usual = median(&mut offs);
            matched = match_events(&shape_cues, &centres, usual);
        }
        // A cue left without an event, beside a neighbour's event that reaches into its time:
        // one hold may have run into the next. Cut that event where its pattern changes.
        let mut cut = None;
        for k in 0..shape_cues.len() {
            if matched[k].is_some() || tried[k] {
                continue;
            }
            tried[k] = true;
            let c = shape_cues[k];
            let (wa, wb) = ((c.start_s - TIMING_S) * rate, (c.end_s + TIMING_S) * rate);
            for j in [k.wrapping_sub(1), k + 1] {
                let Some(Some(e)) = matched.get(j) else {
                    continue;
                };
                let (a, b) = events[*e];
                if (b as f64) <= wa || (a as f64) >= wb {
                    continue;
                }
                if let Some(at) = change_point(&disp, 3 * m, a, b, min_len, threshold) {
                    cut = Some((*e, at));
                    break;
                }
            }
            if cut.is_some() {
                break;
            }
        }
        match cut {
            Some((e, at)) => {
                let (a, b) = events[e];
                events.splice(e..e + 1, [(a, at), (at, b)]);
            }
            None => break matched,
        }
    };

    let mut basis_of: Vec<(String, Vec<f64>)> = Vec::new();
    let mut reports = vec![CueReport {
        cue: neutral_cue.clone(),
        found: Found::Hold {
            onset_s: neutral_cue.start_s,
            offset_s: 0.0,
            held_s: neutral_cue.end_s - neutral_cue.start_s,
            peak_mm: 0.0,
            marker: String::new(),
            clarity: 0.0,
        },
    }];
    let mut col32: Vec<f64> = Vec::new();
    for (k, cue) in shape_cues.iter().enumerate() {
        let Some(e) = matched[k] else {
            reports.push(CueReport {
                cue: (*cue).clone(),
                found: Found::Nothing,
            });
            basis_of.push((cue.shape.clone(), vec![0.0; 3 * m]));
            continue;
        };
        let (a, b) = events[e];
        let peak = sustained[a..b].iter().copied().fold(0.0, f64::max);
        let plateau: Vec<usize> = (a..b).filter(|&g| sustained[g] >= 0.7 * peak).collect();
        let onset = (a.saturating_sub(er)..b)
            .find(|&g| moving[g] >= 0.5 * peak)
            .unwrap_or(a);
        let mut basis = vec![0.0; 3 * m];
        for (i, bv) in basis.iter_mut().enumerate() {
            col32.clear();
            col32.extend(
                plateau
                    .iter()
                    .map(|&g| disp[g * 3 * m + i])
                    .filter(|v| v.is_finite())
                    .map(|v| v as f64),
            );
            if !col32.is_empty() {
                *bv = median(&mut col32) / cue.weight;
            }
        }
        let (peak_mm, marker) = (0..m)
            .map(|mk| {
                let p = &basis[3 * mk..3 * mk + 3];
                ((p[0] * p[0] + p[1] * p[1] + p[2] * p[2]).sqrt(), mk)
            })
            .fold((0.0, 0), |acc, x| if x.0 > acc.0 { x } else { acc });
        reports.push(CueReport {
            cue: (*cue).clone(),
            found: Found::Hold {
                onset_s: onset as f64 / rate,
                offset_s: onset as f64 / rate - cue.start_s,
                held_s: plateau.len() as f64 / rate,
                peak_mm,
                marker: labels[marker].clone(),
                clarity: peak / floor.max(1e-3),
            },
        });
        basis_of.push((cue.shape.clone(), basis));
    }
    basis_of.sort_by_key(|(s, _)| crate::shapes::index(s).unwrap_or(usize::MAX));
    let (shapes, basis): (Vec<String>, Vec<Vec<f64>>) = basis_of.into_iter().unzip();
    let rig = Rig {
        format: FORMAT.into(),
        version: 1,
        units: "mm".into(),
        markers: labels.clone(),
        neutral,
        shapes,
        basis,
        stable_markers: st_idx.iter().map(|&i| labels[i].clone()).collect(),
    };
    rig.validate()
        .map_err(|e| Error::Other(format!("the fitted rig is invalid: {e}")))?;
    Ok(RomReport {
        rig,
        cues: reports,
        threshold_mm: threshold,
        notes,
    })
}

fn mid(c: &Cue) -> f64 {
    (c.start_s + c.end_s) / 2.0
}

fn median(v: &mut [f64]) -> f64 {
    v.sort_by(f64::total_cmp);
    let n = v.len();
    if n % 2 == 1 {
        v[n / 2]
    } else {
        (v[n / 2 - 1] + v[n / 2]) / 2.0
    }
}

/// Cuts the run `[a, b)` of `s` at every valley lower than 60% of the highest points either
/// side of it, pushing the pieces.
fn split_run(s: &[f64], a: usize, b: usize, out: &mut Vec<(usize, usize)>) {
    if b <= a {
        return;
    }
    // Lowest point strictly inside with a higher point on both sides.
    let mut best: Option<(usize, f64)> = None;
    let mut left_max = vec![0f64; b - a];
    let mut m = 0f64;
    for i in a..b {
        m = m.max(s[i]);
        left_max[i - a] = m;
    }
    let mut right = 0f64;
    for i in (a..b).rev() {
        right = right.max(s[i]);
        if i > a && i + 1 < b {
            let side = left_max[i - a].min(right);
            if s[i] < 0.6 * side {
                let depth = s[i] / side;
                if best.is_none_or(|(_, d)| depth < d) {
                    best = Some((i, depth));
                }
            }
        }
    }
    match best {
        Some((i, _)) => {
            split_run(s, a, i, out);
            split_run(s, i + 1, b, out);
        }
        None => out.push((a, b)),
    }
}

/// Where the frames `[a, b)` of `disp` (rows of `w` values) are best told apart as two holds of
/// different shapes: the cut that leaves the least squared spread about each part's mean, if
/// both parts last `min_len` frames, each moves a marker `min_mm` or more, and their means point
/// in clearly different directions over the coordinates that move.
fn change_point(
    disp: &[f32],
    w: usize,
    a: usize,
    b: usize,
    min_len: usize,
    min_mm: f64,
) -> Option<usize> {
    if b < a + 2 * min_len {
        return None;
    }
    let row = |g: usize| {
        disp[g * w..(g + 1) * w]
            .iter()
            .map(|&v| if v.is_finite() { v as f64 } else { 0.0 })
    };
    let mut total = vec![0f64; w];
    for g in a..b {
        for (t, v) in total.iter_mut().zip(row(g)) {
            *t += v;
        }
    }
    let mut left = vec![0f64; w];
    let mut best: Option<(usize, f64)> = None;
    for c in a + 1..b {
        for (l, v) in left.iter_mut().zip(row(c - 1)) {
            *l += v;
        }
        if c < a + min_len || c > b - min_len {
            continue;
        }
        let (n1, n2) = ((c - a) as f64, (b - c) as f64);
        let gain = left.iter().map(|x| x * x).sum::<f64>() / n1
            + left
                .iter()
                .zip(&total)
                .map(|(l, t)| (t - l) * (t - l))
                .sum::<f64>()
                / n2;
        if best.is_none_or(|(_, g)| gain > g) {
            best = Some((c, gain));
        }
    }
    let (c, _) = best?;
    let mut right = vec![0f64; w];
    for g in c..b {
        for (r, v) in right.iter_mut().zip(row(g)) {
            *r += v;
        }
    }
    let (n1, n2) = ((c - a) as f64, (b - c) as f64);
    let l: Vec<f64> = (0..w).map(|i| (total[i] - right[i]) / n1).collect();
    let r: Vec<f64> = right.iter().map(|x| x / n2).collect();
    // Each part moves a marker by `min_mm`, and they differ where the face moves (not in noise).
    let largest = |v: &[f64]| {
        v.chunks_exact(3)
            .map(|p| (p[0] * p[0] + p[1] * p[1] + p[2] * p[2]).sqrt())
            .fold(0.0, f64::max)
    };
    if largest(&l) < min_mm || largest(&r) < min_mm {
        return None;
    }
    let (mut dot, mut ll, mut rr) = (0.0, 0.0, 0.0);
    for (x, y) in l.iter().zip(&r) {
        if x.abs().max(y.abs()) > 0.5 * min_mm {
            dot += x * y;
            ll += x * x;
            rr += y * y;
        }
    }
    let norm = (ll * rr).sqrt();
    (norm > 0.0 && dot / norm < 0.95).then_some(c)
}

/// Matches cues to events in order (each at most once), an event's centre within the cue's
/// hold widened by [`TIMING_S`] either side (shifted by the actor's `usual` lateness); cost: how
/// far the centre is from the cue's, a cue or event left out costs more than any match.
fn match_events(cues: &[&Cue], centres: &[f64], usual: f64) -> Vec<Option<usize>> {
    let (n, k) = (cues.len(), centres.len());
    let skip = 4.0 * TIMING_S;
    let fits = |c: &Cue, t: f64| t >= c.start_s - TIMING_S && t <= c.end_s + TIMING_S;
    // dp[i][j]: best cost of the first i cues with the first j events.
    let mut dp = vec![vec![f64::INFINITY; k + 1]; n + 1];
    let mut how = vec![vec![0u8; k + 1]; n + 1];
    dp[0][0] = 0.0;
    for i in 0..=n {
        for j in 0..=k {
            let here = dp[i][j];
            if !here.is_finite() {
                continue;
            }
            if i < n && here + skip < dp[i + 1][j] {
                dp[i + 1][j] = here + skip;
                how[i + 1][j] = 1;
            }
            if j < k && here + skip < dp[i][j + 1] {
                dp[i][j + 1] = here + skip;
                how[i][j + 1] = 2;
            }
            if i < n && j < k && fits(cues[i], centres[j]) {
                let c = here + (centres[j] - mid(cues[i]) - usual).abs();
                if c < dp[i + 1][j + 1] {
                    dp[i + 1][j + 1] = c;
                    how[i + 1][j + 1] = 3;
                }
            }
        }
    }
    let mut out = vec![None; n];
    let (mut i, mut j) = (n, k);
    while i > 0 || j > 0 {
        match how[i][j] {
            1 => i -= 1,
            2 => j -= 1,
            _ => {
                out[i - 1] = Some(j - 1);
                i -= 1;
                j -= 1;
            }
        }
    }
    out
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_sheet_reads_back_as_written() {
        let shapes: Vec<String> = ["jawOpen", "mouthSmileLeft"].map(String::from).to_vec();
        let (cues, len) = cue_sheet(&shapes, 1.5, 1.0);
        assert_eq!(cues.len(), 3);
        assert!((len - (NEUTRAL_S + 2.0 * 2.5 + 1.0)).abs() < 1e-9);
        assert_eq!(read_cues(&write_cues(&cues)).unwrap(), cues);
    }

    #[test]
    fn a_bad_sheet_is_named_by_line() {
        let e = read_cues("start_s,end_s,shape,weight\n0,3,neutral,0\n4,5,jawOpn,1\n").unwrap_err();
        assert!(e.to_string().contains("line 3"), "{e}");
        assert!(e.to_string().contains("jawOpen"), "{e}");
        let e = read_cues("start_s,end_s,shape,weight\n0,3,jawOpen,1\n").unwrap_err();
        assert!(e.to_string().contains("neutral"), "{e}");
        let e = read_cues(
            "start_s,end_s,shape,weight\n0,3,neutral,0\n4,5,jawOpen,1\n5.5,6,jawOpen,1\n",
        )
        .unwrap_err();
        assert!(e.to_string().contains("twice"), "{e}");
        let e =
            read_cues("start_s,end_s,shape,weight\n0,3,neutral,0\n2,5,jawOpen,1\n").unwrap_err();
        assert!(e.to_string().contains("before"), "{e}");
    }

    #[test]
    fn events_are_matched_in_order_and_a_missing_one_is_left_out() {
        let c: Vec<Cue> = (0..4)
            .map(|i| Cue {
                start_s: 4.0 + 2.5 * i as f64,
                end_s: 5.5 + 2.5 * i as f64,
                shape: ARKIT[i].into(),
                weight: 1.0,
            })
            .collect();
        let refs: Vec<&Cue> = c.iter().collect();
        // Cue 1 skipped; cue 2 late by 0.9 s, a stray event far from any cue.
        let centres = [4.9, 10.5, 12.4, 30.0];
        let m = match_events(&refs, &centres, 0.0);
        assert_eq!(m, vec![Some(0), None, Some(1), Some(2)]);
    }

    #[test]
    fn a_run_is_cut_at_a_deep_valley_only() {
        let s = [1.0, 5.0, 5.0, 2.0, 5.0, 5.0, 4.0, 4.5, 1.0];
        let mut out = Vec::new();
        split_run(&s, 0, s.len(), &mut out);
        assert_eq!(out, vec![(0, 3), (4, 9)]);
    }
}

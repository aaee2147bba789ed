//! The performer performs a range of motion (SPEC section 12): each cued shape held in turn,
//! the way an actor does it: reacting late (sometimes early, now and then by most of a second),
//! holding shorter than asked, not quite reaching the extreme, taking some of the other side and
//! of a neighbouring shape along, blinking, moving the head; filmed with the stage's noise,
//! occlusions and spikes.

use super::capture::HeadMotion;
use super::rand::Rand;
use super::{Performer, RATE_HZ};
use crate::formats::Take;
use crate::rig::rom::{Cue, NEUTRAL};
use crate::shapes::{idx as S, ARKIT, COUNT};

/// What the performer did for one cue.
#[derive(Debug, Clone, PartialEq)]
pub struct Hold {
    /// The cue's shape.
    pub shape: String,
    /// Seconds the hold started after the cue (negative: early).
    pub offset_s: f64,
    /// Seconds the hold lasted at its peak.
    pub held_s: f64,
    /// The weight reached.
    pub peak: f64,
    /// Shapes taken along, with their share of the peak.
    pub leaks: Vec<(String, f64)>,
    /// The performer missed this cue.
    pub skipped: bool,
}

/// A range-of-motion take with its ground truth.
#[derive(Debug, Clone)]
pub struct RomPerformance {
    /// The capture.
    pub take: Take,
    /// The weights that drove the face, per frame.
    pub weights: Vec<[f32; COUNT]>,
    /// Per shape cue, what the performer did.
    pub holds: Vec<Hold>,
}

struct Plan {
    shape: usize,
    on: f64,
    up: f64,
    top: f64,
    down: f64,
    peak: f64,
    leaks: Vec<(usize, f64)>,
}

impl Plan {
    fn level(&self, t: f64) -> f64 {
        let s = |x: f64| {
            let x = x.clamp(0.0, 1.0);
            x * x * (3.0 - 2.0 * x)
        };
        if t < self.on || t > self.top + self.down {
            0.0
        } else if t < self.on + self.up {
            s((t - self.on) / self.up)
        } else if t <= self.top {
            1.0
        } else {
            1.0 - s((t - self.top) / self.down)
        }
    }
}

/// The shape's other side (`...Left` with `...Right`), if it has one.
fn partner(k: usize) -> Option<usize> {
    let n = ARKIT[k];
    let other = if let Some(b) = n.strip_suffix("Left") {
        format!("{b}Right")
    } else if let Some(b) = n.strip_suffix("Right") {
        format!("{b}Left")
    } else {
        return None;
    };
    crate::shapes::index(&other)
}

/// The shape's family (`mouth`, `brow`, `eye`, ...): its name up to the first capital.
fn family(k: usize) -> &'static str {
    let n = ARKIT[k];
    &n[..n.find(|c: char| c.is_ascii_uppercase()).unwrap_or(n.len())]
}

impl Performer {
    /// Performs a cue sheet's range of motion, `length_s` long; the shapes in `skip` are cues
    /// the performer misses.
    pub fn perform_rom(&self, cues: &[Cue], length_s: f64, skip: &[String]) -> RomPerformance {
        let mut plans = Vec::new();
        let mut holds = Vec::new();
        for c in cues.iter().filter(|c| c.shape != NEUTRAL) {
            let Some(k) = crate::shapes::index(&c.shape) else {
                continue;
            };
            let mut r = Rand::derive(self.seed, &["rom", ARKIT[k]]);
            let offset = if r.f64() < 0.12 {
                // A cue noticed late, or anticipated.
                let big = r.range(0.6, 0.95);
                if r.f64() < 0.7 {
                    big
                } else {
                    -big
                }
            } else {
                (0.25 + 0.2 * r.normal()).clamp(-0.4, 0.7)
            };
            let hold = (c.end_s - c.start_s) * r.range(0.55, 1.0);
            let (up, down) = (r.range(0.15, 0.3), r.range(0.2, 0.35));
            let peak = c.weight * r.range(0.92, 1.0);
            let mut leaks = Vec::new();
            if let Some(p) = partner(k) {
                leaks.push((p, r.range(0.05, 0.2)));
            }
            let fam: Vec<usize> = (0..COUNT)
                .filter(|&j| j != k && Some(j) != partner(k) && family(j) == family(k))
                .collect();
            if !fam.is_empty() {
                leaks.push((fam[r.below(fam.len())], r.range(0.02, 0.1)));
            }
            let skipped = skip.iter().any(|s| s == ARKIT[k]);
            holds.push(Hold {
                shape: ARKIT[k].to_string(),
                offset_s: offset,
                held_s: hold,
                peak,
                leaks: leaks
                    .iter()
                    .map(|&(j, x)| (ARKIT[j].to_string(), x))
                    .collect(),
                skipped,
            });
            if !skipped {
                let on = c.start_s + offset;
                plans.push(Plan {
                    shape: k,
                    on,
                    up,
                    top: on + hold,
                    down,
                    peak,
                    leaks,
                });
            }
        }
        let mut rb = Rand::derive(self.seed, &["rom", "blinks"]);
        let mut blinks = Vec::new();
        let mut t = rb.range(1.0, 4.0);
        while t < length_s {
            blinks.push((t, rb.range(0.15, 0.3)));
            t += rb.range(2.5, 6.0);
        }
        let blink = |t: f64| {
            blinks
                .iter()
                .filter(|&&(s, l)| t >= s && t <= s + l)
                .map(|&(s, l)| {
                    let x = (t - s) / l;
                    if x < 0.4 {
                        x / 0.4
                    } else {
                        (1.0 - x) / 0.6
                    }
                })
                .fold(0.0f64, f64::max)
        };
        let frames = (length_s * RATE_HZ).ceil() as usize;
        let mut rc = Rand::derive(self.seed, &["rom", "capture"]);
        let head = HeadMotion::new(&mut rc);
        let (take, weights, _, _) = self.film(frames, &mut rc, &head, |t| {
            let mut w = [0f32; COUNT];
            for p in &plans {
                let l = p.level(t);
                if l <= 0.0 {
                    continue;
                }
                w[p.shape] += (p.peak * l) as f32;
                for &(j, x) in &p.leaks {
                    w[j] += (p.peak * x * l) as f32;
                }
            }
            let b = blink(t) as f32;
            w[S::EYE_BLINK_L] = w[S::EYE_BLINK_L].max(b);
            w[S::EYE_BLINK_R] = w[S::EYE_BLINK_R].max(b);
            for v in w.iter_mut() {
                *v = v.clamp(0.0, 1.0);
            }
            w
        });
        RomPerformance {
            take,
            weights,
            holds,
        }
    }
}

/// Writes the performer's ROM into `dir/rom/`: `rom.c3d`, the cue sheet it followed
/// (`cues.csv`), the weights that drove the face (`rom.weights.csv`) and what it did per cue
/// (`holds.csv`). Returns the take's length, s.
pub fn write_rom(
    dir: &std::path::Path,
    performer: &Performer,
    cues: &[Cue],
    length_s: f64,
    skip: &[String],
) -> crate::Result<f64> {
    use crate::error::Error;
    let d = dir.join("rom");
    std::fs::create_dir_all(&d).map_err(|e| Error::write(&d, e))?;
    let p = performer.perform_rom(cues, length_s, skip);
    crate::formats::write_c3d_file(&d.join("rom.c3d"), &p.take)?;
    let sheet = d.join("cues.csv");
    std::fs::write(&sheet, crate::rig::rom::write_cues(cues))
        .map_err(|e| Error::write(&sheet, e))?;
    let cols: Vec<String> = ARKIT.iter().map(|s| s.to_string()).collect();
    super::write_frames_csv(
        &d.join("rom.weights.csv"),
        &cols,
        p.weights.len(),
        |f, row| row.extend_from_slice(&p.weights[f]),
    )?;
    let mut h = String::from("shape,offset_s,held_s,peak,skipped,leaks\n");
    for x in &p.holds {
        let leaks: Vec<String> = x.leaks.iter().map(|(s, v)| format!("{s}:{v:.3}")).collect();
        h.push_str(&format!(
            "{},{:.3},{:.3},{:.3},{},{}\n",
            x.shape,
            x.offset_s,
            x.held_s,
            x.peak,
            x.skipped,
            leaks.join(" ")
        ));
    }
    let hp = d.join("holds.csv");
    std::fs::write(&hp, h).map_err(|e| Error::write(&hp, e))?;
    Ok(p.take.duration_s())
}

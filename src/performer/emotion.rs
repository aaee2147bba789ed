//! Expression as motion, not poses: each emotion is a set of controls whose activation drifts
//! slowly, bursts on stressed syllables, and reshapes articulation; eyelids blink throughout.

use super::rand::Rand;
use super::speech::{vowel_stress, Articulation, TimedPhone};
use crate::shapes::{idx as S, COUNT};

/// The emotions the performer speaks with. `neutral` first.
pub const EMOTIONS: [&str; 4] = ["neutral", "happy", "angry", "sad"];

/// How an emotion looks and sounds.
#[derive(Debug, Clone)]
pub struct Style {
    /// Name.
    pub name: &'static str,
    /// Timing and articulation.
    pub articulation: Articulation,
    /// Controls held by the emotion and their typical level.
    pub levels: &'static [(usize, f32)],
    /// Controls that burst on stressed syllables, with their gain.
    pub bursts: &'static [(usize, f32)],
    /// Probability that a stressed vowel carries a burst.
    pub burst_prob: f64,
    /// How much a smile flattens lip rounding and widens the mouth's visemes.
    pub smile_interaction: f32,
}

/// The style of a named emotion.
pub fn style(name: &str) -> Option<Style> {
    let s = match name {
        "neutral" => Style {
            name: "neutral",
            articulation: Articulation {
                tempo: 1.0,
                stressed_lengthening: 1.1,
                pause_prob: 0.08,
                pause_s: 0.12,
                jaw: 1.0,
                precision: 1.0,
            },
            levels: &[],
            bursts: &[],
            burst_prob: 0.0,
            smile_interaction: 0.0,
        },
        "happy" => Style {
            name: "happy",
            articulation: Articulation {
                tempo: 0.93,
                stressed_lengthening: 1.2,
                pause_prob: 0.06,
                pause_s: 0.1,
                jaw: 1.08,
                precision: 1.0,
            },
            levels: &[
                (S::MOUTH_SMILE_L, 0.62),
                (S::MOUTH_SMILE_R, 0.56),
                (S::CHEEK_SQUINT_L, 0.42),
                (S::CHEEK_SQUINT_R, 0.38),
                (S::EYE_SQUINT_L, 0.25),
                (S::EYE_SQUINT_R, 0.25),
                (S::MOUTH_DIMPLE_L, 0.18),
                (S::MOUTH_DIMPLE_R, 0.15),
                (S::BROW_OUTER_UP_L, 0.14),
                (S::BROW_OUTER_UP_R, 0.12),
                (S::BROW_INNER_UP, 0.08),
            ],
            bursts: &[
                (S::MOUTH_SMILE_L, 0.3),
                (S::MOUTH_SMILE_R, 0.28),
                (S::CHEEK_SQUINT_L, 0.2),
                (S::CHEEK_SQUINT_R, 0.2),
                (S::BROW_OUTER_UP_L, 0.15),
                (S::BROW_OUTER_UP_R, 0.15),
            ],
            burst_prob: 0.5,
            smile_interaction: 0.5,
        },
        "angry" => Style {
            name: "angry",
            articulation: Articulation {
                tempo: 0.85,
                stressed_lengthening: 1.35,
                pause_prob: 0.1,
                pause_s: 0.08,
                jaw: 1.22,
                precision: 1.05,
            },
            levels: &[
                (S::BROW_DOWN_L, 0.66),
                (S::BROW_DOWN_R, 0.6),
                (S::NOSE_SNEER_L, 0.36),
                (S::NOSE_SNEER_R, 0.3),
                (S::EYE_SQUINT_L, 0.35),
                (S::EYE_SQUINT_R, 0.32),
                (S::MOUTH_UPPER_UP_L, 0.18),
                (S::MOUTH_UPPER_UP_R, 0.14),
                (S::MOUTH_STRETCH_L, 0.16),
                (S::MOUTH_STRETCH_R, 0.16),
                (S::MOUTH_FROWN_L, 0.14),
                (S::MOUTH_FROWN_R, 0.12),
                (S::JAW_FORWARD, 0.15),
                (S::MOUTH_PRESS_L, 0.12),
                (S::MOUTH_PRESS_R, 0.12),
            ],
            bursts: &[
                (S::BROW_DOWN_L, 0.3),
                (S::BROW_DOWN_R, 0.3),
                (S::NOSE_SNEER_L, 0.25),
                (S::NOSE_SNEER_R, 0.22),
                (S::MOUTH_UPPER_UP_L, 0.2),
                (S::MOUTH_UPPER_UP_R, 0.18),
            ],
            burst_prob: 0.7,
            smile_interaction: 0.0,
        },
        "sad" => Style {
            name: "sad",
            articulation: Articulation {
                tempo: 1.28,
                stressed_lengthening: 1.15,
                pause_prob: 0.22,
                pause_s: 0.25,
                jaw: 0.78,
                precision: 0.85,
            },
            levels: &[
                (S::BROW_INNER_UP, 0.62),
                (S::BROW_DOWN_L, 0.12),
                (S::BROW_DOWN_R, 0.12),
                (S::MOUTH_FROWN_L, 0.48),
                (S::MOUTH_FROWN_R, 0.42),
                (S::MOUTH_SHRUG_LOWER, 0.3),
                (S::MOUTH_ROLL_LOWER, 0.1),
                (S::MOUTH_PRESS_L, 0.1),
                (S::MOUTH_PRESS_R, 0.1),
                (S::EYE_BLINK_L, 0.18),
                (S::EYE_BLINK_R, 0.18),
                (S::EYE_LOOK_DOWN_L, 0.3),
                (S::EYE_LOOK_DOWN_R, 0.3),
            ],
            bursts: &[
                (S::BROW_INNER_UP, 0.25),
                (S::MOUTH_FROWN_L, 0.2),
                (S::MOUTH_FROWN_R, 0.18),
                (S::MOUTH_SHRUG_LOWER, 0.2),
            ],
            burst_prob: 0.25,
            smile_interaction: 0.0,
        },
        _ => return None,
    };
    Some(s)
}

/// A smooth random signal in [0, 1]: a sum of sinusoids with random periods of 0.8 to 5 s.
#[derive(Debug, Clone)]
pub struct Drift {
    parts: [(f64, f64, f64); 3],
}

impl Drift {
    /// A new drift.
    pub fn new(r: &mut Rand) -> Self {
        let mut parts = [(0.0, 0.0, 0.0); 3];
        for p in parts.iter_mut() {
            let period = r.range(0.8, 5.0);
            *p = (
                r.range(0.5, 1.0),
                std::f64::consts::TAU / period,
                r.range(0.0, std::f64::consts::TAU),
            );
        }
        Drift { parts }
    }

    /// Value at time `t`, in [0, 1].
    pub fn at(&self, t: f64) -> f64 {
        let (mut s, mut n) = (0.0, 0.0);
        for &(a, w, ph) in &self.parts {
            s += a * (w * t + ph).sin();
            n += a;
        }
        // Scaled so the signal uses most of [0, 1] rather than hovering at its middle.
        (0.5 + 0.5 * s / (0.6 * n)).clamp(0.0, 1.0)
    }
}

#[derive(Debug, Clone)]
struct Burst {
    onset: f64,
    amp: f32,
    tau: f64,
}

/// One take's expression over time (a function of time, so it can be evaluated anywhere).
#[derive(Debug, Clone)]
pub struct ExpressionTrack {
    style: Style,
    global: Drift,
    own: Vec<Drift>,
    bursts: Vec<Burst>,
    blinks: Vec<(f64, f64)>,
}

/// Blink closing time and opening time, seconds (a blink lasts 150 to 300 ms).
const BLINK_CLOSE_S: f64 = 0.07;

impl ExpressionTrack {
    /// A track for `style` over a take whose phones are `phones`, lasting `duration` seconds.
    pub fn new(style: Style, phones: &[TimedPhone], duration: f64, r: &mut Rand) -> Self {
        let global = Drift::new(r);
        let own = style.levels.iter().map(|_| Drift::new(r)).collect();
        let mut bursts = Vec::new();
        for p in phones {
            if vowel_stress(&p.label) == Some(1) && r.f64() < style.burst_prob {
                bursts.push(Burst {
                    onset: p.start - r.range(0.0, 0.06),
                    amp: r.range(0.5, 1.2) as f32,
                    tau: r.range(0.3, 0.6),
                });
            }
        }
        // Blinks: about 17 a minute, at irregular intervals, more often when speaking.
        let mut blinks = Vec::new();
        let mut t = r.range(0.2, 2.5);
        while t < duration {
            blinks.push((t, r.range(0.15, 0.3)));
            t += 0.5 + r.exponential(3.0);
        }
        ExpressionTrack {
            style,
            global,
            own,
            bursts,
            blinks,
        }
    }

    /// The emotion's style.
    pub fn style(&self) -> &Style {
        &self.style
    }

    /// Adds the expression's controls at time `t` to `w`.
    pub fn add_expression(&self, t: f64, w: &mut [f32; COUNT]) {
        let g = self.global.at(t);
        for (k, &(c, level)) in self.style.levels.iter().enumerate() {
            let d = 0.65 * g + 0.35 * self.own[k].at(t);
            w[c] += level * (0.25 + 1.0 * d as f32);
        }
        for b in &self.bursts {
            let dt = t - b.onset;
            if !(-0.1..3.0).contains(&dt) {
                continue;
            }
            let shape = if dt < 0.0 {
                0.0
            } else if dt < 0.08 {
                let u = dt / 0.08;
                u * u * (3.0 - 2.0 * u)
            } else {
                (-(dt - 0.08) / b.tau).exp()
            } as f32;
            for &(c, gain) in self.style.bursts {
                w[c] += gain * b.amp * shape;
            }
        }
    }

    /// Mean smile (0..1) at `t`, for the speech interaction.
    pub fn smile(&self, w: &[f32; COUNT]) -> f32 {
        0.5 * (w[S::MOUTH_SMILE_L] + w[S::MOUTH_SMILE_R]).min(2.0)
    }

    /// Blink closure (0..1) at `t`.
    pub fn blink(&self, t: f64) -> f32 {
        let mut v = 0.0f64;
        for &(start, len) in &self.blinks {
            let dt = t - start;
            if dt < 0.0 || dt > len {
                continue;
            }
            let c = if dt < BLINK_CLOSE_S {
                dt / BLINK_CLOSE_S
            } else {
                1.0 - (dt - BLINK_CLOSE_S) / (len - BLINK_CLOSE_S)
            };
            v = v.max(c.clamp(0.0, 1.0));
        }
        v as f32
    }
}

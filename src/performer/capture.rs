//! What a VICON-like stage adds: head motion, marker noise, occlusions, spikes.

use super::emotion::Drift;
use super::rand::Rand;
use crate::geometry::{rotation_ypr, Rigid};
use nalgebra::{Matrix3, Vector3};

/// Marker noise, mm (standard deviation per axis; optical systems report 0.1 to 0.3 mm).
pub const NOISE_MM: f64 = 0.2;

/// The actor's head motion over a take: slow sways plus nods with speech.
#[derive(Debug, Clone)]
pub struct HeadMotion {
    yaw: Drift,
    pitch: Drift,
    roll: Drift,
    tx: Drift,
    ty: Drift,
    tz: Drift,
    /// Head frame -> world (Z up, actor facing +Y, seated 1.2 m high).
    to_world: Rigid,
}

impl HeadMotion {
    /// A new motion.
    pub fn new(r: &mut Rand) -> Self {
        // World X = -head x, world Y = head z (forward), world Z = head y (up): a proper rotation.
        let m = Matrix3::new(-1.0, 0.0, 0.0, 0.0, 0.0, 1.0, 0.0, 1.0, 0.0);
        HeadMotion {
            yaw: Drift::new(r),
            pitch: Drift::new(r),
            roll: Drift::new(r),
            tx: Drift::new(r),
            ty: Drift::new(r),
            tz: Drift::new(r),
            to_world: Rigid {
                r: m,
                t: Vector3::new(
                    r.range(-50.0, 50.0),
                    r.range(-50.0, 50.0),
                    1200.0 + r.range(-20.0, 20.0),
                ),
            },
        }
    }

    /// Head pose at `t` (head frame -> world), with `nod` (0..1, e.g. jaw opening) adding a small pitch.
    pub fn pose(&self, t: f64, nod: f64) -> Rigid {
        let deg = std::f64::consts::PI / 180.0;
        let c = |d: &Drift| 2.0 * d.at(t) - 1.0;
        let r = rotation_ypr(
            4.0 * deg * c(&self.yaw),
            3.0 * deg * c(&self.pitch) + 1.5 * deg * nod,
            1.8 * deg * c(&self.roll),
        );
        let t_head = Vector3::new(4.0 * c(&self.tx), 3.0 * c(&self.ty), 4.0 * c(&self.tz));
        Rigid {
            r: self.to_world.r * r,
            t: self.to_world.r * t_head + self.to_world.t,
        }
    }
}

/// Occluded runs and spikes for one take.
#[derive(Debug, Clone, Default)]
pub struct Artifacts {
    /// (marker, first frame, frames) runs of NaN.
    pub occlusions: Vec<(usize, usize, usize)>,
    /// (frame, marker, offset mm) single-frame spikes.
    pub spikes: Vec<(usize, usize, [f32; 3])>,
}

impl Artifacts {
    /// Draws artifacts for a take of `frames` frames at `rate` Hz; `weight(m)` says how often
    /// marker `m` is lost (inner lips and lids more than the forehead).
    pub fn draw(
        r: &mut Rand,
        frames: usize,
        rate: f64,
        markers: usize,
        weight: impl Fn(usize) -> f64,
    ) -> Self {
        let secs = frames as f64 / rate;
        let total: f64 = (0..markers).map(&weight).sum();
        let pick = |r: &mut Rand| {
            let mut u = r.f64() * total;
            for m in 0..markers {
                u -= weight(m);
                if u <= 0.0 {
                    return m;
                }
            }
            markers - 1
        };
        let mut a = Artifacts::default();
        for _ in 0..r.poisson(0.5 * secs) {
            let m = pick(r);
            let u = r.f64();
            let len = if u < 0.7 {
                2 + r.below(14)
            } else if u < 0.95 {
                15 + r.below(45)
            } else {
                60 + r.below(180)
            };
            let start = r.below(frames.max(1));
            a.occlusions.push((m, start, len.min(frames - start)));
        }
        for _ in 0..r.poisson(0.08 * secs) {
            let m = pick(r);
            let f = r.below(frames.max(1));
            let mag = r.range(4.0, 12.0) as f32;
            let dir = [r.normal() as f32, r.normal() as f32, r.normal() as f32];
            let n = (dir[0] * dir[0] + dir[1] * dir[1] + dir[2] * dir[2])
                .sqrt()
                .max(1e-6);
            a.spikes
                .push((f, m, [dir[0] / n * mag, dir[1] / n * mag, dir[2] / n * mag]));
        }
        a
    }
}

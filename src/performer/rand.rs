//! The performer's seeded random numbers (Xoshiro256++: the same seed, the same corpus).

use rand::{RngExt, SeedableRng};
use rand_xoshiro::Xoshiro256PlusPlus;

/// A seeded generator with the few distributions the performer needs.
#[derive(Debug, Clone)]
pub struct Rand(Xoshiro256PlusPlus);

impl Rand {
    /// A generator for `seed`.
    pub fn new(seed: u64) -> Self {
        Rand(Xoshiro256PlusPlus::seed_from_u64(seed))
    }

    /// A generator for a named part of the work, independent of the order parts are made in.
    pub fn derive(seed: u64, parts: &[&str]) -> Self {
        let mut h = seed ^ 0x9E37_79B9_7F4A_7C15;
        for p in parts {
            for b in p.bytes() {
                h = splitmix(h ^ b as u64);
            }
            h = splitmix(h ^ 0xFF);
        }
        Rand::new(h)
    }

    /// Uniform in [0, 1).
    pub fn f64(&mut self) -> f64 {
        self.0.random::<f64>()
    }

    /// Uniform in [lo, hi).
    pub fn range(&mut self, lo: f64, hi: f64) -> f64 {
        lo + (hi - lo) * self.f64()
    }

    /// Uniform integer in [0, n).
    pub fn below(&mut self, n: usize) -> usize {
        ((self.f64() * n as f64) as usize).min(n.saturating_sub(1))
    }

    /// Standard normal (Box-Muller).
    pub fn normal(&mut self) -> f64 {
        let u1 = self.f64().max(1e-300);
        let u2 = self.f64();
        (-2.0 * u1.ln()).sqrt() * (std::f64::consts::TAU * u2).cos()
    }

    /// Exponential with the given mean.
    pub fn exponential(&mut self, mean: f64) -> f64 {
        -mean * (1.0 - self.f64()).max(1e-300).ln()
    }

    /// Poisson count with the given mean (small means).
    pub fn poisson(&mut self, mean: f64) -> usize {
        let l = (-mean).exp();
        let (mut k, mut p) = (0, 1.0);
        loop {
            p *= self.f64();
            if p <= l || k > 10_000 {
                return k;
            }
            k += 1;
        }
    }
}

fn splitmix(mut z: u64) -> u64 {
    z = z.wrapping_add(0x9E37_79B9_7F4A_7C15);
    z = (z ^ (z >> 30)).wrapping_mul(0xBF58_476D_1CE4_E5B9);
    z = (z ^ (z >> 27)).wrapping_mul(0x94D0_49BB_1331_11EB);
    z ^ (z >> 31)
}

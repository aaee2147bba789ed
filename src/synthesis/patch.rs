//! Patch-based sampling (Liang et al., "Real-time texture synthesis by patch-based sampling",
//! ACM TOG 2001), as the paper's section 5 applies it to expression trajectories, and exactly as
//! SPEC section 1 fixes it:
//!
//! - candidates: every start `s` whose whole patch lies inside one take (never across a seam);
//! - `D(s) = sum_{j<w_E} |S[s+j] - Y_tail[j]|^2` over the output's last `w_E` frames;
//!   threshold `eps^2 * sum_{j<w_E} |Y_tail[j]|^2`;
//! - pick uniformly among `{s : D(s) < threshold}` with the seeded RNG; if none, take argmin D;
//! - feather: `Y[end - w_E + j] = (1 - a_j) Y + a_j S[s + j]`, `a_j = (j + 1) / (w_E + 1)`;
//!   append the rest of the patch; the first patch is a random one.
//!
//! It is a stream: [`PatchSampler::next_frame`] returns the next frame, forever, in fixed memory.
//! Everything is allocated in [`PatchSampler::new`]; after that no call allocates, locks or
//! blocks. The candidate search for the next patch is spread evenly over the frames of the
//! current one (its boundary zone is final as soon as the patch is laid down), so every frame
//! costs about the same: no spike every `w_B - w_E` frames for the live thread to absorb.

use rand::{RngExt, SeedableRng};
use rand_xoshiro::Xoshiro256PlusPlus;
use std::sync::Arc;

/// Patch size in frames (the paper's value, at 120 Hz).
pub const PATCH: usize = 30;
/// Boundary zone in frames (the paper's value).
pub const BOUNDARY: usize = 5;
/// Tolerance extent (the paper's value), relative to the RMS of the output boundary zone.
pub const TOLERANCE: f64 = 0.03;

/// Sampling parameters.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct PatchParams {
    /// Patch size `w_B`, frames.
    pub patch: usize,
    /// Boundary zone `w_E`, frames.
    pub boundary: usize,
    /// Tolerance `eps`.
    pub tolerance: f64,
}

impl Default for PatchParams {
    fn default() -> Self {
        PatchParams {
            patch: PATCH,
            boundary: BOUNDARY,
            tolerance: TOLERANCE,
        }
    }
}

/// Why a sampler cannot be built.
#[derive(Debug, Clone, PartialEq, Eq, thiserror::Error)]
pub enum PatchError {
    /// Parameters that make no patch.
    #[error("patch {patch} and boundary {boundary}: need 1 <= boundary < patch")]
    Params {
        /// Patch size.
        patch: usize,
        /// Boundary zone.
        boundary: usize,
    },
    /// No take is as long as a patch.
    #[error("no take has {0} frames, the length of one patch")]
    TooShort(usize),
    /// A coordinate is not finite.
    #[error("a source coordinate is not finite")]
    NotFinite,
}

/// Counters a sampler keeps.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq)]
pub struct PatchStats {
    /// Frames emitted.
    pub frames: u64,
    /// Patches laid down after the first.
    pub patches: u64,
    /// Patches for which no candidate qualified (nearest taken instead): "stuck".
    pub stuck: u64,
}

/// A streaming patch sampler over one emotion's trajectories.
#[derive(Debug, Clone)]
pub struct PatchSampler {
    dims: usize,
    p: PatchParams,
    /// Read only, and shared by every sampler over the same takes ([`TABLES`]).
    t: Arc<Tables>,
    cur: Vec<f64>,
    cur_start: u32,
    first: bool,
    pos: usize,
    tail: Vec<f64>,
    threshold: f64,
    scan: usize,
    per_frame: usize,
    best: (f64, u32),
    qualified: Vec<u32>,
    rng: Xoshiro256PlusPlus,
    stats: PatchStats,
}

/// The source and candidates of the samplers alive, so the actors of one model (each a sampler
/// per emotion, seeded apart) hold one copy rather than one each: 10,262 frames an emotion in
/// the built-in model, 0.33 MB with the candidates, which a thread's actors each scanned from
/// their own copy every tick. Taken when a sampler is made, never on the synthesis thread.
static TABLES: crate::interned::Registry<Tables> = crate::interned::Registry::new();

/// Every take's frames end to end, and every patch start.
#[derive(Debug)]
struct Tables {
    source: Box<[f64]>,
    candidates: Box<[u32]>,
}

impl Tables {
    /// Bit for bit: the same takes, the same patch length.
    fn same(&self, o: &Tables) -> bool {
        self.source.len() == o.source.len()
            && self
                .source
                .iter()
                .zip(&o.source)
                .all(|(a, b)| a.to_bits() == b.to_bits())
            && self.candidates == o.candidates
    }
}

impl PatchSampler {
    /// A sampler over `takes` (each a list of `dims`-dimensional frames), seeded.
    pub fn new(
        takes: &[Vec<Vec<f64>>],
        dims: usize,
        p: PatchParams,
        seed: u64,
    ) -> Result<Self, PatchError> {
        if p.boundary == 0 || p.boundary >= p.patch {
            return Err(PatchError::Params {
                patch: p.patch,
                boundary: p.boundary,
            });
        }
        let mut source = Vec::new();
        let mut candidates = Vec::new();
        let mut offset = 0usize;
        for t in takes {
            for f in t {
                if f.len() != dims || f.iter().any(|v| !v.is_finite()) {
                    return Err(PatchError::NotFinite);
                }
                source.extend_from_slice(f);
            }
            if t.len() >= p.patch {
                candidates.extend((offset..=offset + t.len() - p.patch).map(|s| s as u32));
            }
            offset += t.len();
        }
        if candidates.is_empty() {
            return Err(PatchError::TooShort(p.patch));
        }
        let t = TABLES.share(
            Tables {
                source: source.into(),
                candidates: candidates.into(),
            },
            Tables::same,
        );
        let emit = p.patch - p.boundary;
        let mut s = PatchSampler {
            dims,
            p,
            qualified: Vec::with_capacity(t.candidates.len()),
            per_frame: t.candidates.len().div_ceil(emit),
            t,
            cur: vec![0.0; p.patch * dims],
            cur_start: 0,
            first: true,
            pos: 0,
            tail: vec![0.0; p.boundary * dims],
            threshold: 0.0,
            scan: 0,
            best: (f64::INFINITY, 0),
            rng: Xoshiro256PlusPlus::seed_from_u64(seed),
            stats: PatchStats::default(),
        };
        let k = s.rng.random_range(0..s.t.candidates.len());
        let start = s.t.candidates[k];
        s.lay_first(start);
        Ok(s)
    }

    /// Coordinate dimensions.
    pub fn dims(&self) -> usize {
        self.dims
    }

    /// Counters so far.
    pub fn stats(&self) -> PatchStats {
        self.stats
    }

    /// Number of candidate patch starts.
    pub fn candidates(&self) -> usize {
        self.t.candidates.len()
    }

    /// The source frame the next frame comes from, and whether it lies in a feathered overlap.
    pub fn upcoming(&self) -> (usize, bool) {
        (
            self.cur_start as usize + self.pos,
            !self.first && self.pos < self.p.boundary,
        )
    }

    /// Writes the next frame's coordinates into `out` (`dims` values). Allocates nothing.
    pub fn next_frame(&mut self, out: &mut [f64]) {
        let emit = self.p.patch - self.p.boundary;
        if self.pos == emit {
            self.finish_search();
            self.lay_next();
        }
        let d = self.dims;
        out[..d].copy_from_slice(&self.cur[self.pos * d..(self.pos + 1) * d]);
        self.pos += 1;
        self.stats.frames += 1;
        self.search(self.per_frame);
    }

    fn lay_first(&mut self, start: u32) {
        let d = self.dims;
        let s = start as usize * d;
        self.cur
            .copy_from_slice(&self.t.source[s..s + self.p.patch * d]);
        self.cur_start = start;
        self.first = true;
        self.pos = 0;
        self.begin_search();
    }

    /// The boundary zone of the current patch is final once laid: start searching for its successor.
    fn begin_search(&mut self) {
        let d = self.dims;
        let (pb, pe) = ((self.p.patch - self.p.boundary) * d, self.p.patch * d);
        self.tail.copy_from_slice(&self.cur[pb..pe]);
        let energy: f64 = self.tail.iter().map(|v| v * v).sum();
        self.threshold = self.p.tolerance * self.p.tolerance * energy;
        self.scan = 0;
        self.best = (f64::INFINITY, self.t.candidates[0]);
        self.qualified.clear();
    }

    fn search(&mut self, count: usize) {
        let d = self.dims;
        let w = self.p.boundary * d;
        let end = (self.scan + count).min(self.t.candidates.len());
        for k in self.scan..end {
            let s = self.t.candidates[k];
            let src = &self.t.source[s as usize * d..s as usize * d + w];
            let mut dist = 0.0;
            for (a, b) in src.iter().zip(&self.tail) {
                let e = a - b;
                dist += e * e;
            }
            if dist < self.threshold {
                // Capacity is the candidate count: never reallocates.
                self.qualified.push(s);
            }
            if dist < self.best.0 {
                self.best = (dist, s);
            }
        }
        self.scan = end;
    }

    fn finish_search(&mut self) {
        let rest = self.t.candidates.len() - self.scan;
        self.search(rest);
    }

    fn lay_next(&mut self) {
        let start = if self.qualified.is_empty() {
            self.stats.stuck += 1;
            self.best.1
        } else {
            let k = self.rng.random_range(0..self.qualified.len());
            self.qualified[k]
        };
        self.stats.patches += 1;
        let d = self.dims;
        let we = self.p.boundary;
        let s = start as usize * d;
        // Feathered overlap: the old boundary zone blends into the new patch's first frames.
        for j in 0..we {
            let a = (j + 1) as f64 / (we + 1) as f64;
            for k in 0..d {
                self.cur[j * d + k] =
                    (1.0 - a) * self.tail[j * d + k] + a * self.t.source[s + j * d + k];
            }
        }
        let rest = we * d..self.p.patch * d;
        self.cur[rest.clone()].copy_from_slice(&self.t.source[s + rest.start..s + rest.end]);
        self.cur_start = start;
        self.first = false;
        self.pos = 0;
        self.begin_search();
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn sine_takes() -> Vec<Vec<Vec<f64>>> {
        (0..4)
            .map(|t| {
                (0..200)
                    .map(|f| {
                        vec![
                            ((f + 37 * t) as f64 * 0.05).sin() + 3.0,
                            ((f * (t + 1)) as f64 * 0.03).cos(),
                        ]
                    })
                    .collect()
            })
            .collect()
    }

    #[test]
    fn never_crosses_a_take_seam() {
        let takes = sine_takes();
        let mut s = PatchSampler::new(&takes, 2, PatchParams::default(), 3).unwrap();
        let mut out = [0.0; 2];
        for _ in 0..10_000 {
            let (src, _) = s.upcoming();
            // Every emitted frame's source lies in the same take as its patch start.
            assert_eq!(src / 200, s.cur_start as usize / 200);
            s.next_frame(&mut out);
        }
        assert_eq!(s.stats().frames, 10_000);
        assert_eq!(s.stats().patches, (10_000 - 1) / 25);
    }

    #[test]
    fn samplers_over_the_same_takes_share_their_tables_and_not_their_stream() {
        let takes = sine_takes();
        let mut a = PatchSampler::new(&takes, 2, PatchParams::default(), 1).unwrap();
        let mut b = PatchSampler::new(&takes, 2, PatchParams::default(), 2).unwrap();
        assert!(Arc::ptr_eq(&a.t, &b.t));
        // Other takes: tables of their own.
        let mut other = takes.clone();
        other[0][0][0] += 1.0;
        let c = PatchSampler::new(&other, 2, PatchParams::default(), 1).unwrap();
        assert!(!Arc::ptr_eq(&a.t, &c.t));
        // Each its own seed's stream, as a sampler made alone gives it (frames taken in turn).
        let (mut sa, mut sb) = (Vec::new(), Vec::new());
        for _ in 0..500 {
            sa.extend(frames(&mut a, 1));
            sb.extend(frames(&mut b, 1));
        }
        assert_eq!(sa, seeded(&takes, 1, 500));
        assert_eq!(sb, seeded(&takes, 2, 500));
        assert_ne!(sa, sb);
    }

    /// The next `n` frames of a sampler.
    fn frames(s: &mut PatchSampler, n: usize) -> Vec<[f64; 2]> {
        let mut out = [0.0; 2];
        (0..n)
            .map(|_| {
                s.next_frame(&mut out);
                out
            })
            .collect()
    }

    /// The first `n` frames of a sampler over `takes` with this seed.
    fn seeded(takes: &[Vec<Vec<f64>>], seed: u64, n: usize) -> Vec<[f64; 2]> {
        frames(
            &mut PatchSampler::new(takes, 2, PatchParams::default(), seed).unwrap(),
            n,
        )
    }

    #[test]
    fn same_seed_same_stream() {
        let takes = sine_takes();
        let run = |seed| seeded(&takes, seed, 2000);
        assert_eq!(run(5), run(5));
        assert_ne!(run(5), run(6));
    }

    #[test]
    fn refuses_bad_params_and_short_takes() {
        let takes = sine_takes();
        assert!(PatchSampler::new(
            &takes,
            2,
            PatchParams {
                patch: 5,
                boundary: 5,
                tolerance: 0.03
            },
            1
        )
        .is_err());
        let short = vec![vec![vec![0.0, 0.0]; 10]];
        assert_eq!(
            PatchSampler::new(&short, 2, PatchParams::default(), 1).unwrap_err(),
            PatchError::TooShort(30)
        );
    }
}

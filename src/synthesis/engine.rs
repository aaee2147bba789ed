//! The expression engine: one patch sampler per emotion and the reconstruction from eigen-space
//! coordinates to marker displacement. `expressd synth` and the live daemon both run this.
//!
//! Contract: [`Engine::new`] allocates everything; [`Engine::step`] allocates nothing, takes no
//! lock and does no I/O, so the 120 Hz synthesis thread can call it every frame.

use super::patch::{PatchError, PatchParams, PatchSampler, PatchStats};
use crate::error::{Error, Result};
use crate::model::Model;

/// Samplers and reconstruction for a set of emotions of a model.
#[derive(Debug, Clone)]
pub struct Engine {
    emotions: Vec<String>,
    samplers: Vec<PatchSampler>,
    dims: usize,
    mean: Vec<f32>,
    basis: Vec<f32>,
    coords: Vec<f64>,
    disp: Vec<f32>,
}

/// A seed for one emotion's sampler, from the run's seed (independent of which other emotions run).
pub fn emotion_seed(seed: u64, emotion: &str) -> u64 {
    let mut h = seed ^ 0xA076_1D64_78BD_642F;
    for b in emotion.bytes() {
        h = (h ^ b as u64).wrapping_mul(0x100_0000_01B3);
    }
    h
}

impl Engine {
    /// An engine for `emotions` (each must be in the model), seeded.
    pub fn new(model: &Model, emotions: &[String], params: PatchParams, seed: u64) -> Result<Self> {
        let mut samplers = Vec::with_capacity(emotions.len());
        for e in emotions {
            let takes = model.emotions.get(e).ok_or_else(|| {
                Error::Usage(format!(
                    "the model has no emotion {e:?} (it has {:?})",
                    model.emotions.keys().collect::<Vec<_>>()
                ))
            })?;
            let coords: Vec<Vec<Vec<f64>>> = takes.takes.iter().map(|t| t.coords.clone()).collect();
            let s = PatchSampler::new(&coords, model.dims, params, emotion_seed(seed, e)).map_err(
                |err| match err {
                    PatchError::TooShort(n) => Error::Usage(format!(
                        "emotion {e:?}: {err}; the corpus is too small for patches of {n} frames"
                    )),
                    other => Error::Usage(format!("emotion {e:?}: {other}")),
                },
            )?;
            samplers.push(s);
        }
        let m3 = model.width();
        Ok(Engine {
            emotions: emotions.to_vec(),
            samplers,
            dims: model.dims,
            mean: model.mean.iter().map(|&v| v as f32).collect(),
            basis: model.basis.iter().flatten().map(|&v| v as f32).collect(),
            coords: vec![0.0; model.dims * emotions.len()],
            disp: vec![0.0; m3],
        })
    }

    /// The emotions, in the order `step` takes their intensities.
    pub fn emotions(&self) -> &[String] {
        &self.emotions
    }

    /// Eigen-space dimensions.
    pub fn dims(&self) -> usize {
        self.dims
    }

    /// Advances every sampler one frame and returns the displacement `sum_e I_e (mean + B^T c_e)`
    /// (face frame, model marker order, 3M values; in weight space, one weight per model shape). Samplers advance whatever the intensity, so
    /// an intensity curve scales a trajectory without changing it. Allocates nothing.
    pub fn step(&mut self, intensities: &[f32]) -> &[f32] {
        let d = self.dims;
        self.disp.fill(0.0);
        for (e, s) in self.samplers.iter_mut().enumerate() {
            let c = &mut self.coords[e * d..(e + 1) * d];
            s.next_frame(c);
            let w = intensities.get(e).copied().unwrap_or(0.0);
            if w == 0.0 {
                continue;
            }
            for (i, out) in self.disp.iter_mut().enumerate() {
                let mut v = self.mean[i];
                for (k, &ck) in c.iter().enumerate() {
                    v += self.basis[k * self.mean.len() + i] * ck as f32;
                }
                *out += w * v;
            }
        }
        &self.disp
    }

    /// Like [`Engine::step`], but samplers of emotions at zero intensity stand still (live use:
    /// an emotion dialled out costs nothing, and resumes its trajectory where it left off).
    pub fn step_active(&mut self, intensities: &[f32]) -> &[f32] {
        let d = self.dims;
        let n = self.mean.len();
        self.disp.fill(0.0);
        for (e, s) in self.samplers.iter_mut().enumerate() {
            let w = intensities.get(e).copied().unwrap_or(0.0);
            if w == 0.0 {
                continue;
            }
            let c = &mut self.coords[e * d..(e + 1) * d];
            s.next_frame(c);
            for (i, out) in self.disp.iter_mut().enumerate() {
                let mut v = self.mean[i];
                for (k, &ck) in c.iter().enumerate() {
                    v += self.basis[k * n + i] * ck as f32;
                }
                *out += w * v;
            }
        }
        &self.disp
    }

    /// The coordinates each emotion's sampler produced at the last step (`dims` per emotion).
    pub fn last_coords(&self) -> &[f64] {
        &self.coords
    }

    /// Per-emotion sampler counters.
    pub fn stats(&self) -> Vec<(String, PatchStats)> {
        self.emotions
            .iter()
            .cloned()
            .zip(self.samplers.iter().map(|s| s.stats()))
            .collect()
    }

    /// The samplers (for inspection).
    pub fn samplers(&self) -> &[PatchSampler] {
        &self.samplers
    }
}

//! The per-frame solver (SPEC section 5):
//!
//! `min |B w - d|^2 + lambda |w|^2 + mu |w - w_prev|^2` subject to `0 <= w <= 1`,
//!
//! where `d` is the frame's marker displacement from the rig's neutral after head stabilisation
//! on the rig's stable markers, and the rows of markers missing this frame are dropped.
//!
//! `lambda` is applied in proportion to how much of each shape's displacement the visible
//! markers see (`lambda_i = lambda * |B_i visible|^2 / |B_i|^2`; with every marker visible this
//! is exactly `lambda |w|^2`): a shape whose markers have all vanished is then held by the
//! temporal term instead of being pulled to zero in a frame.
//!
//! Method: primal-dual active-set steps on the normal equations `H = B^T B + diag(lambda_i + mu)`,
//! warm-started from the previous frame's bound sets (usually two or three solves a frame), with
//! a bounded-variable least squares (Stark and Parker's BVLS) finish whenever those do not
//! settle, so the answer always meets the KKT conditions. `B^T B` over visible rows
//! is kept as the full product minus the missing rows (rank updates, not a new product), and
//! the Cholesky factor of the free block is cached while neither the free set nor the visible
//! set changes. Every buffer is allocated in [`Solver::new`]: solving a frame allocates nothing.

use super::Rig;
use crate::geometry::Rigid;
use crate::stabilise::Stabiliser;
use std::sync::Arc;

/// Regularisation and iteration settings.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct SolverParams {
    /// Weight of `|w|^2`, mm^2: keeps shapes the markers barely see from taking up residuals.
    pub lambda: f64,
    /// Weight of `|w - w_prev|^2`, mm^2. Shapes whose markers all vanish hold their value.
    pub mu: f64,
    /// Active-set iterations per frame (each frees or fixes one variable).
    pub max_iter: usize,
}

impl Default for SolverParams {
    fn default() -> Self {
        SolverParams {
            // Chosen on performer takes: smaller lets weakly-seen shapes (tongueOut, eye looks)
            // soak up what the linear rig cannot explain; larger shrinks the strong shapes.
            lambda: 3.0,
            mu: 1.0,
            max_iter: 200,
        }
    }
}

/// Active-set iterations that may free several variables at once before switching to one at a time.
const BLOCK_ITERATIONS: usize = 6;
/// Primal-dual active-set steps tried before falling back to BVLS.
const PDAS_ITERATIONS: usize = 8;
/// Factor updates before the factor is computed afresh (bounds the rounding they accumulate).
const MAX_FACTOR_UPDATES: usize = 64;

const FREE: u8 = 0;
const LOWER: u8 = 1;
const UPPER: u8 = 2;

/// What happened to a frame.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum FrameOutcome {
    /// Solved.
    Solved,
    /// Too few stable markers to find the head: the previous weights are held.
    Held,
}

/// A warm-started bounded least-squares solver for one rig and one take layout.
#[derive(Debug, Clone)]
pub struct Solver {
    n: usize,
    m: usize,
    p: SolverParams,
    /// What the rig alone determines (B's nonzeros, `B^T B`, the neutral, the shape order):
    /// one copy for every solver of the same rig, so a stage of actors on one rig keeps one
    /// copy in cache.
    basis: Arc<Basis>,
    /// Markers not visible in the current frame.
    hidden: usize,
    /// Rig marker -> take marker index.
    idx: Vec<usize>,
    /// `B^T B` over the visible rows while a marker is hidden (with every marker visible the
    /// basis's full product is used).
    h: Vec<f64>,
    /// Per-shape `lambda_i + mu` on the diagonal.
    diag: Vec<f64>,
    /// `1 / (H_ii + diag_i)`, for the primal-dual set choice.
    inv_hd: Vec<f64>,
    visible: Vec<bool>,
    visible_gen: u64,
    stab: Stabiliser,
    w: Vec<f64>,
    state: Vec<u8>,
    chol: Vec<f64>,
    /// Reciprocals of the factor's diagonal.
    chol_inv: Vec<f64>,
    chol_free: Vec<usize>,
    chol_gen: u64,
    chol_valid: bool,
    /// Deletions/insertions applied to the factor since it was last computed afresh.
    chol_updates: usize,
    factor_updates: u64,
    upd: Vec<f64>,
    /// Per variable: in the cached factor; in the wanted free set (scratch).
    in_chol: Vec<bool>,
    target: Vec<u32>,
    stamp: u32,
    /// Scratch for the factor's new order.
    order_buf: Vec<usize>,
    free: Vec<usize>,
    g: Vec<f64>,
    grad: Vec<f64>,
    rhs: Vec<f64>,
    sol: Vec<f64>,
    d: Vec<f64>,
    pose: Option<Rigid>,
    iterations: usize,
    refactors: u64,
    pdas_converged: bool,
    /// The weights in rig order.
    w_rig: Vec<f64>,
}

/// The part of a solver that only the rig determines, shared by the solvers of equal rigs.
#[derive(Debug, PartialEq)]
struct Basis {
    /// B's nonzeros (rows are marker coordinates, columns shapes) by row, for the updates of
    /// `B^T B` as markers come and go: row r's are
    /// `sp_col/sp_val[sp_start[r]..sp_start[r + 1]]`.
    sp_start: Vec<u32>,
    sp_col: Vec<u16>,
    sp_val: Vec<f64>,
    /// The same nonzeros by column (shape), for `B^T d` as one running sum per shape:
    /// column k's are `cs_row/cs_val[cs_start[k]..cs_start[k + 1]]`.
    cs_start: Vec<u32>,
    cs_row: Vec<u32>,
    cs_val: Vec<f64>,
    neutral: Vec<f64>,
    /// `B^T B` with every marker visible.
    h_full: Vec<f64>,
    /// Internal position -> rig shape index.
    order: Vec<usize>,
}

/// The bases in use: a new solver of a rig already solved for takes the same one.
static BASES: crate::interned::Registry<Basis> = crate::interned::Registry::new();

/// `B^T B` as it stands: the shared full product while every marker is visible.
fn active<'a>(basis: &'a Basis, own: &'a [f64], hidden: usize) -> &'a [f64] {
    if hidden == 0 {
        &basis.h_full
    } else {
        own
    }
}

impl Solver {
    /// A solver for `rig` on takes whose marker labels are `labels`.
    pub fn new(rig: &Rig, labels: &[String], p: SolverParams) -> Result<Self, Vec<String>> {
        let idx = rig.marker_map(labels)?;
        let n = rig.shapes.len();
        let m = rig.markers.len();
        let rows = 3 * m;
        // Internally, shapes go strongest first: strong shapes stay free frame after frame, so
        // the factor's leading rows survive changes among the weak ones (see `factor_free`).
        let energy: Vec<f64> = rig
            .basis
            .iter()
            .map(|c| c.iter().map(|v| v * v).sum())
            .collect();
        let mut order: Vec<usize> = (0..n).collect();
        order.sort_by(|&a, &b| energy[b].total_cmp(&energy[a]));
        let mut b = vec![0.0; rows * n];
        for (k, &s) in order.iter().enumerate() {
            for r in 0..rows {
                b[r * n + k] = rig.basis[s][r];
            }
        }
        let (sp_start, sp_col, sp_val) = nonzeros(rows, n, |r, k| b[r * n + k]);
        // (Column indices are u16: rigs hold at most 65,535 shapes, see `Rig::validate`.)
        let sp_col: Vec<u16> = sp_col.into_iter().map(|k| k as u16).collect();
        let (cs_start, cs_row, cs_val) = nonzeros(n, rows, |k, r| b[r * n + k]);
        let mut h_full = vec![0.0; n * n];
        for r in 0..rows {
            let row = &b[r * n..(r + 1) * n];
            for i in 0..n {
                if row[i] == 0.0 {
                    continue;
                }
                for j in 0..n {
                    h_full[i * n + j] += row[i] * row[j];
                }
            }
        }
        let mut st_idx = Vec::new();
        let mut st_ref = Vec::new();
        for l in &rig.stable_markers {
            if let Some(k) = rig.markers.iter().position(|x| x == l) {
                st_idx.push(idx[k]);
                st_ref.push([
                    rig.neutral[3 * k] as f32,
                    rig.neutral[3 * k + 1] as f32,
                    rig.neutral[3 * k + 2] as f32,
                ]);
            }
        }
        let inv_hd = (0..n)
            .map(|i| 1.0 / (h_full[i * n + i] + p.lambda + p.mu))
            .collect();
        let basis = BASES.share(
            Basis {
                sp_start,
                sp_col,
                sp_val,
                cs_start,
                cs_row,
                cs_val,
                neutral: rig.neutral.clone(),
                h_full,
                order,
            },
            |a, b| a == b,
        );
        Ok(Solver {
            n,
            m,
            p,
            basis,
            hidden: 0,
            idx,
            h: vec![0.0; n * n],
            diag: vec![p.lambda + p.mu; n],
            inv_hd,
            visible: vec![true; m],
            visible_gen: 0,
            stab: Stabiliser::new(st_idx, st_ref),
            w: vec![0.0; n],
            state: vec![LOWER; n],
            chol: vec![0.0; n * n],
            chol_inv: vec![1.0; n],
            chol_free: Vec::with_capacity(n),
            chol_gen: u64::MAX,
            chol_valid: false,
            chol_updates: 0,
            factor_updates: 0,
            upd: vec![0.0; n],
            in_chol: vec![false; n],
            target: vec![0; n],
            stamp: 0,
            order_buf: Vec::with_capacity(n),
            free: Vec::with_capacity(n),
            g: vec![0.0; n],
            grad: vec![0.0; n],
            rhs: vec![0.0; n],
            sol: vec![0.0; n],
            d: vec![0.0; rows],
            pose: None,
            iterations: 0,
            refactors: 0,
            pdas_converged: false,
            w_rig: vec![0.0; n],
        })
    }

    /// The current weights (rig shape order).
    pub fn weights(&self) -> &[f64] {
        &self.w_rig
    }

    /// The head pose found for the last frame (face frame -> world), if any.
    pub fn pose(&self) -> Option<Rigid> {
        self.pose
    }

    /// Active-set iterations used by the last frame.
    pub fn iterations(&self) -> usize {
        self.iterations
    }

    /// Cholesky factorisations so far (the cache's misses that were not updates).
    pub fn refactors(&self) -> u64 {
        self.refactors
    }

    /// Frames on which the set of visible markers changed.
    pub fn visibility_changes(&self) -> u64 {
        self.visible_gen
    }

    /// Times the cached factor was updated (variables deleted and inserted) instead.
    pub fn factor_updates(&self) -> u64 {
        self.factor_updates
    }

    /// Forgets the previous frame (the next frame starts from zero weights).
    pub fn reset(&mut self) {
        self.w.fill(0.0);
        self.w_rig.fill(0.0);
        self.state.fill(LOWER);
    }

    /// Solves one frame of the take (world frame, mm, NaN = missing). Allocates nothing.
    pub fn solve_frame(&mut self, frame: &[f32]) -> FrameOutcome {
        let Some(to_face) = self.stab.fit(frame) else {
            self.pose = None;
            self.iterations = 0;
            return FrameOutcome::Held;
        };
        self.pose = Some(to_face.inverse());
        let mut changed = false;
        for k in 0..self.m {
            let t = self.idx[k];
            let p = [frame[3 * t], frame[3 * t + 1], frame[3 * t + 2]];
            let vis = p.iter().all(|v| v.is_finite());
            if vis != self.visible[k] {
                self.set_visible(k, vis);
                changed = true;
            }
            if vis {
                let q = to_face.apply(p);
                for a in 0..3 {
                    self.d[3 * k + a] = q[a] as f64 - self.basis.neutral[3 * k + a];
                }
            } else {
                self.d[3 * k..3 * k + 3].fill(0.0);
            }
        }
        if changed {
            self.visibility_changed();
        }
        self.solve_displacement();
        FrameOutcome::Solved
    }

    /// The head transform (world -> face frame) for a frame in the rig's marker order, from the
    /// rig's stable markers. Allocates nothing.
    pub fn fit_head(&mut self, frame: &[f32]) -> Option<Rigid> {
        self.stab.fit(frame)
    }

    /// Solves for a displacement already in the face frame (`3M`, rig marker order; NaN rows are
    /// dropped). Allocates nothing.
    pub fn solve_face(&mut self, disp: &[f64]) {
        let mut changed = false;
        for k in 0..self.m {
            let vis = disp[3 * k..3 * k + 3].iter().all(|v| v.is_finite());
            if vis != self.visible[k] {
                self.set_visible(k, vis);
                changed = true;
            }
            for a in 0..3 {
                self.d[3 * k + a] = if vis { disp[3 * k + a] } else { 0.0 };
            }
        }
        if changed {
            self.visibility_changed();
        }
        self.solve_displacement();
    }

    /// Marker `k` appears or vanishes: its rows' contribution to `B^T B` is added back or
    /// taken out (a rank update over the rows' nonzeros, not a new product).
    fn set_visible(&mut self, k: usize, vis: bool) {
        let n = self.n;
        if self.hidden == 0 {
            // The first marker hidden: the visible rows' product starts from the full one.
            self.h.copy_from_slice(&self.basis.h_full);
        }
        self.visible[k] = vis;
        if vis {
            self.hidden -= 1;
        } else {
            self.hidden += 1;
        }
        let sign = if vis { 1.0 } else { -1.0 };
        let b = &*self.basis;
        for r in 3 * k..3 * k + 3 {
            let (a, z) = (b.sp_start[r] as usize, b.sp_start[r + 1] as usize);
            for x in a..z {
                let (i, vi) = (b.sp_col[x] as usize, sign * b.sp_val[x]);
                for y in a..z {
                    self.h[i * n + b.sp_col[y] as usize] += vi * b.sp_val[y];
                }
            }
        }
    }

    /// After the visible set changed: the per-shape regularisation follows what is seen.
    fn visibility_changed(&mut self) {
        let n = self.n;
        // Everything visible: the exact full product (no drift from the updates).
        let h = active(&self.basis, &self.h, self.hidden);
        for i in 0..n {
            let full = self.basis.h_full[i * n + i];
            let seen = if full > 0.0 {
                (h[i * n + i] / full).clamp(0.0, 1.0)
            } else {
                1.0
            };
            self.diag[i] = self.p.lambda * seen + self.p.mu;
            self.inv_hd[i] = 1.0 / (h[i * n + i] + self.diag[i]);
        }
        self.visible_gen += 1;
    }

    fn solve_displacement(&mut self) {
        let n = self.n;
        let mu = self.p.mu;
        // g = B^T d + mu w_prev (missing rows of d are zero). By B's columns: each shape's sum
        // stays in registers (by rows, every nonzero would be a load and a store of g), and
        // four sums, since one would be a chain of dependent additions.
        let d = &self.d[..];
        let at = |r: u32| d.get(r as usize).copied().unwrap_or(0.0);
        for (k, g) in self.g.iter_mut().enumerate() {
            let b = &*self.basis;
            let (a, z) = (b.cs_start[k] as usize, b.cs_start[k + 1] as usize);
            let (rows, vals) = (&b.cs_row[a..z], &b.cs_val[a..z]);
            let mut s = [0.0f64; 4];
            let (rc, vc) = (rows.chunks_exact(4), vals.chunks_exact(4));
            let (rr, vr) = (rc.remainder(), vc.remainder());
            for (r, v) in rc.zip(vc) {
                s[0] += v[0] * at(r[0]);
                s[1] += v[1] * at(r[1]);
                s[2] += v[2] * at(r[2]);
                s[3] += v[3] * at(r[3]);
            }
            let mut t = (s[0] + s[1]) + (s[2] + s[3]);
            for (&r, &v) in rr.iter().zip(vr) {
                t += v * at(r);
            }
            *g = t;
        }
        for i in 0..n {
            self.g[i] += mu * self.w[i];
        }
        // Start from the previous solution and its bound set (feasible).
        for i in 0..n {
            self.w[i] = self.w[i].clamp(0.0, 1.0);
            if self.state[i] == LOWER {
                self.w[i] = 0.0;
            } else if self.state[i] == UPPER {
                self.w[i] = 1.0;
            }
        }
        let pdas = self.primal_dual();
        let tol = 1e-9;
        let mut it = pdas;
        if self.pdas_converged {
            self.iterations = it;
            self.publish();
            return;
        }
        // The primal-dual steps did not settle: finish with BVLS from the feasible point.
        for i in 0..n {
            self.w[i] = self.w[i].clamp(0.0, 1.0);
            if self.state[i] == LOWER {
                self.w[i] = 0.0;
            } else if self.state[i] == UPPER {
                self.w[i] = 1.0;
            }
        }
        while it < self.p.max_iter {
            it += 1;
            self.free.clear();
            for i in 0..n {
                if self.state[i] == FREE {
                    self.free.push(i);
                }
            }
            // Free-block solve: H_FF w_F = g_F - H_FU * 1.
            if !self.free.is_empty() {
                self.factor_free();
                self.free_rhs();
                self.chol_solve();
            }
            // Step towards the free solution, stopping at the first bound it would cross.
            let mut alpha = 1.0f64;
            let mut hit = usize::MAX;
            for (a, &i) in self.free.iter().enumerate() {
                let target = self.sol[a];
                let cur = self.w[i];
                if target < 0.0 && target < cur {
                    let s = cur / (cur - target);
                    if s < alpha {
                        alpha = s;
                        hit = i;
                    }
                } else if target > 1.0 && target > cur {
                    let s = (1.0 - cur) / (target - cur);
                    if s < alpha {
                        alpha = s;
                        hit = i;
                    }
                }
            }
            for (a, &i) in self.free.iter().enumerate() {
                self.w[i] += alpha * (self.sol[a] - self.w[i]);
            }
            if hit != usize::MAX {
                // Fix the variable that hit its bound (and any that reached one too).
                for a in 0..self.free.len() {
                    let i = self.free[a];
                    if i == hit || self.w[i] <= tol || self.w[i] >= 1.0 - tol {
                        if self.w[i] <= 0.5 {
                            self.w[i] = 0.0;
                            self.state[i] = LOWER;
                        } else {
                            self.w[i] = 1.0;
                            self.state[i] = UPPER;
                        }
                    }
                }
                continue;
            }
            // Optimal on the free set: free bound variables whose multipliers have the wrong
            // sign. All of them at once while that makes progress (most frames then need two or
            // three solves); after `BLOCK_ITERATIONS`, one at a time, as BVLS does, which
            // cannot cycle.
            self.bound_gradient();
            let block = it <= BLOCK_ITERATIONS;
            let mut worst = 1e-12;
            let mut release = usize::MAX;
            let mut released = 0;
            for i in 0..n {
                let v = match self.state[i] {
                    LOWER => -self.grad[i],
                    UPPER => self.grad[i],
                    _ => 0.0,
                };
                if block && v > 1e-12 {
                    self.state[i] = FREE;
                    released += 1;
                } else if v > worst {
                    worst = v;
                    release = i;
                }
            }
            if released == 0 {
                if release == usize::MAX {
                    break;
                }
                self.state[release] = FREE;
            }
        }
        self.iterations = it;
        self.publish();
    }

    fn publish(&mut self) {
        for (k, &s) in self.basis.order.iter().enumerate() {
            self.w_rig[s] = self.w[k];
        }
    }

    /// Primal-dual active set steps (Hintermuller, Ito and Kunisch 2002): bound sets from
    /// `w - grad / H_ii`, an exact solve on the free set, repeated until the sets settle. From a
    /// warm start this usually takes two or three solves. Returns the iterations used and sets
    /// `pdas_converged` when the result satisfies the KKT conditions.
    fn primal_dual(&mut self) -> usize {
        let n = self.n;
        self.pdas_converged = false;
        let mut it = 0;
        while it < PDAS_ITERATIONS {
            it += 1;
            self.free.clear();
            for i in 0..n {
                if self.state[i] == FREE {
                    self.free.push(i);
                }
            }
            if !self.free.is_empty() {
                self.factor_free();
                self.free_rhs();
                self.chol_solve();
            }
            for i in 0..n {
                self.w[i] = match self.state[i] {
                    LOWER => 0.0,
                    UPPER => 1.0,
                    _ => 0.0,
                };
            }
            for (a, &i) in self.free.iter().enumerate() {
                self.w[i] = self.sol[a];
            }
            self.bound_gradient();
            let mut changed = false;
            for i in 0..n {
                let z = self.w[i] - self.grad[i] * self.inv_hd[i];
                let s = if z < 0.0 {
                    LOWER
                } else if z > 1.0 {
                    UPPER
                } else {
                    FREE
                };
                if s != self.state[i] {
                    self.state[i] = s;
                    changed = true;
                }
            }
            if !changed {
                // Settled: free values lie inside the box and bound multipliers have the right sign.
                self.pdas_converged = self.w.iter().all(|w| (0.0..=1.0).contains(w));
                break;
            }
        }
        it
    }

    /// Right-hand side of the free-block system: `g_F - H_FU * 1`.
    fn free_rhs(&mut self) {
        let n = self.n;
        let h = active(&self.basis, &self.h, self.hidden);
        for (a, &i) in self.free.iter().enumerate() {
            self.rhs[a] = self.g[i];
        }
        for j in 0..n {
            if self.state[j] != UPPER {
                continue;
            }
            for (a, &i) in self.free.iter().enumerate() {
                self.rhs[a] -= h[i * n + j];
            }
        }
    }

    /// `grad = H w - g` on the bound variables (the set choices need no more: after an exact
    /// free-block solve the gradient on the free ones is zero up to rounding, and it is set to
    /// zero there).
    fn bound_gradient(&mut self) {
        let n = self.n;
        let h = active(&self.basis, &self.h, self.hidden);
        for i in 0..n {
            self.grad[i] = if self.state[i] == FREE {
                0.0
            } else {
                // H is symmetric: row i is column i.
                dot(&h[i * n..(i + 1) * n], &self.w) + self.diag[i] * self.w[i] - self.g[i]
            };
        }
    }

    /// `grad = H w - g` with the regularised diagonal.
    fn gradient(&mut self) {
        let n = self.n;
        let h = active(&self.basis, &self.h, self.hidden);
        for i in 0..n {
            self.grad[i] = self.diag[i] * self.w[i] - self.g[i];
        }
        // H is symmetric: add w_j times row j for the (few) nonzero weights.
        for (j, row) in h.chunks_exact(n).enumerate() {
            let wj = self.w[j];
            if wj == 0.0 {
                continue;
            }
            for (gr, &h) in self.grad.iter_mut().zip(row) {
                *gr += h * wj;
            }
        }
    }

    /// Makes `chol` the factor of the free block for the free set in `free`, and puts `free` in
    /// the factor's order (the solves pair `free[a]` with row `a`). The factor keeps variables
    /// in the order they became free: a variable freed now goes last, so the ones that stay
    /// free frame after frame settle at the front and the ones that come and go at the back,
    /// where deleting and appending them is cheap.
    fn factor_free(&mut self) {
        let same_h = self.chol_valid && self.chol_gen == self.visible_gen;
        // `target[v] == stamp`: v is in the wanted set (no clearing between calls).
        self.stamp = self.stamp.wrapping_add(1);
        if self.stamp == 0 {
            self.target.fill(0);
            self.stamp = 1;
        }
        let stamp = self.stamp;
        for &v in &self.free {
            self.target[v] = stamp;
        }
        // The new order: the factor's survivors in their order, then the newly free.
        let f_old = self.chol_free.len();
        let (mut first_del, mut deletions, mut cost_update) = (f_old, 0, 0usize);
        self.order_buf.clear();
        for (k, &v) in self.chol_free.iter().enumerate() {
            if self.target[v] == stamp {
                self.order_buf.push(v);
            } else {
                first_del = first_del.min(k);
                deletions += 1;
                let m = f_old - k - 1;
                cost_update += 3 * m * m + k;
            }
        }
        let mut insertions = 0;
        for &v in &self.free {
            if !self.in_chol[v] {
                self.order_buf.push(v);
                insertions += 1;
            }
        }
        self.free.clear();
        self.free.extend_from_slice(&self.order_buf);
        if same_h && deletions == 0 && insertions == 0 {
            return;
        }
        if !same_h {
            self.refactor_from(0);
            return;
        }
        let f_new = self.free.len();
        cost_update += insertions * f_new * f_new / 2;
        let keep = first_del.min(f_old);
        let cost_refactor = (f_new.pow(3) - keep.pow(3)) / 6;
        if self.chol_updates < MAX_FACTOR_UPDATES && cost_update < cost_refactor {
            // Deletions from the back, so the positions of the earlier ones stay put.
            for k in (0..f_old).rev() {
                let v = self.chol_free[k];
                if self.target[v] != stamp {
                    self.chol_delete(k);
                }
            }
            let mut ok = true;
            for a in f_new - insertions..f_new {
                if !self.chol_insert(a, self.free[a]) {
                    ok = false;
                    break;
                }
            }
            if ok {
                debug_assert_eq!(self.chol_free, self.free);
                self.chol_updates += 1;
                self.factor_updates += 1;
                return;
            }
            self.refactor_from(0);
            return;
        }
        self.refactor_from(keep);
    }

    /// Factors rows `keep..` of the free block in `free`'s order, keeping the rows before.
    fn refactor_from(&mut self, keep: usize) {
        let n = self.n;
        let h = active(&self.basis, &self.h, self.hidden);
        let f = self.free.len();
        for a in keep..f {
            let ha = self.free[a] * n;
            for c in 0..=a {
                let mut v = h[ha + self.free[c]];
                if a == c {
                    v += self.diag[self.free[a]];
                }
                v -= dot(&self.chol[a * n..a * n + c], &self.chol[c * n..c * n + c]);
                if a == c {
                    let d = v.max(1e-300).sqrt();
                    self.chol[a * n + a] = d;
                    self.chol_inv[a] = 1.0 / d;
                } else {
                    self.chol[a * n + c] = v * self.chol_inv[c];
                }
            }
        }
        for &v in &self.chol_free {
            self.in_chol[v] = false;
        }
        self.chol_free.clear();
        self.chol_free.extend_from_slice(&self.free);
        for &v in &self.chol_free {
            self.in_chol[v] = true;
        }
        self.chol_gen = self.visible_gen;
        self.chol_valid = true;
        self.chol_updates = 0;
        self.refactors += 1;
    }

    /// Deletes position `pos` from the factor: the rows below move up, and the trailing block
    /// takes a rank-one update with the deleted column.
    fn chol_delete(&mut self, pos: usize) {
        let n = self.n;
        let f = self.chol_free.len();
        let m = f - pos - 1;
        for i in 0..m {
            self.upd[i] = self.chol[(pos + 1 + i) * n + pos];
        }
        for a in pos + 1..f {
            let (src, dst) = (a * n, (a - 1) * n);
            self.chol.copy_within(src..src + pos, dst);
            self.chol.copy_within(src + pos + 1..src + a + 1, dst + pos);
        }
        for a in pos + 1..f {
            self.chol_inv[a - 1] = self.chol_inv[a];
        }
        // L33 L33^T + x x^T, L33 at rows/columns pos.. of the shifted factor.
        for k in 0..m {
            let r0 = (pos + k) * n + pos + k;
            let l = self.chol[r0];
            let x = self.upd[k];
            let r = (l * l + x * x).sqrt();
            let (c, s) = (r / l, x / l);
            self.chol[r0] = r;
            self.chol_inv[pos + k] = 1.0 / r;
            for i in k + 1..m {
                let e = (pos + i) * n + pos + k;
                let li = (self.chol[e] + s * self.upd[i]) / c;
                self.chol[e] = li;
                self.upd[i] = c * self.upd[i] - s * li;
            }
        }
        let v = self.chol_free.remove(pos);
        self.in_chol[v] = false;
    }

    /// Inserts variable `v` at position `pos`: a new row, a new column below it, and a rank-one
    /// downdate of the trailing block. False when the downdate is not positive definite.
    fn chol_insert(&mut self, pos: usize, v: usize) -> bool {
        let n = self.n;
        let h = active(&self.basis, &self.h, self.hidden);
        let f = self.chol_free.len();
        // Rows pos.. move down one, opening column pos.
        for a in (pos..f).rev() {
            let (src, dst) = (a * n, (a + 1) * n);
            self.chol.copy_within(src + pos..src + a + 1, dst + pos + 1);
            self.chol.copy_within(src..src + pos, dst);
            self.chol_inv[a + 1] = self.chol_inv[a];
        }
        // The new row: L[pos][c] for c < pos, then its diagonal.
        let hv = v * n;
        for c in 0..pos {
            let val = h[hv + self.chol_free[c]]
                - dot(
                    &self.chol[pos * n..pos * n + c],
                    &self.chol[c * n..c * n + c],
                );
            self.chol[pos * n + c] = val * self.chol_inv[c];
        }
        let d2 = h[hv + v] + self.diag[v]
            - dot(
                &self.chol[pos * n..pos * n + pos],
                &self.chol[pos * n..pos * n + pos],
            );
        if d2.is_nan() || d2 <= 1e-12 * (h[hv + v] + self.diag[v]) {
            self.chol_valid = false;
            return false;
        }
        let d = d2.sqrt();
        self.chol[pos * n + pos] = d;
        self.chol_inv[pos] = 1.0 / d;
        // The new column below: L[a][pos] for the moved rows.
        let m = f - pos;
        for i in 0..m {
            let a = pos + 1 + i;
            let u = self.chol_free[pos + i];
            let val = h[u * n + v]
                - dot(
                    &self.chol[a * n..a * n + pos],
                    &self.chol[pos * n..pos * n + pos],
                );
            let l = val / d;
            self.chol[a * n + pos] = l;
            self.upd[i] = l;
        }
        // L33 L33^T - x x^T, L33 at rows/columns pos+1...
        for k in 0..m {
            let q = pos + 1 + k;
            let r0 = q * n + q;
            let l = self.chol[r0];
            let x = self.upd[k];
            let r2 = l * l - x * x;
            if r2.is_nan() || r2 <= 1e-12 * l * l {
                self.chol_valid = false;
                return false;
            }
            let r = r2.sqrt();
            let (c, s) = (r / l, x / l);
            self.chol[r0] = r;
            self.chol_inv[q] = 1.0 / r;
            for i in k + 1..m {
                let e = (pos + 1 + i) * n + q;
                let li = (self.chol[e] - s * self.upd[i]) / c;
                self.chol[e] = li;
                self.upd[i] = c * self.upd[i] - s * li;
            }
        }
        self.chol_free.insert(pos, v);
        self.in_chol[v] = true;
        true
    }

    fn chol_solve(&mut self) {
        let n = self.n;
        let f = self.free.len();
        for a in 0..f {
            let dt = dot(&self.chol[a * n..a * n + a], &self.sol[..a]);
            self.sol[a] = (self.rhs[a] - dt) * self.chol_inv[a];
        }
        // L^T x = y, by rows of L (contiguous) rather than its columns.
        for k in (0..f).rev() {
            let xk = self.sol[k] * self.chol_inv[k];
            self.sol[k] = xk;
            for (s, &l) in self.sol[..k].iter_mut().zip(&self.chol[k * n..k * n + k]) {
                *s -= l * xk;
            }
        }
    }

    /// The largest violation of the bounded problem's KKT conditions at the current weights:
    /// stationarity on free variables, the multiplier's sign on bound ones, and feasibility.
    /// (The previous frame's weights enter through `g`.)
    pub fn kkt_violation(&mut self) -> f64 {
        self.gradient();
        let mut worst = 0.0f64;
        for i in 0..self.n {
            let w = self.w[i];
            // The objective's gradient is twice `H w - g`.
            let g = 2.0 * self.grad[i];
            let v = if !(0.0..=1.0).contains(&w) {
                f64::INFINITY
            } else if w <= 0.0 {
                (-g).max(0.0)
            } else if w >= 1.0 {
                g.max(0.0)
            } else {
                g.abs()
            };
            worst = worst.max(v);
        }
        worst
    }
}

/// The nonzeros of an `outer x inner` matrix, outer index by outer index: where each outer
/// index's start, their inner indices and their values.
fn nonzeros(
    outer: usize,
    inner: usize,
    at: impl Fn(usize, usize) -> f64,
) -> (Vec<u32>, Vec<u32>, Vec<f64>) {
    let (mut start, mut idx, mut val) = (vec![0], Vec::new(), Vec::new());
    for o in 0..outer {
        for i in 0..inner {
            let v = at(o, i);
            if v != 0.0 {
                idx.push(i as u32);
                val.push(v);
            }
        }
        start.push(idx.len() as u32);
    }
    (start, idx, val)
}

/// `a . b` with four independent sums (a single running sum is one long dependency chain).
#[inline]
fn dot(a: &[f64], b: &[f64]) -> f64 {
    let n = a.len().min(b.len());
    let (a, b) = (&a[..n], &b[..n]);
    let mut s = [0.0f64; 4];
    let (ac, bc) = (a.chunks_exact(4), b.chunks_exact(4));
    let (ar, br) = (ac.remainder(), bc.remainder());
    for (x, y) in ac.zip(bc) {
        s[0] += x[0] * y[0];
        s[1] += x[1] * y[1];
        s[2] += x[2] * y[2];
        s[3] += x[3] * y[3];
    }
    let mut r = (s[0] + s[1]) + (s[2] + s[3]);
    for (x, y) in ar.iter().zip(br) {
        r += x * y;
    }
    r
}

/// Solves every frame of a take; weights per frame (rig shape order) and the frames held.
pub fn solve_take(
    rig: &Rig,
    take: &crate::formats::Take,
    p: SolverParams,
) -> Result<(Vec<Vec<f64>>, usize), Vec<String>> {
    let mut s = Solver::new(rig, &take.labels, p)?;
    let mut out = Vec::with_capacity(take.frames());
    let mut held = 0;
    for f in 0..take.frames() {
        if s.solve_frame(take.frame(f)) == FrameOutcome::Held {
            held += 1;
        }
        out.push(s.weights().to_vec());
    }
    Ok((out, held))
}

#[cfg(test)]
mod tests {
    use super::*;

    fn random_solver(n: usize, m: usize, seed: u64) -> Solver {
        let mut s = seed;
        let mut r = || {
            s = s
                .wrapping_mul(6364136223846793005)
                .wrapping_add(1442695040888963407);
            (s >> 11) as f64 / (1u64 << 53) as f64 - 0.5
        };
        let markers: Vec<String> = (0..m).map(|i| format!("M{i}")).collect();
        let rig = Rig {
            format: "expressd-rig".into(),
            version: 1,
            units: "mm".into(),
            markers: markers.clone(),
            neutral: vec![0.0; 3 * m],
            shapes: (0..n).map(|k| format!("S{k}")).collect(),
            // Sparse like a real rig: each shape moves about a third of the coordinates.
            basis: (0..n)
                .map(|_| {
                    (0..3 * m)
                        .map(|_| if r() < -0.17 { r() * 6.0 } else { 0.0 })
                        .collect()
                })
                .collect(),
            stable_markers: markers[..3].to_vec(),
        };
        Solver::new(&rig, &markers, SolverParams::default()).unwrap()
    }

    #[test]
    fn solvers_of_one_rig_share_its_basis() {
        let (a, b, c) = (
            random_solver(10, 12, 3),
            random_solver(10, 12, 3),
            random_solver(10, 12, 4),
        );
        assert!(Arc::ptr_eq(&a.basis, &b.basis), "the same rig: one basis");
        assert!(!Arc::ptr_eq(&a.basis, &c.basis), "another rig: its own");
        // Hiding a marker works on the solver's own product; the shared one is untouched.
        let mut a = a;
        let full = b.basis.h_full.clone();
        a.set_visible(4, false);
        a.visibility_changed();
        assert_ne!(a.h, full);
        assert_eq!(b.basis.h_full, full);
        a.set_visible(4, true);
        a.visibility_changed();
        assert_eq!(active(&a.basis, &a.h, a.hidden), &full[..]);
    }

    /// The factor after deletions and insertions equals a fresh factorisation of the same
    /// free block, over hundreds of random changes (and visibility changes in between).
    #[test]
    fn factor_updates_match_fresh_factorisations() {
        let (n, m) = (24, 30);
        let mut s = random_solver(n, m, 5);
        let mut fresh = s.clone();
        let mut seed = 17u64;
        let mut r = move || {
            seed = seed
                .wrapping_mul(6364136223846793005)
                .wrapping_add(1442695040888963407);
            (seed >> 33) as usize
        };
        let mut free: Vec<usize> = (0..n).filter(|i| i % 2 == 0).collect();
        for step in 0..600 {
            // Flip one to four variables, sometimes a marker's visibility.
            for _ in 0..1 + r() % 4 {
                let v = r() % n;
                match free.binary_search(&v) {
                    Ok(p) => {
                        free.remove(p);
                    }
                    Err(p) => free.insert(p, v),
                }
            }
            if step % 97 == 96 {
                let k = r() % m;
                let vis = !s.visible[k];
                s.set_visible(k, vis);
                s.visibility_changed();
                fresh.set_visible(k, vis);
                fresh.visibility_changed();
            }
            s.free.clear();
            s.free.extend_from_slice(&free);
            s.factor_free();
            // The factor keeps its own order of the same set; factor afresh in that order.
            assert_eq!(s.chol_free, s.free);
            let mut set = s.free.clone();
            set.sort();
            assert_eq!(set, free);
            fresh.free.clear();
            fresh.free.extend_from_slice(&s.free);
            fresh.refactor_from(0);
            for a in 0..free.len() {
                for c in 0..=a {
                    let (x, y) = (s.chol[a * n + c], fresh.chol[a * n + c]);
                    assert!(
                        (x - y).abs() <= 1e-9 * (1.0 + y.abs()),
                        "step {step}: L[{a}][{c}] {x} vs {y}"
                    );
                }
                assert!((s.chol_inv[a] * s.chol[a * n + a] - 1.0).abs() < 1e-12);
            }
        }
        assert!(
            s.factor_updates() > 100,
            "updates used: {}",
            s.factor_updates()
        );
    }
}

//! Amortised rebuild of a leaf's `Q = K(X_R,X_R)⁻¹`.
//!
//! A full rebuild is `O(R³)` (≈ R³/2 multiply-adds: Cholesky, triangular inverse, product),
//! milliseconds at R = 200, which would be a latency jump in one `learn` call. Instead a
//! rebuild runs as a job that advances by a budget of about `2R²` multiply-adds per `learn`
//! call (the cost of one update), in three phases over compact `R × R` buffers:
//! 1. left-looking Cholesky `K = L Lᵀ`, one column at a time, with `K`'s entries computed
//!    from the basis points;
//! 2. `X = L⁻¹` by forward substitution, one row at a time;
//! 3. the lower triangle of `Q = Xᵀ X` (all that is stored), one row at a time; then `Q` is
//!    installed.
//!
//! Projections do not touch the basis or `Q`, so the job stays valid while the leaf only
//! projects; an add or removal in that leaf (its generation changes) abandons the job, and the
//! health check will start a new one later, with twice the budget per call for every job
//! abandoned in a row (so a leaf that keeps changing is still repaired, in fewer, larger
//! steps: after `s ≤ 3` abandons a job takes about `(R/4)/2ˢ` calls). One job runs at a time for the whole tree, so the
//! extra memory is two `r_max²` buffers, grown together with the largest leaf.

use std::sync::Arc;

use crate::kernel::Kernel;
use crate::linalg::{cholesky_column, gram_lower_row, invert_lower_row};
use crate::sogp::Sogp;

/// Budget doublings are capped at 2³: a job step then costs at most about `16R²`, a few
/// times one update, never an `O(R³)` jump.
const MAX_STREAK: u32 = 3;

/// Phase of a repair job.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
#[cfg_attr(feature = "serde", derive(serde::Serialize, serde::Deserialize))]
pub(crate) enum Phase {
    Cholesky,
    Invert,
    Product,
}

/// A repair in progress.
#[derive(Debug, Clone, PartialEq)]
pub(crate) struct Job {
    pub leaf: usize,
    pub generation: u64,
    pub r: usize,
    pub phase: Phase,
    pub next: usize,
}

impl Job {
    /// Move to the next row/column, or to `next` phase after the last one.
    fn advance(&mut self, next: Phase) {
        self.next += 1;
        if self.next == self.r {
            self.phase = next;
            self.next = 0;
        }
    }
}

/// The tree's repair state and buffers.
#[derive(Debug, Clone, Default)]
pub(crate) struct Repair {
    pub job: Option<Job>,
    /// `L`, then `Q`'s lower triangle, compact `r × r` (shared copy-on-write with copies of
    /// the model, as the leaves are: `tree/cow.rs`).
    pub l: Arc<Vec<f64>>,
    /// `X = L⁻¹`, compact `r × r` (shared as `l` is).
    pub x: Arc<Vec<f64>>,
    /// Repairs installed, and abandoned (basis changed or `K` not positive definite).
    pub installed: u64,
    /// See `installed`.
    pub abandoned: u64,
    /// Consecutive abandoned jobs: each one doubles the next job's budget per call, so a
    /// leaf that keeps changing still gets its repair, in fewer (larger) steps.
    pub streak: u32,
}

impl PartialEq for Repair {
    fn eq(&self, o: &Self) -> bool {
        let used = |v: &[f64], j: &Option<Job>| -> Vec<u64> {
            let n = j.as_ref().map_or(0, |j| j.r * j.r);
            v[..n.min(v.len())].iter().map(|x| x.to_bits()).collect()
        };
        self.job == o.job
            && self.installed == o.installed
            && self.abandoned == o.abandoned
            && self.streak == o.streak
            && used(&self.l, &self.job) == used(&o.l, &o.job)
            && used(&self.x, &self.job) == used(&o.x, &o.job)
    }
}

/// Structural generation of a leaf: changes whenever its basis (and so `Q`) changes other than
/// by a rebuild.
pub(crate) fn generation(s: &Sogp) -> u64 {
    s.counters
        .added
        .wrapping_add(s.counters.pruned)
        .wrapping_add(s.counters.forced)
        .wrapping_add(s.counters.cut)
}

impl Repair {
    /// Grow the buffers to hold an `cap × cap` block (called when a leaf grows).
    pub fn reserve(&mut self, cap: usize) {
        if self.l.len() < cap * cap {
            Arc::make_mut(&mut self.l).resize(cap * cap, 0.0);
            Arc::make_mut(&mut self.x).resize(cap * cap, 0.0);
        }
    }

    /// Start repairing `leaf` unless a job is already running.
    pub fn start(&mut self, leaf: usize, s: &Sogp) {
        if self.job.is_some() || s.r == 0 || self.l.len() < s.r * s.r {
            return;
        }
        self.job = Some(Job {
            leaf,
            generation: generation(s),
            r: s.r,
            phase: Phase::Cholesky,
            next: 0,
        });
    }

    /// Advance the running job by about `2R²` multiply-adds; install `Q` when done.
    pub fn step(&mut self, leaves: &mut [crate::tree::Leaf], kern: &Kernel) {
        let Some(job) = self.job.as_mut() else {
            return;
        };
        let budget = (2 * job.r * job.r) << self.streak.min(MAX_STREAK);
        let Some(s) = leaves.get_mut(job.leaf) else {
            self.job = None;
            return;
        };
        if generation(s) != job.generation || s.r != job.r {
            self.job = None;
            self.abandoned += 1;
            self.streak = self.streak.saturating_add(1);
            return;
        }
        let r = job.r;
        let mut spent = 0usize;
        while spent < budget {
            match job.phase {
                Phase::Cholesky => {
                    let j = job.next;
                    // Column j of L: L[i][j] for i ≥ j.
                    let pj = s.point(j);
                    let l = Arc::make_mut(&mut self.l);
                    if !cholesky_column(l, r, j, |i| kern.eval_metric(s.point(i), pj)) {
                        self.job = None;
                        self.abandoned += 1;
                        return;
                    }
                    spent += (r - j) * (j + s.dx + 1);
                    job.advance(Phase::Invert);
                }
                Phase::Invert => {
                    let i = job.next;
                    invert_lower_row(&self.l, Arc::make_mut(&mut self.x).as_mut_slice(), r, i);
                    spent += i * i / 2 + r;
                    job.advance(Phase::Product);
                }
                Phase::Product => {
                    // Lower row i of Q = XᵀX, over L (no longer needed).
                    let i = job.next;
                    gram_lower_row(&self.x, r, i, &mut Arc::make_mut(&mut self.l)[i * r..]);
                    spent += (r - i) * (i + 1) + r;
                    job.next += 1;
                    if job.next == r {
                        let cap = s.cap;
                        for i in 0..r {
                            s.q[i * cap..i * cap + i + 1]
                                .copy_from_slice(&self.l[i * r..i * r + i + 1]);
                        }
                        s.counters.rebuilds += 1;
                        s.baseline = f64::NAN;
                        self.installed += 1;
                        self.streak = 0;
                        self.job = None;
                        return;
                    }
                }
            }
        }
    }
}

#[cfg(test)]
mod unit {
    use super::*;
    use crate::{Lsogp, Params, Topology};

    fn model(r_max: usize) -> Lsogp {
        let p = Params {
            topology: Topology::Single,
            r_max,
            health_every: 0,
            ..Params::new(4, 2)
        };
        let mut m = Lsogp::new(p.check().unwrap());
        let mut s: u64 = 7;
        let mut rnd = || {
            s = s
                .wrapping_mul(6364136223846793005)
                .wrapping_add(1442695040888963407);
            ((s >> 11) as f64 / (1u64 << 53) as f64) * 4.0 - 2.0
        };
        for _ in 0..3000 {
            let x = [rnd(), rnd(), rnd(), rnd()];
            m.learn(&x, &[x[0].sin(), x[1] * x[2]]).unwrap();
        }
        m
    }

    #[test]
    fn amortised_rebuild_matches_direct_rebuild() {
        let mut m = model(80);
        let kern = m.params.kernel.clone();
        let r = m.leaves[0].r;
        assert!(r > 40);
        let mut direct = m.leaves[0].clone();
        assert!(direct.rebuild(&kern));
        let mut rp = Repair::default();
        rp.reserve(m.leaves[0].cap);
        rp.start(0, &m.leaves[0]);
        let mut steps = 0;
        while rp.job.is_some() {
            rp.step(&mut m.leaves, &kern);
            steps += 1;
            assert!(steps < 100_000);
        }
        assert_eq!((rp.installed, rp.abandoned), (1, 0));
        assert!(
            steps >= r / 8,
            "a rebuild must be spread over many calls, took {steps}"
        );
        let (a, b) = (&m.leaves[0], &direct);
        let scale = (0..r)
            .flat_map(|i| (0..=i).map(move |j| (i, j)))
            .map(|(i, j)| b.q[i * b.cap + j].abs())
            .fold(0.0, f64::max);
        for i in 0..r {
            for j in 0..=i {
                let (x, y) = (a.q[i * a.cap + j], b.q[i * b.cap + j]);
                // One Cholesky (crate::linalg), run at once or a few rows per update: the
                // same bits.
                assert_eq!(
                    x.to_bits(),
                    y.to_bits(),
                    "Q[{i}][{j}] {x} vs {y} (scale {scale})"
                );
            }
        }
    }

    #[test]
    fn job_is_abandoned_when_the_basis_changes() {
        let mut m = model(30);
        let kern = m.params.kernel.clone();
        let mut rp = Repair::default();
        rp.reserve(m.leaves[0].cap);
        rp.start(0, &m.leaves[0]);
        rp.step(&mut m.leaves, &kern);
        assert!(rp.job.is_some());
        m.leaves[0].counters.added += 1; // as an add would
        rp.step(&mut m.leaves, &kern);
        assert!(rp.job.is_none());
        assert_eq!((rp.installed, rp.abandoned), (0, 1));
    }
}

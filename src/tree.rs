//! The LSOGP tree (Algorithm 2, Fig. 1) and prediction from it.
//!
//! Nodes live in an arena. A leaf owns a local model ([`crate::sogp`]); a parent owns a list of
//! children. Every node keeps the sum and count of the basis points in its subtree, so its
//! centre (the mean of those points, in the kernel metric's coordinates `z = W x`) is kept
//! incrementally in `O(depth · d_x)` per change.
//!
//! **Learning** routes `z` from the root to the nearest child at every level. At the leaf the
//! datum is assessed; if it is significant (`e > ν`) and the leaf already holds `r_max` points:
//! - if the leaf's parent has fewer than `max_children` children, a new leaf initialised with
//!   the datum becomes its sibling;
//! - otherwise (or at the root) the leaf becomes a parent whose two children are its own model
//!   (moved, which is the paper's exact copy without the copy) and a new leaf with the datum.
//!
//! Otherwise the leaf learns it by Algorithm 1, then prunes (at most twice, only while it holds
//! more than `prune_after` points, only points whose score is below `ν`). Cost per sample:
//! `O(depth · max_children · d_x + r_max²)`.
//!
//! **Prediction.** [`PredictionMode::Nearest`] uses the routed leaf (Eqs. 2, 5) and its exact
//! gradients (Eqs. 23–25). [`PredictionMode::Mixture`] takes the `k` nearest leaves among the
//! routed leaf and its sibling leaves (a candidate set bounded by `max_children`) and combines
//! them as a generalised product of experts: with prior variance `s²`, leaf mean `μₑ` and
//! variance `vₑ`, weight `w̃ₑ = max(0, ½ ln(s²/vₑ))`, `wₑ = w̃ₑ / Σw̃`, precision
//! `τ = Σ wₑ/vₑ`, mean `μ = (Σ wₑ μₑ/vₑ)/τ`, variance `1/τ`. A leaf far from the query has
//! `vₑ → s²` and weight `→ 0`, so it fades out instead of pulling the estimate to the prior.
//! The Jacobian differentiates this whole expression, weights included. Both modes are
//! piecewise smooth: the routed leaf and the chosen experts change on Voronoi-like borders.

use std::sync::atomic::{AtomicU64, Ordering};

use crate::error::{LearnError, ParamError, PredictError};
use crate::linalg::sqdist;
use crate::params::{PredictionMode, Topology, ValidParams, MAX_ABS_VALUE};

/// Largest metric coordinate `|(W x)_d|` accepted: squared distances between such points stay
/// finite for every `d_x ≤ 256`.
const MAX_ABS_METRIC: f64 = 1e150;
use crate::repair::Repair;
use crate::sogp::{LeafCounters, LearnScratch, Sogp};

pub(crate) const NO_PARENT: u32 = u32::MAX;

/// A tree node.
#[derive(Debug, Clone, PartialEq)]
pub(crate) struct Node {
    pub parent: u32,
    pub kind: NodeKind,
}

/// Leaf (index into the leaf arena) or parent (child node indices).
#[derive(Debug, Clone, PartialEq)]
pub(crate) enum NodeKind {
    Leaf(u32),
    Parent(Vec<u32>),
}

/// What `learn` did with a sample.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
#[non_exhaustive]
pub enum LearnOutcome {
    /// The datum became a basis point of an existing leaf.
    Added,
    /// The datum was projected onto a leaf's basis.
    Projected,
    /// The datum was significant at a full leaf and started a new leaf.
    Spawned,
    /// The leaf's state gave a non-finite assessment even after rebuilding `Q`; the datum was
    /// not used (counted in [`LeafCounters::skipped`]; never expected).
    Skipped,
}

/// Model-wide statistics (see [`Lsogp::stats`]).
#[derive(Debug, Clone, Default, PartialEq)]
#[cfg_attr(feature = "serde", derive(serde::Serialize, serde::Deserialize))]
pub struct Stats {
    /// Samples learned.
    pub learned: u64,
    /// Leaves (local models).
    pub leaves: usize,
    /// Parent nodes.
    pub parents: usize,
    /// Depth of the deepest leaf (root = 0).
    pub depth: usize,
    /// Basis points over all leaves.
    pub basis_points: usize,
    /// Largest leaf.
    pub max_leaf_points: usize,
    /// Sums of the leaves' counters.
    pub leaf_counters: LeafCounters,
    /// New leaves created.
    pub spawned: u64,
    /// Predictive variances clamped into `[0, s²]` while answering queries.
    pub query_var_clamps: u64,
    /// Largest residual of the last checked column of `Q`, over leaves (a drift estimate).
    pub q_residual: f64,
    /// Amortised rebuilds of a leaf's `Q` installed (also counted in the leaves' `rebuilds`).
    pub repairs_installed: u64,
    /// Amortised rebuilds abandoned because the leaf's basis changed meanwhile.
    pub repairs_abandoned: u64,
    /// Heap bytes held by the model.
    pub heap_bytes: usize,
}

/// The Localized Sparse Online GP: a tree of sparse online GPs. See the module docs.
///
/// `learn` takes `&mut self` and uses the model's own scratch; `predict` and `jacobian` take
/// `&self` plus a caller-owned [`Workspace`], so several readers can query concurrently (for
/// instance behind a `RwLock`) and no call allocates.
#[derive(Debug)]
pub struct Lsogp {
    pub(crate) params: ValidParams,
    pub(crate) nodes: Vec<Node>,
    pub(crate) leaves: Vec<Sogp>,
    /// Per node: sum of its subtree's basis points (`d_x` each, metric coordinates).
    pub(crate) sum: Vec<f64>,
    /// Per node: centre = sum / count.
    pub(crate) centre: Vec<f64>,
    /// Per node: number of basis points in the subtree.
    pub(crate) count: Vec<u64>,
    pub(crate) learned: u64,
    pub(crate) spawned: u64,
    pub(crate) depth: usize,
    pub(crate) query_clamps: AtomicU64,
    pub(crate) repair: Repair,
    scratch: LearnScratch,
    zq: Vec<f64>,
    removed: Vec<f64>,
}

impl Clone for Lsogp {
    fn clone(&self) -> Self {
        Self {
            params: self.params.clone(),
            nodes: self.nodes.clone(),
            leaves: self.leaves.clone(),
            sum: self.sum.clone(),
            centre: self.centre.clone(),
            count: self.count.clone(),
            learned: self.learned,
            spawned: self.spawned,
            depth: self.depth,
            query_clamps: AtomicU64::new(self.query_clamps.load(Ordering::Relaxed)),
            repair: self.repair.clone(),
            scratch: self.scratch.clone(),
            zq: self.zq.clone(),
            removed: self.removed.clone(),
        }
    }
}

impl PartialEq for Lsogp {
    /// Model state equality (parameters, structure, every coefficient); scratch is ignored.
    fn eq(&self, o: &Self) -> bool {
        self.params == o.params
            && self.nodes == o.nodes
            && self.leaves == o.leaves
            && self.sum == o.sum
            && self.centre == o.centre
            && self.count == o.count
            && self.learned == o.learned
            && self.spawned == o.spawned
            && self.depth == o.depth
            && self.repair == o.repair
    }
}

fn check_input(x: &[f64], dx: usize) -> Result<(), PredictError> {
    if x.len() != dx {
        return Err(PredictError::InputDimension {
            expected: dx,
            got: x.len(),
        });
    }
    if let Some((index, &value)) = x.iter().enumerate().find(|(_, v)| !v.is_finite()) {
        return Err(PredictError::InputNotFinite { index, value });
    }
    if let Some((index, &value)) = x.iter().enumerate().find(|(_, v)| v.abs() > MAX_ABS_VALUE) {
        return Err(PredictError::InputTooLarge { index, value });
    }
    Ok(())
}

fn check_buf(name: &'static str, b: &[f64], expected: usize) -> Result<(), PredictError> {
    if b.len() == expected {
        Ok(())
    } else {
        Err(PredictError::OutputBuffer {
            name,
            expected,
            got: b.len(),
        })
    }
}

impl Lsogp {
    /// An empty model. Only [`ValidParams`] build one (see [`crate::Params::check`]).
    pub fn new(params: ValidParams) -> Self {
        let (dx, dy, no) = (params.input_dim(), params.output_dim(), params.n_omega);
        let cap = params.params().r_max + 1;
        let root = Sogp::empty(dx, dy, no, cap);
        Self {
            scratch: LearnScratch::new(cap, dy, no),
            zq: vec![0.0; dx],
            removed: vec![0.0; dx],
            nodes: vec![Node {
                parent: NO_PARENT,
                kind: NodeKind::Leaf(0),
            }],
            leaves: vec![root],
            sum: vec![0.0; dx],
            centre: vec![0.0; dx],
            count: vec![0],
            learned: 0,
            spawned: 0,
            depth: 0,
            query_clamps: AtomicU64::new(0),
            repair: Repair::default(),
            params,
        }
    }

    /// The parameters this model was built with.
    pub fn params(&self) -> &ValidParams {
        &self.params
    }

    /// Input dimension `d_x`.
    pub fn input_dim(&self) -> usize {
        self.params.input_dim()
    }

    /// Output dimension `d_y`.
    pub fn output_dim(&self) -> usize {
        self.params.output_dim()
    }

    /// Number of samples learned so far.
    pub fn learned(&self) -> u64 {
        self.learned
    }

    /// Number of leaves (local models).
    pub fn leaf_count(&self) -> usize {
        self.leaves.len()
    }

    /// Total basis points over all leaves.
    pub fn basis_points(&self) -> usize {
        self.leaves.iter().map(|l| l.r).sum()
    }

    /// Switch the prediction rule (nearest leaf or a mixture of `k` leaves) of a learned
    /// model; what was learned is unchanged, only queries change. `k` is checked as in
    /// [`crate::Params::check`]. A [`Workspace`] made before for a smaller `k` is refused by
    /// the queries (`PredictError::Workspace`): make a new one.
    pub fn set_prediction(&mut self, mode: PredictionMode) -> Result<(), ParamError> {
        let p = crate::Params {
            prediction: mode,
            ..self.params.params().clone()
        };
        self.params = p.check()?;
        Ok(())
    }

    /// Forget everything learned; parameters stay.
    pub fn reset(&mut self) {
        *self = Self::new(self.params.clone());
    }

    /// Learn one sample `(x, y)` (Algorithm 2, step 2). On error the model is untouched.
    pub fn learn(&mut self, x: &[f64], y: &[f64]) -> Result<LearnOutcome, LearnError> {
        let (dx, dy) = (self.input_dim(), self.output_dim());
        if x.len() != dx {
            return Err(LearnError::InputDimension {
                expected: dx,
                got: x.len(),
            });
        }
        if y.len() != dy {
            return Err(LearnError::OutputDimension {
                expected: dy,
                got: y.len(),
            });
        }
        if let Some((index, &value)) = x.iter().enumerate().find(|(_, v)| !v.is_finite()) {
            return Err(LearnError::InputNotFinite { index, value });
        }
        if let Some((index, &value)) = y.iter().enumerate().find(|(_, v)| !v.is_finite()) {
            return Err(LearnError::OutputNotFinite { index, value });
        }
        if let Some((index, &value)) = x.iter().enumerate().find(|(_, v)| v.abs() > MAX_ABS_VALUE) {
            return Err(LearnError::InputTooLarge { index, value });
        }
        if let Some((index, &value)) = y.iter().enumerate().find(|(_, v)| v.abs() > MAX_ABS_VALUE) {
            return Err(LearnError::OutputTooLarge { index, value });
        }
        let mut zq = std::mem::take(&mut self.zq);
        self.params.kernel.to_metric(x, &mut zq);
        if let Some(index) = zq
            .iter()
            .position(|v| v.is_nan() || v.abs() > MAX_ABS_METRIC)
        {
            self.zq = zq;
            return Err(LearnError::InputTooLarge {
                index,
                value: x[index],
            });
        }
        let outcome = self.learn_metric(&zq, y);
        self.zq = zq;
        self.learned = self.learned.wrapping_add(1);
        Ok(outcome)
    }

    fn learn_metric(&mut self, zq: &[f64], y: &[f64]) -> LearnOutcome {
        let p = self.params.params();
        let (nu, r_max, prune_after, health_every, min_res, topo) = (
            p.nu,
            p.r_max,
            p.prune_after,
            p.health_every,
            p.min_residual,
            p.topology,
        );
        let (node, li, _) = self.route(zq);
        let kern = &self.params.kernel;
        let nv = &self.params.noise_var;
        let leaf = &mut self.leaves[li];
        if leaf.r == 0 {
            leaf.init_with(kern, nv, zq, y, &mut self.scratch);
            self.add_to_path(node, zq, 1.0);
            return LearnOutcome::Added;
        }
        let mut a = leaf.assess(kern, nv, zq, y, &mut self.scratch);
        if !(a.gamma.is_finite() && a.e.is_finite()) {
            // Q has lost accuracy badly enough to produce a non-finite residual: repair it
            // from the exact Gram matrix (counted in `rebuilds`) and assess again.
            leaf.rebuild(kern);
            a = leaf.assess(kern, nv, zq, y, &mut self.scratch);
            if !(a.gamma.is_finite() && a.e.is_finite()) {
                leaf.counters.skipped += 1;
                return LearnOutcome::Skipped;
            }
        }
        let significant = a.gamma >= min_res * a.kxx && a.e > nu;
        let outcome = if significant && topo == Topology::Tree && leaf.r >= r_max {
            self.spawn(node, li, zq, y);
            self.repair.step(&mut self.leaves, &self.params.kernel);
            return LearnOutcome::Spawned;
        } else if significant {
            leaf.add(zq, &a, &self.scratch);
            self.add_to_path(node, zq, 1.0);
            LearnOutcome::Added
        } else {
            leaf.project(&mut self.scratch);
            LearnOutcome::Projected
        };
        // Pruning (Eq. 13): at most twice per datum, only above prune_after points.
        for _ in 0..2 {
            let leaf = &mut self.leaves[li];
            if leaf.r <= prune_after.max(1) {
                break;
            }
            match leaf.least_significant() {
                Some((i, score)) if score < nu => {
                    leaf.remove(i, &mut self.scratch, &mut self.removed);
                    leaf.counters.pruned += 1;
                    let removed = std::mem::take(&mut self.removed);
                    self.add_to_path(node, &removed, -1.0);
                    self.removed = removed;
                }
                _ => break,
            }
        }
        if topo == Topology::Single {
            while self.leaves[li].r > r_max {
                let leaf = &mut self.leaves[li];
                let Some((i, _)) = leaf.least_significant() else {
                    break;
                };
                leaf.remove(i, &mut self.scratch, &mut self.removed);
                leaf.counters.forced += 1;
                let removed = std::mem::take(&mut self.removed);
                self.add_to_path(node, &removed, -1.0);
                self.removed = removed;
            }
        }
        let rebuild_drift = self.params.params().rebuild_drift;
        let kern = &self.params.kernel;
        self.repair.reserve(self.leaves[li].cap);
        if self.leaves[li].health_check(health_every, rebuild_drift, kern, &mut self.scratch) {
            self.repair.start(li, &self.leaves[li]);
        }
        self.repair.step(&mut self.leaves, kern);
        outcome
    }

    /// Route `zq` from the root to a leaf: returns (leaf node, leaf index, parent node or
    /// `NO_PARENT`). Every parent has at least two children (by construction, and checked on
    /// restore), so the descent always ends at a leaf.
    #[inline]
    pub(crate) fn route(&self, zq: &[f64]) -> (usize, usize, u32) {
        let dx = self.input_dim();
        let mut node = 0usize;
        let mut parent = NO_PARENT;
        loop {
            let children = match &self.nodes[node].kind {
                NodeKind::Leaf(li) => return (node, *li as usize, parent),
                NodeKind::Parent(children) => children,
            };
            let mut best = (f64::INFINITY, children.first().copied().unwrap_or(0));
            for &c in children {
                let c_us = c as usize;
                let d = sqdist(zq, &self.centre[c_us * dx..(c_us + 1) * dx]);
                if d < best.0 {
                    best = (d, c);
                }
            }
            parent = node as u32;
            node = best.1 as usize;
        }
    }

    /// Add `sign · z` to the sums of `node` and all its ancestors and refresh their centres.
    fn add_to_path(&mut self, node: usize, z: &[f64], sign: f64) {
        let dx = self.input_dim();
        let mut n = node as u32;
        while n != NO_PARENT {
            let i = n as usize;
            if sign > 0.0 {
                self.count[i] += 1;
            } else {
                self.count[i] -= 1;
            }
            let cnt = self.count[i].max(1) as f64;
            let s = &mut self.sum[i * dx..(i + 1) * dx];
            let c = &mut self.centre[i * dx..(i + 1) * dx];
            for d in 0..dx {
                s[d] += sign * z[d];
                c[d] = s[d] / cnt;
            }
            n = self.nodes[i].parent;
        }
    }

    fn push_node(&mut self, parent: u32, kind: NodeKind) -> usize {
        let dx = self.input_dim();
        self.nodes.push(Node { parent, kind });
        self.sum.extend(std::iter::repeat_n(0.0, dx));
        self.centre.extend(std::iter::repeat_n(0.0, dx));
        self.count.push(0);
        self.nodes.len() - 1
    }

    fn node_depth(&self, mut n: usize) -> usize {
        let mut d = 0;
        while self.nodes[n].parent != NO_PARENT {
            n = self.nodes[n].parent as usize;
            d += 1;
        }
        d
    }

    /// A significant datum at a full leaf: new sibling, or split (module docs).
    fn spawn(&mut self, leaf_node: usize, old_leaf: usize, zq: &[f64], y: &[f64]) {
        let (dx, dy, no) = (self.input_dim(), self.output_dim(), self.params.n_omega);
        let max_children = self.params.max_children;
        let cap = self.params.params().r_max + 1;
        let mut fresh = Sogp::empty(dx, dy, no, cap);
        fresh.init_with(
            &self.params.kernel,
            &self.params.noise_var,
            zq,
            y,
            &mut self.scratch,
        );
        let new_leaf = self.leaves.len() as u32;
        self.leaves.push(fresh);
        let parent = self.nodes[leaf_node].parent;
        let has_room = parent != NO_PARENT
            && matches!(&self.nodes[parent as usize].kind,
                NodeKind::Parent(ch) if ch.len() < max_children);
        let new_node = if has_room {
            let nn = self.push_node(parent, NodeKind::Leaf(new_leaf));
            if let NodeKind::Parent(ch) = &mut self.nodes[parent as usize].kind {
                ch.push(nn as u32);
            }
            nn
        } else {
            // The leaf becomes a parent of (its own model, the new leaf).
            let keep = self.push_node(leaf_node as u32, NodeKind::Leaf(old_leaf as u32));
            self.sum
                .copy_within(leaf_node * dx..(leaf_node + 1) * dx, keep * dx);
            self.centre
                .copy_within(leaf_node * dx..(leaf_node + 1) * dx, keep * dx);
            self.count[keep] = self.count[leaf_node];
            let nn = self.push_node(leaf_node as u32, NodeKind::Leaf(new_leaf));
            let mut ch = Vec::with_capacity(4);
            ch.push(keep as u32);
            ch.push(nn as u32);
            self.nodes[leaf_node].kind = NodeKind::Parent(ch);
            nn
        };
        self.add_to_path(new_node, zq, 1.0);
        self.depth = self.depth.max(self.node_depth(new_node));
        self.spawned = self.spawned.wrapping_add(1);
    }

    /// Model-wide statistics.
    pub fn stats(&self) -> Stats {
        let mut c = LeafCounters::default();
        let mut residual = 0.0f64;
        let mut heap = 0usize;
        for l in &self.leaves {
            c.added += l.counters.added;
            c.projected += l.counters.projected;
            c.pruned += l.counters.pruned;
            c.forced += l.counters.forced;
            c.health_checks += l.counters.health_checks;
            c.rebuilds += l.counters.rebuilds;
            c.var_clamps += l.counters.var_clamps;
            c.skipped += l.counters.skipped;
            residual = crate::linalg::nan_max(residual, l.last_residual);
            heap += l.heap_bytes();
        }
        heap += 8 * (self.sum.capacity() + self.centre.capacity() + self.count.capacity());
        heap += self.nodes.capacity() * std::mem::size_of::<Node>();
        for n in &self.nodes {
            if let NodeKind::Parent(ch) = &n.kind {
                heap += 4 * ch.capacity();
            }
        }
        Stats {
            learned: self.learned,
            leaves: self.leaves.len(),
            parents: self.nodes.len() - self.leaves.len(),
            depth: self.depth,
            basis_points: self.basis_points(),
            max_leaf_points: self.leaves.iter().map(|l| l.r).max().unwrap_or(0),
            leaf_counters: c,
            spawned: self.spawned,
            query_var_clamps: self.query_clamps.load(Ordering::Relaxed),
            q_residual: residual,
            repairs_installed: self.repair.installed,
            repairs_abandoned: self.repair.abandoned,
            heap_bytes: heap + 8 * (self.repair.l.capacity() + self.repair.x.capacity()),
        }
    }

    /// Numerical drift: the largest absolute entry of `Q · K(X_R,X_R) − I` over all leaves,
    /// with `K` recomputed from the basis points. `O(Σ R³)`: a diagnostic, not for the
    /// control loop.
    pub fn drift(&self) -> f64 {
        self.leaves
            .iter()
            .map(|l| l.drift(&self.params.kernel))
            .fold(0.0, crate::linalg::nan_max)
    }

    /// Rebuild `Q = K(X_R,X_R)⁻¹` from scratch (Cholesky) in every leaf, `O(Σ R³)`. Returns the
    /// number of leaves whose Gram matrix was not numerically positive definite (those keep
    /// their incrementally updated `Q`).
    pub fn rebuild(&mut self) -> usize {
        let kern = &self.params.kernel;
        let mut failed = 0;
        for l in &mut self.leaves {
            if !l.rebuild(kern) {
                failed += 1;
            }
        }
        failed
    }

    /// Rebuild `Q` of leaf `i` from scratch (Cholesky, `O(R³)`). `None` if there is no leaf
    /// `i`; `Some(false)` if its Gram matrix is not numerically positive definite (its `Q` is
    /// kept).
    pub fn rebuild_leaf(&mut self, i: usize) -> Option<bool> {
        let kern = &self.params.kernel;
        self.leaves.get_mut(i).map(|l| l.rebuild(kern))
    }

    /// Read-only view of leaf `i` (`0..leaf_count()`), for inspection and tests.
    pub fn leaf(&self, i: usize) -> Option<LeafView<'_>> {
        self.leaves.get(i).map(|leaf| LeafView { leaf })
    }

    /// Check the tree's structural invariants: every leaf holds at most `r_max` points, every
    /// parent at most `max_children` children, every node's count and centre equal the count
    /// and mean of its subtree's basis points (to `tol`, relative to the point scale).
    pub fn check_invariants(&self, tol: f64) -> Result<(), String> {
        let dx = self.input_dim();
        let p = self.params.params();
        let limit = match p.topology {
            Topology::Tree | Topology::Single => p.r_max,
        };
        for (i, l) in self.leaves.iter().enumerate() {
            if l.r > limit {
                return Err(format!("leaf {i} holds {} > r_max = {limit} points", l.r));
            }
        }
        // Recompute subtree sums bottom-up by visiting each leaf's ancestors.
        let mut sum = vec![0.0; self.nodes.len() * dx];
        let mut count = vec![0u64; self.nodes.len()];
        for (n, node) in self.nodes.iter().enumerate() {
            match &node.kind {
                NodeKind::Parent(ch) => {
                    if ch.len() > self.params.max_children {
                        return Err(format!("node {n} has {} children", ch.len()));
                    }
                    for &c in ch {
                        if self.nodes[c as usize].parent as usize != n {
                            return Err(format!("child {c} of {n} has another parent"));
                        }
                    }
                }
                NodeKind::Leaf(li) => {
                    let leaf = &self.leaves[*li as usize];
                    let mut a = n as u32;
                    while a != NO_PARENT {
                        let ai = a as usize;
                        count[ai] += leaf.r as u64;
                        for i in 0..leaf.r {
                            for d in 0..dx {
                                sum[ai * dx + d] += leaf.point(i)[d];
                            }
                        }
                        a = self.nodes[ai].parent;
                    }
                }
            }
        }
        for n in 0..self.nodes.len() {
            if count[n] != self.count[n] {
                return Err(format!("node {n}: count {} != {}", self.count[n], count[n]));
            }
            if count[n] == 0 {
                continue;
            }
            for d in 0..dx {
                let want = sum[n * dx + d] / count[n] as f64;
                let got = self.centre[n * dx + d];
                if (want - got).abs() > tol * (1.0 + want.abs()) {
                    return Err(format!("node {n}: centre[{d}] = {got}, mean = {want}"));
                }
            }
        }
        Ok(())
    }

    /// Posterior mean and latent variance (no noise) of every output at `x` (Eqs. 2, 5), with
    /// the configured [`PredictionMode`]. Allocation-free given a [`Workspace`].
    pub fn predict(
        &self,
        x: &[f64],
        ws: &mut Workspace,
        mean: &mut [f64],
        var: &mut [f64],
    ) -> Result<(), PredictError> {
        let dy = self.output_dim();
        check_buf("mean", mean, dy)?;
        check_buf("var", var, dy)?;
        self.query(x, ws, mean, var, false)
    }

    /// Turn latent variances (as `predict` returns them) into variances of a new noisy
    /// observation, `σ²(x) + σ_ε²` per output.
    pub fn add_noise(&self, var: &mut [f64]) {
        for (v, &n) in var.iter_mut().zip(&self.params.noise_var) {
            *v += n;
        }
    }

    /// Mean and variance as [`Lsogp::predict`], plus the Jacobian of the mean, `d_y × d_x`
    /// row-major (`jac[j·d_x + i] = ∂μⱼ/∂xᵢ`, Eqs. 23, 25), and the gradient of each output's
    /// variance, `d_y × d_x` (Eq. 24). Exact for the configured prediction mode.
    pub fn jacobian(
        &self,
        x: &[f64],
        ws: &mut Workspace,
        mean: &mut [f64],
        var: &mut [f64],
        jac: &mut [f64],
        var_grad: &mut [f64],
    ) -> Result<(), PredictError> {
        let (dx, dy) = (self.input_dim(), self.output_dim());
        check_buf("mean", mean, dy)?;
        check_buf("var", var, dy)?;
        check_buf("jacobian", jac, dy * dx)?;
        check_buf("var_grad", var_grad, dy * dx)?;
        self.query(x, ws, mean, var, true)?;
        // query left metric-space gradients in ws.gm / ws.gv; pull back to input space.
        let kern = &self.params.kernel;
        for j in 0..dy {
            kern.pullback(&ws.gm[j * dx..(j + 1) * dx], &mut jac[j * dx..(j + 1) * dx]);
            kern.pullback(
                &ws.gv[j * dx..(j + 1) * dx],
                &mut var_grad[j * dx..(j + 1) * dx],
            );
        }
        Ok(())
    }

    /// Candidate experts for a query routed to `node`: the routed leaf, plus, in Mixture mode,
    /// the nearest sibling leaves, into `ws.experts[..ws.n_experts]` sorted by distance.
    fn select_experts(&self, node: usize, parent: u32, ws: &mut Workspace) {
        let dx = self.input_dim();
        let k = match self.params.params().prediction {
            PredictionMode::Nearest => 1,
            PredictionMode::Mixture { k } => k,
        };
        ws.n_experts = 0;
        if k == 1 || parent == NO_PARENT {
            ws.experts[0] = (0.0, node as u32);
            ws.n_experts = 1;
        } else if let NodeKind::Parent(ch) = &self.nodes[parent as usize].kind {
            for &c in ch {
                if !matches!(self.nodes[c as usize].kind, NodeKind::Leaf(_)) {
                    continue;
                }
                let cu = c as usize;
                let d = sqdist(&ws.zq, &self.centre[cu * dx..(cu + 1) * dx]);
                insert_top_k(&mut ws.experts, &mut ws.n_experts, k, (d, c));
            }
        }
    }

    /// The leaves (indices `0..leaf_count()`) whose models answer a query at `x`, nearest
    /// first: one in `Nearest` mode, up to `k` in `Mixture` mode. Predictions are smooth
    /// wherever this set does not change; a diagnostic (it allocates).
    pub fn experts(&self, x: &[f64]) -> Result<Vec<usize>, PredictError> {
        check_input(x, self.input_dim())?;
        let mut ws = Workspace::new(self);
        self.params.kernel.to_metric(x, &mut ws.zq);
        let (node, _, parent) = self.route(&ws.zq);
        self.select_experts(node, parent, &mut ws);
        Ok(ws.experts[..ws.n_experts]
            .iter()
            .filter_map(|&(_, n)| match self.nodes[n as usize].kind {
                NodeKind::Leaf(li) => Some(li as usize),
                NodeKind::Parent(_) => None,
            })
            .collect())
    }

    fn query(
        &self,
        x: &[f64],
        ws: &mut Workspace,
        mean: &mut [f64],
        var: &mut [f64],
        grads: bool,
    ) -> Result<(), PredictError> {
        let (dx, dy, no) = (self.input_dim(), self.output_dim(), self.params.n_omega);
        check_input(x, dx)?;
        ws.check(self)?;
        self.params.kernel.to_metric(x, &mut ws.zq);
        if let Some(index) = ws
            .zq
            .iter()
            .position(|v| v.is_nan() || v.abs() > MAX_ABS_METRIC)
        {
            return Err(PredictError::InputTooLarge {
                index,
                value: x[index],
            });
        }
        let prior = self.params.kernel.signal_var();
        if self.learned == 0 || self.count[0] == 0 {
            mean.fill(0.0);
            var.fill(prior);
            ws.gm.fill(0.0);
            ws.gv.fill(0.0);
            return Ok(());
        }
        let (node, _, parent) = self.route(&ws.zq);
        self.select_experts(node, parent, ws);
        let mut clamps = 0;
        let ne = ws.n_experts;
        for e in 0..ne {
            let NodeKind::Leaf(li) = self.nodes[ws.experts[e].1 as usize].kind else {
                continue;
            };
            let leaf = &self.leaves[li as usize];
            let (em, ev) = (
                &mut ws.emean[e * dy..(e + 1) * dy],
                &mut ws.evar[e * no..(e + 1) * no],
            );
            let g = if grads {
                Some((
                    &mut ws.egm[e * dy * dx..(e + 1) * dy * dx],
                    &mut ws.egv[e * no * dx..(e + 1) * no * dx],
                    &mut ws.gacc[..],
                ))
            } else {
                None
            };
            clamps += leaf.predict(&self.params.kernel, &ws.zq, &mut ws.k, &mut ws.s, em, ev, g);
        }
        if clamps > 0 {
            self.query_clamps.fetch_add(clamps, Ordering::Relaxed);
        }
        if ne == 1 {
            mean.copy_from_slice(&ws.emean[..dy]);
            for j in 0..dy {
                var[j] = ws.evar[if no == 1 { 0 } else { j }];
            }
            if grads {
                ws.gm.copy_from_slice(&ws.egm[..dy * dx]);
                for j in 0..dy {
                    let o = if no == 1 { 0 } else { j };
                    let (src, dst) = (o * dx, j * dx);
                    ws.gv[dst..dst + dx].copy_from_slice(&ws.egv[src..src + dx]);
                }
            }
            return Ok(());
        }
        ws.combine(prior, dy, dx, no, mean, var, grads);
        Ok(())
    }
}

fn insert_top_k(buf: &mut [(f64, u32)], n: &mut usize, k: usize, item: (f64, u32)) {
    if *n < k {
        buf[*n] = item;
        *n += 1;
    } else if item.0 < buf[*n - 1].0 {
        buf[*n - 1] = item;
    } else {
        return;
    }
    // Insertion sort step: keep buf[..n] sorted by distance (ties keep the earlier child).
    let mut i = *n - 1;
    while i > 0 && buf[i].0 < buf[i - 1].0 {
        buf.swap(i, i - 1);
        i -= 1;
    }
}

/// Caller-owned scratch for queries, sized once for a model (see [`Workspace::new`]).
#[derive(Debug, Clone)]
pub struct Workspace {
    cap: usize,
    dx: usize,
    dy: usize,
    n_omega: usize,
    max_k: usize,
    zq: Vec<f64>,
    k: Vec<f64>,
    s: Vec<f64>,
    experts: Vec<(f64, u32)>,
    n_experts: usize,
    emean: Vec<f64>,
    evar: Vec<f64>,
    egm: Vec<f64>,
    egv: Vec<f64>,
    /// Metric-space Jacobian of the mean, `d_y × d_x`.
    gm: Vec<f64>,
    /// Metric-space variance gradient per output, `d_y × d_x`.
    gv: Vec<f64>,
    d_wsum: Vec<f64>,
    d_tau: Vec<f64>,
    d_num: Vec<f64>,
    /// Gradient scratch: coefficient and offset columns, `(d_y + n_omega + d_x) × cap`.
    gacc: Vec<f64>,
}

impl Workspace {
    /// Scratch sized for `model` (its `r_max`, dimensions and mixture size).
    pub fn new(model: &Lsogp) -> Self {
        let p = model.params.params();
        let (dx, dy, no) = (model.input_dim(), model.output_dim(), model.params.n_omega);
        let cap = p.r_max + 1;
        let max_k = match p.prediction {
            PredictionMode::Nearest => 1,
            PredictionMode::Mixture { k } => k,
        };
        Self {
            cap,
            dx,
            dy,
            n_omega: no,
            max_k,
            zq: vec![0.0; dx],
            k: vec![0.0; cap],
            s: vec![0.0; cap * no],
            experts: vec![(0.0, 0); max_k],
            n_experts: 0,
            emean: vec![0.0; max_k * dy],
            evar: vec![0.0; max_k * no],
            egm: vec![0.0; max_k * dy * dx],
            egv: vec![0.0; max_k * no * dx],
            gm: vec![0.0; dy * dx],
            gv: vec![0.0; dy * dx],
            d_wsum: vec![0.0; dx],
            d_tau: vec![0.0; dx],
            d_num: vec![0.0; dx],
            gacc: vec![0.0; (dx + dy + no) * cap],
        }
    }

    fn check(&self, m: &Lsogp) -> Result<(), PredictError> {
        let p = m.params.params();
        let k = match p.prediction {
            PredictionMode::Nearest => 1,
            PredictionMode::Mixture { k } => k,
        };
        let fits = self.cap > p.r_max
            && self.dx == m.input_dim()
            && self.dy == m.output_dim()
            && self.n_omega == m.params.n_omega
            && self.max_k >= k;
        if fits {
            Ok(())
        } else {
            Err(PredictError::Workspace {
                needed: p.r_max + 1,
                has: self.cap,
            })
        }
    }

    /// Generalised product of experts over `n_experts` (module docs), with exact gradients.
    #[allow(clippy::too_many_arguments)]
    fn combine(
        &mut self,
        prior: f64,
        dy: usize,
        dx: usize,
        no: usize,
        mean: &mut [f64],
        var: &mut [f64],
        grads: bool,
    ) {
        let ne = self.n_experts;
        let vmin = 1e-12 * prior;
        for j in 0..dy {
            let o = if no == 1 { 0 } else { j };
            // Raw weights and their sum.
            let mut wsum = 0.0;
            self.d_wsum.fill(0.0);
            for e in 0..ne {
                let v = self.evar[e * no + o].max(vmin);
                let w = 0.5 * (prior / v).ln();
                if w > 0.0 {
                    wsum += w;
                    if grads && self.evar[e * no + o] > vmin {
                        let dv = &self.egv[(e * no + o) * dx..(e * no + o + 1) * dx];
                        for d in 0..dx {
                            self.d_wsum[d] += -0.5 * dv[d] / v;
                        }
                    }
                }
            }
            if wsum <= 0.0 {
                // Every expert is at the prior: the routed leaf (expert 0) answers alone.
                mean[j] = self.emean[j];
                var[j] = self.evar[o];
                if grads {
                    let src = &self.egm[j * dx..(j + 1) * dx];
                    self.gm[j * dx..(j + 1) * dx].copy_from_slice(src);
                    let srcv = &self.egv[o * dx..(o + 1) * dx];
                    self.gv[j * dx..(j + 1) * dx].copy_from_slice(srcv);
                }
                continue;
            }
            let mut tau = 0.0;
            let mut num = 0.0;
            self.d_tau.fill(0.0);
            self.d_num.fill(0.0);
            for e in 0..ne {
                let raw_v = self.evar[e * no + o];
                let v = raw_v.max(vmin);
                let wr = 0.5 * (prior / v).ln();
                if wr <= 0.0 {
                    continue;
                }
                let w = wr / wsum;
                let mu = self.emean[e * dy + j];
                tau += w / v;
                num += w * mu / v;
                if grads {
                    let dv_live = raw_v > vmin;
                    let dv = &self.egv[(e * no + o) * dx..(e * no + o + 1) * dx];
                    let dmu = &self.egm[(e * dy + j) * dx..(e * dy + j + 1) * dx];
                    for d in 0..dx {
                        let dvd = if dv_live { dv[d] } else { 0.0 };
                        let dwr = -0.5 * dvd / v;
                        let dw = (dwr - w * self.d_wsum[d]) / wsum;
                        self.d_tau[d] += dw / v - w * dvd / (v * v);
                        self.d_num[d] += dw * mu / v + w * dmu[d] / v - w * mu * dvd / (v * v);
                    }
                }
            }
            let m = num / tau;
            mean[j] = m;
            var[j] = 1.0 / tau;
            if grads {
                for d in 0..dx {
                    self.gm[j * dx + d] = (self.d_num[d] - m * self.d_tau[d]) / tau;
                    self.gv[j * dx + d] = -self.d_tau[d] / (tau * tau);
                }
            }
        }
    }
}

/// Read-only view of one leaf; matrices are copied out as full `R × R` row-major.
#[derive(Debug, Clone, Copy)]
pub struct LeafView<'a> {
    leaf: &'a Sogp,
}

impl LeafView<'_> {
    /// Number of basis points `R`.
    pub fn len(&self) -> usize {
        self.leaf.r
    }
    /// Whether the leaf holds no point.
    pub fn is_empty(&self) -> bool {
        self.leaf.r == 0
    }
    /// Basis point `i` (`0..len()`) in metric coordinates `z = W x`.
    pub fn point_metric(&self, i: usize) -> Option<&[f64]> {
        (i < self.leaf.r).then(|| self.leaf.point(i))
    }
    fn compact(&self, m: &[f64]) -> Vec<f64> {
        crate::linalg::sym_full(m, self.leaf.cap, self.leaf.r)
    }
    /// `Q`, the running inverse of `K(X_R,X_R)`, as a full `R × R` row-major matrix.
    pub fn q(&self) -> Vec<f64> {
        self.compact(&self.leaf.q)
    }
    /// `Ω` number `o` (0 when outputs share it), full `R × R` row-major; `None` past the last.
    pub fn omega(&self, o: usize) -> Option<Vec<f64>> {
        let c2 = self.leaf.cap * self.leaf.cap;
        (o < self.leaf.n_omega).then(|| self.compact(&self.leaf.omega[o * c2..(o + 1) * c2]))
    }
    /// `α`, `R × d_y` row-major.
    pub fn alpha(&self) -> Vec<f64> {
        self.leaf.alpha[..self.leaf.r * self.leaf.dy].to_vec()
    }
    /// The leaf's counters.
    pub fn counters(&self) -> LeafCounters {
        self.leaf.counters
    }
    /// Heap bytes held by this leaf.
    pub fn heap_bytes(&self) -> usize {
        self.leaf.heap_bytes()
    }
}

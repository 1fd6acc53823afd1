//! The tree of local models, in three topologies ([`Topology`]), and prediction from it.
//!
//! Nodes live in an arena. A leaf owns a local model ([`crate::sogp`]); a parent owns a list of
//! children (the paper's tree) or a cut (the split tree). Every node keeps the sum and count of
//! the basis points in its subtree, so its centre (the mean of those points, in the kernel
//! metric's coordinates `z = W x`) is kept incrementally in `O(depth · d_x)` per change.
//!
//! **[`Topology::Tree`], the paper's Algorithm 2.** Learning routes `z` from the root to the
//! nearest child at every level. At the leaf the datum is assessed; if it is significant
//! (`e > ν`) and the leaf already holds `r_max` points:
//! - if the leaf's parent has fewer than `max_children` children, a new leaf initialised with
//!   the datum becomes its sibling;
//! - otherwise (or at the root) the leaf becomes a parent whose two children are its own model
//!   (moved, which is the paper's exact copy without the copy) and a new leaf with the datum.
//!
//! Otherwise the leaf learns it by Algorithm 1, then prunes (at most twice, only while it holds
//! more than `prune_after` points, only points whose score is below `ν`). Cost per sample:
//! `O(depth · max_children · d_x + r_max²)`. A new leaf starts from one point, so information
//! fragments over many thin leaves.
//!
//! **[`Topology::Split`].** A full leaf splits into two children along a direction of its
//! points' spread at their median; each child inherits its half of the parent's points and
//! what the parent learned there, built over the following calls (`split.rs`). Routing is one
//! comparison (or one `d_x` dot product) per level, an overlap around each cut is learned by
//! both children, and smooth gate weights blend the children's predictions across it
//! (`gate.rs`, `blend.rs`).
//!
//! **[`Topology::Single`]** is one local model (SOGP).
//!
//! **Prediction.** [`PredictionMode::Nearest`] uses the routed leaf (Eqs. 2, 5) and its exact
//! gradients (Eqs. 23–25). [`PredictionMode::Mixture`] takes `k` leaves near the query (the
//! routed leaf and its sibling leaves in the tree; the routed leaf and the leaves across the
//! cuts above it in the split tree) and combines them as a generalised product of experts:
//! with prior variance `s²`, leaf mean `μₑ` and variance `vₑ`, weight
//! `w̃ₑ = max(0, ½ ln(s²/vₑ))`, `wₑ = w̃ₑ / Σw̃`, precision `τ = Σ wₑ/vₑ`, mean
//! `μ = (Σ wₑ μₑ/vₑ)/τ`, variance `1/τ`. A leaf far from the query has `vₑ → s²` and weight
//! `→ 0`, so it fades out instead of pulling the estimate to the prior. Both are piecewise
//! smooth: the chosen leaves change on borders. [`PredictionMode::Blend`] (split tree only)
//! combines every leaf its gates admit as a product of experts with the gate weights as
//! expert weights (`blend.rs`), and is continuously differentiable everywhere. Every
//! Jacobian differentiates the whole expression, weights included.

use std::sync::atomic::{AtomicU64, Ordering};

use crate::error::{InputError, LearnError, ParamError, Which};
use crate::linalg::sqdist;
use crate::params::{PredictionMode, Topology, ValidParams};

/// Largest metric coordinate `|(W x)_d|` accepted: squared distances between such points stay
/// finite for every `d_x ≤ 256`.
pub(crate) const MAX_ABS_METRIC: f64 = 1e150;
use crate::repair::Repair;
use crate::sogp::{LearnScratch, Sogp};

mod blend;
mod budget;
mod cow;
mod gate;
mod inspect;
mod mixture;
mod predict;
mod split;

pub use budget::Budget;
#[cfg(feature = "serde")]
pub(crate) use budget::MergeJob;
pub(crate) use cow::Leaf;
#[cfg(feature = "serde")]
pub(crate) use gate::Gate;
pub use inspect::{Cut, LeafView, Stats, Surprise};
pub use predict::Workspace;
#[cfg(feature = "serde")]
pub(crate) use split::SplitJob;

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
    /// [`Topology::Split`]: a cut, index into `Lsogp::gates`.
    Gate(u32),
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
    /// [`Topology::Split`]: the datum was significant at a full leaf and started splitting
    /// it; the leaf projected the datum and its children-to-be learned it.
    Split,
    /// The leaf's state gave a non-finite assessment even after rebuilding `Q`; the datum was
    /// not used (counted in [`crate::LeafCounters::skipped`]; never expected).
    Skipped,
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
    /// The local models, shared copy-on-write with copies of the model (`cow.rs`).
    pub(crate) leaves: Vec<Leaf>,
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
    /// [`Topology::Split`]: the cuts, their directions (`d_x` each), the split being built
    /// and its direction.
    pub(crate) gates: Vec<gate::Gate>,
    pub(crate) gate_dir: Vec<f64>,
    pub(crate) job: Option<split::SplitJob>,
    pub(crate) job_dir: Vec<f64>,
    /// Counters of the leaves that splits replaced.
    pub(crate) retired: crate::sogp::LeafCounters,
    /// The model's surprise: each sample's `z²` against the leaf that learned it (for a
    /// split tree's sample, the learner leaf); its `forgets` counts the model-wide
    /// back-to-prior steps ([`crate::Forgetting::Auto`]).
    pub(crate) surprise: crate::sogp::Surprise,
    /// Back-to-prior steps of single leaves, model-wide ones included.
    pub(crate) forgotten: u64,
    /// The memory budget's merge being run (`budget.rs`), merges completed and the points
    /// they moved.
    pub(crate) merge: Option<budget::MergeJob>,
    /// See `merge`.
    pub(crate) reclaimed: u64,
    /// See `merge`.
    pub(crate) reclaimed_points: u64,
    /// Spare leaf buffers (not model state).
    pub(crate) pool: Vec<Leaf>,
    split_scratch: split::SplitScratch,
    scratch: LearnScratch,
    zq: Vec<f64>,
    removed: Vec<f64>,
    /// A merge's point and target (`d_x`, `d_y`).
    zq_merge: Vec<f64>,
    y_merge: Vec<f64>,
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
            gates: self.gates.clone(),
            gate_dir: self.gate_dir.clone(),
            job: self.job.clone(),
            job_dir: self.job_dir.clone(),
            retired: self.retired,
            surprise: self.surprise,
            forgotten: self.forgotten,
            merge: self.merge,
            reclaimed: self.reclaimed,
            reclaimed_points: self.reclaimed_points,
            pool: Vec::new(),
            split_scratch: self.split_scratch.clone(),
            scratch: self.scratch.clone(),
            zq: self.zq.clone(),
            removed: self.removed.clone(),
            zq_merge: self.zq_merge.clone(),
            y_merge: self.y_merge.clone(),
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
            && self.gates == o.gates
            && self.gate_dir == o.gate_dir
            && self.job == o.job
            && (self.job.is_none() || self.job_dir == o.job_dir)
            && self.retired == o.retired
            && self.surprise == o.surprise
            && self.forgotten == o.forgotten
            && self.merge == o.merge
            && self.reclaimed == o.reclaimed
            && self.reclaimed_points == o.reclaimed_points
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
            leaves: vec![Leaf::from(root)],
            sum: vec![0.0; dx],
            centre: vec![0.0; dx],
            count: vec![0],
            learned: 0,
            spawned: 0,
            depth: 0,
            query_clamps: AtomicU64::new(0),
            repair: Repair::default(),
            gates: Vec::new(),
            gate_dir: Vec::new(),
            job: None,
            job_dir: vec![0.0; dx],
            retired: crate::sogp::LeafCounters::default(),
            surprise: crate::sogp::Surprise::default(),
            forgotten: 0,
            merge: None,
            reclaimed: 0,
            reclaimed_points: 0,
            zq_merge: vec![0.0; dx],
            y_merge: vec![0.0; dy],
            pool: Vec::with_capacity(4),
            split_scratch: split::SplitScratch::new(cap, dx),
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
        crate::check_sample(x, y, self.input_dim(), self.output_dim())?;
        let mut zq = std::mem::take(&mut self.zq);
        self.params.kernel.to_metric(x, &mut zq);
        if let Some(index) = zq
            .iter()
            .position(|v| v.is_nan() || v.abs() > MAX_ABS_METRIC)
        {
            self.zq = zq;
            return Err(LearnError::Input(InputError::TooLarge {
                which: Which::Input,
                index,
                value: x[index],
            }));
        }
        self.scratch.z2 = f64::NAN;
        let outcome = self.learn_metric(&zq, y);
        self.zq = zq;
        // Saturates: a restored count at 2⁶⁴−1 stays there rather than wrapping to 0.
        self.learned = self.learned.saturating_add(1);
        let p = self.params.params();
        self.surprise
            .observe(self.scratch.z2, p.surprise_window, p.surprise_reference);
        self.forgotten += std::mem::take(&mut self.scratch.forgets);
        // The model-wide detector: a change every leaf feels (a payload, a recalibration)
        // shows in the model's surprise long before each leaf has seen a window of it.
        if p.forgetting == crate::Forgetting::Auto
            && self.surprise.fires(p.surprise_threshold, p.surprise_window)
        {
            let step = p.forget_step;
            self.forget(step);
            self.surprise.forgets += 1;
        }
        Ok(outcome)
    }

    fn learn_metric(&mut self, zq: &[f64], y: &[f64]) -> LearnOutcome {
        if self.params.params().topology == Topology::Split {
            return self.learn_split(zq, y);
        }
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
            let a = leaf.init_with(kern, nv, zq, y, &mut self.scratch);
            self.scratch.z2 = a.z2;
            leaf.after_learning(a.z2, self.params.params(), false, &mut self.scratch);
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
        self.scratch.z2 = a.z2;
        let significant = a.gamma >= min_res * a.kxx && a.e > nu;
        let outcome = if significant && topo == Topology::Tree && leaf.r >= r_max {
            // The full leaf does not learn the sample (a new leaf does), but it was surprised.
            leaf.after_learning(a.z2, self.params.params(), false, &mut self.scratch);
            self.spawn(node, li, zq, y);
            self.repair.step(&mut self.leaves, &self.params.kernel);
            return LearnOutcome::Spawned;
        } else if significant {
            leaf.add(zq, y, &a, &self.scratch);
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
        self.leaves[li].after_learning(a.z2, self.params.params(), true, &mut self.scratch);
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
                NodeKind::Gate(_) => {
                    let leaf = self.route_hard(zq, node);
                    let li = match self.nodes[leaf].kind {
                        NodeKind::Leaf(li) => li as usize,
                        _ => 0,
                    };
                    return (leaf, li, self.nodes[leaf].parent);
                }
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
        path_add(
            &self.nodes,
            &mut self.count,
            &mut self.sum,
            &mut self.centre,
            node,
            z,
            sign,
        );
    }

    pub(crate) fn push_node(&mut self, parent: u32, kind: NodeKind) -> usize {
        let dx = self.input_dim();
        self.nodes.push(Node { parent, kind });
        self.sum.extend(std::iter::repeat_n(0.0, dx));
        self.centre.extend(std::iter::repeat_n(0.0, dx));
        self.count.push(0);
        self.nodes.len() - 1
    }

    pub(crate) fn node_depth(&self, mut n: usize) -> usize {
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
        self.leaves.push(Leaf::from(fresh));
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
}

/// Add `sign · z` to the sums of `node` and all its ancestors and refresh their centres
/// (`O(depth · d_x)`).
pub(crate) fn path_add(
    nodes: &[Node],
    count: &mut [u64],
    sum: &mut [f64],
    centre: &mut [f64],
    node: usize,
    z: &[f64],
    sign: f64,
) {
    let dx = z.len();
    let mut n = node as u32;
    while n != NO_PARENT {
        let i = n as usize;
        if sign > 0.0 {
            count[i] += 1;
        } else {
            count[i] -= 1;
        }
        let cnt = count[i].max(1) as f64;
        let s = &mut sum[i * dx..(i + 1) * dx];
        let c = &mut centre[i * dx..(i + 1) * dx];
        for d in 0..dx {
            s[d] += sign * z[d];
            c[d] = s[d] / cnt;
        }
        n = nodes[i].parent;
    }
}

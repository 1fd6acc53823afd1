//! Inspection: model-wide statistics, drift and rebuild diagnostics, the structural
//! invariants, and read-only views of the leaves.

use std::sync::atomic::Ordering;

use super::{Lsogp, Node, NodeKind, NO_PARENT};
use crate::params::Topology;
use crate::sogp::{LeafCounters, Sogp};

/// The surprise gauge (see [`Stats::surprise`]): how well the model predicted the samples it
/// learned. `z²` is a sample's squared standardised residual, the mean over outputs of
/// `(yⱼ − μⱼ)²/(σⱼ² + σ_εⱼ²)` with the mean and latent variance of the leaf that learned it,
/// taken before learning it: about 1 for a model that predicts as well as its variance says,
/// far above 1 while the model is wrong (a plant that changed, a region never seen with an
/// overconfident model). A control loop can slow down while `recent` is high.
#[derive(Debug, Clone, Copy, Default, PartialEq)]
#[cfg_attr(feature = "serde", derive(serde::Serialize, serde::Deserialize))]
pub struct Surprise {
    /// Mean `z²` over about the last `surprise_window` samples (exponential).
    pub recent: f64,
    /// Mean `z²` over about the last `surprise_reference` samples (exponential).
    pub long: f64,
    /// `z²` of the last sample learned (0 before the first).
    pub last: f64,
    /// The largest recent mean `z²` of any leaf.
    pub worst_leaf: f64,
    /// Leaves whose recent surprise exceeds `surprise_threshold` times their own long-run
    /// level now: the leaves the model is wrong in (under [`crate::Forgetting::Auto`], those
    /// forgetting, a step per `surprise_window` samples while it lasts).
    pub surprised_leaves: usize,
    /// Back-to-prior steps taken by single leaves so far ([`crate::Forgetting`]; a
    /// model-wide step counts one per leaf).
    pub forgetting_steps: u64,
    /// Model-wide back-to-prior steps ([`crate::Forgetting::Auto`]'s model-wide detector).
    pub model_forgets: u64,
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
    /// Sums of the leaves' counters, including the leaves a split replaced (a sample that a
    /// splitting leaf and one of its children-to-be both learned counts twice).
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
    /// Heap bytes held by the model: its leaves, a split's children being built, the spare
    /// leaf buffers it keeps for reuse, the repair buffers and the tree's arenas.
    pub heap_bytes: usize,
    /// The surprise gauge, model-wide and per leaf (summarised).
    pub surprise: Surprise,
    /// The memory budget: its size, the points held and how often room was made.
    pub budget: super::Budget,
}

impl Lsogp {
    /// The surprise gauge alone (what [`Lsogp::stats`] reports in `surprise`), `O(leaves)`.
    pub fn surprise(&self) -> Surprise {
        let p = self.params.params();
        let mut surprise = Surprise {
            recent: self.surprise.recent,
            long: self.surprise.long,
            last: self.surprise.last,
            forgetting_steps: self.forgotten,
            model_forgets: self.surprise.forgets,
            ..Surprise::default()
        };
        for l in &self.leaves {
            surprise.worst_leaf = surprise.worst_leaf.max(l.surprise.recent);
            surprise.surprised_leaves += usize::from(l.surprise.high(p.surprise_threshold));
        }
        surprise
    }

    /// Model-wide statistics.
    pub fn stats(&self) -> Stats {
        // Leaves replaced by their children left their counts in `retired`.
        let mut c = self.retired;
        let mut residual = 0.0f64;
        let mut heap = 0usize;
        for l in &self.leaves {
            c.absorb(&l.counters);
            residual = crate::linalg::nan_max(residual, l.last_residual);
            heap += l.heap_bytes();
        }
        // The children of a split being built and the spare buffers are held too.
        let spare = self.job.iter().flat_map(|j| j.children.iter());
        heap += spare
            .chain(self.pool.iter())
            .map(|l| l.heap_bytes())
            .sum::<usize>();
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
            surprise: self.surprise(),
            budget: self.budget(),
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

    /// Forget now, everywhere: one back-to-prior step ([`crate::Forgetting`]) by `lambda` in
    /// `[0, 1]` (clamped; NaN forgets nothing) on every leaf, the children of a split being
    /// built included, `O(Σ R²)`; `0` forgets every value learned and keeps the basis points
    /// and the tree. For a change the caller knows of (a tool change, a payload picked up).
    /// A split still copying its parent starts the copy over. Every leaf's recent surprise,
    /// and the model's, start over.
    pub fn forget(&mut self, lambda: f64) {
        let lambda = if lambda.is_nan() {
            1.0
        } else {
            lambda.clamp(0.0, 1.0)
        };
        let children = match self.job.as_mut() {
            Some(j) if !j.copying => &mut j.children[..],
            _ => &mut [],
        };
        for l in self.leaves.iter_mut().chain(children.iter_mut()) {
            l.forget(lambda);
            l.surprise.since = 0;
            self.forgotten += 1;
        }
        self.surprise.since = 0;
        if let Some(li) = self.job.as_ref().map(|j| j.leaf as usize) {
            self.restart_copy_of(li);
        }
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
        if let Some(li) = self.job.as_ref().map(|j| j.leaf as usize) {
            self.restart_copy_of(li);
        }
        failed
    }

    /// Rebuild `Q` of leaf `i` from scratch (Cholesky, `O(R³)`). `None` if there is no leaf
    /// `i`; `Some(false)` if its Gram matrix is not numerically positive definite (its `Q` is
    /// kept).
    pub fn rebuild_leaf(&mut self, i: usize) -> Option<bool> {
        let kern = &self.params.kernel;
        let done = self.leaves.get_mut(i).map(|l| l.rebuild(kern));
        self.restart_copy_of(i);
        done
    }

    /// Every basis point of `leaf` (at `node`) lies on its side of every cut above it (but the
    /// cut a merge is dissolving, for the leaf that absorbs the other side's points).
    fn check_sides(&self, node: usize, leaf: &Sogp) -> Result<(), String> {
        let mut child = node;
        let mut a = self.nodes[node].parent;
        // The leaves of the subtree absorbing a merged leaf learn its points on its side.
        let merging = self.merge.map(|j| j.node);
        while a != NO_PARENT {
            if merging == Some(a) && self.merge.is_some_and(|j| j.keep_node as usize == child) {
                child = a as usize;
                a = self.nodes[a as usize].parent;
                continue;
            }
            if let NodeKind::Gate(g) = self.nodes[a as usize].kind {
                let gate = self.gates[g as usize];
                let side = usize::from(gate.right as usize == child);
                for i in 0..leaf.r {
                    let s = self.gate_offset(g as usize, leaf.point(i));
                    if !super::gate::on_side(side, s, gate.half_width) {
                        return Err(format!(
                            "node {node}: point {i} at offset {s} is off side {side} of cut {a}"
                        ));
                    }
                }
            }
            child = a as usize;
            a = self.nodes[a as usize].parent;
        }
        Ok(())
    }

    /// The cuts of the split topology (empty for the other topologies), in the order they were
    /// made: each is the hyperplane `vᵀz = c` in metric coordinates with its overlap `|vᵀz − c| < o`.
    pub fn cuts(&self) -> Vec<Cut> {
        self.gates
            .iter()
            .enumerate()
            .map(|(g, gate)| Cut {
                direction: self.gate_dir(g).to_vec(),
                threshold: gate.threshold,
                half_width: gate.half_width,
            })
            .collect()
    }

    /// Read-only view of leaf `i` (`0..leaf_count()`), for inspection and tests.
    pub fn leaf(&self, i: usize) -> Option<LeafView<'_>> {
        self.leaves.get(i).map(|leaf| LeafView { leaf })
    }

    /// Check the tree's structural invariants: every leaf holds at most `r_max` points, every
    /// parent at most `max_children` children, every node's count and centre equal the count
    /// and mean of its subtree's basis points (to `tol`, relative to the point scale). In the
    /// split topology also: every cut has two children that name it as parent, and every
    /// basis point lies on its leaf's side of every cut above it, overlap included (where
    /// routing sends it); the children of a split being built hold at most `r_max` points.
    pub fn check_invariants(&self, tol: f64) -> Result<(), String> {
        let dx = self.input_dim();
        let p = self.params.params();
        let limit = p.r_max;
        if let Some(job) = &self.job {
            if let Some(c) = job.children.iter().find(|c| c.r > limit) {
                return Err(format!("a building child holds {} > r_max = {limit}", c.r));
            }
            if !matches!(self.nodes.get(job.node as usize).map(|n| &n.kind),
                Some(NodeKind::Leaf(l)) if *l == job.leaf)
            {
                return Err(format!(
                    "split job names node {} / leaf {}",
                    job.node, job.leaf
                ));
            }
        }
        for (i, l) in self.leaves.iter().enumerate() {
            if l.r > limit {
                return Err(format!("leaf {i} holds {} > r_max = {limit} points", l.r));
            }
        }
        if let Some(j) = &self.merge {
            let named = |n: u32, l: u32| {
                matches!(self.nodes.get(n as usize).map(|n| &n.kind),
                    Some(NodeKind::Leaf(x)) if *x == l)
            };
            let gate = match self.nodes.get(j.node as usize).map(|n| &n.kind) {
                Some(NodeKind::Gate(g)) => self.gates.get(*g as usize),
                _ => None,
            };
            let children = gate.is_some_and(|g| {
                [g.left, g.right].contains(&j.keep_node) && [g.left, g.right].contains(&j.drop_node)
            });
            if !(children && j.keep_node != j.drop_node && named(j.drop_node, j.drop)) {
                return Err(format!("merge job {j:?} does not match the tree"));
            }
            if self.job.is_some() {
                return Err("a split and a merge run at once".into());
            }
        }
        let n = p.max_basis_points;
        if n > 0 {
            let held = self.points_held();
            if held > n {
                return Err(format!("{held} basis points held > max_basis_points = {n}"));
            }
            let leaves = self.leaves.len();
            let limit = (2 * n / p.r_max).max(1);
            if leaves > limit {
                return Err(format!("{leaves} leaves > the budget's {limit}"));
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
                NodeKind::Gate(g) => {
                    let gate = self.gates[*g as usize];
                    for c in [gate.left, gate.right] {
                        if self.nodes[c as usize].parent as usize != n {
                            return Err(format!("child {c} of cut {n} has another parent"));
                        }
                    }
                }
                NodeKind::Leaf(li) => {
                    let leaf = &self.leaves[*li as usize];
                    if p.topology == Topology::Split {
                        self.check_sides(n, leaf)?;
                    }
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
}

/// One cut of the split topology (see [`Lsogp::cuts`]).
#[derive(Debug, Clone, PartialEq)]
pub struct Cut {
    /// Unit direction `v` in metric coordinates `z = W x`.
    pub direction: Vec<f64>,
    /// Threshold `c`: the left child holds `vᵀz < c`.
    pub threshold: f64,
    /// Half-width `o` of the overlap, where both children have a positive weight.
    pub half_width: f64,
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
    /// The leaf's recent and long-run mean squared standardised residual ([`Surprise`]).
    pub fn surprise(&self) -> (f64, f64) {
        (self.leaf.surprise.recent, self.leaf.surprise.long)
    }
    /// Back-to-prior steps this leaf took ([`crate::Forgetting`]).
    pub fn forgetting_steps(&self) -> u64 {
        self.leaf.surprise.forgets
    }
    /// `α`, `R × d_y` row-major.
    pub fn alpha(&self) -> Vec<f64> {
        self.leaf.alpha[..self.leaf.r * self.leaf.dy].to_vec()
    }
    /// The observed target of each basis point, `R × d_y` row-major.
    pub fn targets(&self) -> Vec<f64> {
        self.leaf.y[..self.leaf.r * self.leaf.dy].to_vec()
    }
    /// The model's sample count when this leaf last learned a sample (the memory budget
    /// merges the leaves with the oldest first).
    pub fn last_learned(&self) -> u64 {
        self.leaf.last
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

//! The memory budget of [`Topology::Split`](crate::Topology::Split)
//! ([`Params::max_basis_points`](crate::Params::max_basis_points) `= N > 0`).
//!
//! **What is bounded.** The basis points in use: the leaves' and, while a split is built,
//! `2·r_max` reserved for its two children (each holds at most `r_max`), so a split never has
//! to give points back to finish. Also the leaves: at most `L = max(1, ⌊2N / r_max⌋)`. Every
//! leaf buffer holds at most `r_max + 1` points, buffers are recycled through the pool, and so
//! learning never holds more than `L + 1` of them: [`Lsogp::memory_bound`].
//!
//! **How it holds.** At the start of each `learn` call:
//! - if fewer than 2 points are free, no leaf grows in this call: a significant sample is
//!   added and the leaf's least significant point removed (Eqs. 13–19, counted in `forced`),
//!   as one SOGP does at `r_max`;
//! - a split starts only if `2·r_max + 2` points and one leaf are free; otherwise the full
//!   leaf replaces its least significant point instead, and the model starts making room.
//!
//! **Making room** ([`Reclaim`]): one job at a time, splits and merges never together, on the
//! coldest leaf `D` (the one whose last sample is the oldest) and its sibling `S` across the
//! cut above it (a leaf or a subtree):
//! - [`Reclaim::Merge`]: `S` absorbs `D`. Each operation takes `D`'s least significant point,
//!   removes it from `D` by Eqs. 13–19 (what it taught stays in `D`, projected onto its other
//!   points, so `D` keeps answering its region), and the leaf of `S` that the point routes to
//!   learns it with `D`'s posterior mean there as the target: added if significant, else
//!   projected; a full leaf drops its own least significant point. Points in use never grow.
//!   Samples that reach `D` meanwhile are learned by the leaf of `S` they route to, as ordinary
//!   samples with their observed `y`. Once `D` is empty the cut goes:
//!   `S` takes the cut's place in the tree and answers for both regions (each leaf of `S` for
//!   the part of `D`'s region that routes to it); `D`'s buffers go back to the pool. It costs
//!   `O(r_max²)` per operation, in the budget a split would have.
//! - [`Reclaim::Evict`]: `D` and its cut go at once; `S` answers for its region with what it
//!   learned in the overlap.
//!
//! A region merged away and visited again is learned again: the merged leaf fills and splits
//! as any leaf does.

use super::{path_add, Lsogp, NodeKind, NO_PARENT};
use crate::params::Reclaim;

/// A merge being run (module docs): the cut's node, the node of the sibling `S` that absorbs,
/// and the leaf `D` being emptied with its node.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub(crate) struct MergeJob {
    /// The cut being dissolved (its node).
    pub node: u32,
    /// `S`: the node (a leaf or a subtree) that absorbs.
    pub keep_node: u32,
    /// `D`: the leaf being emptied into `S`.
    pub drop: u32,
    /// `D`'s node.
    pub drop_node: u32,
}

/// What the budget reports ([`crate::Stats::budget`]).
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq)]
#[cfg_attr(feature = "serde", derive(serde::Serialize, serde::Deserialize))]
pub struct Budget {
    /// [`crate::Params::max_basis_points`] (0: none).
    pub max_basis_points: usize,
    /// Basis points held: every leaf's, and a split's children being built.
    pub basis_points: usize,
    /// Times room was made: merges (or evictions) completed.
    pub reclaimed: u64,
    /// Basis points merges moved out of the leaves they emptied (learned by their sibling,
    /// as a point or projected) or evictions dropped.
    pub reclaimed_points: u64,
}

impl Lsogp {
    /// Basis points the leaves hold plus, while a split is built, what its children hold.
    pub fn points_held(&self) -> usize {
        let children = self
            .job
            .as_ref()
            .map_or(0, |j| j.children[0].r + j.children[1].r);
        self.count[0] as usize + children
    }

    /// Points counted against the budget: the leaves', plus `2·r_max` reserved while a split
    /// is built (module docs).
    fn points_in_use(&self) -> usize {
        let reserved = if self.job.is_some() {
            2 * self.params.params().r_max
        } else {
            0
        };
        self.count[0] as usize + reserved
    }

    /// The budget's leaf limit `L` (module docs); `usize::MAX` without a budget.
    fn leaf_limit(&self) -> usize {
        let p = self.params.params();
        match p.max_basis_points {
            0 => usize::MAX,
            n => (2 * n / p.r_max).max(1),
        }
    }

    /// Whether fewer than 2 points are free: no leaf may grow in this call.
    pub(super) fn budget_tight(&self) -> bool {
        let n = self.params.params().max_basis_points;
        n > 0 && self.points_in_use() + 2 > n
    }

    /// Whether the budget leaves room for a split to start (module docs).
    pub(super) fn split_fits(&self) -> bool {
        let p = self.params.params();
        p.max_basis_points == 0
            || (self.points_in_use() + 2 * p.r_max + 2 <= p.max_basis_points
                && self.leaves.len() < self.leaf_limit())
    }

    /// The most heap bytes learning can make the model hold under its budget (`None` without
    /// one): `L + 1` leaf buffers at `r_max` (module docs), the repair buffers and the tree's
    /// arenas for `2L` nodes; scratch space and what [`Lsogp::reserve_leaves`] adds come on
    /// top.
    pub fn memory_bound(&self) -> Option<usize> {
        if self.params.params().max_basis_points == 0 {
            return None;
        }
        let (dx, dy, no) = (self.input_dim(), self.output_dim(), self.params.n_omega);
        let cap = self.params.params().r_max + 1;
        let leaf = 8 * ((1 + no) * cap * cap + cap * (dx + 2 * dy));
        let leaves = self.leaf_limit();
        let nodes = 2 * leaves;
        let arenas = nodes * (std::mem::size_of::<super::Node>() + 8 + 16 * dx)
            + leaves * (std::mem::size_of::<super::gate::Gate>() + 8 * dx);
        Some((leaves + 1) * leaf + 16 * cap * cap + arenas)
    }

    /// Whether the memory budget is merging two leaves (module docs).
    pub fn merge_in_progress(&self) -> bool {
        self.merge.is_some()
    }

    /// The budget's figures.
    pub fn budget(&self) -> Budget {
        Budget {
            max_basis_points: self.params.params().max_basis_points,
            basis_points: self.points_held(),
            reclaimed: self.reclaimed,
            reclaimed_points: self.reclaimed_points,
        }
    }

    /// The coldest leaf below a cut: `(its node, its leaf)`.
    fn coldest_leaf(&self) -> Option<(usize, u32)> {
        let mut best: Option<(u64, usize, u32)> = None;
        for (n, node) in self.nodes.iter().enumerate() {
            let NodeKind::Leaf(li) = node.kind else {
                continue;
            };
            if node.parent == NO_PARENT {
                continue;
            }
            let last = self.leaves[li as usize].last;
            if best.is_none_or(|b| last < b.0) {
                best = Some((last, n, li));
            }
        }
        best.map(|(_, n, li)| (n, li))
    }

    /// Start making room (module docs) unless a split or a merge is running; returns whether
    /// one started. An eviction completes at once.
    pub(super) fn start_reclaim(&mut self) -> bool {
        if self.job.is_some() || self.merge.is_some() {
            return false;
        }
        let Some((drop_node, drop)) = self.coldest_leaf() else {
            return false;
        };
        let node = self.nodes[drop_node].parent as usize;
        let NodeKind::Gate(g) = self.nodes[node].kind else {
            return false;
        };
        let gate = self.gates[g as usize];
        let keep_node = if gate.left as usize == drop_node {
            gate.right
        } else {
            gate.left
        };
        // A rebuild of D's Q would be installed into a leaf whose basis has changed (S's
        // leaves count their adds, which abandons a rebuild of theirs).
        if self
            .repair
            .job
            .as_ref()
            .is_some_and(|j| j.leaf == drop as usize)
        {
            self.repair.job = None;
            self.repair.abandoned += 1;
        }
        self.merge = Some(MergeJob {
            node: node as u32,
            keep_node,
            drop,
            drop_node: drop_node as u32,
        });
        if self.params.params().reclaim == Reclaim::Evict {
            self.evict_dropped();
            self.finish_merge();
        }
        true
    }

    /// [`Reclaim::Evict`]: take all of `D`'s points out of the node sums at once.
    fn evict_dropped(&mut self) {
        let Some(job) = self.merge else {
            return;
        };
        let dx = self.input_dim();
        let d = &self.leaves[job.drop as usize];
        for i in 0..d.r {
            self.zq_merge.copy_from_slice(&d.point(i)[..dx]);
            path_add(
                &self.nodes,
                &mut self.count,
                &mut self.sum,
                &mut self.centre,
                job.drop_node as usize,
                &self.zq_merge,
                -1.0,
            );
        }
        // D is removed by `finish_merge` in the same call: not written here, so a copy of
        // the model that shares it is not cloned for nothing.
        self.reclaimed_points += d.r as u64;
    }

    /// The leaf node that learns a sample at `zq` drawn to leaf node `node`: `node` itself,
    /// or, when `node` is the leaf a merge is emptying, the leaf of the absorbing sibling that
    /// `zq` routes to.
    pub(super) fn merge_redirect(&self, node: usize, zq: &[f64]) -> usize {
        match self.merge {
            Some(j) if j.drop_node as usize == node => self.route_hard(zq, j.keep_node as usize),
            _ => node,
        }
    }

    /// Advance the running merge by operations worth `budget` (each costs `r²` of the two
    /// leaves it touches, at least one operation); finish it once `D` is empty.
    pub(super) fn advance_merge(&mut self, budget: usize) {
        let Some(job) = self.merge else {
            return;
        };
        let (dx, dy) = (self.input_dim(), self.output_dim());
        let mut spent = 0;
        while spent < budget {
            let d = &self.leaves[job.drop as usize];
            let Some((i, _)) = d.least_significant() else {
                break;
            };
            // D's posterior mean at its point i (Eq. 2), the target S learns there.
            let kern = &self.params.kernel;
            d.mean_at_point(kern, i, &mut self.scratch.k, &mut self.y_merge[..dy]);
            spent += d.r * d.r;
            let d = &mut self.leaves[job.drop as usize];
            d.remove(i, &mut self.scratch, &mut self.removed);
            self.zq_merge.copy_from_slice(&self.removed[..dx]);
            path_add(
                &self.nodes,
                &mut self.count,
                &mut self.sum,
                &mut self.centre,
                job.drop_node as usize,
                &self.zq_merge,
                -1.0,
            );
            self.reclaimed_points += 1;
            let target = self.route_hard(&self.zq_merge, job.keep_node as usize);
            let NodeKind::Leaf(li) = self.nodes[target].kind else {
                break;
            };
            let cx = super::split::Ctx::of(&self.params);
            let how = super::split::How {
                feed: super::split::Feed::Transfer,
                when_full: super::split::WhenFull::Force,
                full_at: cx.p.r_max,
                prune: false,
            };
            let (nodes, count, sum, centre) = (
                &self.nodes,
                &mut self.count,
                &mut self.sum,
                &mut self.centre,
            );
            super::split::learn_into(
                &mut self.leaves[li as usize],
                &cx,
                &mut self.scratch,
                &mut self.removed,
                &self.zq_merge,
                &self.y_merge,
                how,
                &mut spent,
                |z, sign| path_add(nodes, count, sum, centre, target, z, sign),
            );
        }
        if self.leaves[job.drop as usize].r == 0 {
            self.finish_merge();
        }
    }

    /// `D` is empty: `S` moves into the cut's node (so the root stays node 0), and `D`, the cut
    /// and the two nodes they had go.
    fn finish_merge(&mut self) {
        let Some(job) = self.merge.take() else {
            return;
        };
        let dx = self.input_dim();
        let (node, keep_node) = (job.node as usize, job.keep_node as usize);
        let NodeKind::Gate(g) = self.nodes[node].kind else {
            return;
        };
        // S's kind, sums and children into the cut's node (D is empty: the cut's sums are S's
        // but for rounding).
        let kind = std::mem::replace(&mut self.nodes[keep_node].kind, NodeKind::Leaf(u32::MAX));
        self.nodes[node].kind = kind;
        self.count[node] = self.count[keep_node];
        self.sum
            .copy_within(keep_node * dx..(keep_node + 1) * dx, node * dx);
        self.centre
            .copy_within(keep_node * dx..(keep_node + 1) * dx, node * dx);
        self.adopt_children(node);
        // D's last sample is the oldest of all (that is why it went): nothing to carry over.
        let (a, b) = (
            job.keep_node.max(job.drop_node) as usize,
            job.keep_node.min(job.drop_node) as usize,
        );
        self.remove_node(a);
        self.remove_node(b);
        let dropped = self.remove_leaf(job.drop as usize);
        self.retired.absorb(&dropped.counters);
        self.recycle(dropped);
        self.remove_gate(g as usize);
        self.depth = self
            .nodes
            .iter()
            .enumerate()
            .filter(|(_, n)| matches!(n.kind, NodeKind::Leaf(_)))
            .map(|(i, _)| self.node_depth(i))
            .max()
            .unwrap_or(0);
        self.reclaimed += 1;
    }

    /// Point the children of `node` (its cut's two, or its parent's list) back at it.
    fn adopt_children(&mut self, node: usize) {
        let children = match &self.nodes[node].kind {
            NodeKind::Gate(_) => 2,
            NodeKind::Parent(ch) => ch.len(),
            NodeKind::Leaf(_) => 0,
        };
        for k in 0..children {
            let c = match &self.nodes[node].kind {
                NodeKind::Gate(g) => {
                    let gate = self.gates[*g as usize];
                    [gate.left, gate.right][k]
                }
                NodeKind::Parent(ch) => ch[k],
                NodeKind::Leaf(_) => break,
            };
            self.nodes[c as usize].parent = node as u32;
        }
    }

    /// Remove node `n`, which nothing refers to any more, from the arena; the last node moves
    /// into its slot and every reference to it follows.
    fn remove_node(&mut self, n: usize) {
        let dx = self.input_dim();
        let last = self.nodes.len() - 1;
        self.nodes.swap_remove(n);
        self.count.swap_remove(n);
        if n != last {
            self.sum.copy_within(last * dx..(last + 1) * dx, n * dx);
            self.centre.copy_within(last * dx..(last + 1) * dx, n * dx);
        }
        self.sum.truncate(last * dx);
        self.centre.truncate(last * dx);
        if n == last {
            return;
        }
        let (from, to) = (last as u32, n as u32);
        let parent = self.nodes[n].parent;
        if parent != NO_PARENT {
            match &mut self.nodes[parent as usize].kind {
                NodeKind::Gate(g) => {
                    let gate = &mut self.gates[*g as usize];
                    if gate.left == from {
                        gate.left = to;
                    }
                    if gate.right == from {
                        gate.right = to;
                    }
                }
                NodeKind::Parent(ch) => {
                    for c in ch.iter_mut().filter(|c| **c == from) {
                        *c = to;
                    }
                }
                NodeKind::Leaf(_) => {}
            }
        }
        self.adopt_children(n);
        if let Some(j) = self.job.as_mut() {
            if j.node == from {
                j.node = to;
            }
        }
    }

    /// Remove leaf `li` from the arena and return it; the last leaf moves into its slot and
    /// the node, split and repair naming it follow.
    fn remove_leaf(&mut self, li: usize) -> super::Leaf {
        let last = self.leaves.len() - 1;
        if self.repair.job.as_ref().is_some_and(|j| j.leaf == li) {
            self.repair.job = None;
            self.repair.abandoned += 1;
        }
        let out = self.leaves.swap_remove(li);
        if li != last {
            for n in &mut self.nodes {
                if n.kind == NodeKind::Leaf(last as u32) {
                    n.kind = NodeKind::Leaf(li as u32);
                }
            }
            if let Some(j) = self.job.as_mut() {
                if j.leaf as usize == last {
                    j.leaf = li as u32;
                }
            }
            if let Some(j) = self.repair.job.as_mut() {
                if j.leaf == last {
                    j.leaf = li;
                }
            }
        }
        out
    }

    /// Remove cut `g` (no node refers to it any more); the last cut moves into its slot.
    fn remove_gate(&mut self, g: usize) {
        let dx = self.input_dim();
        let last = self.gates.len() - 1;
        self.gates.swap_remove(g);
        if g != last {
            self.gate_dir
                .copy_within(last * dx..(last + 1) * dx, g * dx);
            for n in &mut self.nodes {
                if n.kind == NodeKind::Gate(last as u32) {
                    n.kind = NodeKind::Gate(g as u32);
                }
            }
        }
        self.gate_dir.truncate(last * dx);
    }
}

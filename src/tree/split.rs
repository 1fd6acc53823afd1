//! Learning in [`Topology::Split`](crate::Topology::Split): a full leaf splits into two
//! children that inherit what it learned, built a few `O(R²)` operations per `learn` call.
//!
//! **The learner.** A sample is learned by one leaf: outside every overlap the only leaf whose
//! region contains it, inside an overlap one of the leaves with a positive gate weight (see
//! `gate.rs`), drawn with probability equal to its weight from a hash of the sample count (as
//! LoG-GP assigns overlapping data; deterministic, so every process and every restored
//! snapshot draws the same). The leaf learns by Algorithm 1 (add if significant, else
//! project; then prune, as in the tree).
//!
//! **A split starts** when a significant datum reaches a full leaf `P` and no other split is
//! being built (one at a time for the whole model, like the amortised rebuild of `Q`; a full
//! leaf that has to wait adds the datum and drops its least significant point, as one SOGP
//! does, counted in `forced`):
//! 1. the cut: a direction `v` ([`SplitDirection`]: the widest metric coordinate, or the
//!    principal axis), the threshold `c` halfway between the two middle offsets `vᵀzᵢ` of
//!    `P`'s points (the median), and the half-width `o` such that a share
//!    [`Params::overlap`](crate::Params::overlap) of them lies within `|vᵀz − c| < o`; the
//!    left child keeps the points with `s < o`, the right one those with `s > −o`, so no
//!    child starts from fewer than two points and neither from all of them;
//! 2. two children from the pool of spare leaves (allocated if it is empty,
//!    [`Lsogp::reserve_leaves`] fills it ahead).
//!
//! **While it is built** `P` keeps learning (it only projects, so its basis and `Q` stay
//! fixed, and its health check waits). With [`ChildInit::Project`] it answers until the
//! children's copy is complete, and from then on the children answer in its place
//! (`blend.rs`), so a region the robot enters meanwhile is learned by a child that can add
//! points, not only projected by the full `P`; rebuilt children answer once installed.
//! Projected children first become copies of `P`, a block of rows per operation; every
//! projection `P` makes meanwhile is applied to the rows already copied, entry for entry as
//! `P` applied it, so the finished copy equals `P` bit for bit. Then each operation removes
//! one of the other side's points from a child by Eqs. 13–19: the parent's posterior
//! projected onto the child's basis, keeping what the removed points and every projected
//! sample taught. With
//! [`ChildInit::Rebuild`] each operation adds one of the child's own points with the target
//! the parent stored for it: the exact GP on those points (what `P` only projected is lost).
//! A sample that reaches `P` once the copy is done is also learned by the child on its side
//! (in the overlap, one drawn by its gate weight); a full child first removes one of the other
//! side's points to make room.
//!
//! **The budget.** A call may spend [`Params::split_budget`](crate::Params::split_budget)
//! `O(r_max²)` operations, where an operation on a leaf of `r` points counts `(r/r_max)²` of
//! one; the build gets what the learner left, and at least one operation per call.
//!
//! **Installed**, once both children hold only their own side's points: `P`'s node becomes
//! the cut, the children its leaves (the left one takes `P`'s slot), `P`'s buffers go back to
//! the pool. No call pays the children's `O(R³)` at once.

use super::gate::{offset, on_side, Gate};
use super::{path_add, LearnOutcome, Lsogp, NodeKind};
use crate::kernel::Kernel;
use crate::params::{ChildInit, Params, SplitDirection, ValidParams};
use crate::sogp::{LearnScratch, Sogp};

/// A number in `[0, 1)` from `n` and a salt (splitmix64): the model's deterministic draw,
/// reproducible in every process and after a restore.
fn unit_hash(n: u64, salt: u64) -> f64 {
    let mut z = n.wrapping_add(salt).wrapping_mul(0x9E37_79B9_7F4A_7C15);
    z = (z ^ (z >> 30)).wrapping_mul(0xBF58_476D_1CE4_E5B9);
    z = (z ^ (z >> 27)).wrapping_mul(0x94D0_49BB_1331_11EB);
    z ^= z >> 31;
    (z >> 11) as f64 / (1u64 << 53) as f64
}

/// A split being built.
#[derive(Debug, Clone, PartialEq)]
pub(crate) struct SplitJob {
    /// The splitting leaf `P` (leaf index) and its node.
    pub leaf: u32,
    /// See `leaf`.
    pub node: u32,
    /// The cut's `c`.
    pub threshold: f64,
    /// The cut's `o`.
    pub half_width: f64,
    /// Left and right child.
    pub children: [super::Leaf; 2],
    /// [`ChildInit::Rebuild`]: the next point of `P` each child considers.
    pub next: [usize; 2],
    /// [`ChildInit::Project`]: the children are still being copied from `P` (each holds `P`'s
    /// leading block and mirrors its projections).
    pub copying: bool,
}

/// Matrix entries (lower triangles, per child and matrix) one copy operation moves.
fn copy_rows(r: usize, from: usize) -> usize {
    // About a quarter of the lower triangle per operation.
    let budget = (r * r / 8).max(1);
    let (mut upto, mut spent) = (from, 0);
    while upto < r && spent < budget {
        spent += upto + 1;
        upto += 1;
    }
    upto
}

/// Scratch of the cut computation, sized for `r_max + 1` points.
#[derive(Debug, Clone)]
pub(crate) struct SplitScratch {
    proj: Vec<f64>,
    tmp: Vec<f64>,
    mean: Vec<f64>,
    cov: Vec<f64>,
    v: Vec<f64>,
    delta: Vec<f64>,
}

impl SplitScratch {
    pub fn new(cap: usize, dx: usize) -> Self {
        Self {
            proj: vec![0.0; cap],
            tmp: vec![0.0; cap],
            mean: vec![0.0; dx],
            cov: vec![0.0; dx * dx],
            v: vec![0.0; dx],
            delta: vec![0.0; dx],
        }
    }
}

/// What a leaf does with a significant datum when it is full.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub(super) enum WhenFull {
    /// Leave the leaf untouched and report [`Step::Full`] (the caller starts a split).
    Report,
    /// Add, then remove the least significant point (counted in `forced`).
    Force,
    /// Project it.
    Project,
}

/// What [`learn_into`] did.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub(super) enum Step {
    Added,
    Projected,
    /// Significant at a full leaf under [`WhenFull::Report`]; the assessment is in the scratch.
    Full,
    Skipped,
}

/// The model's fixed parts that learning reads.
pub(super) struct Ctx<'a> {
    pub(super) kern: &'a Kernel,
    pub(super) nv: &'a [f64],
    pub(super) p: &'a Params,
}

impl<'a> Ctx<'a> {
    pub(super) fn of(params: &'a ValidParams) -> Self {
        Self {
            kern: &params.kernel,
            nv: &params.noise_var,
            p: params.params(),
        }
    }
}

/// What a datum fed to [`learn_into`] is.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub(super) enum Feed {
    /// A sample: added if significant (`e > ν`), its surprise observed.
    Sample,
    /// A parent's stored point rebuilding a child's exact GP ([`ChildInit::Rebuild`]): added
    /// whenever the residual allows; not a sample, not a surprise, never pruned.
    Replay,
    /// A point a merge moves into the leaf that absorbs its sibling (`budget.rs`): added if
    /// significant, else projected, as a sample; not a surprise, never pruned.
    Transfer,
}

/// How [`learn_into`] learns a datum.
#[derive(Debug, Clone, Copy)]
pub(super) struct How {
    /// What the datum is.
    pub feed: Feed,
    /// What a full leaf does with a significant datum.
    pub when_full: WhenFull,
    /// The size at which the leaf counts as full: `r_max`, or its size now when the model's
    /// memory budget allows no point more (`budget.rs`).
    pub full_at: usize,
    /// Prune (Eq. 13) after learning a sample (a splitting parent keeps its basis).
    pub prune: bool,
}

impl How {
    /// A sample, full at `r_max`.
    pub(super) fn sample(p: &Params, when_full: WhenFull, prune: bool) -> Self {
        Self {
            feed: Feed::Sample,
            when_full,
            full_at: p.r_max,
            prune,
        }
    }
}

/// Learn `(zq, y)` into `leaf` by Algorithm 1 (module docs), as `how` says. `changed(z, ±1)`
/// is told of every basis point added or removed; `cost_spent` grows by the `O(R²)`
/// operations spent.
#[allow(clippy::too_many_arguments)]
pub(super) fn learn_into(
    leaf: &mut Sogp,
    cx: &Ctx<'_>,
    sc: &mut LearnScratch,
    removed: &mut [f64],
    zq: &[f64],
    y: &[f64],
    how: How,
    cost_spent: &mut usize,
    mut changed: impl FnMut(&[f64], f64),
) -> Step {
    let ops = cost_spent;
    let p = cx.p;
    let observe = how.feed == Feed::Sample;
    let cost = |leaf: &Sogp| leaf.r.max(1) * leaf.r.max(1);
    *ops += cost(leaf);
    if leaf.r == 0 {
        let a = leaf.init_with(cx.kern, cx.nv, zq, y, sc);
        if observe {
            sc.z2 = a.z2;
            leaf.after_learning(a.z2, p, false, sc);
        }
        changed(zq, 1.0);
        return Step::Added;
    }
    let mut a = leaf.assess(cx.kern, cx.nv, zq, y, sc);
    if !(a.gamma.is_finite() && a.e.is_finite()) {
        leaf.rebuild(cx.kern);
        a = leaf.assess(cx.kern, cx.nv, zq, y, sc);
        if !(a.gamma.is_finite() && a.e.is_finite()) {
            leaf.counters.skipped += 1;
            return Step::Skipped;
        }
    }
    // A rebuilt child replays its parent's points, a merge moves a leaf's: not samples, not
    // surprises.
    if observe {
        sc.z2 = a.z2;
    }
    let room = a.gamma >= p.min_residual * a.kxx;
    let significant = room && (how.feed == Feed::Replay || a.e > p.nu);
    *ops += cost(leaf);
    let step = if significant && leaf.r >= how.full_at {
        match how.when_full {
            WhenFull::Report => {
                // The sample goes to the children of a split (or, if the leaf has no cut, back
                // here under `Force`, which observes it a second time: rare).
                leaf.after_learning(a.z2, p, false, sc);
                return Step::Full;
            }
            WhenFull::Project => {
                leaf.project(sc);
                Step::Projected
            }
            WhenFull::Force => {
                leaf.add(zq, y, &a, sc);
                changed(zq, 1.0);
                if let Some((i, _)) = leaf.least_significant() {
                    leaf.remove(i, sc, removed);
                    leaf.counters.forced += 1;
                    *ops += cost(leaf);
                    changed(removed, -1.0);
                }
                Step::Added
            }
        }
    } else if significant {
        leaf.add(zq, y, &a, sc);
        changed(zq, 1.0);
        Step::Added
    } else {
        leaf.project(sc);
        Step::Projected
    };
    if how.prune && observe {
        // Pruning (Eq. 13), as in the tree: at most twice, only above prune_after points.
        for _ in 0..2 {
            if leaf.r <= p.prune_after.max(1) {
                break;
            }
            match leaf.least_significant() {
                Some((i, score)) if score < p.nu => {
                    leaf.remove(i, sc, removed);
                    leaf.counters.pruned += 1;
                    *ops += cost(leaf);
                    changed(removed, -1.0);
                }
                _ => break,
            }
        }
    }
    if observe {
        // A splitting parent (prune = false) keeps its state: its children copy it.
        leaf.after_learning(a.z2, p, how.prune, sc);
    }
    step
}

/// The last point of `child` outside its side `side` of the cut, if any (`O(R · d_x)`).
fn misplaced(child: &Sogp, side: usize, dir: &[f64], threshold: f64, o: f64) -> Option<usize> {
    (0..child.r)
        .rev()
        .find(|&i| !on_side(side, offset(dir, threshold, child.point(i)), o))
}

impl Lsogp {
    /// Learn one sample in the split topology (module docs).
    pub(super) fn learn_split(&mut self, zq: &[f64], y: &[f64]) -> LearnOutcome {
        // One learner: a leaf drawn with probability equal to its gate weight (outside every
        // overlap the only leaf with a positive weight), from a hash of the sample count.
        let u = unit_hash(self.learned, 0x5EED_1EAF);
        let (mut cum, mut chosen) = (0.0, usize::MAX);
        self.visit_leaves(zq, |node| {
            if chosen == usize::MAX || cum <= u {
                cum += self.path_weight(node, zq, None);
                chosen = node;
            }
        });
        // A leaf being merged away gives its samples to the leaf that absorbs it.
        let chosen = self.merge_redirect(chosen, zq);
        let (outcome, spent, blocked) = self.learn_split_leaf(chosen, zq, y);
        if blocked {
            // The budget kept a leaf from growing or splitting: make room.
            self.start_reclaim();
        }
        // The build takes what the call's budget leaves, and at least one operation.
        let p = self.params.params();
        let left = (p.split_budget * p.r_max * p.r_max)
            .saturating_sub(spent)
            .max(1);
        if self.merge.is_some() {
            self.advance_merge(left);
        } else {
            self.advance_split(left);
        }
        self.repair.step(&mut self.leaves, &self.params.kernel);
        outcome
    }

    /// How the learner leaf `li` takes a sample: what it does when full (split, project as a
    /// splitting parent, or replace its least significant point) and at what size it is
    /// full; and whether the memory budget is what keeps it from growing.
    fn learner_how(&self, li: usize) -> (How, bool) {
        let p = self.params.params();
        let leaf = &self.leaves[li];
        let is_parent = self.job.as_ref().is_some_and(|j| j.leaf as usize == li);
        // While a split is being built, the splitting leaf projects (its children mirror it)
        // and another full leaf adds a significant datum and drops its least significant
        // point, as one SOGP does, so a region the robot enters meanwhile is learned.
        // Under `Forgetting::Auto`, a leaf that forgot within the last `surprise_reference`
        // samples replaces its least significant point instead of splitting: its old points
        // carry what it forgot, and splitting it would only spread the new data thinner.
        let recently_forgot = p.forgetting == crate::Forgetting::Auto
            && leaf.surprise.forgets > 0
            && leaf.surprise.since < u64::from(p.surprise_reference);
        let idle = self.job.is_none() && self.merge.is_none() && !recently_forgot;
        let fits = self.split_fits();
        let when_full = if is_parent {
            WhenFull::Project
        } else if idle && fits {
            WhenFull::Report
        } else {
            WhenFull::Force
        };
        // With fewer than 2 points free, the leaf is full at the size it has.
        let tight = self.budget_tight();
        let full_at = if tight { leaf.r.min(p.r_max) } else { p.r_max };
        let how = How {
            full_at,
            ..How::sample(p, when_full, !is_parent)
        };
        (how, tight || (idle && !fits))
    }

    /// The learner leaf (at `node`) learns the sample; returns the outcome, the `O(R²)`
    /// operations spent (the leaf's, and feeding the children of a split being built) and
    /// whether the memory budget made a full leaf replace a point instead of growing or
    /// splitting.
    fn learn_split_leaf(
        &mut self,
        node: usize,
        zq: &[f64],
        y: &[f64],
    ) -> (LearnOutcome, usize, bool) {
        let Some(NodeKind::Leaf(li)) = self.nodes.get(node).map(|n| &n.kind) else {
            return (LearnOutcome::Skipped, 0, false);
        };
        let li = *li as usize;
        let is_parent = self.job.as_ref().is_some_and(|j| j.leaf as usize == li);
        let (how, budget_bound) = self.learner_how(li);
        let mut spent = 0;
        let rebuilds_before = self.leaves[li].counters.rebuilds;
        let forced_before = self.leaves[li].counters.forced;
        self.leaves[li].last = self.learned;
        let mut step = self.learn_leaf(node, li, zq, y, how, &mut spent);
        let mut started = false;
        if step == Step::Full {
            if self.start_split(node, li) {
                // The assessment is still in the scratch: the parent projects the datum, and
                // the children (copied before it) learn it below.
                self.leaves[li].project(&mut self.scratch);
                spent += self.leaves[li].r * self.leaves[li].r;
                started = true;
            } else {
                // No usable cut (the points do not spread): keep the leaf bounded instead.
                let how = How::sample(self.params.params(), WhenFull::Force, true);
                step = self.learn_leaf(node, li, zq, y, how, &mut spent);
            }
        }
        let blocked = budget_bound && self.leaves[li].counters.forced > forced_before;
        // The sample's surprise is the learner leaf's, whatever the children make of it.
        let z2 = self.scratch.z2;
        let copying = self.job.as_ref().is_some_and(|j| j.copying);
        let fed = spent
            + if (is_parent || started) && copying {
                // The children are P's leading block: they take P's projection as P did. If P
                // did not project (a skipped sample) or rebuilt its Q, the copy starts over.
                let clean = (step == Step::Projected || started)
                    && self.leaves[li].counters.rebuilds == rebuilds_before;
                if let Some(job) = self.job.as_mut() {
                    for child in &mut job.children {
                        if clean {
                            child.apply_projection(&self.scratch);
                        } else {
                            child.restart_from(&self.leaves[li]);
                        }
                    }
                }
                0
            } else if is_parent || started {
                self.feed_children(zq, y)
            } else {
                0
            };
        let p = self.params.params();
        let (every, drift) = (p.health_every, p.rebuild_drift);
        self.repair.reserve(self.leaves[li].cap);
        // A splitting leaf's Q stays as its children copied it.
        let splitting = self.job.as_ref().is_some_and(|j| j.leaf as usize == li);
        if !splitting
            && self.leaves[li].health_check(every, drift, &self.params.kernel, &mut self.scratch)
        {
            self.repair.start(li, &self.leaves[li]);
        }
        self.scratch.z2 = z2;
        let outcome = match step {
            _ if started => LearnOutcome::Split,
            Step::Added => LearnOutcome::Added,
            Step::Projected | Step::Full => LearnOutcome::Projected,
            Step::Skipped => LearnOutcome::Skipped,
        };
        (outcome, fed, blocked)
    }

    /// Tree leaf `li` (at `node`) learns `(zq, y)` by [`learn_into`], the node sums following.
    fn learn_leaf(
        &mut self,
        node: usize,
        li: usize,
        zq: &[f64],
        y: &[f64],
        how: How,
        spent: &mut usize,
    ) -> Step {
        let cx = Ctx::of(&self.params);
        let (nodes, count, sum, centre) = (
            &self.nodes,
            &mut self.count,
            &mut self.sum,
            &mut self.centre,
        );
        learn_into(
            &mut self.leaves[li],
            &cx,
            &mut self.scratch,
            &mut self.removed,
            zq,
            y,
            how,
            spent,
            |z, sign| path_add(nodes, count, sum, centre, node, z, sign),
        )
    }

    /// A child of the running split learns a sample that reached its parent: the child on
    /// its side of the cut, or in the overlap one drawn with probability equal to its gate
    /// weight, as after the split. Returns the build operations spent (one, or two when the
    /// child first had to make room).
    fn feed_children(&mut self, zq: &[f64], y: &[f64]) -> usize {
        let Some(job) = self.job.as_mut() else {
            return 0;
        };
        let cx = Ctx::of(&self.params);
        let dir = &self.job_dir;
        let (c, o) = (job.threshold, job.half_width);
        let s = offset(dir, c, zq);
        let (g, _) = super::gate::smoothstep(s, o);
        let side = usize::from(unit_hash(self.learned, 0xC41D) < g);
        let child = &mut job.children[side];
        let mut ops = 0;
        if child.r >= cx.p.r_max && cx.p.child_init == ChildInit::Project {
            // Make room by doing the build's next removal now.
            if let Some(i) = misplaced(child, side, dir, c, o) {
                ops += child.r * child.r;
                child.remove(i, &mut self.scratch, &mut self.removed);
                child.counters.cut += 1;
            }
        }
        learn_into(
            child,
            &cx,
            &mut self.scratch,
            &mut self.removed,
            zq,
            y,
            How::sample(cx.p, WhenFull::Project, true),
            &mut ops,
            |_, _| {},
        );
        ops
    }

    /// Choose the cut of leaf `li` and start building its children; `false` (nothing
    /// started) if its points do not spread along the chosen direction.
    fn start_split(&mut self, node: usize, li: usize) -> bool {
        let Some((threshold, half_width)) = self.choose_cut(li) else {
            return false;
        };
        let parent = &self.leaves[li];
        let (dx, dy, no) = (parent.dx, parent.dy, parent.n_omega);
        let cap_limit = parent.cap_limit;
        let mut take = || {
            self.pool
                .pop()
                .unwrap_or_else(|| super::Leaf::from(Sogp::empty(dx, dy, no, cap_limit)))
        };
        let mut children = [take(), take()];
        for child in &mut children {
            child.restart_from(parent);
            child.ensure_cap(parent.cap);
        }
        self.job = Some(SplitJob {
            leaf: li as u32,
            node: node as u32,
            threshold,
            half_width,
            children,
            next: [0, 0],
            copying: self.params.params().child_init == ChildInit::Project,
        });
        // A rebuild of P's Q must not land in the middle of the copy.
        if self.repair.job.as_ref().is_some_and(|j| j.leaf == li) {
            self.repair.job = None;
            self.repair.abandoned += 1;
        }
        true
    }

    /// The cut of leaf `li` (module docs) into `job_dir`: `(c, o)`, or `None` if the points do
    /// not spread or a side would keep fewer than two or all of them.
    fn choose_cut(&mut self, li: usize) -> Option<(f64, f64)> {
        let leaf = &self.leaves[li];
        let (r, dx) = (leaf.r, leaf.dx);
        if r < 4 {
            return None;
        }
        let ss = &mut self.split_scratch;
        ss.mean.fill(0.0);
        for i in 0..r {
            for (m, &z) in ss.mean.iter_mut().zip(leaf.point(i)) {
                *m += z;
            }
        }
        for m in &mut ss.mean {
            *m /= r as f64;
        }
        // Variance per coordinate; the widest coordinate.
        ss.v.fill(0.0);
        for i in 0..r {
            for ((v, &z), &m) in ss.v.iter_mut().zip(leaf.point(i)).zip(&ss.mean) {
                *v += (z - m) * (z - m);
            }
        }
        let widest = (0..dx).fold(0, |b, d| if ss.v[d] > ss.v[b] { d } else { b });
        let dir = &mut self.job_dir;
        dir.fill(0.0);
        dir[widest] = 1.0;
        if self.params.params().split_direction == SplitDirection::Principal {
            ss.cov.fill(0.0);
            for i in 0..r {
                let z = leaf.point(i);
                for a in 0..dx {
                    let da = z[a] - ss.mean[a];
                    for b in 0..=a {
                        ss.cov[a * dx + b] += da * (z[b] - ss.mean[b]);
                    }
                }
            }
            for a in 0..dx {
                for b in 0..a {
                    ss.cov[b * dx + a] = ss.cov[a * dx + b];
                }
            }
            // Power iteration from the widest axis (which it can only improve on).
            for _ in 0..64 {
                for a in 0..dx {
                    ss.delta[a] = crate::linalg::dot(&ss.cov[a * dx..(a + 1) * dx], dir);
                }
                let norm = ss.delta.iter().map(|v| v * v).sum::<f64>().sqrt();
                if !(norm.is_finite() && norm > 0.0) {
                    break;
                }
                for (d, &v) in dir.iter_mut().zip(&ss.delta) {
                    *d = v / norm;
                }
            }
            // A fixed sign: the largest component positive.
            let big = (0..dx).fold(0, |b, d| if dir[d].abs() > dir[b].abs() { d } else { b });
            if dir[big] < 0.0 {
                for d in dir.iter_mut() {
                    *d = -*d;
                }
            }
        }
        for i in 0..r {
            ss.proj[i] = offset(dir, 0.0, leaf.point(i));
        }
        let (lo, hi) = ss.proj[..r]
            .iter()
            .fold((f64::INFINITY, f64::NEG_INFINITY), |(a, b), &v| {
                (a.min(v), b.max(v))
            });
        // The median: halfway between the two middle offsets.
        ss.tmp[..r].copy_from_slice(&ss.proj[..r]);
        let h = r / 2;
        let (below, upper, _) = ss.tmp[..r].select_nth_unstable_by(h, f64::total_cmp);
        let upper = *upper;
        let lower = below.iter().copied().fold(f64::NEG_INFINITY, f64::max);
        let c = 0.5 * (lower + upper);
        let spread = hi - lo;
        if !(spread.is_finite() && spread > 1e-12 * (1.0 + c.abs())) {
            return None;
        }
        // The half-width: the `overlap` quantile of |s|.
        for i in 0..r {
            ss.tmp[i] = (ss.proj[i] - c).abs();
        }
        let k = ((self.params.params().overlap * r as f64) as usize).min(r - 1);
        let (_, kth, _) = ss.tmp[..r].select_nth_unstable_by(k, f64::total_cmp);
        let o = kth.max(1e-3 * spread);
        // Offsets from the same formula the gate will use.
        let (mut left, mut right) = (0, 0);
        for i in 0..r {
            let s = offset(dir, c, leaf.point(i));
            left += usize::from(on_side(0, s, o));
            right += usize::from(on_side(1, s, o));
        }
        (left >= 2 && right >= 2 && left < r && right < r).then_some((c, o))
    }

    /// The split being built whose children answer for the splitting leaf (`blend.rs`): with
    /// [`ChildInit::Project`] once their copy of `P` is complete (each then holds `P`'s
    /// posterior and what it learned since). Rebuilt children start empty and hold only part
    /// of `P`'s knowledge until installed, so `P` answers for them.
    pub(super) fn answering_job(&self) -> Option<&SplitJob> {
        let project = self.params.params().child_init == ChildInit::Project;
        self.job.as_ref().filter(|j| project && !j.copying)
    }

    /// Advance the running split by operations worth `budget` (an operation on a child of
    /// `r` points costs `r²`, a copy the entries it moves; at least one operation when
    /// `budget > 0`), each taken from the child with more left to do; install it when both
    /// children hold only their own side's points.
    pub(super) fn advance_split(&mut self, budget: usize) {
        let Some(job) = self.job.as_mut() else {
            return;
        };
        let cx = Ctx::of(&self.params);
        let dir = &self.job_dir;
        let (c, o) = (job.threshold, job.half_width);
        let parent = &self.leaves[job.leaf as usize];
        let init = cx.p.child_init;
        // What each child has left: misplaced points (Project) or points to add (Rebuild).
        let left_to_do = |job: &SplitJob, side: usize| -> usize {
            match init {
                ChildInit::Project => {
                    let ch = &job.children[side];
                    (0..ch.r)
                        .filter(|&i| !on_side(side, offset(dir, c, ch.point(i)), o))
                        .count()
                }
                ChildInit::Rebuild => (job.next[side]..parent.r)
                    .filter(|&i| on_side(side, offset(dir, c, parent.point(i)), o))
                    .count(),
            }
        };
        let mut spent = 0;
        while job.copying && spent < budget {
            let from = job.children[0].r;
            let upto = copy_rows(parent.r, from);
            for child in &mut job.children {
                child.ensure_cap(parent.cap);
                child.copy_rows_from(parent, upto);
                debug_assert_eq!(child.r, upto, "a child's capacity is below its parent's");
            }
            // Moving an entry into a cold buffer costs about what a rank-1 update of one costs;
            // 2 children × (1 + n_Ω) matrices, twice for the write.
            let entries = (upto * (upto + 1) - from * (from + 1)) / 2;
            spent += 4 * (1 + job.children[0].n_omega) * entries;
            job.copying = upto < parent.r;
        }
        if job.copying {
            return;
        }
        let mut todo = [left_to_do(job, 0), left_to_do(job, 1)];
        while spent < budget {
            let side = usize::from(todo[1] > todo[0]);
            if todo[side] == 0 {
                break;
            }
            let child = &mut job.children[side];
            match init {
                ChildInit::Project => {
                    if let Some(i) = misplaced(child, side, dir, c, o) {
                        spent += child.r * child.r;
                        child.remove(i, &mut self.scratch, &mut self.removed);
                        child.counters.cut += 1;
                    }
                }
                ChildInit::Rebuild => {
                    let next = &mut job.next[side];
                    while *next < parent.r && !on_side(side, offset(dir, c, parent.point(*next)), o)
                    {
                        *next += 1;
                    }
                    if *next < parent.r {
                        let i = *next;
                        *next += 1;
                        learn_into(
                            child,
                            &cx,
                            &mut self.scratch,
                            &mut self.removed,
                            parent.point(i),
                            parent.target(i),
                            How {
                                feed: Feed::Replay,
                                when_full: WhenFull::Force,
                                full_at: cx.p.r_max,
                                prune: false,
                            },
                            &mut spent,
                            |_, _| {},
                        );
                    }
                }
            }
            todo[side] -= 1;
        }
        if todo == [0, 0] {
            self.install_split();
        }
    }

    /// Replace the split leaf by its cut and the two children (module docs).
    fn install_split(&mut self) {
        let Some(job) = self.job.take() else {
            return;
        };
        let dx = self.input_dim();
        let (li, node) = (job.leaf as usize, job.node as usize);
        let [left, right] = job.children;
        let right_li = self.leaves.len() as u32;
        let ln = self.push_node(node as u32, NodeKind::Leaf(li as u32));
        let rn = self.push_node(node as u32, NodeKind::Leaf(right_li));
        let old = std::mem::replace(&mut self.leaves[li], left);
        self.retired.absorb(&old.counters);
        self.recycle(old);
        self.leaves.push(right);
        let g = self.gates.len() as u32;
        self.gates.push(Gate {
            left: ln as u32,
            right: rn as u32,
            threshold: job.threshold,
            half_width: job.half_width,
        });
        self.gate_dir.extend_from_slice(&self.job_dir);
        self.nodes[node].kind = NodeKind::Gate(g);
        // Counts and centres: the new leaves from their points, the cut node and its
        // ancestors by the difference (points in the overlap are now held twice).
        let delta = &mut self.split_scratch.delta;
        delta.copy_from_slice(&self.sum[node * dx..(node + 1) * dx]);
        for d in delta.iter_mut() {
            *d = -*d;
        }
        let mut total = 0u64;
        for (n, leaf) in [(ln, li), (rn, right_li as usize)] {
            let l = &self.leaves[leaf];
            let s = &mut self.sum[n * dx..(n + 1) * dx];
            s.fill(0.0);
            for i in 0..l.r {
                for (a, &z) in s.iter_mut().zip(l.point(i)) {
                    *a += z;
                }
            }
            self.count[n] = l.r as u64;
            total += l.r as u64;
            let cnt = (l.r as f64).max(1.0);
            for d in 0..dx {
                self.centre[n * dx + d] = self.sum[n * dx + d] / cnt;
                delta[d] += self.sum[n * dx + d];
            }
        }
        let old_count = self.count[node];
        let mut a = node as u32;
        while a != super::NO_PARENT {
            let i = a as usize;
            self.count[i] = self.count[i] + total - old_count;
            let cnt = self.count[i].max(1) as f64;
            for d in 0..dx {
                self.sum[i * dx + d] += delta[d];
                self.centre[i * dx + d] = self.sum[i * dx + d] / cnt;
            }
            a = self.nodes[i].parent;
        }
        self.depth = self.depth.max(self.node_depth(ln));
        self.spawned = self.spawned.wrapping_add(1);
        if self.repair.job.as_ref().is_some_and(|j| j.leaf == li) {
            self.repair.job = None;
            self.repair.abandoned += 1;
        }
        let cap = self.leaves[li].cap.max(self.leaves[right_li as usize].cap);
        self.repair.reserve(cap);
    }

    /// Take `old`'s buffers back into the pool. While a copy of the model (a snapshot being
    /// written) still shares them, a fresh buffer of the same capacity takes their place,
    /// so the pool keeps its size and learning after the snapshot allocates nothing.
    pub(super) fn recycle(&mut self, old: super::Leaf) {
        let (dx, dy, no, limit, cap) = (old.dx, old.dy, old.n_omega, old.cap_limit, old.cap);
        match old.into_spare() {
            Some(spare) => self.pool.push(spare),
            None => {
                let mut s = Sogp::empty(dx, dy, no, limit);
                s.reset_with_cap(cap);
                self.pool.push(super::Leaf::from(s));
            }
        }
    }

    /// After leaf `li`'s `Q` was rebuilt: if it is the parent of a split whose children are
    /// still being copied, the copy starts over (rows copied before and after the rebuild
    /// would belong to different matrices).
    pub(super) fn restart_copy_of(&mut self, li: usize) {
        if let Some(job) = self.job.as_mut() {
            if job.copying && job.leaf as usize == li {
                for child in &mut job.children {
                    child.restart_from(&self.leaves[li]);
                }
            }
        }
    }

    /// Whether a split is being built (its children are not yet in the tree).
    pub fn split_in_progress(&self) -> bool {
        self.job.is_some()
    }

    /// Finish a split being built now, in one call (`O(r_max³)`: for tests and for settling
    /// a model outside the control loop). Returns whether there was one.
    pub fn finish_split(&mut self) -> bool {
        let had = self.job.is_some();
        while self.job.is_some() {
            self.advance_split(self.params.params().r_max + 1);
        }
        had
    }

    /// Allocate ahead what `n` more splits need (the children's matrices at `r_max`, the
    /// tree's arenas), so that learning allocates nothing until they are used. Each split
    /// takes two pooled leaves and gives one back.
    pub fn reserve_leaves(&mut self, n: usize) {
        let dx = self.input_dim();
        let (dy, no) = (self.output_dim(), self.params.n_omega);
        let cap = self.params.params().r_max + 1;
        // Every buffer in circulation at full size, so that none has to grow later.
        for leaf in self
            .leaves
            .iter_mut()
            .chain(self.job.iter_mut().flat_map(|j| j.children.iter_mut()))
        {
            leaf.ensure_cap(cap);
        }
        for leaf in &mut self.pool {
            leaf.ensure_cap(cap);
        }
        self.pool.reserve(n + 2);
        while self.pool.len() < n + 1 {
            let mut s = Sogp::empty(dx, dy, no, cap);
            s.reset_with_cap(cap);
            self.pool.push(super::Leaf::from(s));
        }
        self.leaves.reserve(n);
        self.nodes.reserve(2 * n);
        self.count.reserve(2 * n);
        self.sum.reserve(2 * n * dx);
        self.centre.reserve(2 * n * dx);
        self.gates.reserve(n);
        self.gate_dir.reserve(n * dx);
        self.repair.reserve(cap);
    }
}

//! Snapshot and restore of a whole [`Lsogp`] (feature `serde`).
//!
//! Two encodings of the same content:
//! - binary: a postcard-encoded header `{magic: "LSOGP", version}` followed by the
//!   postcard-encoded body (f64 as 8 little-endian bytes, integers as varints);
//! - JSON: `{"format": "lsogp", "version": N, "model": {…}}`, floats written so that they
//!   parse back to the same bits (serde_json `float_roundtrip`).
//!
//! The body carries the parameters and every leaf's symmetric matrices as packed lower
//! triangles.
//! Restoring validates the parameters and every length and index, so a corrupt or foreign
//! snapshot gives a [`RestoreError`], never a panic, and a restored model predicts bit for bit
//! what the original did.

use serde::{Deserialize, Serialize};

use crate::error::RestoreError;
use crate::params::{ChildInit, Params, Precision, PredictionMode, SplitDirection, Topology};
use crate::repair::{Job, Phase, Repair};
use crate::sogp::Surprise;
use crate::sogp::{LeafCounters, Sogp};
use crate::tree::{Gate, Lsogp, Node, NodeKind, SplitJob, NO_PARENT};

/// Snapshot format version written by this build (4: the memory budget's parameters, every
/// leaf's last sample, the merge being run and the budget's counters; 3: forgetting's
/// parameters, every leaf's surprise and the model's; versions 2 and 3 still restore).
pub const FORMAT_VERSION: u32 = 4;
const MAGIC: [u8; 5] = *b"LSOGP";

#[derive(Serialize, Deserialize)]
struct Header {
    magic: [u8; 5],
    version: u32,
}

#[derive(Serialize, Deserialize)]
#[serde(rename_all = "kebab-case")]
enum NodeRepr {
    Leaf { parent: u32, leaf: u32 },
    Parent { parent: u32, children: Vec<u32> },
    Gate { parent: u32, gate: u32 },
}

#[derive(Serialize, Deserialize)]
#[serde(rename_all = "kebab-case")]
struct GateRepr {
    left: u32,
    right: u32,
    threshold: f64,
    half_width: f64,
}

#[derive(Serialize, Deserialize)]
#[serde(rename_all = "kebab-case")]
struct JobRepr<L> {
    leaf: u32,
    node: u32,
    threshold: f64,
    half_width: f64,
    dir: Vec<f64>,
    children: Vec<L>,
    next: [usize; 2],
    copying: bool,
}

/// A leaf as format 2 wrote it; format 3 adds its surprise ([`LeafRepr`]).
#[derive(Serialize, Deserialize)]
#[serde(rename_all = "kebab-case")]
struct LeafBase {
    r: usize,
    z: Vec<f64>,
    alpha: Vec<f64>,
    y: Vec<f64>,
    omega: Vec<f64>,
    q: Vec<f64>,
    refine_col: usize,
    since_refine: u32,
    /// Bits of the f64 (it may be NaN, which JSON cannot carry).
    last_residual: u64,
    /// Bits of the f64 (NaN right after a rebuild).
    baseline: u64,
    baseline_generation: u64,
    counters: LeafCounters,
}

/// A leaf as format 3 wrote it.
#[derive(Serialize, Deserialize)]
#[serde(rename_all = "kebab-case")]
struct LeafReprV3 {
    base: LeafBase,
    surprise: Surprise,
}

/// A leaf: format 4 adds the sample count at its last sample.
#[derive(Serialize, Deserialize)]
#[serde(rename_all = "kebab-case")]
struct LeafRepr {
    base: LeafBase,
    surprise: Surprise,
    last: u64,
}

impl From<LeafBase> for LeafRepr {
    fn from(base: LeafBase) -> Self {
        Self {
            base,
            surprise: Surprise::default(),
            last: 0,
        }
    }
}

impl From<LeafReprV3> for LeafRepr {
    fn from(l: LeafReprV3) -> Self {
        Self {
            base: l.base,
            surprise: l.surprise,
            last: 0,
        }
    }
}

/// What format 3 adds at the end of the body.
#[derive(Serialize, Deserialize, Default)]
#[serde(rename_all = "kebab-case")]
struct ExtraV3 {
    surprise: Surprise,
    forgotten: u64,
}

/// What the body ends with: format 3's, then the memory budget's merge being run (`(cut
/// node, absorbing node, emptied leaf, its node)`) and counters.
#[derive(Serialize, Deserialize, Default)]
#[serde(rename_all = "kebab-case")]
struct Extra {
    surprise: Surprise,
    forgotten: u64,
    merge: Option<(u32, u32, u32, u32)>,
    reclaimed: u64,
    reclaimed_points: u64,
}

impl From<ExtraV3> for Extra {
    fn from(e: ExtraV3) -> Self {
        Self {
            surprise: e.surprise,
            forgotten: e.forgotten,
            ..Self::default()
        }
    }
}

impl From<()> for Extra {
    fn from((): ()) -> Self {
        Self::default()
    }
}

/// The parameters as format 3 wrote them (before the memory budget's).
#[derive(Deserialize)]
#[serde(rename_all = "kebab-case")]
struct ParamsV3 {
    input_dim: usize,
    output_dim: usize,
    precision: Precision,
    signal_var: f64,
    noise_std: Vec<f64>,
    nu: f64,
    r_max: usize,
    max_children: usize,
    prune_after: usize,
    prediction: PredictionMode,
    topology: Topology,
    min_residual: f64,
    health_every: u32,
    rebuild_drift: f64,
    split_direction: SplitDirection,
    child_init: ChildInit,
    overlap: f64,
    split_budget: usize,
    forgetting: crate::params::Forgetting,
    forget_step: f64,
    forget_lambda: f64,
    surprise_threshold: f64,
    surprise_window: u32,
    surprise_reference: u32,
}

impl From<ParamsV3> for Params {
    /// No memory budget, as format 3's models had.
    fn from(p: ParamsV3) -> Self {
        Self {
            input_dim: p.input_dim,
            output_dim: p.output_dim,
            precision: p.precision,
            signal_var: p.signal_var,
            noise_std: p.noise_std,
            nu: p.nu,
            r_max: p.r_max,
            max_children: p.max_children,
            prune_after: p.prune_after,
            prediction: p.prediction,
            topology: p.topology,
            min_residual: p.min_residual,
            health_every: p.health_every,
            rebuild_drift: p.rebuild_drift,
            split_direction: p.split_direction,
            child_init: p.child_init,
            overlap: p.overlap,
            split_budget: p.split_budget,
            forgetting: p.forgetting,
            forget_step: p.forget_step,
            forget_lambda: p.forget_lambda,
            surprise_threshold: p.surprise_threshold,
            surprise_window: p.surprise_window,
            surprise_reference: p.surprise_reference,
            ..Params::new(p.input_dim, p.output_dim)
        }
    }
}

/// The parameters as format 2 wrote them (before forgetting's).
#[derive(Deserialize)]
#[serde(rename_all = "kebab-case")]
struct ParamsV2 {
    input_dim: usize,
    output_dim: usize,
    precision: Precision,
    signal_var: f64,
    noise_std: Vec<f64>,
    nu: f64,
    r_max: usize,
    max_children: usize,
    prune_after: usize,
    prediction: PredictionMode,
    topology: Topology,
    min_residual: f64,
    health_every: u32,
    rebuild_drift: f64,
    split_direction: SplitDirection,
    child_init: ChildInit,
    overlap: f64,
    split_budget: usize,
}

impl From<ParamsV2> for Params {
    /// Forgetting's parameters at their defaults (no forgetting, as format 2's models had).
    fn from(p: ParamsV2) -> Self {
        Self {
            input_dim: p.input_dim,
            output_dim: p.output_dim,
            precision: p.precision,
            signal_var: p.signal_var,
            noise_std: p.noise_std,
            nu: p.nu,
            r_max: p.r_max,
            max_children: p.max_children,
            prune_after: p.prune_after,
            prediction: p.prediction,
            topology: p.topology,
            min_residual: p.min_residual,
            health_every: p.health_every,
            rebuild_drift: p.rebuild_drift,
            split_direction: p.split_direction,
            child_init: p.child_init,
            overlap: p.overlap,
            split_budget: p.split_budget,
            ..Params::new(p.input_dim, p.output_dim)
        }
    }
}

#[derive(Serialize, Deserialize)]
#[serde(rename_all = "kebab-case")]
struct RepairRepr {
    job: Option<(usize, u64, usize, Phase, usize)>,
    l: Vec<f64>,
    x: Vec<f64>,
    installed: u64,
    abandoned: u64,
    streak: u32,
}

/// The body: format 4 is `Body<Params, LeafRepr, Extra>`, format 3
/// `Body<ParamsV3, LeafReprV3, ExtraV3>`, format 2 `Body<ParamsV2, LeafBase, ()>` (a unit
/// encodes as nothing).
#[derive(Serialize, Deserialize)]
#[serde(rename_all = "kebab-case")]
struct Body<P, L, E> {
    params: P,
    nodes: Vec<NodeRepr>,
    leaves: Vec<L>,
    sum: Vec<f64>,
    centre: Vec<f64>,
    count: Vec<u64>,
    learned: u64,
    spawned: u64,
    depth: usize,
    query_clamps: u64,
    repair: RepairRepr,
    gates: Vec<GateRepr>,
    gate_dir: Vec<f64>,
    job: Option<JobRepr<L>>,
    retired: LeafCounters,
    #[serde(default)]
    extra: E,
}

type BodyV4 = Body<Params, LeafRepr, Extra>;
type BodyV3 = Body<ParamsV3, LeafReprV3, ExtraV3>;
type BodyV2 = Body<ParamsV2, LeafBase, ()>;

impl<P: Into<Params>, L: Into<LeafRepr>, E: Into<Extra>> Body<P, L, E> {
    /// An earlier format's body as format 4's.
    fn upgrade(self) -> BodyV4 {
        let b = self;
        let leaves = |v: Vec<L>| v.into_iter().map(Into::into).collect();
        Body {
            params: b.params.into(),
            nodes: b.nodes,
            leaves: leaves(b.leaves),
            sum: b.sum,
            centre: b.centre,
            count: b.count,
            learned: b.learned,
            spawned: b.spawned,
            depth: b.depth,
            query_clamps: b.query_clamps,
            repair: b.repair,
            gates: b.gates,
            gate_dir: b.gate_dir,
            job: b.job.map(|j| JobRepr {
                leaf: j.leaf,
                node: j.node,
                threshold: j.threshold,
                half_width: j.half_width,
                dir: j.dir,
                children: leaves(j.children),
                next: j.next,
                copying: j.copying,
            }),
            retired: b.retired,
            extra: b.extra.into(),
        }
    }
}

#[derive(Serialize, Deserialize)]
struct JsonEnvelope<M> {
    format: String,
    version: u32,
    model: M,
}

/// The lower triangle of the leading `r × r` block, packed row by row (`r(r+1)/2` entries).
fn packed(m: &[f64], cap: usize, r: usize) -> Vec<f64> {
    let mut out = Vec::with_capacity(r * (r + 1) / 2);
    for i in 0..r {
        out.extend_from_slice(&m[i * cap..i * cap + i + 1]);
    }
    out
}

/// Unpack a packed lower triangle into an `r × r` buffer (stride `r`).
fn unpacked(p: &[f64], r: usize) -> Vec<f64> {
    let mut out = vec![0.0; r * r];
    let mut k = 0;
    for i in 0..r {
        out[i * r..i * r + i + 1].copy_from_slice(&p[k..k + i + 1]);
        k += i + 1;
    }
    out
}

fn leaf_repr(l: &Sogp) -> LeafRepr {
    let c2 = l.cap * l.cap;
    let mut omega = Vec::with_capacity(l.n_omega * l.r * (l.r + 1) / 2);
    for o in 0..l.n_omega {
        omega.extend(packed(&l.omega[o * c2..(o + 1) * c2], l.cap, l.r));
    }
    let base = LeafBase {
        r: l.r,
        z: l.z[..l.r * l.dx].to_vec(),
        alpha: l.alpha[..l.r * l.dy].to_vec(),
        y: l.y[..l.r * l.dy].to_vec(),
        omega,
        q: packed(&l.q, l.cap, l.r),
        refine_col: l.refine_col,
        since_refine: l.since_refine,
        last_residual: l.last_residual.to_bits(),
        baseline: l.baseline.to_bits(),
        baseline_generation: l.baseline_generation,
        counters: l.counters,
    };
    LeafRepr {
        base,
        surprise: l.surprise,
        last: l.last,
    }
}

/// A leaf from its representation, every length and value checked.
fn leaf_from(
    repr: LeafRepr,
    (dx, dy, no): (usize, usize, usize),
    cap_limit: usize,
) -> Result<Sogp, RestoreError> {
    let LeafRepr {
        base: l,
        surprise,
        last,
    } = repr;
    if !surprise_ok(&surprise) {
        return Err(RestoreError::Corrupt("leaf surprise"));
    }
    let r = l.r;
    let ok = r < cap_limit
        && l.z.len() == r * dx
        && l.alpha.len() == r * dy
        && l.y.len() == r * dy
        && l.omega.len() == no * r * (r + 1) / 2
        && l.q.len() == r * (r + 1) / 2
        && (r == 0 || l.refine_col < r);
    if !ok {
        return Err(RestoreError::Corrupt("leaf sizes"));
    }
    let all = [&l.z, &l.alpha, &l.y, &l.omega, &l.q];
    if all.iter().any(|v| v.iter().any(|x| !x.is_finite())) {
        return Err(RestoreError::Corrupt("non-finite leaf entry"));
    }
    let mut s = Sogp::empty(dx, dy, no, cap_limit);
    s.r = r;
    s.cap = r;
    s.z = l.z;
    s.alpha = l.alpha;
    s.y = l.y;
    let tri = r * (r + 1) / 2;
    s.omega = (0..no)
        .flat_map(|o| unpacked(&l.omega[o * tri..(o + 1) * tri], r))
        .collect();
    s.q = unpacked(&l.q, r);
    s.refine_col = l.refine_col;
    s.since_refine = l.since_refine;
    s.last_residual = f64::from_bits(l.last_residual);
    s.baseline = f64::from_bits(l.baseline);
    s.baseline_generation = l.baseline_generation;
    s.counters = l.counters;
    s.surprise = surprise;
    s.last = last;
    Ok(s)
}

/// Surprise averages are finite and non-negative, and `since ≤ seen`.
fn surprise_ok(s: &Surprise) -> bool {
    [s.recent, s.long, s.last]
        .iter()
        .all(|v| v.is_finite() && *v >= 0.0)
        && s.since <= s.seen
}

impl Lsogp {
    fn to_body(&self) -> BodyV4 {
        let nodes = self
            .nodes
            .iter()
            .map(|n| match &n.kind {
                NodeKind::Leaf(l) => NodeRepr::Leaf {
                    parent: n.parent,
                    leaf: *l,
                },
                NodeKind::Parent(ch) => NodeRepr::Parent {
                    parent: n.parent,
                    children: ch.clone(),
                },
                NodeKind::Gate(g) => NodeRepr::Gate {
                    parent: n.parent,
                    gate: *g,
                },
            })
            .collect();
        let leaves = self.leaves.iter().map(|l| leaf_repr(l)).collect();
        Body {
            params: self.params.params().clone(),
            nodes,
            leaves,
            sum: self.sum.clone(),
            centre: self.centre.clone(),
            count: self.count.clone(),
            learned: self.learned,
            spawned: self.spawned,
            depth: self.depth,
            query_clamps: self.query_clamps.load(std::sync::atomic::Ordering::Relaxed),
            repair: {
                let rp = &self.repair;
                let n = rp.job.as_ref().map_or(0, |j| j.r * j.r);
                RepairRepr {
                    job: rp
                        .job
                        .as_ref()
                        .map(|j| (j.leaf, j.generation, j.r, j.phase, j.next)),
                    l: rp.l[..n].to_vec(),
                    x: rp.x[..n].to_vec(),
                    installed: rp.installed,
                    abandoned: rp.abandoned,
                    streak: rp.streak,
                }
            },
            gates: self
                .gates
                .iter()
                .map(|g| GateRepr {
                    left: g.left,
                    right: g.right,
                    threshold: g.threshold,
                    half_width: g.half_width,
                })
                .collect(),
            gate_dir: self.gate_dir.clone(),
            retired: self.retired,
            job: self.job.as_ref().map(|j| JobRepr {
                leaf: j.leaf,
                node: j.node,
                threshold: j.threshold,
                half_width: j.half_width,
                dir: self.job_dir.clone(),
                children: j.children.iter().map(|l| leaf_repr(l)).collect(),
                next: j.next,
                copying: j.copying,
            }),
            extra: Extra {
                surprise: self.surprise,
                forgotten: self.forgotten,
                merge: self
                    .merge
                    .map(|j| (j.node, j.keep_node, j.drop, j.drop_node)),
                reclaimed: self.reclaimed,
                reclaimed_points: self.reclaimed_points,
            },
        }
    }

    fn from_body(b: BodyV4) -> Result<Self, RestoreError> {
        use RestoreError::Corrupt;
        if !surprise_ok(&b.extra.surprise) {
            return Err(Corrupt("model surprise"));
        }
        let params = b.params.check()?;
        let (dx, dy, no) = (params.input_dim(), params.output_dim(), params.n_omega);
        let cap_limit = params.params().r_max + 1;
        let n_nodes = b.nodes.len();
        if n_nodes == 0 || n_nodes >= NO_PARENT as usize {
            return Err(Corrupt("node count"));
        }
        if b.sum.len() != n_nodes * dx || b.centre.len() != n_nodes * dx {
            return Err(Corrupt("node sums"));
        }
        if b.count.len() != n_nodes {
            return Err(Corrupt("node counts"));
        }
        let mut leaf_seen = vec![false; b.leaves.len()];
        let mut gate_seen = vec![false; b.gates.len()];
        if b.gate_dir.len() != b.gates.len() * dx || b.gate_dir.iter().any(|v| !v.is_finite()) {
            return Err(Corrupt("cut directions"));
        }
        let mut nodes = Vec::with_capacity(n_nodes);
        for (i, n) in b.nodes.into_iter().enumerate() {
            let (parent, kind) = match n {
                NodeRepr::Leaf { parent, leaf } => {
                    let seen = leaf_seen
                        .get_mut(leaf as usize)
                        .ok_or(Corrupt("leaf index"))?;
                    if *seen {
                        return Err(Corrupt("leaf referenced twice"));
                    }
                    *seen = true;
                    (parent, NodeKind::Leaf(leaf))
                }
                NodeRepr::Parent { parent, children } => {
                    if children.len() < 2 || children.iter().any(|&c| c as usize >= n_nodes) {
                        return Err(Corrupt("parent children"));
                    }
                    (parent, NodeKind::Parent(children))
                }
                NodeRepr::Gate { parent, gate } => {
                    let ok = b.gates.get(gate as usize).is_some_and(|g| {
                        (g.left as usize) < n_nodes
                            && (g.right as usize) < n_nodes
                            && g.left != g.right
                            && g.threshold.is_finite()
                            && g.half_width.is_finite()
                            && g.half_width > 0.0
                    });
                    if !ok || gate_seen[gate as usize] {
                        return Err(Corrupt("cut"));
                    }
                    gate_seen[gate as usize] = true;
                    (parent, NodeKind::Gate(gate))
                }
            };
            if (i == 0) != (parent == NO_PARENT)
                || (parent != NO_PARENT && parent as usize >= n_nodes)
            {
                return Err(Corrupt("parent index"));
            }
            nodes.push(Node { parent, kind });
        }
        if leaf_seen.iter().chain(&gate_seen).any(|s| !s) {
            return Err(Corrupt("orphan leaf or cut"));
        }
        // Cuts belong to the split topology, parents with child lists to the paper's tree.
        let split = params.params().topology == crate::params::Topology::Split;
        let foreign = nodes.iter().any(|n| match n.kind {
            NodeKind::Gate(_) => !split,
            NodeKind::Parent(_) => {
                split || params.params().topology == crate::params::Topology::Single
            }
            NodeKind::Leaf(_) => false,
        });
        if foreign || (!split && b.job.is_some()) {
            return Err(Corrupt("node kinds do not match the topology"));
        }
        for (i, n) in nodes.iter().enumerate() {
            let linked = |c: &u32| nodes[*c as usize].parent as usize == i;
            let ok = match &n.kind {
                NodeKind::Parent(ch) => ch.iter().all(linked),
                NodeKind::Gate(g) => {
                    let g = &b.gates[*g as usize];
                    linked(&g.left) && linked(&g.right)
                }
                NodeKind::Leaf(_) => true,
            };
            if !ok {
                return Err(Corrupt("child's parent link"));
            }
        }
        let dims = (dx, dy, no);
        let leaves = b
            .leaves
            .into_iter()
            .map(|l| leaf_from(l, dims, cap_limit))
            .collect::<Result<Vec<_>, _>>()?;
        let job = match b.job {
            None => None,
            Some(j) => {
                let ok = j.dir.len() == dx
                    && j.dir.iter().all(|v| v.is_finite())
                    && j.threshold.is_finite()
                    && j.half_width.is_finite()
                    && j.half_width > 0.0
                    && j.children.len() == 2
                    && matches!(nodes.get(j.node as usize).map(|n| &n.kind),
                        Some(NodeKind::Leaf(l)) if *l == j.leaf);
                if !ok {
                    return Err(Corrupt("split job"));
                }
                let parent_r = leaves[j.leaf as usize].r;
                let copied_ok = j.children.iter().all(|c| c.base.r <= parent_r);
                if j.next.iter().any(|&n| n > parent_r) || !copied_ok {
                    return Err(Corrupt("split job progress"));
                }
                let mut ch = j
                    .children
                    .into_iter()
                    .map(|l| leaf_from(l, dims, cap_limit));
                let (Some(left), Some(right)) = (ch.next(), ch.next()) else {
                    return Err(Corrupt("split job"));
                };
                Some((
                    SplitJob {
                        leaf: j.leaf,
                        node: j.node,
                        threshold: j.threshold,
                        half_width: j.half_width,
                        children: [left?.into(), right?.into()],
                        next: j.next,
                        copying: j.copying,
                    },
                    j.dir,
                ))
            }
        };
        let mut m = Lsogp::new(params);
        m.nodes = nodes;
        m.leaves = leaves.into_iter().map(crate::tree::Leaf::from).collect();
        m.sum = b.sum;
        m.centre = b.centre;
        m.count = b.count;
        m.learned = b.learned;
        m.spawned = b.spawned;
        m.depth = b.depth;
        m.query_clamps = std::sync::atomic::AtomicU64::new(b.query_clamps);
        m.gates = b
            .gates
            .iter()
            .map(|g| Gate {
                left: g.left,
                right: g.right,
                threshold: g.threshold,
                half_width: g.half_width,
            })
            .collect();
        m.gate_dir = b.gate_dir;
        m.retired = b.retired;
        m.surprise = b.extra.surprise;
        m.forgotten = b.extra.forgotten;
        m.reclaimed = b.extra.reclaimed;
        m.reclaimed_points = b.extra.reclaimed_points;
        if let Some((node, keep_node, drop, drop_node)) = b.extra.merge {
            // The cut's two children must be the nodes named, the emptied one the leaf named,
            // and no split may run.
            let gate = match m.nodes.get(node as usize).map(|n| &n.kind) {
                Some(NodeKind::Gate(g)) => m.gates.get(*g as usize).copied(),
                _ => None,
            };
            let leaf_at = |n: u32| m.nodes.get(n as usize).map(|n| &n.kind);
            let ok = gate.is_some_and(|g| {
                let pair = [g.left, g.right];
                pair.contains(&keep_node) && pair.contains(&drop_node) && keep_node != drop_node
            }) && leaf_at(drop_node) == Some(&NodeKind::Leaf(drop))
                && job.is_none();
            if !ok {
                return Err(Corrupt("merge job"));
            }
            m.merge = Some(crate::tree::MergeJob {
                node,
                keep_node,
                drop,
                drop_node,
            });
        }
        if let Some((job, dir)) = job {
            m.job = Some(job);
            m.job_dir = dir;
        }
        let rp = b.repair;
        let job = match rp.job {
            Some((leaf, generation, r, phase, next)) => {
                // A splitting leaf's Q is never rebuilt while it is split (its children copy it).
                let splitting = m.job.as_ref().is_some_and(|j| j.leaf as usize == leaf);
                let ok = leaf < m.leaves.len()
                    && r == m.leaves[leaf].r
                    && next < r
                    && rp.l.len() == r * r
                    && rp.x.len() == r * r
                    && !splitting;
                if !ok {
                    return Err(Corrupt("repair job"));
                }
                Some(Job {
                    leaf,
                    generation,
                    r,
                    phase,
                    next,
                })
            }
            None => None,
        };
        m.repair = Repair {
            job,
            l: rp.l.into(),
            x: rp.x.into(),
            installed: rp.installed,
            abandoned: rp.abandoned,
            streak: rp.streak,
        };
        // Size the repair buffers as the original had them (for the largest leaf), so that a
        // repair starts exactly when it would have in the original.
        let largest = m.leaves.iter().map(|l| l.r).max().unwrap_or(0);
        m.repair.reserve(largest);
        // Counts must equal the subtree sizes (exact integers); sums must be finite.
        let mut count = vec![0u64; m.nodes.len()];
        for (i, n) in m.nodes.iter().enumerate() {
            if let NodeKind::Leaf(li) = n.kind {
                let r = m.leaves[li as usize].r as u64;
                let mut a = i as u32;
                let mut steps = 0;
                while a != NO_PARENT {
                    count[a as usize] += r;
                    a = m.nodes[a as usize].parent;
                    steps += 1;
                    if steps > m.nodes.len() {
                        return Err(Corrupt("cycle in tree"));
                    }
                }
            }
        }
        if count != m.count || m.sum.iter().chain(&m.centre).any(|v| !v.is_finite()) {
            return Err(Corrupt("node counts or centres"));
        }
        Ok(m)
    }

    /// Serialise the whole model to the compact binary snapshot format.
    pub fn to_bytes(&self) -> Vec<u8> {
        let header = Header {
            magic: MAGIC,
            version: FORMAT_VERSION,
        };
        // Serialising plain data into a Vec cannot fail; an empty result would be refused on
        // restore rather than panic here.
        let mut out = postcard::to_allocvec(&header).unwrap_or_default();
        out.extend(postcard::to_allocvec(&self.to_body()).unwrap_or_default());
        out
    }

    /// Restore a model from [`Lsogp::to_bytes`] output.
    pub fn from_bytes(bytes: &[u8]) -> Result<Self, RestoreError> {
        let (h, rest): (Header, _) =
            postcard::take_from_bytes(bytes).map_err(|e| RestoreError::Format(e.to_string()))?;
        if h.magic != MAGIC {
            return Err(RestoreError::Format("bad magic".into()));
        }
        let format = |e: postcard::Error| RestoreError::Format(e.to_string());
        let body: BodyV4 = match h.version {
            FORMAT_VERSION => postcard::from_bytes(rest).map_err(format)?,
            3 => postcard::from_bytes::<BodyV3>(rest)
                .map_err(format)?
                .upgrade(),
            2 => postcard::from_bytes::<BodyV2>(rest)
                .map_err(format)?
                .upgrade(),
            got => {
                return Err(RestoreError::Version {
                    expected: FORMAT_VERSION,
                    got,
                })
            }
        };
        Self::from_body(body)
    }

    /// Serialise the whole model as JSON (bit-exact floats).
    pub fn to_json(&self) -> String {
        let env = JsonEnvelope {
            format: "lsogp".to_string(),
            version: FORMAT_VERSION,
            model: self.to_body(),
        };
        serde_json::to_string(&env).unwrap_or_default()
    }

    /// Restore a model from [`Lsogp::to_json`] output.
    pub fn from_json(text: &str) -> Result<Self, RestoreError> {
        let env: JsonEnvelope<Box<serde_json::value::RawValue>> =
            serde_json::from_str(text).map_err(|e| RestoreError::Format(e.to_string()))?;
        if env.format != "lsogp" {
            return Err(RestoreError::Format(format!("format is {:?}", env.format)));
        }
        let format = |e: serde_json::Error| RestoreError::Format(e.to_string());
        let text = env.model.get();
        let body: BodyV4 = match env.version {
            FORMAT_VERSION => serde_json::from_str(text).map_err(format)?,
            3 => serde_json::from_str::<BodyV3>(text)
                .map_err(format)?
                .upgrade(),
            2 => serde_json::from_str::<BodyV2>(text)
                .map_err(format)?
                .upgrade(),
            got => {
                return Err(RestoreError::Version {
                    expected: FORMAT_VERSION,
                    got,
                })
            }
        };
        Self::from_body(body)
    }

    /// [`Lsogp::from_json`], refusing a snapshot whose dimensions differ from
    /// `(input_dim, output_dim)` with [`RestoreError::DimensionMismatch`].
    pub fn from_json_expecting(
        text: &str,
        input_dim: usize,
        output_dim: usize,
    ) -> Result<Self, RestoreError> {
        Self::from_json(text).and_then(|m| m.expect_dims(input_dim, output_dim))
    }

    fn expect_dims(self, input_dim: usize, output_dim: usize) -> Result<Self, RestoreError> {
        let got = (self.input_dim(), self.output_dim());
        if got != (input_dim, output_dim) {
            return Err(RestoreError::DimensionMismatch {
                expected: (input_dim, output_dim),
                got,
            });
        }
        Ok(self)
    }

    /// [`Lsogp::from_bytes`], refusing a snapshot whose dimensions differ from
    /// `(input_dim, output_dim)` with [`RestoreError::DimensionMismatch`].
    pub fn from_bytes_expecting(
        bytes: &[u8],
        input_dim: usize,
        output_dim: usize,
    ) -> Result<Self, RestoreError> {
        Self::from_bytes(bytes).and_then(|m| m.expect_dims(input_dim, output_dim))
    }
}

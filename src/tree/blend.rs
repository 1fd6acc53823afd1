//! Prediction in [`Topology::Split`](crate::Topology::Split).
//!
//! - [`PredictionMode::Blend`](crate::PredictionMode::Blend): with `wₗ(z)` the gate weight of
//!   leaf `l` (the product of the smooth gates on its path, see `gate.rs`; `Σ wₗ = 1`),
//!   `μ(z) = Σ wₗ μₗ(z)` and `σ²(z) = Σ wₗ σₗ²(z)` over the leaves with `wₗ > 0`. Its
//!   Jacobian is the exact derivative, weights included:
//!   `∂μ/∂z = Σ (wₗ ∂μₗ/∂z + μₗ ∂wₗ/∂z)` (and the same for `σ²`), with the leaves' own
//!   gradients from Eqs. 23–25. Every term is `C¹` in `z`, so the mean and its Jacobian are
//!   continuous across every cut.
//! - [`PredictionMode::Nearest`](crate::PredictionMode::Nearest): the leaf the query routes
//!   to (`s < 0` left at every cut).
//! - [`PredictionMode::Mixture`](crate::PredictionMode::Mixture): that leaf and, for each cut
//!   above it from the lowest up, the leaf the query routes to on the cut's other side, until
//!   there are `k`; combined as the tree's generalised product of experts (`mixture.rs`).

use super::predict::Workspace;
use super::{Lsogp, NodeKind};

impl Lsogp {
    /// Experts for `Nearest` and `Mixture` in the split topology (module docs) into
    /// `ws.experts`.
    pub(super) fn select_split_experts(&self, ws: &mut Workspace) {
        let k = self.params.params().prediction.slots();
        let leaf = self.route_hard(&ws.zq, 0);
        ws.experts[0] = (0.0, leaf as u32);
        ws.n_experts = 1;
        let mut node = leaf;
        while ws.n_experts < k {
            let parent = self.nodes[node].parent;
            let Some(NodeKind::Gate(g)) = self.nodes.get(parent as usize).map(|n| &n.kind) else {
                break;
            };
            let gate = self.gates[*g as usize];
            let other = if gate.left as usize == node {
                gate.right
            } else {
                gate.left
            };
            let across = self.route_hard(&ws.zq, other as usize);
            ws.experts[ws.n_experts] = (ws.n_experts as f64, across as u32);
            ws.n_experts += 1;
            node = parent as usize;
        }
    }

    /// The blended answer (module docs) into `mean`, `var` and, with `grads`, the metric-space
    /// gradients `ws.gm`, `ws.gv`. Returns the leaves' variance clamps.
    pub(super) fn blend(
        &self,
        ws: &mut Workspace,
        mean: &mut [f64],
        var: &mut [f64],
        grads: bool,
    ) -> u64 {
        let (dx, dy, no) = (self.input_dim(), self.output_dim(), self.params.n_omega);
        mean.fill(0.0);
        var.fill(0.0);
        ws.gm.fill(0.0);
        ws.gv.fill(0.0);
        let mut clamps = 0;
        // The query point and the weight gradient leave the workspace for the walk (moving a
        // Vec does not allocate), so the leaves can write the rest of it.
        let zq = std::mem::take(&mut ws.zq);
        let mut gw = std::mem::take(&mut ws.gw);
        self.visit_leaves(&zq, |node| {
            let NodeKind::Leaf(li) = self.nodes[node].kind else {
                return;
            };
            let w = self.path_weight(node, &zq, grads.then_some(&mut gw[..]));
            if w <= 0.0 {
                return;
            }
            clamps += self.expert_predict(&zq, 0, li as usize, ws, grads);
            for j in 0..dy {
                let o = if no == 1 { 0 } else { j };
                let (mu, v) = (ws.emean[j], ws.evar[o]);
                mean[j] += w * mu;
                var[j] += w * v;
                if grads {
                    for d in 0..dx {
                        ws.gm[j * dx + d] += w * ws.egm[j * dx + d] + mu * gw[d];
                        ws.gv[j * dx + d] += w * ws.egv[o * dx + d] + v * gw[d];
                    }
                }
            }
        });
        ws.zq = zq;
        ws.gw = gw;
        clamps
    }
}

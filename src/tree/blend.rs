//! Prediction in [`Topology::Split`](crate::Topology::Split).
//!
//! - [`PredictionMode::Blend`](crate::PredictionMode::Blend): with `wₗ(z)` the gate weight of
//!   leaf `l` (the product of the smooth gates on its path, see `gate.rs`; `Σ wₗ = 1`) and
//!   `σₗ²(z)` its latent variance, the leaves with `wₗ > 0` are combined as a generalised
//!   product of experts whose expert weights are the gate weights (Cao and Fleet, 2014):
//!   `τ = Σ wₗ / σₗ²`, `μ(z) = Σ (wₗ / σₗ²) μₗ(z) / τ` and `σ²(z) = 1 / τ`. Each leaf counts
//!   by its gate and by how much it knows at `z`: in the overlap around a cut, a child whose
//!   points lie elsewhere along the other coordinates answers near the prior and weighs
//!   little (on the inverse-dynamics stream this took the split tree from 19× to 2.8× the
//!   exact GP's nMSE, bench/README.md). Its Jacobian is the
//!   exact derivative, weights included:
//!   `∂τ = Σ (∂wₗ / σₗ² − wₗ ∂σₗ² / σₗ⁴)`, `∂(τμ) = Σ (∂wₗ μₗ / σₗ² + wₗ ∂μₗ / σₗ² −
//!   wₗ μₗ ∂σₗ² / σₗ⁴)`, `∂μ = (∂(τμ) − μ ∂τ) / τ`, `∂σ² = −∂τ / τ²`, with the leaves' own
//!   gradients from Eqs. 23–25. Every term is `C¹` in `z` (a leaf's weight reaches 0 with
//!   its gate), so the mean and its Jacobian are continuous across every cut. Variances are
//!   floored at `10⁻¹² s²` (the mixture's floor), where their gradient is taken as 0.
//! - [`PredictionMode::Nearest`](crate::PredictionMode::Nearest): the leaf the query routes
//!   to (`s < 0` left at every cut).
//! - **While a leaf is split** with [`ChildInit::Project`](crate::ChildInit::Project), once
//!   its children are copied, they answer in its place under
//!   every rule: in `Blend` both, weighted by the leaf's weight times their gate at the cut
//!   being built (exactly as after installation), in `Nearest` and `Mixture` the child on the
//!   query's side. They hold what the full parent could only project.
//! - [`PredictionMode::Mixture`](crate::PredictionMode::Mixture): that leaf and, for each cut
//!   above it from the lowest up, the leaf the query routes to on the cut's other side, until
//!   there are `k`; combined as the tree's generalised product of experts (`mixture.rs`).

use super::gate::{offset, smoothstep};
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
        let prior = self.params.kernel.signal_var();
        let vmin = 1e-12 * prior;
        // Accumulate τμ in `mean`, τ in `var`, ∂(τμ) in `gm` and ∂τ in `gv`.
        mean.fill(0.0);
        var.fill(0.0);
        ws.gm.fill(0.0);
        ws.gv.fill(0.0);
        let mut clamps = 0;
        // The query point and the weight gradients leave the workspace for the walk (moving a
        // Vec does not allocate), so the leaves can write the rest of it.
        let zq = std::mem::take(&mut ws.zq);
        let mut gw = std::mem::take(&mut ws.gw);
        let mut gc = std::mem::take(&mut ws.gw_child);
        let job = self.answering_job();
        let mut answered = 0usize;
        self.visit_leaves(&zq, |node| {
            let NodeKind::Leaf(li) = self.nodes[node].kind else {
                return;
            };
            let w = self.path_weight(node, &zq, grads.then_some(&mut gw[..]));
            if w <= 0.0 {
                return;
            }
            let Some(job) = job.filter(|j| j.leaf == li) else {
                clamps += self.model_predict(&self.leaves[li as usize], &zq, 0, ws, grads);
                accumulate(ws, dx, dy, no, vmin, w, &gw, mean, var, grads);
                answered += 1;
                return;
            };
            // A leaf being split whose children are copied: they answer in its place, each
            // weighted by its gate at the cut being built (as once it is installed).
            let (gr, dgr) = smoothstep(offset(&self.job_dir, job.threshold, &zq), job.half_width);
            for (side, child) in job.children.iter().enumerate() {
                let (g, dg) = if side == 1 {
                    (gr, dgr)
                } else {
                    (1.0 - gr, -dgr)
                };
                if g <= 0.0 {
                    continue;
                }
                if grads {
                    for ((c, &a), &v) in gc.iter_mut().zip(&gw).zip(&self.job_dir) {
                        *c = a * g + w * dg * v;
                    }
                }
                clamps += self.model_predict(child, &zq, 0, ws, grads);
                accumulate(ws, dx, dy, no, vmin, w * g, &gc, mean, var, grads);
                answered += 1;
            }
        });
        ws.zq = zq;
        ws.gw = gw;
        ws.gw_child = gc;
        if answered == 1 {
            // One expert, of weight exactly 1 (the gate weights sum to 1) and weight gradient 0
            // to rounding: its own answer, bit for bit (`τμ / τ` would round it), in slot 0.
            ws.answer_alone(dy, dx, no, mean, var, grads);
            return clamps;
        }
        for j in 0..dy {
            let tau = var[j];
            if !(tau > 0.0 && tau.is_finite()) {
                // No leaf answered (not expected: the gate weights sum to 1): the prior.
                mean[j] = 0.0;
                var[j] = prior;
                ws.gm[j * dx..(j + 1) * dx].fill(0.0);
                ws.gv[j * dx..(j + 1) * dx].fill(0.0);
                continue;
            }
            let m = mean[j] / tau;
            mean[j] = m;
            var[j] = 1.0 / tau;
            if grads {
                for d in 0..dx {
                    let dtau = ws.gv[j * dx + d];
                    ws.gm[j * dx + d] = (ws.gm[j * dx + d] - m * dtau) / tau;
                    ws.gv[j * dx + d] = -dtau / (tau * tau);
                }
            }
        }
        clamps
    }
}

/// Add one expert of weight `w` (gradient `gw`), whose answer is in the workspace's slot 0, to
/// the blend's sums: `τμ` in `mean`, `τ` in `var`, `∂(τμ)` in `ws.gm`, `∂τ` in `ws.gv`.
#[allow(clippy::too_many_arguments)]
fn accumulate(
    ws: &mut Workspace,
    dx: usize,
    dy: usize,
    no: usize,
    vmin: f64,
    w: f64,
    gw: &[f64],
    mean: &mut [f64],
    var: &mut [f64],
    grads: bool,
) {
    for j in 0..dy {
        let o = if no == 1 { 0 } else { j };
        let (mu, raw_v) = (ws.emean[j], ws.evar[o]);
        // A NaN variance stays NaN (a damaged leaf shows in the answer, not as a 1e12 weight).
        let v = if raw_v.is_nan() {
            raw_v
        } else {
            raw_v.max(vmin)
        };
        let wv = w / v;
        mean[j] += wv * mu;
        var[j] += wv;
        if grads {
            let live = raw_v > vmin;
            for d in 0..dx {
                let dv = if live { ws.egv[o * dx + d] } else { 0.0 };
                let dtau = gw[d] / v - wv * dv / v;
                ws.gv[j * dx + d] += dtau;
                ws.gm[j * dx + d] += dtau * mu + wv * ws.egm[j * dx + d];
            }
        }
    }
}

//! Queries: the posterior mean and variance (Eqs. 2, 5) and their gradients (Eqs. 23–25)
//! from the routed leaf or from several leaves, into a caller-owned [`Workspace`].

use std::sync::atomic::Ordering;

use super::gate::offset;
use super::{Lsogp, NodeKind, MAX_ABS_METRIC};
use crate::error::{InputError, PredictError, Which};
use crate::params::{PredictionMode, Topology};
use crate::sogp::Sogp;

fn check_input(x: &[f64], dx: usize) -> Result<(), PredictError> {
    Ok(crate::check_input(x, dx)?)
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

    /// The leaves (indices `0..leaf_count()`) whose models answer a query at `x`, nearest
    /// first: one in `Nearest` mode, up to `k` in `Mixture` mode. Predictions are smooth
    /// wherever this set does not change, except that a leaf being split answers through its
    /// children once they are copied (`blend.rs`), which `Nearest` and `Mixture` switch
    /// between at the cut being built; a diagnostic (it allocates).
    pub fn experts(&self, x: &[f64]) -> Result<Vec<usize>, PredictError> {
        check_input(x, self.input_dim())?;
        let mut ws = Workspace::new(self);
        self.params.kernel.to_metric(x, &mut ws.zq);
        let p = self.params.params();
        if p.topology == Topology::Split && p.prediction == PredictionMode::Blend {
            let mut out = Vec::new();
            self.visit_leaves(&ws.zq, |n| {
                if let NodeKind::Leaf(li) = self.nodes[n].kind {
                    out.push((self.path_weight(n, &ws.zq, None), li as usize));
                }
            });
            // Heaviest first; leaves at a weight of exactly 0 (the overlap's edge) answer nothing.
            out.sort_by(|a, b| b.0.total_cmp(&a.0));
            return Ok(out.into_iter().filter(|e| e.0 > 0.0).map(|e| e.1).collect());
        }
        if p.topology == Topology::Split {
            self.select_split_experts(&mut ws);
        } else {
            let (node, _, parent) = self.route(&ws.zq);
            self.select_experts(node, parent, &mut ws);
        }
        Ok(ws.experts[..ws.n_experts]
            .iter()
            .filter_map(|&(_, n)| match self.nodes[n as usize].kind {
                NodeKind::Leaf(li) => Some(li as usize),
                NodeKind::Parent(_) | NodeKind::Gate(_) => None,
            })
            .collect())
    }

    /// Leaf `li` answers at `zq` into expert slot `e` (mean, variance and, with `grads`,
    /// their metric-space gradients); returns the variance clamps. While `li` is being split
    /// and its children are copied, the child on `zq`'s side answers in its place
    /// ([`Lsogp::answering_model`]).
    pub(super) fn expert_predict(
        &self,
        zq: &[f64],
        e: usize,
        li: usize,
        ws: &mut Workspace,
        grads: bool,
    ) -> u64 {
        self.model_predict(self.answering_model(li, zq), zq, e, ws, grads)
    }

    /// The local model that answers for leaf `li` at `zq`: the leaf itself, or, while it is
    /// being split with [`crate::ChildInit::Project`] and its children's copy is complete, the
    /// child on `zq`'s side of the cut (`s < 0` left). The children hold the parent's posterior projected onto their points and
    /// every sample learned since the copy, which the full parent could only project.
    pub(super) fn answering_model(&self, li: usize, zq: &[f64]) -> &Sogp {
        match self.answering_job() {
            Some(job) if job.leaf as usize == li => {
                let s = offset(&self.job_dir, job.threshold, zq);
                &job.children[usize::from(s >= 0.0)]
            }
            _ => &self.leaves[li],
        }
    }

    /// Local model `leaf` answers at `zq` into expert slot `e` (see [`Self::expert_predict`]).
    pub(super) fn model_predict(
        &self,
        leaf: &Sogp,
        zq: &[f64],
        e: usize,
        ws: &mut Workspace,
        grads: bool,
    ) -> u64 {
        let (dx, dy, no) = (self.input_dim(), self.output_dim(), self.params.n_omega);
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
        leaf.predict(&self.params.kernel, zq, &mut ws.k, &mut ws.s, em, ev, g)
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
            return Err(PredictError::Input(InputError::TooLarge {
                which: Which::Input,
                index,
                value: x[index],
            }));
        }
        let prior = self.params.kernel.signal_var();
        if self.learned == 0 || self.count[0] == 0 {
            mean.fill(0.0);
            var.fill(prior);
            ws.gm.fill(0.0);
            ws.gv.fill(0.0);
            return Ok(());
        }
        let split = self.params.params().topology == Topology::Split;
        if split && self.params.params().prediction == PredictionMode::Blend {
            let clamps = self.blend(ws, mean, var, grads);
            if clamps > 0 {
                self.query_clamps.fetch_add(clamps, Ordering::Relaxed);
            }
            return Ok(());
        }
        if split {
            self.select_split_experts(ws);
        } else {
            let (node, _, parent) = self.route(&ws.zq);
            self.select_experts(node, parent, ws);
        }
        let mut clamps = 0;
        let ne = ws.n_experts;
        let zq = std::mem::take(&mut ws.zq);
        for e in 0..ne {
            if let NodeKind::Leaf(li) = self.nodes[ws.experts[e].1 as usize].kind {
                clamps += self.expert_predict(&zq, e, li as usize, ws, grads);
            }
        }
        ws.zq = zq;
        if clamps > 0 {
            self.query_clamps.fetch_add(clamps, Ordering::Relaxed);
        }
        if ne == 1 {
            ws.answer_alone(dy, dx, no, mean, var, grads);
            return Ok(());
        }
        ws.combine(prior, dy, dx, no, mean, var, grads);
        Ok(())
    }
}

/// Caller-owned scratch for queries, sized once for a model (see [`Workspace::new`]).
#[derive(Debug, Clone)]
pub struct Workspace {
    pub(super) cap: usize,
    pub(super) dx: usize,
    pub(super) dy: usize,
    pub(super) n_omega: usize,
    pub(super) max_k: usize,
    pub(super) zq: Vec<f64>,
    pub(super) k: Vec<f64>,
    pub(super) s: Vec<f64>,
    pub(super) experts: Vec<(f64, u32)>,
    pub(super) n_experts: usize,
    pub(super) emean: Vec<f64>,
    pub(super) evar: Vec<f64>,
    pub(super) egm: Vec<f64>,
    pub(super) egv: Vec<f64>,
    /// Metric-space Jacobian of the mean, `d_y × d_x`.
    pub(super) gm: Vec<f64>,
    /// Metric-space variance gradient per output, `d_y × d_x`.
    pub(super) gv: Vec<f64>,
    pub(super) d_wsum: Vec<f64>,
    pub(super) d_tau: Vec<f64>,
    pub(super) d_num: Vec<f64>,
    /// Gradient scratch: coefficient and offset columns, `(d_y + n_omega + d_x) × cap`.
    pub(super) gacc: Vec<f64>,
    /// Gradient of a leaf's gate weight, `d_x` ([`PredictionMode::Blend`]).
    pub(super) gw: Vec<f64>,
    /// Gradient of the weight of a splitting leaf's child, `d_x` (`blend.rs`).
    pub(super) gw_child: Vec<f64>,
}

impl Workspace {
    /// The answer of the expert in slot 0 alone, bit for bit: its mean and variance into
    /// `mean` and `var` and, with `grads`, its gradients into `gm` and `gv`.
    pub(super) fn answer_alone(
        &mut self,
        dy: usize,
        dx: usize,
        no: usize,
        mean: &mut [f64],
        var: &mut [f64],
        grads: bool,
    ) {
        mean.copy_from_slice(&self.emean[..dy]);
        for j in 0..dy {
            let o = if no == 1 { 0 } else { j };
            var[j] = self.evar[o];
            if grads {
                self.gm[j * dx..(j + 1) * dx].copy_from_slice(&self.egm[j * dx..(j + 1) * dx]);
                self.gv[j * dx..(j + 1) * dx].copy_from_slice(&self.egv[o * dx..(o + 1) * dx]);
            }
        }
    }

    /// Scratch sized for `model` (its `r_max`, dimensions and mixture size).
    pub fn new(model: &Lsogp) -> Self {
        let p = model.params.params();
        let (dx, dy, no) = (model.input_dim(), model.output_dim(), model.params.n_omega);
        let cap = p.r_max + 1;
        let max_k = p.prediction.slots();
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
            gw: vec![0.0; dx],
            gw_child: vec![0.0; dx],
        }
    }

    pub(super) fn check(&self, m: &Lsogp) -> Result<(), PredictError> {
        let p = m.params.params();
        let k = p.prediction.slots();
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
}

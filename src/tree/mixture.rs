//! The mixture prediction (the paper's future work 5): choosing the `k` nearest leaves and
//! combining them as a generalised product of experts, with exact gradients (module docs of
//! [`crate::tree`]).

use super::predict::Workspace;
use super::{Lsogp, NodeKind, NO_PARENT};
use crate::linalg::sqdist;

impl Lsogp {
    /// Candidate experts for a query routed to `node`: the routed leaf, plus, in Mixture mode,
    /// the nearest sibling leaves, into `ws.experts[..ws.n_experts]` sorted by distance.
    pub(super) fn select_experts(&self, node: usize, parent: u32, ws: &mut Workspace) {
        let dx = self.input_dim();
        let k = self.params.params().prediction.slots();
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

impl Workspace {
    /// Generalised product of experts over `n_experts` (module docs), with exact gradients.
    #[allow(clippy::too_many_arguments)]
    pub(super) fn combine(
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

//! One local model: the sparse online GP of Section III-A and Algorithm 1, multi-output.
//!
//! State, for `R` basis points `X_R` (stored in metric coordinates `z = W x`, see
//! [`crate::kernel`]):
//! - `α`, `R × d_y`: posterior-mean coefficients, `μ(x) = k_xᵀ α` (Eq. 2);
//! - `Ω`, `R × R` (one shared by all outputs when they have equal noise, else one per output):
//!   the posterior-covariance correction, `Σ(x,x') = K(x,x') + k_xᵀ Ω k_x'` (Eq. 5);
//!   Csató and Opper call it `C`;
//! - `Q = K(X_R,X_R)⁻¹`, updated by the block-inverse formula on add and downdated on removal;
//!
//! Matrices have a row stride equal to the leaf's capacity, which grows geometrically up to
//! `r_max + 1`; nothing is reserved before it is used.
//!
//! One datum `(x, y)` costs `O(R²)`:
//! 1. assess: `k = K(X_R,x)`, `s = Ωk`, `μ = kᵀα`, `σ² = K(x,x) + kᵀs`,
//!    `q = (y-μ)/(σ²+σ_ε²)` (Eq. 4), `r = -1/(σ²+σ_ε²)` (Eq. 7), `β = Qk` (Eq. 9),
//!    `γ = K(x,x) - kᵀβ` (the projection residual `ε²`), significance `e = maxⱼ |qⱼ|·γ` (Eq. 12;
//!    with several outputs, the largest over outputs, so a datum is kept if any output needs it);
//! 2. add (Eqs. 3, 6): `α ← [α; 0] + [s; 1] q`, `Ω ← [Ω 0; 0 0] + r [s; 1][s; 1]ᵀ`,
//!    `Q ← [Q + ββᵀ/γ, -β/γ; -βᵀ/γ, 1/γ]`; or project (Eqs. 10, 11): `α ← α + (s+β) q`,
//!    `Ω ← Ω + r (s+β)(s+β)ᵀ`;
//! 3. remove point `i` (Eqs. 13, 18, 19) with `q* = Qᵢᵢ`, `Qᵢ = Q[-i,i]`, `Ωᵢ = Ω[-i,i]`,
//!    `ω = Ωᵢᵢ`, `a = αᵢ`: `α ← α₋ᵢ − Qᵢ a/q*`,
//!    `Ω ← Ω₋ᵢ + ω QᵢQᵢᵀ/q*² − (QᵢΩᵢᵀ + ΩᵢQᵢᵀ)/q*`, `Q ← Q₋ᵢ − QᵢQᵢᵀ/q*`. Point `i` is first
//!    swapped with the last one, so the update is one fused symmetric rank-2 pass over a
//!    contiguous block: with `u = Qᵢ/q*` and `t = (ω/2)u − Ωᵢ`, `Ω ← Ω + utᵀ + tuᵀ`.
//!
//! `Q` and `Ω` are symmetric and stored as their lower triangles (see `linalg.rs`), so
//! every update writes half the entries and they stay exactly symmetric by construction.
//!
//! Numerical health: `Q` is updated incrementally, so rounding error could accumulate. Every
//! `health_every` updates the leaf measures the residual `e_c − Q g_c` of one column `c`
//! (round robin; `g_c = K(X_R, x_c)` from the stored points, `O(R²)`), a running estimate of
//! the drift `max |Q K − I|`. When that residual exceeds `rebuild_drift` and has grown 100×
//! past what the last rebuild reached, `Q` is rebuilt from `K` by Cholesky, amortised over
//! the following updates (see `repair.rs`). `K` itself is not stored: two `R × R` matrices
//! (`Q`, `Ω`) per leaf. [`crate::Lsogp::drift`] measures the full drift and
//! [`crate::Lsogp::rebuild`] rebuilds on demand. `Ω` cannot be rebuilt (the projected data
//! are gone): predictive variances are clamped to `[0, s²]`, with the clamps counted.
//!
//! **Surprise and forgetting** (the paper's future work, item 2). Each assessment also gives
//! the sample's squared standardised residual `z² = (1/d_y) Σⱼ (yⱼ − μⱼ)²/(σⱼ² + σ_εⱼ²)`
//! (`= −qⱼ²/rⱼ` from Eqs. 4, 7, before the sample is learned). A leaf keeps a recent and a
//! long-run exponential average of it (`Surprise`). Forgetting is KRLS-T's back-to-prior
//! step (Van Vaerenbergh et al. 2012): the posterior over the basis, mean `Kα` and covariance
//! `K + KΩK`, becomes `√λ Kα` and `λ(K + KΩK) + (1 − λ)K`, which is `α ← √λ α`, `Ω ← λ Ω`
//! (`Q` unchanged), `O(R²)` (`Sogp::forget`). [`crate::Forgetting::BackToPrior`] takes it
//! after every sample a leaf learns; [`crate::Forgetting::Auto`] when the leaf's recent
//! average exceeds `surprise_threshold` times its long-run one (`Surprise::fires`), at most
//! once per `surprise_window` samples; the tree does the same with the model's averages and
//! then steps every leaf ([`crate::Lsogp::forget`]).

use crate::kernel::Kernel;
use crate::linalg::{dot, nan_max, spd_inverse, sym_swap, symv, syr, syr2};
pub(crate) use crate::surprise::Surprise;

/// What happened to one datum at a leaf.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Update {
    /// Added as a new basis point (Eqs. 3, 6).
    Added,
    /// Projected onto the existing basis (Eqs. 10, 11).
    Projected,
}

/// Counters a leaf keeps about its own history.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq)]
#[cfg_attr(feature = "serde", derive(serde::Serialize, serde::Deserialize))]
pub struct LeafCounters {
    /// Data added as basis points.
    pub added: u64,
    /// Data projected.
    pub projected: u64,
    /// Basis points removed by pruning because their score was below `ν` (Eq. 13).
    pub pruned: u64,
    /// Basis points removed to respect `r_max` although their score was above `ν`
    /// ([`crate::Topology::Single`], and a full leaf of the split tree while another leaf's
    /// split is being built or its points allow no cut).
    pub forced: u64,
    /// Column residuals of `Q` measured by the health check.
    pub health_checks: u64,
    /// Full rebuilds of `Q` from `K(X_R,X_R)`.
    pub rebuilds: u64,
    /// Predictive variances clamped into `[0, s²]` while learning.
    pub var_clamps: u64,
    /// Data skipped because the leaf's state gave a non-finite assessment even after a
    /// rebuild (never expected; counted so it cannot go unnoticed).
    pub skipped: u64,
    /// Basis points removed while this leaf was built as a child of a split
    /// ([`crate::Topology::Split`], [`crate::ChildInit::Project`]): the other side's points,
    /// projected onto the remaining basis by Eqs. 13–19.
    pub cut: u64,
}

impl LeafCounters {
    /// Add `o`'s counts to these.
    pub fn absorb(&mut self, o: &LeafCounters) {
        self.added += o.added;
        self.projected += o.projected;
        self.pruned += o.pruned;
        self.forced += o.forced;
        self.health_checks += o.health_checks;
        self.rebuilds += o.rebuilds;
        self.var_clamps += o.var_clamps;
        self.skipped += o.skipped;
        self.cut += o.cut;
    }
}

/// Result of assessing a datum against a leaf.
#[derive(Debug, Clone, Copy)]
pub(crate) struct Assessment {
    /// Prior variance `K(x,x)`.
    pub kxx: f64,
    /// Projection residual `γ = K(x,x) − kᵀQk`.
    pub gamma: f64,
    /// Significance `e = maxⱼ |qⱼ| γ` (Eq. 12).
    pub e: f64,
    /// Squared standardised residual, mean over outputs ([`Surprise`]).
    pub z2: f64,
}

/// Scratch space for learning, sized once for `r_max + 1` points.
#[derive(Debug, Clone)]
pub(crate) struct LearnScratch {
    pub k: Vec<f64>,
    /// `Ω k`, then `Ωk + β`, per `Ω` (`n_omega × (r_max+1)`).
    pub s: Vec<f64>,
    pub beta: Vec<f64>,
    pub u: Vec<f64>,
    pub t: Vec<f64>,
    /// `q` per output (Eq. 4).
    pub q: Vec<f64>,
    /// `z²` of the sample being learned against the leaf that learns it (NaN if none did).
    pub z2: f64,
    /// Back-to-prior steps taken while learning the current sample.
    pub forgets: u64,
    /// `r` per `Ω` (Eq. 7).
    pub r: Vec<f64>,
    pub cap: usize,
}

impl LearnScratch {
    pub fn new(cap: usize, dy: usize, n_omega: usize) -> Self {
        Self {
            k: vec![0.0; cap],
            s: vec![0.0; cap * n_omega],
            beta: vec![0.0; cap],
            u: vec![0.0; cap],
            t: vec![0.0; cap],
            q: vec![0.0; dy],
            z2: f64::NAN,
            forgets: 0,
            r: vec![0.0; n_omega],
            cap,
        }
    }
}

/// A local sparse online GP.
#[derive(Debug, Clone)]
pub(crate) struct Sogp {
    pub dx: usize,
    pub dy: usize,
    pub n_omega: usize,
    /// Number of basis points `R`.
    pub r: usize,
    /// Allocated capacity (row stride of the matrices).
    pub cap: usize,
    /// Largest capacity this leaf may grow to (`r_max + 1`).
    pub cap_limit: usize,
    /// Basis points in metric coordinates, `cap × dx`.
    pub z: Vec<f64>,
    /// `α`, `cap × dy`.
    pub alpha: Vec<f64>,
    /// The observed target of each basis point, `cap × dy` (what [`crate::ChildInit::Rebuild`]
    /// rebuilds a split child from).
    pub y: Vec<f64>,
    /// `Ω`, `n_omega` blocks of `cap × cap`.
    pub omega: Vec<f64>,
    /// `Q = K(X_R,X_R)⁻¹`, `cap × cap`.
    pub q: Vec<f64>,
    /// Next column of `Q` to check.
    pub refine_col: usize,
    /// Updates since the last health check.
    pub since_refine: u32,
    /// Residual of the last checked column of `Q` (a running drift estimate).
    pub last_residual: f64,
    /// Residual measured on the first check after the last rebuild (`NaN` until then; 0
    /// before any rebuild): the accuracy a rebuild can reach for this basis, `≈ κ(K)·ε`.
    pub baseline: f64,
    /// Structural generation (adds + removals) when `baseline` was measured.
    pub baseline_generation: u64,
    /// History counters.
    pub counters: LeafCounters,
    /// Surprise at the samples learned, and forgetting.
    pub surprise: Surprise,
    /// The model's sample count when this leaf last learned a sample (how cold it is: the
    /// memory budget merges the coldest leaves first).
    pub last: u64,
}

impl PartialEq for Sogp {
    /// State equality: the used lower triangles and vectors, not the capacity padding.
    fn eq(&self, o: &Self) -> bool {
        let block = |a: &Self, m: &[f64], b: usize| -> Vec<u64> {
            let (r, c) = (a.r, a.cap);
            let base = b * c * c;
            (0..r)
                .flat_map(|i| {
                    m[base + i * c..base + i * c + i + 1]
                        .iter()
                        .map(|v| v.to_bits())
                })
                .collect()
        };
        let bits = |v: &[f64]| -> Vec<u64> { v.iter().map(|x| x.to_bits()).collect() };
        (self.dx, self.dy, self.n_omega, self.r, self.cap_limit)
            == (o.dx, o.dy, o.n_omega, o.r, o.cap_limit)
            && (self.refine_col, self.since_refine, self.counters)
                == (o.refine_col, o.since_refine, o.counters)
            && self.last_residual.to_bits() == o.last_residual.to_bits()
            && self.baseline.to_bits() == o.baseline.to_bits()
            && self.baseline_generation == o.baseline_generation
            && self.surprise == o.surprise
            && self.last == o.last
            && bits(&self.z[..self.r * self.dx]) == bits(&o.z[..o.r * o.dx])
            && bits(&self.alpha[..self.r * self.dy]) == bits(&o.alpha[..o.r * o.dy])
            && bits(&self.y[..self.r * self.dy]) == bits(&o.y[..o.r * o.dy])
            && block(self, &self.q, 0) == block(o, &o.q, 0)
            && (0..self.n_omega).all(|b| block(self, &self.omega, b) == block(o, &o.omega, b))
    }
}

impl Sogp {
    /// An empty local model.
    pub fn empty(dx: usize, dy: usize, n_omega: usize, cap_limit: usize) -> Self {
        Self {
            dx,
            dy,
            n_omega,
            r: 0,
            cap: 0,
            cap_limit,
            z: Vec::new(),
            alpha: Vec::new(),
            y: Vec::new(),
            omega: Vec::new(),
            q: Vec::new(),
            refine_col: 0,
            since_refine: 0,
            last_residual: 0.0,
            baseline: 0.0,
            baseline_generation: 0,
            counters: LeafCounters::default(),
            surprise: Surprise::default(),
            last: 0,
        }
    }

    /// Bytes of heap storage currently allocated by this leaf.
    pub fn heap_bytes(&self) -> usize {
        8 * (self.z.capacity()
            + self.alpha.capacity()
            + self.y.capacity()
            + self.omega.capacity()
            + self.q.capacity())
    }

    /// Basis point `i` in metric coordinates.
    #[inline]
    pub fn point(&self, i: usize) -> &[f64] {
        &self.z[i * self.dx..(i + 1) * self.dx]
    }

    #[inline]
    fn omega_block(&self, o: usize) -> &[f64] {
        let c2 = self.cap * self.cap;
        &self.omega[o * c2..(o + 1) * c2]
    }

    /// Grow the capacity (geometrically, up to `cap_limit`) so that one more point fits.
    fn reserve_one(&mut self) {
        if self.r < self.cap {
            return;
        }
        let new_cap = (self.cap * 2).max(8).min(self.cap_limit).max(self.r + 1);
        let (old, r) = (self.cap, self.r);
        let regrid = |m: &Vec<f64>, blocks: usize| -> Vec<f64> {
            let mut out = vec![0.0; blocks * new_cap * new_cap];
            for b in 0..blocks {
                for i in 0..r {
                    let src = b * old * old + i * old;
                    let dst = b * new_cap * new_cap + i * new_cap;
                    out[dst..dst + r].copy_from_slice(&m[src..src + r]);
                }
            }
            out
        };
        self.omega = regrid(&self.omega, self.n_omega);
        self.q = regrid(&self.q, 1);
        self.z.resize(new_cap * self.dx, 0.0);
        self.alpha.resize(new_cap * self.dy, 0.0);
        self.y.resize(new_cap * self.dy, 0.0);
        self.cap = new_cap;
    }

    /// Kernel vector `k = K(X_R, z)` into `k[..R]`.
    #[inline]
    pub fn kernel_vector(&self, kern: &Kernel, zq: &[f64], k: &mut [f64]) {
        for (i, ki) in k[..self.r].iter_mut().enumerate() {
            *ki = kern.eval_metric(zq, self.point(i));
        }
    }

    /// Assess a datum (step 1 in the module docs). Leaves `k`, `s = Ωk`, `β`, `q`, `r` in
    /// the scratch for [`Sogp::add`] / [`Sogp::project`].
    pub fn assess(
        &mut self,
        kern: &Kernel,
        noise_var: &[f64],
        zq: &[f64],
        y: &[f64],
        sc: &mut LearnScratch,
    ) -> Assessment {
        let (r, dy, cap) = (self.r, self.dy, sc.cap);
        let kxx = kern.signal_var();
        self.kernel_vector(kern, zq, &mut sc.k);
        let k = &sc.k[..r];
        for o in 0..self.n_omega {
            let c = self.cap;
            symv(
                self.omega_block(o),
                c,
                r,
                k,
                &mut sc.s[o * cap..o * cap + r],
            );
            let mut var = kxx + dot(k, &sc.s[o * cap..o * cap + r]);
            if !(0.0..=kxx).contains(&var) {
                self.counters.var_clamps += 1;
                var = var.clamp(0.0, kxx);
            }
            let j0 = if self.n_omega == 1 { 0 } else { o };
            sc.r[o] = -1.0 / (var + noise_var[j0]);
        }
        // μ = kᵀα per output, then q (Eq. 4).
        for j in 0..dy {
            sc.q[j] = 0.0;
        }
        for (i, &ki) in k.iter().enumerate() {
            let row = &self.alpha[i * dy..(i + 1) * dy];
            for (qj, &a) in sc.q.iter_mut().zip(row) {
                *qj += ki * a;
            }
        }
        let (mut qmax, mut z2) = (0.0f64, 0.0);
        for j in 0..dy {
            let o = if self.n_omega == 1 { 0 } else { j };
            // q = (y − μ)/(σ² + σ_ε²) = −r (y − μ), so (y − μ)²/(σ² + σ_ε²) = −q²/r.
            let qj = -sc.r[o] * (y[j] - sc.q[j]);
            sc.q[j] = qj;
            qmax = nan_max(qmax, qj.abs());
            z2 -= qj * qj / sc.r[o];
        }
        symv(&self.q, self.cap, r, k, &mut sc.beta[..r]);
        let gamma = kxx - dot(k, &sc.beta[..r]);
        Assessment {
            kxx,
            gamma,
            e: qmax * gamma,
            z2: z2 / dy as f64,
        }
    }

    /// Add the assessed datum `(zq, y)` as a basis point (Eqs. 3, 6 and the block-inverse
    /// update of Q).
    pub fn add(&mut self, zq: &[f64], y: &[f64], a: &Assessment, sc: &LearnScratch) {
        self.reserve_one();
        let (r, dy, cap, scap) = (self.r, self.dy, self.cap, sc.cap);
        // α ← [α; 0] + [s; 1] q
        for i in 0..r {
            for j in 0..dy {
                let o = if self.n_omega == 1 { 0 } else { j };
                self.alpha[i * dy + j] += sc.s[o * scap + i] * sc.q[j];
            }
        }
        self.alpha[r * dy..(r + 1) * dy].copy_from_slice(&sc.q[..dy]);
        // Ω ← [Ω 0; 0 0] + r [s; 1][s; 1]ᵀ
        for o in 0..self.n_omega {
            let ro = sc.r[o];
            let s = &sc.s[o * scap..o * scap + r];
            let blk = &mut self.omega[o * cap * cap..(o + 1) * cap * cap];
            syr(blk, cap, r, ro, s);
            for (i, &si) in s.iter().enumerate() {
                blk[r * cap + i] = ro * si;
            }
            blk[r * cap + r] = ro;
        }
        // Q ← [Q + ββᵀ/γ, −β/γ; −βᵀ/γ, 1/γ]
        let inv_g = 1.0 / a.gamma;
        let beta = &sc.beta[..r];
        syr(&mut self.q, cap, r, inv_g, beta);
        for (i, &bi) in beta.iter().enumerate() {
            self.q[r * cap + i] = -bi * inv_g;
        }
        self.q[r * cap + r] = inv_g;
        self.z[r * self.dx..(r + 1) * self.dx].copy_from_slice(zq);
        self.y[r * dy..(r + 1) * dy].copy_from_slice(&y[..dy]);
        self.r += 1;
        self.counters.added += 1;
    }

    /// Project the assessed datum onto the current basis (Eqs. 10, 11).
    pub fn project(&mut self, sc: &mut LearnScratch) {
        let (r, scap) = (self.r, sc.cap);
        for o in 0..self.n_omega {
            for (si, &bi) in sc.s[o * scap..o * scap + r].iter_mut().zip(&sc.beta[..r]) {
                *si += bi;
            }
        }
        self.apply_projection(sc);
        self.counters.projected += 1;
    }

    /// KRLS-T's back-to-prior step (Van Vaerenbergh et al. 2012, in this leaf's
    /// parametrisation): the posterior over the basis, mean `K α` and covariance
    /// `K + K Ω K` (Eqs. 2, 5), becomes mean `√λ K α` and covariance `λ(K + KΩK) + (1 − λ) K`,
    /// that is `α ← √λ α`, `Ω ← λ Ω`; `Q` is unchanged. `O(R²)`, no allocation.
    pub fn forget(&mut self, lambda: f64) {
        let (r, dy, cap) = (self.r, self.dy, self.cap);
        let root = lambda.sqrt();
        for a in &mut self.alpha[..r * dy] {
            *a *= root;
        }
        for o in 0..self.n_omega {
            let blk = &mut self.omega[o * cap * cap..(o + 1) * cap * cap];
            for i in 0..r {
                for w in &mut blk[i * cap..i * cap + i + 1] {
                    *w *= lambda;
                }
            }
        }
        self.surprise.forgets += 1;
    }

    /// Score of basis point `i` (Eq. 13): `maxⱼ |αᵢⱼ| / Qᵢᵢ`.
    #[inline]
    pub fn score(&self, i: usize) -> f64 {
        let a = self.alpha[i * self.dy..(i + 1) * self.dy]
            .iter()
            .fold(0.0f64, |m, v| m.max(v.abs()));
        a / self.q[i * self.cap + i]
    }

    /// The basis point with the lowest score and that score.
    pub fn least_significant(&self) -> Option<(usize, f64)> {
        (0..self.r)
            .map(|i| (i, self.score(i)))
            .min_by(|a, b| a.1.total_cmp(&b.1))
    }

    /// Remove basis point `i` and project it onto the remaining basis (Eqs. 18, 19), in
    /// `O(R²)`. Returns the removed point's metric coordinates through `removed`.
    pub fn remove(&mut self, i: usize, sc: &mut LearnScratch, removed: &mut [f64]) {
        let (cap, dy, dx) = (self.cap, self.dy, self.dx);
        let l = self.r - 1;
        // Swap i with the last point so the removal acts on a contiguous leading block.
        if i != l {
            for o in 0..self.n_omega {
                sym_swap(
                    &mut self.omega[o * cap * cap..(o + 1) * cap * cap],
                    cap,
                    self.r,
                    i,
                    l,
                );
            }
            sym_swap(&mut self.q, cap, self.r, i, l);
            for c in 0..dy {
                self.alpha.swap(i * dy + c, l * dy + c);
                self.y.swap(i * dy + c, l * dy + c);
            }
            for c in 0..dx {
                self.z.swap(i * dx + c, l * dx + c);
            }
        }
        removed.copy_from_slice(&self.z[l * dx..(l + 1) * dx]);
        let qstar = self.q[l * cap + l];
        let inv_q = 1.0 / qstar;
        // u = Qᵢ / q*
        for m in 0..l {
            sc.u[m] = self.q[l * cap + m] * inv_q;
        }
        // α ← α₋ᵢ − Qᵢ a / q*
        for m in 0..l {
            let um = sc.u[m];
            for j in 0..dy {
                self.alpha[m * dy + j] -= um * self.alpha[l * dy + j];
            }
        }
        // Ω ← Ω₋ᵢ + u tᵀ + t uᵀ with t = (ω/2) u − Ωᵢ
        for o in 0..self.n_omega {
            let blk = &mut self.omega[o * cap * cap..(o + 1) * cap * cap];
            let half_w = 0.5 * blk[l * cap + l];
            for m in 0..l {
                sc.t[m] = half_w * sc.u[m] - blk[l * cap + m];
            }
            syr2(blk, cap, l, &sc.u, &sc.t);
        }
        // Q ← Q₋ᵢ − QᵢQᵢᵀ / q*  (as −q*·uuᵀ)
        syr(&mut self.q, cap, l, -qstar, &sc.u);
        self.r = l;
        if self.refine_col >= self.r {
            self.refine_col = 0;
        }
    }

    /// Residual of column `c` of `Q`: `ρ = e_c − Q g_c` with `g_c = K(X_R, x_c)` computed
    /// from the basis points (`R` kernel values), `ρ` into `out[..R]`; returns `max |ρ|`.
    fn column_residual(&self, kern: &Kernel, c: usize, g: &mut [f64], out: &mut [f64]) -> f64 {
        let r = self.r;
        self.kernel_vector(kern, self.point(c), g);
        symv(&self.q, self.cap, r, &g[..r], &mut out[..r]);
        let mut worst = 0.0f64;
        for (m, o) in out[..r].iter_mut().enumerate() {
            *o = f64::from(u8::from(m == c)) - *o;
            worst = nan_max(worst, o.abs());
        }
        worst
    }

    /// Health check, if due (every `every` updates): measure the residual of one column of
    /// `Q` (round robin, `O(R²)`, so a full sweep of the leaf takes `every · R` updates) and
    /// keep it as the leaf's running drift estimate. Returns `true` when `Q` should be
    /// rebuilt: the residual exceeds `threshold` and is 100× above what the last rebuild
    /// reached (`baseline`, the attainable `≈ κ(K)·ε` for an ill-conditioned basis, where a
    /// rebuild cannot do better), or it is not finite. The rebuild itself is amortised by the
    /// tree (see [`crate::tree`] and `repair.rs`).
    pub fn health_check(
        &mut self,
        every: u32,
        threshold: f64,
        kern: &Kernel,
        sc: &mut LearnScratch,
    ) -> bool {
        if every == 0 || self.r == 0 {
            return false;
        }
        self.since_refine = self.since_refine.saturating_add(1);
        if self.since_refine < every {
            return false;
        }
        self.since_refine = 0;
        let c = self.refine_col.min(self.r - 1);
        self.refine_col = (c + 1) % self.r;
        let res = self.column_residual(kern, c, &mut sc.k, &mut sc.u);
        self.last_residual = res;
        self.counters.health_checks += 1;
        // The baseline describes the basis of the last rebuild; once R structural changes
        // have replaced that basis, fall back to the absolute threshold.
        let generation = crate::repair::generation(self);
        if generation.wrapping_sub(self.baseline_generation) > self.r as u64 {
            self.baseline = 0.0;
        }
        if self.baseline.is_nan() {
            self.baseline = res;
            self.baseline_generation = generation;
            return false;
        }
        !res.is_finite() || res > threshold.max(100.0 * self.baseline)
    }

    /// `max |Q K(X_R,X_R) − I|` over the leaf with `K` recomputed from the basis points,
    /// `O(R³)` (a diagnostic; it allocates one column).
    pub fn drift(&self, kern: &Kernel) -> f64 {
        let r = self.r;
        let (mut g, mut out) = (vec![0.0; r], vec![0.0; r]);
        (0..r)
            .map(|c| self.column_residual(kern, c, &mut g, &mut out))
            .fold(0.0, nan_max)
    }

    /// Recompute `Q = K(X_R,X_R)⁻¹` from the basis points by Cholesky, `O(R³)`. Returns
    /// `false` (and leaves `Q` as it was) if `K` is not numerically positive definite.
    pub fn rebuild(&mut self, kern: &Kernel) -> bool {
        let (r, cap) = (self.r, self.cap);
        let mut gram = vec![0.0; r * r];
        for i in 0..r {
            for j in 0..=i {
                let v = kern.eval_metric(self.point(i), self.point(j));
                gram[i * r + j] = v;
                gram[j * r + i] = v;
            }
        }
        let mut out = vec![0.0; r * r];
        let (mut l, mut x) = (vec![0.0; r * r], vec![0.0; r * r]);
        if spd_inverse(&gram, r, r, &mut out, &mut l, &mut x).is_err() {
            return false;
        }
        for i in 0..r {
            self.q[i * cap..i * cap + i + 1].copy_from_slice(&out[i * r..i * r + i + 1]);
        }
        self.counters.rebuilds += 1;
        self.baseline = f64::NAN;
        true
    }

    /// Initialise an empty leaf with its first datum (Algorithm 1, step 2); returns its
    /// assessment against the prior.
    pub fn init_with(
        &mut self,
        kern: &Kernel,
        noise_var: &[f64],
        zq: &[f64],
        y: &[f64],
        sc: &mut LearnScratch,
    ) -> Assessment {
        debug_assert_eq!(self.r, 0);
        let a = self.assess(kern, noise_var, zq, y, sc);
        self.add(zq, y, &a, sc);
        a
    }

    /// After this leaf learned a sample whose assessment gave `z2`: take it into the leaf's
    /// [`Surprise`] and, if `may_forget` and the forgetting rule says so, take one
    /// back-to-prior step ([`Sogp::forget`]), counted in `sc.forgets`.
    pub fn after_learning(
        &mut self,
        z2: f64,
        p: &crate::Params,
        may_forget: bool,
        sc: &mut LearnScratch,
    ) {
        self.surprise
            .observe(z2, p.surprise_window, p.surprise_reference);
        if !may_forget {
            return;
        }
        let lambda = match p.forgetting {
            crate::Forgetting::None => return,
            crate::Forgetting::Auto => {
                if !self.surprise.fires(p.surprise_threshold, p.surprise_window) {
                    return;
                }
                // The recent average starts over on what follows the step.
                self.surprise.since = 0;
                p.forget_step
            }
            crate::Forgetting::BackToPrior => p.forget_lambda,
        };
        self.forget(lambda);
        sc.forgets += 1;
    }

    /// Forget every basis point and counter, keeping the allocated buffers (a pooled leaf
    /// made ready for reuse).
    pub fn clear(&mut self) {
        self.r = 0;
        self.refine_col = 0;
        self.since_refine = 0;
        self.last_residual = 0.0;
        self.baseline = 0.0;
        self.baseline_generation = 0;
        self.counters = LeafCounters::default();
        self.surprise = Surprise::default();
        self.last = 0;
    }

    /// [`Sogp::clear`] for a child of `parent`'s split: it goes on judging surprise from its
    /// parent's history (its own step count starts at 0).
    pub fn restart_from(&mut self, parent: &Sogp) {
        self.clear();
        self.surprise = Surprise {
            forgets: 0,
            ..parent.surprise
        };
        self.last = parent.last;
    }

    /// Grow the buffers (keeping the points held) to a capacity of at least `n`, up to the
    /// limit; nothing happens when they are that large already. Fresh buffers come from the
    /// allocator zeroed (lazily, page by page), not filled.
    pub fn ensure_cap(&mut self, n: usize) {
        let n = n.min(self.cap_limit);
        if self.cap >= n {
            return;
        }
        let (old, r) = (self.cap, self.r);
        let regrid = |m: &[f64], blocks: usize| -> Vec<f64> {
            let mut out = vec![0.0; blocks * n * n];
            for b in 0..blocks {
                for i in 0..r {
                    let src = b * old * old + i * old;
                    let dst = b * n * n + i * n;
                    out[dst..dst + i + 1].copy_from_slice(&m[src..src + i + 1]);
                }
            }
            out
        };
        self.omega = regrid(&self.omega, self.n_omega);
        self.q = regrid(&self.q, 1);
        let grow = |v: &[f64], len: usize| -> Vec<f64> {
            let mut out = vec![0.0; len];
            out[..v.len().min(len)].copy_from_slice(&v[..v.len().min(len)]);
            out
        };
        self.z = grow(&self.z, n * self.dx);
        self.alpha = grow(&self.alpha, n * self.dy);
        self.y = grow(&self.y, n * self.dy);
        self.cap = n;
    }

    /// Copy `src`'s points `self.r..upto` with their rows of `α`, targets, `Q` and `Ω`, so
    /// that this leaf holds `src`'s leading `upto × upto` block (a copy made a few rows at a
    /// time). The capacity must already hold `upto` points ([`Sogp::ensure_cap`]).
    pub fn copy_rows_from(&mut self, src: &Sogp, upto: usize) {
        let (dx, dy, cap, sc) = (self.dx, self.dy, self.cap, src.cap);
        let upto = upto.min(src.r).min(cap);
        for i in self.r..upto {
            self.z[i * dx..(i + 1) * dx].copy_from_slice(src.point(i));
            self.alpha[i * dy..(i + 1) * dy].copy_from_slice(&src.alpha[i * dy..(i + 1) * dy]);
            self.y[i * dy..(i + 1) * dy].copy_from_slice(src.target(i));
            self.q[i * cap..i * cap + i + 1].copy_from_slice(&src.q[i * sc..i * sc + i + 1]);
            for o in 0..self.n_omega {
                let (d, s) = (o * cap * cap + i * cap, o * sc * sc + i * sc);
                self.omega[d..d + i + 1].copy_from_slice(&src.omega[s..s + i + 1]);
            }
        }
        self.r = self.r.max(upto);
    }

    /// The update of Eqs. 10, 11 with `s + β` already in the scratch: `α ← α + (s+β) q`,
    /// `Ω ← Ω + r (s+β)(s+β)ᵀ` over this leaf's points. [`Sogp::project`] applies it to its own
    /// basis; applied to a leaf holding another leaf's leading block (a split child being
    /// copied), right after that leaf projected, it is entry for entry the same arithmetic, so
    /// the partial copy stays equal to its source bit for bit.
    pub fn apply_projection(&mut self, sc: &LearnScratch) {
        let (r, dy, cap, scap) = (self.r, self.dy, self.cap, sc.cap);
        for i in 0..r {
            for j in 0..dy {
                let o = if self.n_omega == 1 { 0 } else { j };
                self.alpha[i * dy + j] += sc.s[o * scap + i] * sc.q[j];
            }
        }
        for o in 0..self.n_omega {
            let blk = &mut self.omega[o * cap * cap..(o + 1) * cap * cap];
            syr(blk, cap, r, sc.r[o], &sc.s[o * scap..o * scap + r]);
        }
    }

    /// Forget everything (as [`Sogp::clear`]) and lay the buffers out for capacity `cap`
    /// (allocation-free when they already hold that much).
    pub fn reset_with_cap(&mut self, cap: usize) {
        self.clear();
        self.cap = cap.min(self.cap_limit);
        let cap = self.cap;
        self.z.resize(cap * self.dx, 0.0);
        self.alpha.resize(cap * self.dy, 0.0);
        self.y.resize(cap * self.dy, 0.0);
        self.q.resize(cap * cap, 0.0);
        self.omega.resize(self.n_omega * cap * cap, 0.0);
    }

    /// The posterior mean at basis point `i` (Eq. 2, `μ = k_iᵀα`) into `out[..d_y]`, with
    /// `k` (`R` entries) as scratch.
    pub fn mean_at_point(&self, kern: &Kernel, i: usize, k: &mut [f64], out: &mut [f64]) {
        let dy = self.dy;
        self.kernel_vector(kern, self.point(i), k);
        out[..dy].fill(0.0);
        for (m, &km) in k[..self.r].iter().enumerate() {
            for (o, &a) in out[..dy].iter_mut().zip(&self.alpha[m * dy..(m + 1) * dy]) {
                *o += km * a;
            }
        }
    }

    /// The observed target of basis point `i`.
    #[inline]
    pub fn target(&self, i: usize) -> &[f64] {
        &self.y[i * self.dy..(i + 1) * self.dy]
    }

    /// Gradients (Eqs. 23–25 in metric coordinates): dot products of the coefficient columns `cₜ` (`d_y + n_Ω` of
    /// them) with the offset columns `g_d = (zᵢ − z)_d`, each over `R`, in `acc`.
    #[allow(clippy::too_many_arguments)]
    fn grad_general(
        &self,
        k: &[f64],
        s: &[f64],
        scap: usize,
        zq: &[f64],
        dmean: &mut [f64],
        dvar: &mut [f64],
        acc: &mut [f64],
        clamped: &[bool],
    ) {
        let (r, dy, dx) = (self.r, self.dy, self.dx);
        // ∂μⱼ/∂z_d = Σᵢ αᵢⱼ kᵢ (zᵢ − z)_d and ∂vₒ/∂z_d = 2 Σᵢ (Ωₒk)ᵢ kᵢ (zᵢ − z)_d
        // (Eqs. 23–25 in metric coordinates): dot products of the coefficient columns
        // cₜ (d_y + n_Ω of them) with the offset columns g_d = (zᵢ − z)_d, each over R.
        let no = self.n_omega;
        let t_n = dy + no;
        let (cols, gcols) = acc.split_at_mut(t_n * r);
        for i in 0..r {
            let ki = k[i];
            for j in 0..dy {
                cols[j * r + i] = self.alpha[i * dy + j] * ki;
            }
            for o in 0..no {
                cols[(dy + o) * r + i] = 2.0 * s[o * scap + i] * ki;
            }
            let zi = self.point(i);
            for d in 0..dx {
                gcols[d * r + i] = zi[d] - zq[d];
            }
        }
        for d in 0..dx {
            let g = &gcols[d * r..(d + 1) * r];
            for j in 0..dy {
                dmean[j * dx + d] = dot(&cols[j * r..(j + 1) * r], g);
            }
            for o in 0..no {
                dvar[o * dx + d] = if clamped[o] {
                    0.0
                } else {
                    dot(&cols[(dy + o) * r..(dy + o + 1) * r], g)
                };
            }
        }
    }

    /// Predict at `zq`: mean per output into `mean`, latent variance per `Ω` into `var`
    /// (clamped to `[0, s²]`; returns the number of clamps). With `grads`, also the
    /// metric-space gradients: `dmean` (`d_y × d_x`, Eq. 23) and `dvar` (`n_omega × d_x`,
    /// Eq. 24), using `acc` (`(d_y + n_omega + d_x) × R` entries) as scratch; a clamped
    /// variance has a zero gradient.
    #[allow(clippy::too_many_arguments)]
    pub fn predict(
        &self,
        kern: &Kernel,
        zq: &[f64],
        k: &mut [f64],
        s: &mut [f64],
        mean: &mut [f64],
        var: &mut [f64],
        grads: Option<(&mut [f64], &mut [f64], &mut [f64])>,
    ) -> u64 {
        let (r, dy) = (self.r, self.dy);
        let kxx = kern.signal_var();
        self.kernel_vector(kern, zq, k);
        let k = &k[..r];
        mean[..dy].fill(0.0);
        for (i, &ki) in k.iter().enumerate() {
            for (m, &a) in mean.iter_mut().zip(&self.alpha[i * dy..(i + 1) * dy]) {
                *m += ki * a;
            }
        }
        let mut clamps = 0;
        let cap = self.cap;
        let scap = s.len() / self.n_omega.max(1);
        let mut clamped = [false; crate::params::MAX_OUTPUT_DIM];
        for o in 0..self.n_omega {
            let so = &mut s[o * scap..o * scap + r];
            symv(self.omega_block(o), cap, r, k, so);
            let v = kxx + dot(k, so);
            if (0.0..=kxx).contains(&v) {
                var[o] = v;
            } else {
                var[o] = v.clamp(0.0, kxx);
                clamped[o] = true;
                clamps += 1;
            }
        }
        if let Some((dmean, dvar, acc)) = grads {
            self.grad_general(k, s, scap, zq, dmean, dvar, acc, &clamped);
        }
        clamps
    }
}

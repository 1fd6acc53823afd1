//! `lsogp-bench stream`: per-sample cost as the stream grows, and the memory budget.
//!
//! The arm stream (`--target arm`, the default) is a synthetic 7-joint arm (`chain_fk`: seven
//! revolute joints whose axes cycle z, y, x, links of 0.15 m, reach ≈ 1 m) driven along
//! control-like trajectories: the joint vector moves smoothly toward a random target that
//! changes every 200 samples, with a little exploration noise, and the output is the
//! end-effector position plus noise σ = 0.01; its held-out set is 1000 points of another
//! trajectory of the same kind. `--target inverse-dynamics` streams the spiral arm's
//! inverse dynamics (`invdyn.rs`: 21 → 7, standardised, the interleaved and the fresh held-out
//! sets). At each checkpoint T the learn latency of the 1000 samples before T is summarised,
//! then predict and jacobian are timed on the first held-out set.
//!
//! With `--max-basis-points N` (or `--budget-fraction F`: `N` = F times the unbounded model's
//! final basis points), the unbounded model runs first and then, on the same samples in the
//! same process, one budgeted model per `--reclaim` rule; the summary gives each one's
//! checkpoints, learn percentiles over the whole stream and final nMSE per held-out set, and
//! their ratios to the unbounded model's.

use anyhow::Result;
use lsogp::{Lsogp, Params, PredictionMode, Reclaim, Workspace};
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use std::time::Instant;

use lsogp_sim::output::LatencyUs;
use lsogp_sim::runner::{latency_histogram, record};

/// The stream `stream` learns.
#[derive(Debug, Clone, Copy, PartialEq, Eq, clap::ValueEnum)]
pub enum Target {
    /// The 7-joint arm's forward kinematics along control-like trajectories (7 → 3).
    Arm,
    /// The spiral arm's inverse dynamics along smooth random trajectories (21 → 7).
    InverseDynamics,
}

/// Arguments of `stream`.
#[derive(clap::Args)]
pub struct Args {
    /// Samples to stream.
    #[arg(long, default_value_t = 1_000_000)]
    samples: usize,
    /// Checkpoints (sample counts) at which latency is summarised.
    #[arg(
        long,
        value_delimiter = ',',
        default_value = "1000,10000,100000,1000000"
    )]
    checkpoints: Vec<usize>,
    /// The stream: the arm's forward kinematics or its inverse dynamics.
    #[arg(long, value_enum, default_value = "arm")]
    target: Target,
    /// Maximum basis points per local model.
    #[arg(long, default_value_t = 200)]
    r_max: usize,
    /// Prediction rule: `nearest` or `mixture:K`.
    #[arg(long, default_value = "nearest", value_parser = str::parse::<PredictionMode>)]
    predict: PredictionMode,
    /// Random seed.
    #[arg(long, default_value_t = 1)]
    seed: u64,
    /// Numerical floor on the projection residual (see `Params::min_residual`).
    #[arg(long)]
    min_residual: Option<f64>,
    /// Model topology: `tree` (the paper's Algorithm 2), `split` or `single`.
    #[arg(long, default_value = "tree", value_parser = str::parse::<lsogp::Topology>)]
    topology: lsogp::Topology,
    /// Allocate ahead the buffers of this many splits (`Lsogp::reserve_leaves`).
    #[arg(long, default_value_t = 0)]
    reserve_leaves: usize,
    /// One SOGP capped at r_max (Algorithm 1): an alias of `--topology single`.
    #[arg(long)]
    single: bool,
    /// Arm input stream: `trajectory` (control-like paths) or `uniform` (joint vectors drawn
    /// uniformly from [-π, π]⁷, every sample new: the add-and-remove path, the worst case).
    #[arg(long, default_value = "trajectory")]
    input: String,
    /// How leaves forget (`Params::forgetting`): `none`, `auto` or `back-to-prior`.
    #[arg(long, default_value = "none", value_parser = str::parse::<lsogp::Forgetting>)]
    forgetting: lsogp::Forgetting,
    /// Also run a model with this memory budget (`Params::max_basis_points`), after the
    /// unbounded one, on the same samples.
    #[arg(long, conflicts_with = "budget_fraction")]
    max_basis_points: Option<usize>,
    /// Also run a budgeted model whose budget is this share of the unbounded model's final
    /// basis points, in (0, 1].
    #[arg(long)]
    budget_fraction: Option<f64>,
    /// How the budgeted models make room (`Params::reclaim`), one model per rule.
    #[arg(long, value_delimiter = ',', default_value = "merge",
          value_parser = str::parse::<Reclaim>)]
    reclaim: Vec<Reclaim>,
}

/// End-effector position of a 7-joint chain whose joint axes cycle z, y, x (links 0.15 m).
pub fn chain_fk(q: &[f64]) -> [f64; 3] {
    let mut r = [[1.0, 0.0, 0.0], [0.0, 1.0, 0.0], [0.0, 0.0, 1.0]];
    let mut p = [0.0, 0.0, 0.1];
    for (k, &qk) in q.iter().enumerate() {
        let (s, c) = (qk + 0.3 * k as f64).sin_cos();
        let rot = match k % 3 {
            0 => [[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]],
            1 => [[c, 0.0, s], [0.0, 1.0, 0.0], [-s, 0.0, c]],
            _ => [[1.0, 0.0, 0.0], [0.0, c, -s], [0.0, s, c]],
        };
        let mut n = [[0.0; 3]; 3];
        for i in 0..3 {
            for j in 0..3 {
                n[i][j] = (0..3).map(|m| r[i][m] * rot[m][j]).sum();
            }
        }
        r = n;
        for i in 0..3 {
            p[i] += 0.15 * r[i][0];
        }
    }
    p
}

/// A control-like trajectory generator over joint space.
pub struct Trajectory {
    rng: ChaCha8Rng,
    q: [f64; 7],
    target: [f64; 7],
    t: usize,
    uniform: bool,
}

impl Trajectory {
    /// A trajectory starting at q = 0; `uniform` draws independent joint vectors instead.
    pub fn new(seed: u64, uniform: bool) -> Self {
        Self {
            rng: ChaCha8Rng::seed_from_u64(seed),
            q: [0.0; 7],
            target: [0.0; 7],
            t: 0,
            uniform,
        }
    }

    /// Next (x, y) sample.
    pub fn next_sample(&mut self) -> ([f64; 7], [f64; 3]) {
        if self.uniform {
            for v in &mut self.q {
                *v = self
                    .rng
                    .random_range(-std::f64::consts::PI..std::f64::consts::PI);
            }
        } else if self.t % 200 == 0 {
            for v in &mut self.target {
                *v = self.rng.random_range(-1.5..1.5);
            }
        }
        self.t += 1;
        for i in 0..7 {
            if self.uniform {
                break;
            }
            self.q[i] +=
                0.05 * (self.target[i] - self.q[i]) + 0.01 * self.rng.random_range(-1.0..1.0);
        }
        let mut y = chain_fk(&self.q);
        for v in &mut y {
            *v += 0.01 * self.rng.random_range(-1.0..1.0) * 3f64.sqrt();
        }
        (self.q, y)
    }
}

#[derive(serde::Serialize)]
struct Checkpoint {
    samples: usize,
    learn_us: LatencyUs,
    predict_us: LatencyUs,
    jacobian_us: LatencyUs,
    leaves: usize,
    depth: usize,
    basis_points: usize,
    heap_bytes: usize,
    bytes_per_leaf: usize,
    counters: lsogp::LeafCounters,
    q_residual: f64,
    nmse: Vec<f64>,
    budget: lsogp::Budget,
}

/// One model's run over the whole stream.
#[derive(serde::Serialize)]
struct Run {
    label: String,
    max_basis_points: usize,
    reclaim: Option<Reclaim>,
    checkpoints: Vec<Checkpoint>,
    learn_us_all: LatencyUs,
    /// Mean nMSE over the outputs, per held-out set, after the last sample.
    final_nmse: Vec<(String, f64)>,
    /// Bytes the budget bounds the model to (`Lsogp::memory_bound`).
    memory_bound: Option<usize>,
    /// Basis points held after the last sample.
    final_basis_points: usize,
}

/// The samples and held-out sets of one stream.
struct Samples {
    /// Arm trajectories are generated as they are learned; inverse dynamics in advance.
    arm: Option<(u64, bool)>,
    stored: Vec<(Vec<f64>, Vec<f64>)>,
    tests: Vec<crate::accuracy::TestSet>,
    dims: (usize, usize),
}

impl Samples {
    fn new(a: &Args) -> Result<Self> {
        match a.target {
            Target::Arm => {
                let uniform = match a.input.as_str() {
                    "trajectory" => false,
                    "uniform" => true,
                    s => anyhow::bail!("--input: expected `trajectory` or `uniform`, got {s:?}"),
                };
                let mut held = Trajectory::new(a.seed ^ 0x5eed, uniform);
                let held_out: Vec<([f64; 7], [f64; 3])> =
                    (0..1000).map(|_| held.next_sample()).collect();
                let xs = held_out.iter().map(|s| s.0.to_vec()).collect();
                let ys = held_out.iter().map(|s| chain_fk(&s.0).to_vec()).collect();
                Ok(Self {
                    arm: Some((a.seed, uniform)),
                    stored: Vec::new(),
                    tests: vec![("arm held-out".into(), xs, ys)],
                    dims: (7, 3),
                })
            }
            Target::InverseDynamics => {
                let s = crate::invdyn::stream(a.seed, a.samples, 1000);
                Ok(Self {
                    arm: None,
                    stored: s.train,
                    tests: s.tests,
                    dims: (21, 7),
                })
            }
        }
    }

    /// Feed every sample to `f` in order.
    fn each(&self, n: usize, mut f: impl FnMut(usize, &[f64], &[f64]) -> Result<()>) -> Result<()> {
        match self.arm {
            Some((seed, uniform)) => {
                let mut traj = Trajectory::new(seed, uniform);
                for t in 1..=n {
                    let (x, y) = traj.next_sample();
                    f(t, &x, &y)?;
                }
            }
            None => {
                for (t, (x, y)) in self.stored.iter().take(n).enumerate() {
                    f(t + 1, x, y)?;
                }
            }
        }
        Ok(())
    }
}

/// The model's predictions at every point of `xs`.
fn predictions(m: &Lsogp, xs: &[Vec<f64>]) -> Result<Vec<Vec<f64>>> {
    let (dy, mut ws) = (m.output_dim(), Workspace::new(m));
    let (mut mean, mut var) = (vec![0.0; dy], vec![0.0; dy]);
    xs.iter()
        .map(|x| {
            m.predict(x, &mut ws, &mut mean, &mut var)?;
            Ok(mean.clone())
        })
        .collect()
}

/// The checkpoint at sample `t`: latency of the window, predict and jacobian timed over the
/// first held-out set, the model's figures.
fn checkpoint(
    m: &Lsogp,
    t: usize,
    window: &hdrhistogram::Histogram<u64>,
    s: &Samples,
) -> Result<Checkpoint> {
    let (dx, dy) = s.dims;
    let (_, xs, ys) = &s.tests[0];
    let mut ws = Workspace::new(m);
    let (mut mean, mut var) = (vec![0.0; dy], vec![0.0; dy]);
    let (mut jac, mut vg) = (vec![0.0; dx * dy], vec![0.0; dx * dy]);
    let (mut hp, mut hj) = (latency_histogram(), latency_histogram());
    let mut preds = Vec::with_capacity(xs.len());
    for q in xs {
        let t1 = Instant::now();
        m.predict(q, &mut ws, &mut mean, &mut var)?;
        record(&mut hp, t1.elapsed());
        preds.push(mean.clone());
        let t2 = Instant::now();
        m.jacobian(q, &mut ws, &mut mean, &mut var, &mut jac, &mut vg)?;
        record(&mut hj, t2.elapsed());
    }
    let st = m.stats();
    Ok(Checkpoint {
        samples: t,
        learn_us: LatencyUs::of(window),
        predict_us: LatencyUs::of(&hp),
        jacobian_us: LatencyUs::of(&hj),
        leaves: st.leaves,
        depth: st.depth,
        basis_points: st.basis_points,
        heap_bytes: st.heap_bytes,
        bytes_per_leaf: st.heap_bytes / st.leaves.max(1),
        counters: st.leaf_counters,
        q_residual: st.q_residual,
        nmse: crate::data::nmse(&preds, ys),
        budget: st.budget,
    })
}

/// Learn the whole stream into a model with `params`, the checkpoints on the way.
fn run_model(a: &Args, label: &str, params: Params, s: &Samples) -> Result<Run> {
    let reclaim = (params.max_basis_points > 0).then_some(params.reclaim);
    let max_basis_points = params.max_basis_points;
    let mut m = Lsogp::new(params.check()?);
    m.reserve_leaves(a.reserve_leaves);
    let mut window = latency_histogram();
    let mut every = latency_histogram();
    let mut checkpoints = a.checkpoints.clone();
    checkpoints.sort_unstable();
    let mut out = Vec::new();
    eprintln!("{label}:");
    eprintln!(
        "{:>9} {:>9} {:>9} {:>9} {:>9} {:>9} {:>7} {:>5} {:>8} {:>10}",
        "samples",
        "learn p50",
        "learn p99",
        "learn max",
        "pred p99",
        "jac p99",
        "leaves",
        "depth",
        "points",
        "MiB"
    );
    s.each(a.samples, |t, x, y| {
        let t0 = Instant::now();
        m.learn(x, y)?;
        let d = t0.elapsed();
        record(&mut every, d);
        if checkpoints.iter().any(|&c| t + 1000 > c && t <= c) {
            record(&mut window, d);
        }
        if checkpoints.contains(&t) {
            let c = checkpoint(&m, t, &window, s)?;
            eprintln!(
                "{:>9} {:>9.1} {:>9.1} {:>9.1} {:>9.1} {:>9.1} {:>7} {:>5} {:>8} {:>10.1}",
                t,
                c.learn_us.p50,
                c.learn_us.p99,
                c.learn_us.max,
                c.predict_us.p99,
                c.jacobian_us.p99,
                c.leaves,
                c.depth,
                c.basis_points,
                c.heap_bytes as f64 / (1024.0 * 1024.0)
            );
            out.push(c);
            window.reset();
        }
        Ok(())
    })?;
    let all = LatencyUs::of(&every);
    eprintln!(
        "every learn call ({} samples): p50 {:.1} p99 {:.1} p99.9 {:.1} max {:.1} µs",
        a.samples, all.p50, all.p99, all.p999, all.max
    );
    let final_nmse = s
        .tests
        .iter()
        .map(|(name, xs, ys)| {
            let p = predictions(&m, xs)?;
            Ok((name.clone(), crate::accuracy::mean_nmse(&p, ys)))
        })
        .collect::<Result<Vec<_>>>()?;
    eprintln!("final nMSE: {final_nmse:?}");
    Ok(Run {
        label: label.into(),
        max_basis_points,
        reclaim,
        checkpoints: out,
        learn_us_all: all,
        final_nmse,
        memory_bound: m.memory_bound(),
        final_basis_points: m.points_held(),
    })
}

/// The learner's parameters for the stream (`--target`'s kernel, noise and floor).
fn base_params(a: &Args) -> Params {
    let (dx, dy) = match a.target {
        Target::Arm => (7, 3),
        Target::InverseDynamics => (21, 7),
    };
    let base = match a.target {
        Target::Arm => Params::arm(),
        Target::InverseDynamics => Params {
            noise_std: vec![crate::invdyn::NOISE_REL],
            precision: lsogp::Precision::Isotropic(
                1.0 / (crate::invdyn::LENGTHSCALE * crate::invdyn::LENGTHSCALE),
            ),
            ..Params::new(dx, dy)
        },
    };
    Params {
        r_max: a.r_max,
        max_children: a.r_max,
        prediction: a.predict,
        min_residual: a.min_residual.unwrap_or(base.min_residual),
        topology: if a.single {
            lsogp::Topology::Single
        } else {
            a.topology
        },
        forgetting: a.forgetting,
        ..base
    }
}

/// Run `stream`.
pub fn run(a: Args) -> Result<()> {
    if let Some(f) = a.budget_fraction {
        anyhow::ensure!(
            f > 0.0 && f <= 1.0,
            "--budget-fraction must be in (0, 1], got {f}"
        );
    }
    let samples = Samples::new(&a)?;
    let base = base_params(&a);
    let mut runs = vec![run_model(&a, "unbounded", base.clone(), &samples)?];
    let unbounded_points = runs[0].final_basis_points;
    let budget = match (a.max_basis_points, a.budget_fraction) {
        (Some(n), _) => Some(n),
        (None, Some(f)) => Some(((unbounded_points as f64 * f) as usize).max(a.r_max)),
        (None, None) => None,
    };
    if let Some(n) = budget {
        for &reclaim in &a.reclaim {
            let p = Params {
                max_basis_points: n,
                reclaim,
                ..base.clone()
            };
            runs.push(run_model(
                &a,
                &format!("budget {n}, {reclaim}"),
                p,
                &samples,
            )?);
        }
    }
    // Ratios of every budgeted run to the unbounded one: learn p99 and final nMSE per set.
    let ratios: Vec<serde_json::Value> = runs[1..]
        .iter()
        .map(|r| {
            let nmse: Vec<f64> = r
                .final_nmse
                .iter()
                .zip(&runs[0].final_nmse)
                .map(|(b, u)| b.1 / u.1)
                .collect();
            serde_json::json!({
                "label": r.label,
                "learn_p99": r.learn_us_all.p99 / runs[0].learn_us_all.p99,
                "learn_p50": r.learn_us_all.p50 / runs[0].learn_us_all.p50,
                "nmse": nmse,
            })
        })
        .collect();
    for r in &ratios {
        eprintln!("against the unbounded model: {r}");
    }
    let first = runs.first().map(|r| (&r.checkpoints, r.learn_us_all));
    println!(
        "{}",
        serde_json::to_string(&serde_json::json!({
            "target": format!("{:?}", a.target),
            "seed": a.seed,
            "checkpoints": first.map(|f| f.0),
            "learn_us_all": first.map(|f| f.1),
            "runs": runs,
            "ratios": ratios,
        }))?
    );
    Ok(())
}

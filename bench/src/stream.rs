//! `lsogp-bench stream`: per-sample cost as the stream grows.
//!
//! The stream is a synthetic 7-joint arm (`chain_fk`: seven revolute joints whose axes cycle
//! z, y, x, links of 0.15 m, reach ≈ 1 m) driven along control-like trajectories: the joint
//! vector moves smoothly toward a random target that changes every 200 samples, with a little
//! exploration noise, and the output is the end-effector position plus noise σ = 0.01. At each
//! checkpoint T the learn latency of the 1000 samples before T is summarised, then predict and
//! jacobian are timed on 1000 held-out points of the same trajectory distribution.

use anyhow::Result;
use lsogp::{Lsogp, Params, PredictionMode, Workspace};
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use std::time::Instant;

use lsogp_sim::output::LatencyUs;
use lsogp_sim::runner::{latency_histogram, record};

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
    /// Input stream: `trajectory` (control-like paths) or `uniform` (joint vectors drawn
    /// uniformly from [-π, π]⁷, every sample new: the add-and-remove path, the worst case).
    #[arg(long, default_value = "trajectory")]
    input: String,
    /// How leaves forget (`Params::forgetting`): `none`, `auto` or `back-to-prior`.
    #[arg(long, default_value = "none", value_parser = str::parse::<lsogp::Forgetting>)]
    forgetting: lsogp::Forgetting,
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
}

/// Run `stream`.
pub fn run(a: Args) -> Result<()> {
    let mode = a.predict;
    let params = Params {
        r_max: a.r_max,
        max_children: a.r_max,
        prediction: mode,
        min_residual: a.min_residual.unwrap_or(Params::arm().min_residual),
        topology: if a.single {
            lsogp::Topology::Single
        } else {
            a.topology
        },
        forgetting: a.forgetting,
        ..Params::arm()
    }
    .check()?;
    let mut m = Lsogp::new(params);
    m.reserve_leaves(a.reserve_leaves);
    let mut ws = Workspace::new(&m);
    let uniform = match a.input.as_str() {
        "trajectory" => false,
        "uniform" => true,
        s => anyhow::bail!("--input: expected `trajectory` or `uniform`, got {s:?}"),
    };
    let mut traj = Trajectory::new(a.seed, uniform);
    let mut held = Trajectory::new(a.seed ^ 0x5eed, uniform);
    let held_out: Vec<([f64; 7], [f64; 3])> = (0..1000).map(|_| held.next_sample()).collect();
    let queries: Vec<[f64; 7]> = held_out.iter().map(|s| s.0).collect();
    let truth: Vec<Vec<f64>> = held_out.iter().map(|s| chain_fk(&s.0).to_vec()).collect();
    let mut window = latency_histogram();
    let mut every = latency_histogram();
    let mut out = Vec::new();
    let (mut mean, mut var, mut jac, mut vg) = ([0.0; 3], [0.0; 3], [0.0; 21], [0.0; 21]);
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
    let mut checkpoints = a.checkpoints.clone();
    checkpoints.sort_unstable();
    for t in 1..=a.samples {
        let (x, y) = traj.next_sample();
        let t0 = Instant::now();
        m.learn(&x, &y)?;
        let d = t0.elapsed();
        record(&mut every, d);
        if checkpoints.iter().any(|&c| t + 1000 > c && t <= c) {
            record(&mut window, d);
        }
        if checkpoints.contains(&t) {
            let (mut hp, mut hj) = (latency_histogram(), latency_histogram());
            let mut preds = Vec::with_capacity(queries.len());
            for q in &queries {
                let t1 = Instant::now();
                m.predict(q, &mut ws, &mut mean, &mut var)?;
                record(&mut hp, t1.elapsed());
                preds.push(mean.to_vec());
                let t2 = Instant::now();
                m.jacobian(q, &mut ws, &mut mean, &mut var, &mut jac, &mut vg)?;
                record(&mut hj, t2.elapsed());
            }
            let st = m.stats();
            let c = Checkpoint {
                samples: t,
                learn_us: LatencyUs::of(&window),
                predict_us: LatencyUs::of(&hp),
                jacobian_us: LatencyUs::of(&hj),
                leaves: st.leaves,
                depth: st.depth,
                basis_points: st.basis_points,
                heap_bytes: st.heap_bytes,
                bytes_per_leaf: st.heap_bytes / st.leaves.max(1),
                counters: st.leaf_counters,
                q_residual: st.q_residual,
                nmse: crate::data::nmse(&preds, &truth),
            };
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
    }
    let all = LatencyUs::of(&every);
    eprintln!(
        "every learn call ({} samples): p50 {:.1} p99 {:.1} p99.9 {:.1} max {:.1} µs",
        a.samples, all.p50, all.p99, all.p999, all.max
    );
    println!(
        "{}",
        serde_json::to_string(&serde_json::json!({ "checkpoints": out, "learn_us_all": all }))?
    );
    Ok(())
}

//! `lsogp-bench replay`: learn a logged training set one sample at a time, predict a test set.

use anyhow::{bail, Context, Result};
use lsogp::{Lsogp, Params, Precision, PredictionMode, Topology, Workspace};
use std::path::PathBuf;
use std::time::Instant;

use crate::data::nmse;
use crate::exact::ExactGp;
use lsogp_service::dataset;
use lsogp_sim::output::LatencyUs;
use lsogp_sim::runner::{latency_histogram, record};

/// Arguments of `replay`.
#[derive(clap::Args)]
pub struct Args {
    /// Training CSV: header `x0,…,x{d-1},y0,…,y{m-1}`, one sample per row, learned in order.
    #[arg(long)]
    train: PathBuf,
    /// Test CSV in the same format; every row is predicted after training.
    #[arg(long)]
    test: PathBuf,
    /// Output CSV: header `mean0,…,var0,…` (latent variance, without noise), one row per test row.
    #[arg(long)]
    out: PathBuf,
    /// Kernel precision P: one value (isotropic) or one per input dimension (diagonal).
    #[arg(long, value_delimiter = ',', default_value = "1")]
    precision: Vec<f64>,
    /// Kernel signal variance s².
    #[arg(long, default_value_t = 1.0)]
    signal_var: f64,
    /// Noise standard deviation σ_ε: one value, or one per output.
    #[arg(long, value_delimiter = ',', default_value = "0.01")]
    noise: Vec<f64>,
    /// Significance threshold ν (Eq. 12).
    #[arg(long, default_value_t = 0.01)]
    nu: f64,
    /// Maximum basis points per local model.
    #[arg(long, default_value_t = 200)]
    r_max: usize,
    /// Maximum children per tree node (default: r_max).
    #[arg(long)]
    max_children: Option<usize>,
    /// Prune only while a local model holds more than this many points.
    #[arg(long, default_value_t = 100)]
    prune_after: usize,
    /// Prediction rule: `nearest`, `blend` (split topology) or `mixture:K`.
    #[arg(long, default_value = "nearest", value_parser = str::parse::<PredictionMode>)]
    predict: PredictionMode,
    /// Model topology: `tree` (the paper's Algorithm 2), `split` or `single`.
    #[arg(long, default_value = "tree", value_parser = str::parse::<Topology>)]
    topology: Topology,
    /// One SOGP capped at r_max (Algorithm 1), no tree: an alias of `--topology single`.
    #[arg(long, conflicts_with = "exact")]
    single: bool,
    /// The exact batch GP (Cholesky on all training data) with the same hyperparameters.
    #[arg(long)]
    exact: bool,
}

#[derive(serde::Serialize)]
struct Summary {
    learner: &'static str,
    train: usize,
    test: usize,
    leaves: usize,
    basis_points: usize,
    depth: usize,
    nmse: Vec<f64>,
    update_us: LatencyUs,
    predict_us: LatencyUs,
    heap_bytes: usize,
}

/// Run `replay`.
pub fn run(a: Args) -> Result<()> {
    let train = dataset::read(&a.train)?;
    let test = dataset::read(&a.test)?;
    if (train.dx, train.dy) != (test.dx, test.dy) {
        bail!(
            "{} has {} inputs and {} outputs but {} has {} and {}",
            a.train.display(),
            train.dx,
            train.dy,
            a.test.display(),
            test.dx,
            test.dy
        );
    }
    let precision = match a.precision.as_slice() {
        [p] => Precision::Isotropic(*p),
        ps => Precision::Diagonal(ps.to_vec()),
    };
    let params = Params {
        precision,
        signal_var: a.signal_var,
        noise_std: a.noise.clone(),
        nu: a.nu,
        r_max: a.r_max,
        max_children: a.max_children.unwrap_or(a.r_max),
        prune_after: a.prune_after,
        prediction: a.predict,
        topology: if a.single {
            Topology::Single
        } else {
            a.topology
        },
        ..Params::new(train.dx, train.dy)
    }
    .check()
    .context("invalid learner parameters")?;
    let (dy, n_test) = (train.dy, test.x.len());
    let mut upd = latency_histogram();
    let mut pre = latency_histogram();
    let mut means = vec![vec![0.0; dy]; n_test];
    let mut vars = vec![vec![0.0; dy]; n_test];
    let summary = if a.exact {
        let noise_var: Vec<f64> = (0..dy).filter_map(|j| params.noise_var(j)).collect();
        let t0 = Instant::now();
        let gp = ExactGp::fit(params.kernel().clone(), &train.x, &train.y, &noise_var)?;
        // The exact GP has no per-sample update: its cost for a new sample is a refit.
        record(&mut upd, t0.elapsed());
        for (i, x) in test.x.iter().enumerate() {
            let t = Instant::now();
            gp.predict(x, &mut means[i], &mut vars[i]);
            record(&mut pre, t.elapsed());
        }
        Summary {
            learner: "exact",
            train: train.x.len(),
            test: n_test,
            leaves: 1,
            basis_points: train.x.len(),
            depth: 0,
            nmse: nmse(&means, &test.y),
            update_us: LatencyUs::of(&upd),
            predict_us: LatencyUs::of(&pre),
            heap_bytes: 8 * train.x.len() * train.x.len(),
        }
    } else {
        let mut m = Lsogp::new(params);
        for (i, (x, y)) in train.x.iter().zip(&train.y).enumerate() {
            let t = Instant::now();
            m.learn(x, y)
                .with_context(|| format!("{}:{}: sample refused", a.train.display(), i + 2))?;
            record(&mut upd, t.elapsed());
        }
        let mut ws = Workspace::new(&m);
        for (i, x) in test.x.iter().enumerate() {
            let t = Instant::now();
            m.predict(x, &mut ws, &mut means[i], &mut vars[i])?;
            record(&mut pre, t.elapsed());
        }
        let st = m.stats();
        Summary {
            learner: if a.single { "sogp" } else { "lsogp" },
            train: train.x.len(),
            test: n_test,
            leaves: st.leaves,
            basis_points: st.basis_points,
            depth: st.depth,
            nmse: nmse(&means, &test.y),
            update_us: LatencyUs::of(&upd),
            predict_us: LatencyUs::of(&pre),
            heap_bytes: st.heap_bytes,
        }
    };
    let mut w = csv::Writer::from_path(&a.out)
        .with_context(|| format!("cannot create {}", a.out.display()))?;
    let header = (0..dy)
        .map(|j| format!("mean{j}"))
        .chain((0..dy).map(|j| format!("var{j}")));
    w.write_record(header)?;
    for (mu, v) in means.iter().zip(&vars) {
        w.write_record(mu.iter().chain(v).map(|x| format!("{x:e}")))?;
    }
    w.flush()?;
    println!("{}", serde_json::to_string(&summary)?);
    Ok(())
}

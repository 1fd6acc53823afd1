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
    /// The learner's parameters from a TOML file (as `lsogp-service --config` reads, and
    /// `lsogp-bench fit` writes); the flags below, where given, override it. Without it the
    /// flags' defaults apply.
    #[arg(long)]
    config: Option<PathBuf>,
    /// Kernel precision P: one value (isotropic) or one per input dimension (diagonal)
    /// [default: 1].
    #[arg(long, value_delimiter = ',')]
    precision: Option<Vec<f64>>,
    /// Kernel signal variance s² [default: 1].
    #[arg(long)]
    signal_var: Option<f64>,
    /// Noise standard deviation σ_ε: one value, or one per output [default: 0.01].
    #[arg(long, value_delimiter = ',')]
    noise: Option<Vec<f64>>,
    /// Significance threshold ν (Eq. 12) [default: 0.01].
    #[arg(long)]
    nu: Option<f64>,
    /// Maximum basis points per local model [default: 200].
    #[arg(long)]
    r_max: Option<usize>,
    /// Maximum children per tree node (default: r_max).
    #[arg(long)]
    max_children: Option<usize>,
    /// Prune only while a local model holds more than this many points [default: 100].
    #[arg(long)]
    prune_after: Option<usize>,
    /// Prediction rule: `nearest`, `blend` (split topology) or `mixture:K` [default:
    /// nearest].
    #[arg(long, value_parser = str::parse::<PredictionMode>)]
    predict: Option<PredictionMode>,
    /// Memory budget of the model in basis points (0: unbounded) [default: unbounded]. Needs
    /// `--topology split` or `single`.
    #[arg(long, value_name = "N")]
    max_basis_points: Option<usize>,
    /// Model topology: `tree` (the paper's Algorithm 2), `split` or `single` [default: tree].
    #[arg(long, value_parser = str::parse::<Topology>)]
    topology: Option<Topology>,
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

/// The learner's parameters: the `--config` file's (dimensions checked against the data) or
/// the flags' defaults, then every flag given.
fn params_of(a: &Args, dx: usize, dy: usize) -> Result<Params> {
    let mut p = match &a.config {
        Some(path) => {
            let text = std::fs::read_to_string(path)
                .with_context(|| format!("cannot read {}", path.display()))?;
            lsogp::config::params_from_toml(&text, &[], Some((dx, dy)))
                .with_context(|| format!("{}: not a valid learner configuration", path.display()))?
                .params
        }
        None => Params {
            precision: Precision::Isotropic(1.0),
            signal_var: 1.0,
            noise_std: vec![0.01],
            nu: 0.01,
            r_max: 200,
            max_children: 200,
            prune_after: 100,
            prediction: PredictionMode::Nearest,
            topology: Topology::Tree,
            ..Params::new(dx, dy)
        },
    };
    if let Some(v) = &a.precision {
        p.precision = match v.as_slice() {
            [x] => Precision::Isotropic(*x),
            xs => Precision::Diagonal(xs.to_vec()),
        };
    }
    if let Some(v) = a.signal_var {
        p.signal_var = v;
    }
    if let Some(v) = &a.noise {
        p.noise_std = v.clone();
    }
    if let Some(v) = a.nu {
        p.nu = v;
    }
    if let Some(v) = a.max_basis_points {
        p.max_basis_points = v;
    }
    if let Some(v) = a.r_max {
        p.r_max = v;
        if a.max_children.is_none() {
            p.max_children = v;
        }
    }
    if let Some(v) = a.max_children {
        p.max_children = v;
    }
    if let Some(v) = a.prune_after {
        p.prune_after = v;
    }
    if let Some(v) = a.predict {
        p.prediction = v;
    }
    if let Some(v) = a.topology {
        p.topology = v;
    }
    if a.single {
        p.topology = Topology::Single;
    }
    Ok(p)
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
    let params = params_of(&a, train.dx, train.dy)?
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

//! `lsogp-bench fit`: fit the kernel's precision, signal variance and noise to a samples CSV
//! by maximum marginal likelihood (`lsogp::fit`) and write a complete parameter TOML that
//! `lsogp-service --config` reads. Nothing is written when the data or the fit fails.

use std::path::PathBuf;

use anyhow::{Context, Result};
use lsogp::fit::{fit, FitSettings, Subset};
use lsogp::Params;
use lsogp_service::dataset;

/// `lsogp-bench fit`.
#[derive(clap::Args)]
pub struct Args {
    /// Samples CSV: header `x0,…,x{d-1},y0,…,y{m-1}`, one sample per row.
    #[arg(long)]
    data: PathBuf,
    /// Largest subset the likelihood is computed on (O(n³) per evaluation).
    #[arg(long, default_value_t = 1000)]
    max_points: usize,
    /// One precision per input (the default).
    #[arg(long, conflicts_with = "isotropic")]
    ard: bool,
    /// One precision for all inputs.
    #[arg(long)]
    isotropic: bool,
    /// One noise level for all outputs (default: one per output).
    #[arg(long)]
    shared_noise: bool,
    /// How the subset is chosen: `random` or `farthest`.
    #[arg(long, default_value = "random")]
    subset: String,
    /// Starts of the search.
    #[arg(long, default_value_t = 3)]
    restarts: usize,
    /// L-BFGS iterations per start.
    #[arg(long, default_value_t = 100)]
    max_iters: u64,
    /// The starts run on this many samples of the subset; the best is refined on all of it.
    #[arg(long, default_value_t = FitSettings::default().coarse_points)]
    coarse_points: usize,
    /// Lower bound of each fitted noise level, as a share of its outputs' standard deviation.
    #[arg(long, default_value_t = FitSettings::default().noise_floor)]
    noise_floor: f64,
    /// Threads the fit's noise groups are computed on (default: every core).
    #[arg(long)]
    threads: Option<usize>,
    /// Seed of the subset and the starts.
    #[arg(long, default_value_t = 1)]
    seed: u64,
    /// The other parameters (r_max, topology, …) from this TOML instead of the defaults.
    #[arg(long)]
    base: Option<PathBuf>,
    /// Where the complete parameter TOML goes.
    #[arg(long)]
    out: PathBuf,
}

/// Run `fit`.
pub fn run(a: Args) -> Result<()> {
    let data = dataset::read(&a.data)?;
    let base = match &a.base {
        Some(p) => {
            let text = std::fs::read_to_string(p)
                .with_context(|| format!("cannot read {}", p.display()))?;
            lsogp::config::params_from_toml(&text, &[], Some((data.dx, data.dy)))
                .with_context(|| format!("{}: not a valid learner configuration", p.display()))?
                .params
        }
        None => Params::new(data.dx, data.dy),
    };
    let subset = match a.subset.as_str() {
        "random" => Subset::Random { seed: a.seed },
        "farthest" => Subset::Farthest,
        s => anyhow::bail!("--subset: expected `random` or `farthest`, got {s:?}"),
    };
    let settings = FitSettings {
        max_points: a.max_points,
        subset,
        ard: !a.isotropic,
        noise_per_output: !a.shared_noise,
        restarts: a.restarts,
        max_iters: a.max_iters,
        seed: a.seed,
        coarse_points: a.coarse_points,
        noise_floor: a.noise_floor,
        threads: a.threads.unwrap_or_else(crate::cores),
    };
    let f = fit(&base, &data.x, &data.y, &settings).context("fitting the hyperparameters")?;
    let seconds = f.elapsed.as_secs_f64();
    f.params.check().context("the fitted parameters")?;
    let text = toml::to_string(&f.params).context("writing the parameters as TOML")?;
    std::fs::write(&a.out, text).with_context(|| format!("cannot write {}", a.out.display()))?;
    let length_scales = f.params.precision.length_scales();
    println!(
        "{}",
        serde_json::json!({
            "points": f.points, "log_likelihood": f.log_likelihood,
            "iterations": f.iterations, "evaluations": f.evaluations, "seconds": seconds,
            "refine_iterations": f.refine_iterations, "refine_evaluations": f.refine_evaluations,
            "length_scales": length_scales, "signal_var": f.params.signal_var,
            "noise_std": f.params.noise_std, "out": a.out,
        })
    );
    Ok(())
}

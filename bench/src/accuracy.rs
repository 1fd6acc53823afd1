//! `lsogp-bench accuracy`: the accuracy price of bounded cost. On the same streams, the nMSE
//! of the paper's tree (nearest and mixture prediction), of the split tree (blend, nearest and
//! mixture) and of one SOGP for each `r_max`, over the exact GP's nMSE on the same samples with
//! the same hyperparameters, with update and predict times, leaves and memory beside it.

use std::path::PathBuf;
use std::time::Instant;

use anyhow::{Context, Result};
use lsogp::{ChildInit, Lsogp, Params, PredictionMode, SplitDirection, Topology, Workspace};

use crate::data::{Inputs, Source, Target, NOISE_STD};
use crate::exact::ExactGp;
use lsogp_sim::output::write_json;
use lsogp_sim::runner::{latency_histogram, record};

/// Arguments of `accuracy`.
#[derive(clap::Args, Clone, Debug)]
pub struct Args {
    /// Samples per stream (the exact GP is fitted on all of them).
    #[arg(long, default_value_t = 10_000)]
    pub samples: usize,
    /// `r_max` values of the bounded learners.
    #[arg(long, value_delimiter = ',', default_value = "100,200,400,800")]
    pub r_max: Vec<usize>,
    /// Input streams of the `arm` and `smooth` targets.
    #[arg(long, value_delimiter = ',', default_value = "exploration,trajectory")]
    pub inputs: Vec<Inputs>,
    /// Functions learned: `arm` and `smooth` (7 → 3, along each of `--inputs`) and
    /// `inverse-dynamics` (21 → 7, smooth trajectories, tested interleaved and on a fresh
    /// trajectory).
    #[arg(long, value_enum, value_delimiter = ',', default_value = "arm")]
    pub target: Vec<AccuracyTarget>,
    /// Topologies to run: `tree` (the paper's Algorithm 2), `split`, `single` (one SOGP).
    #[arg(long, value_delimiter = ',', default_value = "tree,split,single",
          value_parser = str::parse::<Topology>)]
    pub topology: Vec<Topology>,
    /// Experts of the mixture prediction.
    #[arg(long, default_value_t = 4)]
    pub mixture_k: usize,
    /// Split topology: cut direction.
    #[arg(long, value_enum, default_value = "widest")]
    pub split_direction: DirectionArg,
    /// Split topology: what the children start from.
    #[arg(long, value_enum, default_value = "project")]
    pub child_init: InitArg,
    /// Split topology: share of a splitting leaf's points in the overlap.
    #[arg(long, default_value_t = 0.2)]
    pub overlap: f64,
    /// Split topology: O(R²) operations per learn call, the learner's included.
    #[arg(long, default_value_t = 3)]
    pub split_budget: usize,
    /// The learners' numerical floor on the projection residual (`Params::min_residual`;
    /// default: the stream's, else the library's).
    #[arg(long)]
    pub min_residual: Option<f64>,
    /// The learners' significance threshold `ν` (`Params::nu`; default: the library's).
    #[arg(long)]
    pub nu: Option<f64>,
    /// Pruning runs only above this many points (`Params::prune_after`; default: the
    /// library's).
    #[arg(long)]
    pub prune_after: Option<usize>,
    /// Memory budget of the split and single learners in basis points (0 or absent:
    /// unbounded; the paper's tree takes none). Must hold one full leaf (`r_max`).
    #[arg(long, value_name = "N")]
    pub max_basis_points: Option<usize>,
    /// Held-out points.
    #[arg(long, default_value_t = 1000)]
    pub test_points: usize,
    /// Also fit the kernel and noise (`lsogp::fit`: ARD, one noise per output, default
    /// settings) on this many of each stream's training samples, drawn at random, and run the
    /// exact GP and every learner with the fitted parameters beside the preset ones.
    #[arg(long)]
    pub fit_points: Option<usize>,
    /// With `--fit-points`: threads of the fit (default: every core).
    #[arg(long)]
    pub fit_threads: Option<usize>,
    /// With `--fit-points`: only fit (fit.json), no learners and no exact GP.
    #[arg(long, requires = "fit_points")]
    pub fit_only: bool,
    /// With `--fit-points`: how the fit's subset is chosen, `random` or `farthest`.
    #[arg(long, default_value = "random")]
    pub fit_subset: String,
    /// Seed.
    #[arg(long, default_value_t = 1)]
    pub seed: u64,
    /// Output folder (accuracy.md, accuracy.json, and with `--fit-points` fit.json).
    #[arg(long, default_value = "bench/results/accuracy")]
    pub out: PathBuf,
}

/// What `accuracy` learns.
#[derive(Debug, Clone, Copy, PartialEq, Eq, clap::ValueEnum, serde::Serialize)]
pub enum AccuracyTarget {
    /// The spiral arm's end-effector position.
    Arm,
    /// The smooth synthetic function of `data.rs`.
    Smooth,
    /// The spiral arm's inverse dynamics (`invdyn.rs`).
    InverseDynamics,
}

/// [`SplitDirection`] on the command line.
#[derive(Debug, Clone, Copy, PartialEq, Eq, clap::ValueEnum, serde::Serialize)]
pub enum DirectionArg {
    /// The widest metric coordinate.
    Widest,
    /// The principal axis.
    Principal,
}

/// [`ChildInit`] on the command line.
#[derive(Debug, Clone, Copy, PartialEq, Eq, clap::ValueEnum, serde::Serialize)]
pub enum InitArg {
    /// The parent's posterior projected onto the child's basis.
    Project,
    /// The exact GP on the child's points, from stored targets.
    Rebuild,
}

impl Args {
    /// The split knobs as learner parameters.
    pub fn apply_split(&self, p: Params) -> Params {
        Params {
            split_direction: match self.split_direction {
                DirectionArg::Widest => SplitDirection::Widest,
                DirectionArg::Principal => SplitDirection::Principal,
            },
            child_init: match self.child_init {
                InitArg::Project => ChildInit::Project,
                InitArg::Rebuild => ChildInit::Rebuild,
            },
            overlap: self.overlap,
            split_budget: self.split_budget,
            ..p
        }
    }
}

/// One line of the table.
#[derive(Debug, Clone, serde::Serialize)]
pub struct Row {
    /// Stream and test set.
    pub stream: String,
    /// `preset` (the stream's kernel and noise) or `fitted` (`--fit-points`).
    pub params: String,
    /// Learner.
    pub learner: String,
    /// Its `r_max` (none for the exact GP).
    pub r_max: Option<usize>,
    /// nMSE on the held-out set (mean over outputs).
    pub nmse: f64,
    /// nMSE over the exact GP's.
    pub ratio_to_exact: f64,
    /// Update time, median, µs (the exact GP: one fit on all samples).
    pub update_p50_us: f64,
    /// Update time, 99th percentile, µs.
    pub update_p99_us: f64,
    /// Slowest update, µs.
    pub update_max_us: f64,
    /// Predict time, median, µs.
    pub predict_p50_us: f64,
    /// Predict time, 99th percentile, µs.
    pub predict_p99_us: f64,
    /// Local models.
    pub leaves: usize,
    /// Heap bytes of the model.
    pub heap_bytes: usize,
}

/// Test set: its name, inputs and noise-free outputs.
pub type TestSet = (String, Vec<Vec<f64>>, Vec<Vec<f64>>);

/// Samples and held-out sets of one stream, any dimensions.
pub struct Stream {
    /// Training inputs and noisy outputs, in stream order.
    pub train: Vec<(Vec<f64>, Vec<f64>)>,
    /// Held-out sets, each scored on its own.
    pub tests: Vec<TestSet>,
    /// Observation noise of the training outputs (the learners' and the exact GP's `σ_ε`).
    pub noise_std: f64,
    /// Isotropic kernel precision of the learners and the exact GP (`None`: `P = I`).
    pub precision: Option<f64>,
    /// The learners' `min_residual` (`None`: the default).
    pub min_residual: Option<f64>,
}

impl Stream {
    /// The arm or smooth stream of `data.rs`.
    pub fn forward(target: Target, inputs: Inputs, seed: u64, n: usize, test: usize) -> Self {
        let mut src = Source::new(target, inputs, seed);
        let train = (0..n)
            .map(|_| {
                let (x, y) = src.next_sample();
                (x.to_vec(), y.to_vec())
            })
            .collect();
        let t = Source::test_set(target, inputs, seed, test);
        Self {
            train,
            tests: vec![(
                format!("{inputs:?}"),
                t.x.iter().map(|x| x.to_vec()).collect(),
                t.y.iter().map(|y| y.to_vec()).collect(),
            )],
            noise_std: NOISE_STD,
            precision: None,
            min_residual: None,
        }
    }

    fn dims(&self) -> (usize, usize) {
        (self.train[0].0.len(), self.train[0].1.len())
    }
}

/// nMSE averaged over the outputs.
pub(crate) fn mean_nmse<P: AsRef<[f64]>, T: AsRef<[f64]>>(pred: &[P], truth: &[T]) -> f64 {
    let v = crate::data::nmse(pred, truth);
    v.iter().sum::<f64>() / v.len().max(1) as f64
}

/// A model and the prediction rules (with their table names) it is asked with.
type Learner = (Lsogp, Vec<(String, PredictionMode)>);

/// The learners of one `r_max`: a model per topology and the prediction rules it is asked with.
fn learners(a: &Args, base: &Params) -> Result<Vec<Learner>> {
    let mix = PredictionMode::Mixture { k: a.mixture_k };
    let mut out = Vec::new();
    for &t in &a.topology {
        let rules: Vec<(String, PredictionMode)> = match t {
            Topology::Tree => vec![
                ("LSOGP nearest".into(), PredictionMode::Nearest),
                ("LSOGP mixture".into(), mix),
            ],
            Topology::Split => vec![
                ("Split blend".into(), PredictionMode::Blend),
                ("Split nearest".into(), PredictionMode::Nearest),
                ("Split mixture".into(), mix),
            ],
            _ => vec![("SOGP".into(), PredictionMode::Nearest)],
        };
        let p = Params {
            topology: t,
            prediction: rules[0].1,
            max_basis_points: match t {
                Topology::Tree => 0,
                _ => a.max_basis_points.unwrap_or(0),
            },
            ..base.clone()
        };
        out.push((Lsogp::new(p.check()?), rules));
    }
    Ok(out)
}

/// What one fit on a stream gave (`fit.json`).
#[derive(Debug, Clone, serde::Serialize)]
pub struct FitRow {
    /// The stream (its first test set's name).
    pub stream: String,
    /// Samples the fit used.
    pub points: usize,
    /// Wall time, s.
    pub seconds: f64,
    /// L-BFGS iterations and likelihood evaluations (all stages).
    pub iterations: u64,
    /// See `iterations`.
    pub evaluations: u64,
    /// Of those, the refinement's on the whole subset.
    pub refine_iterations: u64,
    /// See `refine_iterations`.
    pub refine_evaluations: u64,
    /// Log marginal likelihood on the subset.
    pub log_likelihood: f64,
    /// Fitted length-scales `1/√p_d`.
    pub length_scales: Vec<f64>,
    /// Fitted signal variance.
    pub signal_var: f64,
    /// Fitted noise per output.
    pub noise_std: Vec<f64>,
}

/// The stream's preset parameters (its noise and isotropic precision, the flags' knobs).
fn preset(a: &Args, s: &Stream) -> Params {
    let (dx, dy) = s.dims();
    a.apply_split(Params {
        noise_std: vec![s.noise_std],
        precision: s
            .precision
            .map_or(lsogp::Precision::Identity, lsogp::Precision::Isotropic),
        min_residual: a
            .min_residual
            .or(s.min_residual)
            .unwrap_or(Params::new(dx, dy).min_residual),
        nu: a.nu.unwrap_or(Params::new(dx, dy).nu),
        prune_after: a.prune_after.unwrap_or(Params::new(dx, dy).prune_after),
        ..Params::new(dx, dy)
    })
}

/// Fit the kernel and noise on `points` of the stream's training samples.
fn fit_stream(a: &Args, s: &Stream, points: usize) -> Result<(Params, FitRow)> {
    let x: Vec<&[f64]> = s.train.iter().map(|d| d.0.as_slice()).collect();
    let y: Vec<&[f64]> = s.train.iter().map(|d| d.1.as_slice()).collect();
    let subset = match a.fit_subset.as_str() {
        "random" => lsogp::fit::Subset::Random { seed: a.seed },
        "farthest" => lsogp::fit::Subset::Farthest,
        o => anyhow::bail!("--fit-subset: expected `random` or `farthest`, got {o:?}"),
    };
    let settings = lsogp::fit::FitSettings {
        max_points: points,
        subset,
        threads: a.fit_threads.unwrap_or_else(crate::cores),
        ..Default::default()
    };
    let f = lsogp::fit::fit(&preset(a, s), &x, &y, &settings).context("fitting")?;
    let length_scales = f.params.precision.length_scales();
    let row = FitRow {
        stream: s.tests[0].0.clone(),
        points: f.points,
        seconds: f.elapsed.as_secs_f64(),
        iterations: f.iterations,
        evaluations: f.evaluations,
        refine_iterations: f.refine_iterations,
        refine_evaluations: f.refine_evaluations,
        log_likelihood: f.log_likelihood,
        length_scales,
        signal_var: f.params.signal_var,
        noise_std: f.params.noise_std.clone(),
    };
    Ok((f.params, row))
}

/// Run the learners of `a` on one stream with `base`'s kernel and noise (`label` names them);
/// the rows, per test set the exact GP first.
pub fn run_stream(
    a: &Args,
    s: &Stream,
    base: &Params,
    label: &str,
    pb: &indicatif::ProgressBar,
) -> Result<Vec<Row>> {
    let dy = s.dims().1;
    let noise_var: Vec<f64> = (0..dy)
        .map(|j| base.noise_std[j.min(base.noise_std.len() - 1)].powi(2))
        .collect();
    let kernel = base.check()?.kernel().clone();
    let x: Vec<Vec<f64>> = s.train.iter().map(|d| d.0.clone()).collect();
    let y: Vec<Vec<f64>> = s.train.iter().map(|d| d.1.clone()).collect();
    let t0 = Instant::now();
    let exact = ExactGp::fit(kernel, &x, &y, &noise_var).context("exact GP")?;
    let fit_us = t0.elapsed().as_secs_f64() * 1e6;
    let exact_nmse: Vec<f64> = s
        .tests
        .iter()
        .map(|(_, tx, ty)| mean_nmse(&exact.means(tx), ty))
        .collect();
    drop(exact);
    pb.inc(1);
    let mut rows: Vec<Vec<Row>> = s
        .tests
        .iter()
        .zip(&exact_nmse)
        .map(|((name, _, _), &nmse)| {
            vec![Row {
                stream: name.clone(),
                params: label.into(),
                learner: "exact GP (one fit on all samples)".into(),
                r_max: None,
                nmse,
                ratio_to_exact: 1.0,
                update_p50_us: fit_us,
                update_p99_us: fit_us,
                update_max_us: fit_us,
                predict_p50_us: f64::NAN,
                predict_p99_us: f64::NAN,
                leaves: 1,
                heap_bytes: 8 * x.len() * x.len(),
            }]
        })
        .collect();
    let q = |h: &hdrhistogram::Histogram<u64>, q: f64| h.value_at_quantile(q) as f64 / 1e3;
    for &r in &a.r_max {
        let mut models = learners(
            a,
            &Params {
                r_max: r,
                ..base.clone()
            },
        )?;
        let mut hists: Vec<_> = models.iter().map(|_| latency_histogram()).collect();
        let n = models.len();
        for (i, (x, y)) in s.train.iter().enumerate() {
            // Interleaved, the order rotating, so every learner sees the same machine.
            for k in 0..n {
                let m = (i + k) % n;
                let t = Instant::now();
                models[m].0.learn(x, y)?;
                record(&mut hists[m], t.elapsed());
            }
        }
        for ((model, rules), h) in models.iter_mut().zip(&hists) {
            for (name, rule) in rules.iter() {
                model.set_prediction(*rule)?;
                let mut ws = Workspace::new(model);
                let mut var = vec![0.0; dy];
                for (t, (set, tx, ty)) in s.tests.iter().enumerate() {
                    let mut hp = latency_histogram();
                    let mut pred = vec![vec![0.0; dy]; tx.len()];
                    for (xq, p) in tx.iter().zip(pred.iter_mut()) {
                        let t0 = Instant::now();
                        model.predict(xq, &mut ws, p, &mut var)?;
                        record(&mut hp, t0.elapsed());
                    }
                    let nmse = mean_nmse(&pred, ty);
                    let st = model.stats();
                    rows[t].push(Row {
                        stream: set.clone(),
                        params: label.into(),
                        learner: name.clone(),
                        r_max: Some(r),
                        nmse,
                        ratio_to_exact: nmse / exact_nmse[t],
                        update_p50_us: q(h, 0.5),
                        update_p99_us: q(h, 0.99),
                        update_max_us: h.max() as f64 / 1e3,
                        predict_p50_us: q(&hp, 0.5),
                        predict_p99_us: q(&hp, 0.99),
                        leaves: st.leaves,
                        heap_bytes: st.heap_bytes,
                    });
                }
            }
        }
        pb.inc(1);
    }
    Ok(rows.concat())
}

/// Run the accuracy benchmark; returns the rows (also written to `--out`).
pub fn run(a: &Args) -> Result<Vec<Row>> {
    std::fs::create_dir_all(&a.out)?;
    let mut rows = Vec::new();
    let mut streams = 0;
    for t in &a.target {
        streams += if *t == AccuracyTarget::InverseDynamics {
            1
        } else {
            a.inputs.len()
        };
    }
    let runs = if a.fit_points.is_some() { 2 } else { 1 };
    let pb = indicatif::ProgressBar::new((runs * streams * (1 + a.r_max.len())) as u64);
    let mut fits = Vec::new();
    let mut each = |s: Stream, rows: &mut Vec<Row>| -> Result<()> {
        if a.fit_only {
            if let Some(points) = a.fit_points {
                fits.push(fit_stream(a, &s, points)?.1);
            }
            return Ok(());
        }
        rows.extend(run_stream(a, &s, &preset(a, &s), "preset", &pb)?);
        if let Some(points) = a.fit_points {
            let (params, row) = fit_stream(a, &s, points)?;
            fits.push(row);
            rows.extend(run_stream(a, &s, &params, "fitted", &pb)?);
        }
        Ok(())
    };
    for &target in &a.target {
        let fwd = match target {
            AccuracyTarget::Arm => Target::Arm,
            AccuracyTarget::Smooth => Target::Smooth,
            AccuracyTarget::InverseDynamics => {
                each(
                    crate::invdyn::stream(a.seed, a.samples, a.test_points),
                    &mut rows,
                )?;
                continue;
            }
        };
        for &inputs in &a.inputs {
            each(
                Stream::forward(fwd, inputs, a.seed, a.samples, a.test_points),
                &mut rows,
            )?;
        }
    }
    pb.finish_and_clear();
    if !a.fit_only {
        std::fs::write(a.out.join("accuracy.md"), table(&rows))?;
        write_json(&a.out.join("accuracy.json"), &rows)?;
    }
    if a.fit_points.is_some() {
        write_json(&a.out.join("fit.json"), &fits)?;
    }
    Ok(rows)
}

/// The markdown table of rows.
pub fn table(rows: &[Row]) -> String {
    let mut s = String::from(
        "| stream | params | learner | r_max | nMSE | ÷ exact GP | update p50 µs | update p99 µs | update max µs | predict p50 µs | predict p99 µs | leaves | memory MB |\n| --- | --- | --- | ---: | ---: | ---: | ---: | ---: | ---: | ---: | ---: | ---: | ---: |\n",
    );
    for r in rows {
        s += &format!(
            "| {} | {} | {} | {} | {:.3e} | {:.2} | {:.1} | {:.1} | {:.1} | {:.1} | {:.1} | {} | {:.1} |\n",
            r.stream,
            r.params,
            r.learner,
            r.r_max.map_or("—".into(), |v| v.to_string()),
            r.nmse,
            r.ratio_to_exact,
            r.update_p50_us,
            r.update_p99_us,
            r.update_max_us,
            r.predict_p50_us,
            r.predict_p99_us,
            r.leaves,
            r.heap_bytes as f64 / 1e6,
        );
    }
    s
}

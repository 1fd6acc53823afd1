//! `lsogp-bench accuracy`: the accuracy price of bounded cost. On the same streams, the nMSE
//! of LSOGP (nearest and mixture prediction) and of one SOGP for each `r_max`, over the exact
//! GP's nMSE on the same data, with the time per update beside it.

use std::path::PathBuf;
use std::time::Instant;

use anyhow::{Context, Result};
use lsogp::{Lsogp, Params, PredictionMode, Topology, Workspace};

use crate::baselines::{Baseline, ExactRefit};
use crate::data::{Inputs, Source, Target, TestSet, NOISE_STD};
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
    /// Input streams.
    #[arg(long, value_delimiter = ',', default_value = "exploration,trajectory")]
    pub inputs: Vec<Inputs>,
    /// Function learned.
    #[arg(long, value_enum, default_value = "arm")]
    pub target: Target,
    /// Experts of the mixture prediction.
    #[arg(long, default_value_t = 4)]
    pub mixture_k: usize,
    /// Held-out points.
    #[arg(long, default_value_t = 1000)]
    pub test_points: usize,
    /// Seed.
    #[arg(long, default_value_t = 1)]
    pub seed: u64,
    /// Output folder (accuracy.md, accuracy.json).
    #[arg(long, default_value = "bench/results/accuracy")]
    pub out: PathBuf,
}

/// One line of the table.
#[derive(Debug, Clone, serde::Serialize)]
pub struct Row {
    /// Input stream.
    pub inputs: Inputs,
    /// Learner.
    pub learner: String,
    /// Its `r_max` (none for the exact GP).
    pub r_max: Option<usize>,
    /// nMSE on the held-out set.
    pub nmse: f64,
    /// nMSE over the exact GP's.
    pub ratio_to_exact: f64,
    /// Update time, median, µs (the exact GP: one fit on all samples).
    pub update_p50_us: f64,
    /// Update time, 99th percentile, µs.
    pub update_p99_us: f64,
    /// Local models.
    pub leaves: usize,
}

fn nmse_of(model: &Lsogp, test: &TestSet) -> Result<f64> {
    let mut ws = Workspace::new(model);
    let mut pred = vec![[0.0; 3]; test.x.len()];
    let mut var = [0.0; 3];
    for (x, p) in test.x.iter().zip(pred.iter_mut()) {
        model.predict(x, &mut ws, p, &mut var)?;
    }
    Ok(test.nmse(&pred))
}

/// Run the accuracy benchmark; returns the rows (also written to `--out`).
pub fn run(a: &Args) -> Result<Vec<Row>> {
    std::fs::create_dir_all(&a.out)?;
    let mut rows = Vec::new();
    let noise_var = NOISE_STD * NOISE_STD;
    let pb = indicatif::ProgressBar::new((a.inputs.len() * (1 + a.r_max.len())) as u64);
    for &inputs in &a.inputs {
        let mut src = Source::new(a.target, inputs, a.seed);
        let data: Vec<([f64; 7], [f64; 3])> = (0..a.samples).map(|_| src.next_sample()).collect();
        let test = Source::test_set(a.target, inputs, a.seed, a.test_points);
        let x: Vec<[f64; 7]> = data.iter().map(|d| d.0).collect();
        let y: Vec<[f64; 3]> = data.iter().map(|d| d.1).collect();
        let kernel = Params::arm().check()?.kernel().clone();
        let t0 = Instant::now();
        let mut exact = ExactRefit::fit(kernel, noise_var, &x, &y).context("exact GP")?;
        let fit_us = t0.elapsed().as_secs_f64() * 1e6;
        let exact_nmse = test.nmse(&exact.means(&test.x)?);
        drop(exact);
        pb.inc(1);
        rows.push(Row {
            inputs,
            learner: "exact GP (one fit on all samples)".into(),
            r_max: None,
            nmse: exact_nmse,
            ratio_to_exact: 1.0,
            update_p50_us: fit_us,
            update_p99_us: fit_us,
            leaves: 1,
        });
        for &r in &a.r_max {
            let p = Params {
                r_max: r,
                ..Params::arm()
            };
            let mut tree = Lsogp::new(p.clone().check()?);
            let mut single = Lsogp::new(
                Params {
                    topology: Topology::Single,
                    ..p
                }
                .check()?,
            );
            let (mut ht, mut hs) = (latency_histogram(), latency_histogram());
            for (i, (x, y)) in data.iter().enumerate() {
                // Interleaved, the order alternating, so both see the same machine.
                for k in 0..2 {
                    if (i + k) % 2 == 0 {
                        let t = Instant::now();
                        tree.learn(x, y)?;
                        record(&mut ht, t.elapsed());
                    } else {
                        let t = Instant::now();
                        single.learn(x, y)?;
                        record(&mut hs, t.elapsed());
                    }
                }
            }
            let near = nmse_of(&tree, &test)?;
            tree.set_prediction(PredictionMode::Mixture { k: a.mixture_k })?;
            let mix = nmse_of(&tree, &test)?;
            let sog = nmse_of(&single, &test)?;
            let q = |h: &hdrhistogram::Histogram<u64>, q: f64| h.value_at_quantile(q) as f64 / 1e3;
            for (learner, nmse, h, leaves) in [
                ("LSOGP nearest", near, &ht, tree.leaf_count()),
                ("LSOGP mixture", mix, &ht, tree.leaf_count()),
                ("SOGP", sog, &hs, 1),
            ] {
                rows.push(Row {
                    inputs,
                    learner: learner.into(),
                    r_max: Some(r),
                    nmse,
                    ratio_to_exact: nmse / exact_nmse,
                    update_p50_us: q(h, 0.5),
                    update_p99_us: q(h, 0.99),
                    leaves,
                });
            }
            pb.inc(1);
        }
    }
    pb.finish_and_clear();
    std::fs::write(a.out.join("accuracy.md"), table(&rows))?;
    std::fs::write(
        a.out.join("accuracy.json"),
        serde_json::to_string_pretty(&rows)? + "\n",
    )?;
    Ok(rows)
}

/// The markdown table of rows.
pub fn table(rows: &[Row]) -> String {
    let mut s = String::from(
        "| inputs | learner | r_max | nMSE | ÷ exact GP | update p50 µs | update p99 µs | leaves |\n| --- | --- | ---: | ---: | ---: | ---: | ---: | ---: |\n",
    );
    for r in rows {
        s += &format!(
            "| {:?} | {} | {} | {:.3e} | {:.2} | {:.1} | {:.1} | {} |\n",
            r.inputs,
            r.learner,
            r.r_max.map_or("—".into(), |v| v.to_string()),
            r.nmse,
            r.ratio_to_exact,
            r.update_p50_us,
            r.update_p99_us,
            r.leaves
        );
    }
    s
}

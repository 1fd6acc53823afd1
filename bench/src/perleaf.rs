//! `lsogp-bench per-leaf`: would fitting each local model's hyperparameters (the paper's
//! suggestion, Section V) beat one global fit? Measured with everything else held equal: the
//! split tree with the globally fitted parameters is learned on the stream, every training
//! and test point is routed to the leaf holding its nearest basis point (metric of the global
//! kernel), and on each leaf's region an exact GP is built twice on the same samples, once
//! with the global parameters and once with parameters fitted on that region alone. The test
//! nMSE of the two ensembles is compared (and the split tree's own, for scale). If the local
//! fits do not win even for exact local GPs, they cannot win inside the bounded leaves.

use std::path::PathBuf;

use anyhow::{Context, Result};
use lsogp::fit::{fit, FitSettings, Subset};
use lsogp::{Lsogp, Params, Workspace};

use crate::accuracy::{AccuracyTarget, Stream};
use crate::data::{Inputs, Target};
use crate::exact::ExactGp;
use lsogp_sim::output::write_json;

/// Arguments of `per-leaf`.
#[derive(clap::Args)]
pub struct Args {
    /// Samples per stream.
    #[arg(long, default_value_t = 10_000)]
    samples: usize,
    /// Streams: `arm` (exploration and trajectories) and `inverse-dynamics`.
    #[arg(
        long,
        value_enum,
        value_delimiter = ',',
        default_value = "arm,inverse-dynamics"
    )]
    target: Vec<AccuracyTarget>,
    /// Samples each fit uses at most (the global one and each leaf's).
    #[arg(long, default_value_t = 1000)]
    fit_points: usize,
    /// Regions with fewer training samples keep the global parameters.
    #[arg(long, default_value_t = 50)]
    min_samples: usize,
    /// `r_max` of the split tree that makes the partition.
    #[arg(long, default_value_t = 200)]
    r_max: usize,
    /// Held-out points.
    #[arg(long, default_value_t = 1000)]
    test_points: usize,
    /// Seed.
    #[arg(long, default_value_t = 1)]
    seed: u64,
    /// Output folder (per-leaf.json).
    #[arg(long, default_value = "bench/results/fit/per-leaf")]
    out: PathBuf,
}

/// One test set's result.
#[derive(Debug, serde::Serialize)]
struct Row {
    stream: String,
    leaves: usize,
    regions_fitted: usize,
    nmse_split_tree: f64,
    nmse_local_exact_global_params: f64,
    nmse_local_exact_leaf_params: f64,
}

/// The region (leaf index) of each point: the leaf holding its nearest basis point.
fn regions(model: &Lsogp, xs: &[Vec<f64>]) -> Vec<usize> {
    let kernel = model.params().kernel();
    let mut basis: Vec<(usize, Vec<f64>)> = Vec::new();
    for l in 0..model.leaf_count() {
        if let Some(view) = model.leaf(l) {
            for i in 0..view.len() {
                if let Some(z) = view.point_metric(i) {
                    basis.push((l, z.to_vec()));
                }
            }
        }
    }
    let mut z = vec![0.0; model.input_dim()];
    xs.iter()
        .map(|x| {
            kernel.to_metric(x, &mut z);
            basis
                .iter()
                .map(|(l, b)| {
                    (
                        *l,
                        b.iter()
                            .zip(&z)
                            .map(|(p, q)| (p - q) * (p - q))
                            .sum::<f64>(),
                    )
                })
                .fold((0, f64::INFINITY), |a, b| if b.1 < a.1 { b } else { a })
                .0
        })
        .collect()
}

fn settings(a: &Args) -> FitSettings {
    FitSettings {
        max_points: a.fit_points,
        subset: Subset::Random { seed: a.seed },
        threads: crate::cores(),
        ..FitSettings::default()
    }
}

fn noise_var(p: &Params, dy: usize) -> Vec<f64> {
    (0..dy)
        .map(|j| p.noise_std[j.min(p.noise_std.len() - 1)].powi(2))
        .collect()
}

fn run_stream(a: &Args, s: &Stream, rows: &mut Vec<Row>) -> Result<()> {
    let (dx, dy) = (s.train[0].0.len(), s.train[0].1.len());
    let x: Vec<Vec<f64>> = s.train.iter().map(|d| d.0.clone()).collect();
    let y: Vec<Vec<f64>> = s.train.iter().map(|d| d.1.clone()).collect();
    let base = Params {
        noise_std: vec![s.noise_std],
        r_max: a.r_max,
        ..Params::new(dx, dy)
    };
    let global = fit(&base, &x, &y, &settings(a))
        .context("global fit")?
        .params;
    let mut model = Lsogp::new(global.clone().check()?);
    for (xi, yi) in x.iter().zip(&y) {
        model.learn(xi, yi)?;
    }
    let train_region = regions(&model, &x);
    let leaves = model.leaf_count();
    // Per region: the exact GP with the global parameters and with its own.
    let mut local: Vec<Option<(ExactGp, ExactGp)>> = Vec::with_capacity(leaves);
    let mut fitted = 0;
    for l in 0..leaves {
        let idx: Vec<usize> = (0..x.len()).filter(|&i| train_region[i] == l).collect();
        if idx.is_empty() {
            local.push(None);
            continue;
        }
        let (rx, ry): (Vec<Vec<f64>>, Vec<Vec<f64>>) =
            idx.iter().map(|&i| (x[i].clone(), y[i].clone())).unzip();
        let own = if idx.len() >= a.min_samples {
            match fit(&global, &rx, &ry, &settings(a)) {
                Ok(f) => {
                    fitted += 1;
                    f.params
                }
                Err(_) => global.clone(),
            }
        } else {
            global.clone()
        };
        let g = ExactGp::fit(
            global.clone().check()?.kernel().clone(),
            &rx,
            &ry,
            &noise_var(&global, dy),
        )?;
        let o = ExactGp::fit(
            own.clone().check()?.kernel().clone(),
            &rx,
            &ry,
            &noise_var(&own, dy),
        )?;
        local.push(Some((g, o)));
    }
    let mut ws = Workspace::new(&model);
    for (name, tx, ty) in &s.tests {
        let test_region = regions(&model, tx);
        let (mut tree, mut pg, mut po) = (Vec::new(), Vec::new(), Vec::new());
        for (q, &l) in tx.iter().zip(&test_region) {
            let (mut m, mut v) = (vec![0.0; dy], vec![0.0; dy]);
            model.predict(q, &mut ws, &mut m, &mut v)?;
            tree.push(m);
            let (g, o) = local[l]
                .as_ref()
                .context("a test point in an empty region")?;
            pg.push(g.means(std::slice::from_ref(q)).remove(0));
            po.push(o.means(std::slice::from_ref(q)).remove(0));
        }
        rows.push(Row {
            stream: name.clone(),
            leaves,
            regions_fitted: fitted,
            nmse_split_tree: crate::accuracy::mean_nmse(&tree, ty),
            nmse_local_exact_global_params: crate::accuracy::mean_nmse(&pg, ty),
            nmse_local_exact_leaf_params: crate::accuracy::mean_nmse(&po, ty),
        });
        println!("{:?}", rows.last());
    }
    Ok(())
}

/// Run `per-leaf`.
pub fn run(a: Args) -> Result<()> {
    std::fs::create_dir_all(&a.out)?;
    let mut rows = Vec::new();
    for &t in &a.target {
        match t {
            AccuracyTarget::InverseDynamics => {
                let s = crate::invdyn::stream(a.seed, a.samples, a.test_points);
                run_stream(&a, &s, &mut rows)?;
            }
            AccuracyTarget::Arm | AccuracyTarget::Smooth => {
                let target = if t == AccuracyTarget::Arm {
                    Target::Arm
                } else {
                    Target::Smooth
                };
                for inputs in [Inputs::Exploration, Inputs::Trajectory] {
                    let s = Stream::forward(target, inputs, a.seed, a.samples, a.test_points);
                    run_stream(&a, &s, &mut rows)?;
                }
            }
        }
    }
    write_json(&a.out.join("per-leaf.json"), &rows)?;
    Ok(())
}

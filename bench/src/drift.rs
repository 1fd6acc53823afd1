//! `lsogp-bench drift`: a plant that changes under the learner (issue 14's drift case). The
//! arm's forward kinematics are learned for `--before` samples, then its plant changes
//! (`--change`, several applied together; the default is the issue's: links 30 % longer and
//! the first three joints recalibrated by 0.4 rad) and `--after` more samples come from the
//! changed arm. Every learner is tested on held-out points of the changed arm: the exact GP
//! and LSOGP (default topology) on everything, and on the post-change samples only (a fresh
//! model), all with the same kernel and noise. This is the baseline forgetting is measured
//! against.

use std::path::PathBuf;

use anyhow::{Context, Result};
use lsogp::{Lsogp, Params, Workspace};
use lsogp_sim::change::PlantChange;
use lsogp_sim::plants::SpiralArm;

use crate::data::{Inputs, Source, Target};
use crate::exact::ExactGp;
use lsogp_sim::output::write_json;

/// Arguments of `drift`.
#[derive(clap::Args)]
pub struct Args {
    /// Samples from the arm before the change.
    #[arg(long, default_value_t = 3000)]
    before: usize,
    /// Samples from the changed arm.
    #[arg(long, default_value_t = 1000)]
    after: usize,
    /// The changes, applied together (`link-scale:F`, `joint-offset:RAD`).
    #[arg(long, value_delimiter = ',', default_value = "link-scale:1.3,joint-offset:0.4",
          value_parser = str::parse::<PlantChange>)]
    change: Vec<PlantChange>,
    /// Inputs: `exploration` (random joint vectors) or `trajectory`.
    #[arg(long, value_enum, default_value = "exploration")]
    inputs: Inputs,
    /// Held-out points of the changed arm.
    #[arg(long, default_value_t = 1000)]
    test_points: usize,
    /// Seed.
    #[arg(long, default_value_t = 1)]
    seed: u64,
    /// Output folder (drift.json, drift.md).
    #[arg(long, default_value = "bench/results/drift")]
    out: PathBuf,
}

/// One learner's result.
#[derive(Debug, serde::Serialize)]
struct Row {
    learner: String,
    trained_on: String,
    samples: usize,
    nmse: Vec<f64>,
    nmse_mean: f64,
}

/// Run `drift`.
pub fn run(a: Args) -> Result<()> {
    std::fs::create_dir_all(&a.out)?;
    let mut changed = SpiralArm::standard();
    for &c in &a.change {
        c.apply_to_arm(&mut changed).context("--change")?;
    }
    let mut old = Source::new(Target::Arm, a.inputs, a.seed);
    let mut samples: Vec<(Vec<f64>, Vec<f64>)> = (0..a.before)
        .map(|_| {
            let (x, y) = old.next_sample();
            (x.to_vec(), y.to_vec())
        })
        .collect();
    // The changed arm continues the same input stream (another seed for its noise).
    let mut new = Source::new(Target::Arm, a.inputs, a.seed + 1).with_arm(changed);
    samples.extend((0..a.after).map(|_| {
        let (x, y) = new.next_sample();
        (x.to_vec(), y.to_vec())
    }));
    let test = Source::test_set_of(Target::Arm, a.inputs, a.seed, a.test_points, &changed);
    let params = Params::arm();
    let kernel = params.clone().check()?.kernel().clone();
    let nv: Vec<f64> = vec![params.noise_std[0].powi(2); 3];
    let score = |pred: &[Vec<f64>]| -> Vec<f64> { crate::data::nmse(pred, &test.y) };
    let mut rows = Vec::new();
    for (trained_on, from) in [
        ("everything", 0),
        ("the post-change samples only", a.before),
    ] {
        let part = &samples[from..];
        let (x, y): (Vec<Vec<f64>>, Vec<Vec<f64>>) = part.iter().cloned().unzip();
        let exact = ExactGp::fit(kernel.clone(), &x, &y, &nv).context("exact GP")?;
        let tx: Vec<Vec<f64>> = test.x.iter().map(|q| q.to_vec()).collect();
        let e = score(&exact.means(&tx));
        let mut model = Lsogp::new(params.clone().check()?);
        for (xi, yi) in part {
            model.learn(xi, yi)?;
        }
        let mut ws = Workspace::new(&model);
        let pred: Vec<Vec<f64>> = test
            .x
            .iter()
            .map(|q| {
                let (mut m, mut v) = (vec![0.0; 3], vec![0.0; 3]);
                model.predict(q, &mut ws, &mut m, &mut v).map(|()| m)
            })
            .collect::<Result<_, _>>()?;
        let l = score(&pred);
        for (learner, nmse) in [("exact GP", e), ("LSOGP (split blend)", l)] {
            rows.push(Row {
                learner: learner.into(),
                trained_on: trained_on.into(),
                samples: part.len(),
                nmse_mean: nmse.iter().sum::<f64>() / nmse.len() as f64,
                nmse,
            });
        }
    }
    let mut md = format!(
        "Changes {:?} after {} samples, {} after; {:?} inputs; nMSE on {} held-out points of the changed arm.\n\n| learner | trained on | samples | nMSE per output | mean |\n| --- | --- | ---: | --- | ---: |\n",
        a.change, a.before, a.after, a.inputs, a.test_points
    );
    for r in &rows {
        md += &format!(
            "| {} | {} | {} | {} | {:.3e} |\n",
            r.learner,
            r.trained_on,
            r.samples,
            r.nmse
                .iter()
                .map(|v| format!("{v:.3}"))
                .collect::<Vec<_>>()
                .join(" / "),
            r.nmse_mean
        );
    }
    std::fs::write(a.out.join("drift.md"), &md)?;
    write_json(&a.out.join("drift.json"), &rows)?;
    println!("{md}");
    Ok(())
}

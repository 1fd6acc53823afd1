//! `lsogp-bench drift`: a plant that changes under the learner. The
//! arm's forward kinematics are learned for `--before` samples, then its plant changes
//! (`--change`, several applied together; the default: links 30 % longer and
//! the first three joints recalibrated by 0.4 rad) and `--after` more samples come from the
//! changed arm. Every learner is tested on held-out points of the changed arm: the exact GP
//! and LSOGP (default topology) on everything, and on the post-change samples only (a fresh
//! model), all with the same kernel and noise; the LSOGP on everything once per `--forgetting`
//! (and, with `--told λ`, once told of the change by `Lsogp::forget`). Learn time per sample is
//! timed for every LSOGP. `--stationary` keeps the arm unchanged (what forgetting costs when
//! nothing changes).

use std::path::PathBuf;

use anyhow::{Context, Result};
use lsogp::{Forgetting, Lsogp, Params, Workspace};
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
    /// Forgetting of the LSOGP trained on everything, one row each (`none`, `auto`,
    /// `back-to-prior`); a fresh LSOGP on the post-change samples is always added.
    #[arg(long, value_delimiter = ',', default_value = "none,auto",
          value_parser = str::parse::<Forgetting>)]
    forgetting: Vec<Forgetting>,
    /// `forget_lambda`, for `back-to-prior` (default: the library's).
    #[arg(long)]
    forget_lambda: Option<f64>,
    /// `forget_step`, for `auto` (default: the library's).
    #[arg(long)]
    forget_step: Option<f64>,
    /// `surprise_threshold` (default: the library's).
    #[arg(long)]
    surprise_threshold: Option<f64>,
    /// `surprise_window` (default: the library's).
    #[arg(long)]
    surprise_window: Option<u32>,
    /// `surprise_reference` (default: the library's).
    #[arg(long)]
    surprise_reference: Option<u32>,
    /// Add a row for a model told of the change: `Lsogp::forget(λ)` right before the first
    /// post-change sample, no forgetting otherwise.
    #[arg(long, value_name = "λ")]
    told: Option<f64>,
    /// No change: the same arm all along (forgetting on a stationary stream).
    #[arg(long)]
    stationary: bool,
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
    /// LSOGP: learn time per sample, median and 99th percentile (µs), and back-to-prior steps.
    learn_p50_us: Option<f64>,
    learn_p99_us: Option<f64>,
    learn_max_us: Option<f64>,
    forgets: Option<u64>,
}

/// Run `drift`.
pub fn run(a: Args) -> Result<()> {
    std::fs::create_dir_all(&a.out)?;
    let mut changed = SpiralArm::standard();
    if !a.stationary {
        for &c in &a.change {
            c.apply_to_arm(&mut changed).context("--change")?;
        }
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
    let mut params = Params::arm();
    if let Some(v) = a.forget_lambda {
        params.forget_lambda = v;
    }
    if let Some(v) = a.forget_step {
        params.forget_step = v;
    }
    if let Some(v) = a.surprise_threshold {
        params.surprise_threshold = v;
    }
    if let Some(v) = a.surprise_window {
        params.surprise_window = v;
    }
    if let Some(v) = a.surprise_reference {
        params.surprise_reference = v;
    }
    let kernel = params.clone().check()?.kernel().clone();
    let nv: Vec<f64> = vec![params.noise_std[0].powi(2); 3];
    let score = |pred: &[Vec<f64>]| -> Vec<f64> { crate::data::nmse(pred, &test.y) };
    let tx: Vec<Vec<f64>> = test.x.iter().map(|q| q.to_vec()).collect();
    let mut rows = Vec::new();
    let push = |rows: &mut Vec<Row>, learner: String, trained_on: &str, n, nmse: Vec<f64>| {
        rows.push(Row {
            learner,
            trained_on: trained_on.into(),
            samples: n,
            nmse_mean: nmse.iter().sum::<f64>() / nmse.len() as f64,
            nmse,
            learn_p50_us: None,
            learn_p99_us: None,
            learn_max_us: None,
            forgets: None,
        })
    };
    let post = if a.stationary {
        "the last samples only"
    } else {
        "the post-change samples only"
    };
    for (trained_on, from) in [("everything", 0), (post, a.before)] {
        let (x, y): (Vec<Vec<f64>>, Vec<Vec<f64>>) = samples[from..].iter().cloned().unzip();
        let exact = ExactGp::fit(kernel.clone(), &x, &y, &nv).context("exact GP")?;
        push(
            &mut rows,
            "exact GP".into(),
            trained_on,
            x.len(),
            score(&exact.means(&tx)),
        );
    }
    let mut runs: Vec<(Forgetting, Option<f64>, &str, usize)> = a
        .forgetting
        .iter()
        .map(|&f| (f, None, "everything", 0))
        .collect();
    if let Some(l) = a.told {
        runs.push((
            Forgetting::None,
            Some(l),
            "everything, told of the change",
            0,
        ));
    }
    runs.push((Forgetting::None, None, post, a.before));
    for (forgetting, told, trained_on, from) in runs {
        let p = Params {
            forgetting,
            ..params.clone()
        };
        let part = &samples[from..];
        let mut model = Lsogp::new(p.check()?);
        let mut times = Vec::with_capacity(part.len());
        for (k, (xi, yi)) in part.iter().enumerate() {
            if let (Some(l), true) = (told, from == 0 && k == a.before) {
                model.forget(l);
            }
            let t = std::time::Instant::now();
            model.learn(xi, yi)?;
            times.push(t.elapsed().as_secs_f64() * 1e6);
        }
        times.sort_by(f64::total_cmp);

        let at = |q: f64| {
            let last = times.len().checked_sub(1)?;
            times.get((last as f64 * q).round() as usize).copied()
        };
        let mut ws = Workspace::new(&model);
        let pred: Vec<Vec<f64>> = test
            .x
            .iter()
            .map(|q| {
                let (mut m, mut v) = (vec![0.0; 3], vec![0.0; 3]);
                model.predict(q, &mut ws, &mut m, &mut v).map(|()| m)
            })
            .collect::<Result<_, _>>()?;
        let name = format!("LSOGP (split blend), forgetting {forgetting}");
        push(&mut rows, name, trained_on, part.len(), score(&pred));
        if let Some(r) = rows.last_mut() {
            r.learn_p50_us = at(0.5);
            r.learn_p99_us = at(0.99);
            r.learn_max_us = at(1.0);
            r.forgets = Some(model.stats().surprise.forgetting_steps);
        }
    }
    let mut md = format!(
        "Changes {:?} after {} samples, {} after; {:?} inputs, seed {}; nMSE on {} held-out points of the changed arm. Forgetting settings: back-to-prior λ {}, auto step {} and threshold {}, window {}, reference {}.\n\n| learner | trained on | samples | nMSE per output | mean | learn p50 / p99 / max µs | back-to-prior steps |\n| --- | --- | ---: | --- | ---: | ---: | ---: |\n",
        if a.stationary { vec![] } else { a.change.clone() },
        a.before, a.after, a.inputs, a.seed, a.test_points,
        params.forget_lambda, params.forget_step, params.surprise_threshold, params.surprise_window, params.surprise_reference,
    );
    for r in &rows {
        md += &format!(
            "| {} | {} | {} | {} | {:.3e} | {} | {} |\n",
            r.learner,
            r.trained_on,
            r.samples,
            r.nmse
                .iter()
                .map(|v| format!("{v:.3}"))
                .collect::<Vec<_>>()
                .join(" / "),
            r.nmse_mean,
            match (r.learn_p50_us, r.learn_p99_us, r.learn_max_us) {
                (Some(a), Some(b), Some(c)) => format!("{a:.1} / {b:.1} / {c:.0}"),
                _ => "–".into(),
            },
            r.forgets.map_or("–".into(), |f| f.to_string()),
        );
    }
    std::fs::write(a.out.join("drift.md"), &md)?;
    write_json(&a.out.join("drift.json"), &rows)?;
    println!("{md}");
    Ok(())
}

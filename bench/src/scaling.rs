//! `lsogp-bench scaling`: per-sample update and predict time, error and memory as the stream
//! grows, for LSOGP (nearest and mixture prediction), one SOGP, the exact GP refit, the full
//! online GP and `friedrich`, in one process.
//!
//! The online learners (LSOGP tree, SOGP) take the whole stream, sample by sample, their
//! updates interleaved (the order alternates every sample). At each checkpoint `T` the update
//! times since the previous checkpoint are summarised, and predict time (mean and variance,
//! one point per call) and the nMSE on a held-out set are measured. At the batch checkpoints
//! the batch learners are built in batch on the first `T` samples, then take the next
//! `--updates` samples one by one, interleaved with copies of the LSOGP tree and SOGP taking
//! the same samples (so the ratio of those update times is taken at the same moment); a
//! learner whose state would pass `--memory-mib` is skipped, and the exact refit stops after
//! `--refit-budget-s` seconds of updates.

use std::path::PathBuf;
use std::time::{Duration, Instant};

use anyhow::{Context, Result};
use lsogp::{Lsogp, Params, PredictionMode, Topology, Workspace};

use crate::baselines::{state_bytes, Baseline, ExactRefit, Friedrich, FullOgp};
use crate::data::{Inputs, Source, Target, TestSet, NOISE_STD};
use lsogp_sim::output::write_json;
use lsogp_sim::plot;
use lsogp_sim::runner::{latency_histogram, record};

/// Arguments of `scaling`.
#[derive(clap::Args, Clone, Debug)]
pub struct Args {
    /// Stream length for the online learners.
    #[arg(long, default_value_t = 1_000_000)]
    pub max_t: usize,
    /// Checkpoints of the online learners.
    #[arg(
        long,
        value_delimiter = ',',
        default_value = "1000,3000,10000,30000,100000,300000,1000000"
    )]
    pub checkpoints: Vec<usize>,
    /// Checkpoints at which the batch learners (exact GP, OGP, friedrich) are built.
    #[arg(long, value_delimiter = ',', default_value = "1000,3000,10000")]
    pub batch_at: Vec<usize>,
    /// Largest `T` for friedrich (its nalgebra Cholesky is unblocked: ≈ 1 min per output at
    /// `T = 10⁴` on this machine).
    #[arg(long, default_value_t = 3000)]
    pub friedrich_max_t: usize,
    /// Further samples each batch learner takes one by one at a checkpoint.
    #[arg(long, default_value_t = 20)]
    pub updates: usize,
    /// Time budget of the exact refit's further updates per checkpoint, s (at least one).
    #[arg(long, default_value_t = 60.0)]
    pub refit_budget_s: f64,
    /// Skip a batch learner whose state would need more than this, MiB.
    #[arg(long, default_value_t = 4096)]
    pub memory_mib: usize,
    /// Functions to learn.
    #[arg(long, value_delimiter = ',', default_value = "arm,smooth")]
    pub targets: Vec<Target>,
    /// Input stream.
    #[arg(long, value_enum, default_value = "trajectory")]
    pub inputs: Inputs,
    /// r_max of LSOGP and SOGP.
    #[arg(long, default_value_t = 200)]
    pub r_max: usize,
    /// Topology of the bounded learner: `tree` (the paper's Algorithm 2) or `split`.
    #[arg(long, default_value = "tree", value_parser = str::parse::<Topology>)]
    pub topology: Topology,
    /// Experts of the mixture prediction.
    #[arg(long, default_value_t = 4)]
    pub mixture_k: usize,
    /// Held-out points for the nMSE.
    #[arg(long, default_value_t = 1000)]
    pub test_points: usize,
    /// Points at which single predictions are timed.
    #[arg(long, default_value_t = 200)]
    pub timed_points: usize,
    /// Seed of the streams.
    #[arg(long, default_value_t = 1)]
    pub seed: u64,
    /// Output folder (scaling.md, scaling.json, PNG plots).
    #[arg(long, default_value = "bench/results/scaling")]
    pub out: PathBuf,
}

/// One line of the table.
#[derive(Debug, Clone, serde::Serialize)]
pub struct Row {
    /// `arm` or `smooth`.
    pub target: Target,
    /// Samples seen.
    pub t: usize,
    /// Learner.
    pub learner: String,
    /// Update time, median, µs.
    pub update_p50_us: f64,
    /// Update time, 99th percentile, µs.
    pub update_p99_us: f64,
    /// Updates timed.
    pub updates: u64,
    /// Predict (mean and variance, one point), median, µs.
    pub predict_p50_us: f64,
    /// nMSE on the held-out set.
    pub nmse: f64,
    /// State, bytes.
    pub memory_bytes: usize,
    /// For the batch learners: their update time over LSOGP's on the same samples.
    pub ratio_to_lsogp: Option<f64>,
    /// Remarks (build time, skips).
    pub note: String,
}

fn us(h: &hdrhistogram::Histogram<u64>, q: f64) -> f64 {
    h.value_at_quantile(q) as f64 / 1e3
}

struct Online {
    name: &'static str,
    model: Lsogp,
    ws: Workspace,
    window: hdrhistogram::Histogram<u64>,
}

impl Online {
    fn new(name: &'static str, params: Params) -> Result<Self> {
        let model = Lsogp::new(params.check().context("learner parameters")?);
        let ws = Workspace::new(&model);
        Ok(Self {
            name,
            model,
            ws,
            window: latency_histogram(),
        })
    }

    fn learn(&mut self, x: &[f64; 7], y: &[f64; 3]) -> Result<()> {
        let t0 = Instant::now();
        self.model.learn(x, y)?;
        record(&mut self.window, t0.elapsed());
        Ok(())
    }
}

/// Time single predictions on the first `timed` points and the nMSE on all of them.
fn eval_lsogp(
    model: &Lsogp,
    ws: &mut Workspace,
    test: &TestSet,
    timed: usize,
) -> Result<(f64, f64)> {
    let mut h = latency_histogram();
    let mut pred = vec![[0.0; 3]; test.x.len()];
    let mut var = [0.0; 3];
    for (i, (x, p)) in test.x.iter().zip(pred.iter_mut()).enumerate() {
        let t0 = Instant::now();
        model.predict(x, ws, p, &mut var)?;
        if i < timed {
            record(&mut h, t0.elapsed());
        }
    }
    Ok((us(&h, 0.5), test.nmse(&pred)))
}

fn eval_baseline(b: &mut dyn Baseline, test: &TestSet, timed: usize) -> Result<(f64, f64)> {
    let mut h = latency_histogram();
    for x in test.x.iter().take(timed) {
        let t0 = Instant::now();
        std::hint::black_box(b.predict(x)?);
        record(&mut h, t0.elapsed());
    }
    let pred = b.means(&test.x)?;
    Ok((us(&h, 0.5), test.nmse(&pred)))
}

/// Run the scaling benchmark; returns the rows (also written to `--out`).
pub fn run(a: &Args) -> Result<Vec<Row>> {
    std::fs::create_dir_all(&a.out)?;
    let mut rows = Vec::new();
    let base = Params {
        r_max: a.r_max,
        topology: a.topology,
        ..Params::arm()
    };
    let (nearest_label, mixture_label) = match a.topology {
        Topology::Split => ("Split nearest", "Split mixture"),
        _ => ("LSOGP nearest", "LSOGP mixture"),
    };
    let kernel = base.check()?.kernel().clone();
    let noise_var = NOISE_STD * NOISE_STD;
    let mut checkpoints: Vec<usize> = a
        .checkpoints
        .iter()
        .copied()
        .filter(|&t| t <= a.max_t)
        .collect();
    checkpoints.sort_unstable();
    checkpoints.dedup();
    let keep = a.batch_at.iter().copied().max().unwrap_or(0);
    let mixture = PredictionMode::Mixture { k: a.mixture_k };
    for &target in &a.targets {
        let test = Source::test_set(target, a.inputs, a.seed, a.test_points);
        let mut src = Source::new(target, a.inputs, a.seed);
        let mut tree = Online::new(nearest_label, base.clone())?;
        let mut single = Online::new(
            "SOGP",
            Params {
                topology: Topology::Single,
                ..base.clone()
            },
        )?;
        let mut data: Vec<([f64; 7], [f64; 3])> = Vec::with_capacity(keep);
        let pb = indicatif::ProgressBar::new(a.max_t as u64);
        pb.set_message(format!("{target:?}"));
        let mut t = 0usize;
        for &cp in &checkpoints {
            while t < cp {
                let (x, y) = src.next_sample();
                if t % 2 == 0 {
                    tree.learn(&x, &y)?;
                    single.learn(&x, &y)?;
                } else {
                    single.learn(&x, &y)?;
                    tree.learn(&x, &y)?;
                }
                if data.len() < keep {
                    data.push((x, y));
                }
                t += 1;
                if t % 1000 == 0 {
                    pb.set_position(t as u64);
                }
            }
            // Online learners at T.
            let tree_mem = tree.model.stats().heap_bytes;
            let mut rules = vec![
                (PredictionMode::Nearest, nearest_label),
                (mixture, mixture_label),
            ];
            if a.topology == Topology::Split {
                rules.insert(0, (PredictionMode::Blend, "Split blend"));
            }
            for (mode, label) in rules {
                tree.model.set_prediction(mode)?;
                let mut ws = Workspace::new(&tree.model);
                let (p50, nmse) = eval_lsogp(&tree.model, &mut ws, &test, a.timed_points)?;
                rows.push(Row {
                    target,
                    t,
                    learner: label.to_string(),
                    update_p50_us: us(&tree.window, 0.5),
                    update_p99_us: us(&tree.window, 0.99),
                    updates: tree.window.len(),
                    predict_p50_us: p50,
                    nmse,
                    memory_bytes: tree_mem,
                    ratio_to_lsogp: None,
                    note: format!("{} leaves", tree.model.leaf_count()),
                });
            }
            tree.model.set_prediction(PredictionMode::Nearest)?;
            let (p50, nmse) = eval_lsogp(&single.model, &mut single.ws, &test, a.timed_points)?;
            rows.push(Row {
                target,
                t,
                learner: single.name.to_string(),
                update_p50_us: us(&single.window, 0.5),
                update_p99_us: us(&single.window, 0.99),
                updates: single.window.len(),
                predict_p50_us: p50,
                nmse,
                memory_bytes: single.model.stats().heap_bytes,
                ratio_to_lsogp: None,
                note: String::new(),
            });
            tree.window.reset();
            single.window.reset();
            if a.batch_at.contains(&t) && data.len() >= t {
                pb.suspend(|| eprintln!("{target:?}: batch learners at T = {t}"));
                // The further samples: the stream's next ones, from a copy of the source (the
                // online learners then see the same ones).
                let mut ahead = src.clone();
                let further: Vec<_> = (0..a.updates).map(|_| ahead.next_sample()).collect();
                let ctx = Ctx {
                    a,
                    target,
                    kernel: &kernel,
                    noise_var,
                    test: &test,
                };
                rows.extend(batch_checkpoint(
                    &ctx,
                    &data[..t],
                    &further,
                    &tree,
                    &single,
                )?);
            }
            pb.suspend(|| {
                for r in rows.iter().filter(|r| r.target == target && r.t == t) {
                    eprintln!(
                        "{:?} T={} {:<18} update p50 {:>10.1} µs p99 {:>10.1} µs, predict {:>9.1} µs, nMSE {:.2e}, {:.1} MiB {}",
                        r.target, r.t, r.learner, r.update_p50_us, r.update_p99_us, r.predict_p50_us, r.nmse,
                        r.memory_bytes as f64 / 1048576.0, r.note
                    );
                }
            });
        }
        pb.finish_and_clear();
    }
    write_outputs(a, &rows)?;
    Ok(rows)
}

struct Ctx<'a> {
    a: &'a Args,
    target: Target,
    kernel: &'a lsogp::Kernel,
    noise_var: f64,
    test: &'a TestSet,
}

fn batch_checkpoint(
    ctx: &Ctx<'_>,
    data: &[([f64; 7], [f64; 3])],
    further: &[([f64; 7], [f64; 3])],
    tree: &Online,
    single: &Online,
) -> Result<Vec<Row>> {
    let (a, target, kernel, noise_var, test) =
        (ctx.a, ctx.target, ctx.kernel, ctx.noise_var, ctx.test);
    let t = data.len();
    let x: Vec<[f64; 7]> = data.iter().map(|d| d.0).collect();
    let y: Vec<[f64; 3]> = data.iter().map(|d| d.1).collect();
    let cap = a.memory_mib * 1024 * 1024;
    let mut learners: Vec<(String, Box<dyn Baseline>, String)> = Vec::new();
    let mut rows = Vec::new();
    for (name, need) in state_bytes(t) {
        let skip = |why: String| Row {
            target,
            t,
            learner: name.to_string(),
            update_p50_us: f64::NAN,
            update_p99_us: f64::NAN,
            updates: 0,
            predict_p50_us: f64::NAN,
            nmse: f64::NAN,
            memory_bytes: need,
            ratio_to_lsogp: None,
            note: why,
        };
        if need > cap {
            rows.push(skip(format!(
                "skipped: needs {:.1} GiB > {} MiB",
                need as f64 / 1073741824.0,
                a.memory_mib
            )));
            continue;
        }
        if name == "friedrich" && t > a.friedrich_max_t {
            rows.push(skip(format!(
                "skipped: T > --friedrich-max-t {}",
                a.friedrich_max_t
            )));
            continue;
        }
        let t0 = Instant::now();
        let b: Box<dyn Baseline> = match name {
            "exact GP (refit)" => Box::new(ExactRefit::fit(kernel.clone(), noise_var, &x, &y)?),
            "OGP (full)" => Box::new(FullOgp::fit(kernel.clone(), noise_var, &x, &y, a.updates)?),
            _ => Box::new(Friedrich::fit(kernel.signal_var(), NOISE_STD, &x, &y)),
        };
        learners.push((
            name.to_string(),
            b,
            format!("built in {:.2} s", t0.elapsed().as_secs_f64()),
        ));
    }
    // The further samples, one by one, interleaved with copies of the online learners.
    let mut tree_c = tree.model.clone();
    let mut single_c = single.model.clone();
    let mut h: Vec<hdrhistogram::Histogram<u64>> =
        (0..learners.len()).map(|_| latency_histogram()).collect();
    let (mut ht, mut hs) = (latency_histogram(), latency_histogram());
    let budget = Duration::from_secs_f64(a.refit_budget_s.max(0.0));
    let mut refit_time = Duration::ZERO;
    for (x, y) in further {
        let t0 = Instant::now();
        tree_c.learn(x, y)?;
        record(&mut ht, t0.elapsed());
        let t0 = Instant::now();
        single_c.learn(x, y)?;
        record(&mut hs, t0.elapsed());
        for (i, (name, b, _)) in learners.iter_mut().enumerate() {
            if name.starts_with("exact") && refit_time > budget {
                continue;
            }
            let t0 = Instant::now();
            b.update(x, y)?;
            let d = t0.elapsed();
            record(&mut h[i], d);
            if name.starts_with("exact") {
                refit_time += d;
            }
        }
    }
    let tree_p50 = us(&ht, 0.5);
    rows.push(Row {
        target,
        t,
        learner: format!("{} (same samples)", tree.name),
        update_p50_us: tree_p50,
        update_p99_us: us(&ht, 0.99),
        updates: ht.len(),
        predict_p50_us: f64::NAN,
        nmse: f64::NAN,
        memory_bytes: 0,
        ratio_to_lsogp: Some(1.0),
        note: "a copy of the tree, interleaved with the rows below".into(),
    });
    rows.push(Row {
        target,
        t,
        learner: "SOGP (same samples)".into(),
        update_p50_us: us(&hs, 0.5),
        update_p99_us: us(&hs, 0.99),
        updates: hs.len(),
        predict_p50_us: f64::NAN,
        nmse: f64::NAN,
        memory_bytes: 0,
        ratio_to_lsogp: Some(us(&hs, 0.5) / tree_p50),
        note: String::new(),
    });
    for ((name, mut b, note), hh) in learners.into_iter().zip(h) {
        let (p50, nmse) = eval_baseline(b.as_mut(), test, a.timed_points.min(50))?;
        rows.push(Row {
            target,
            t,
            learner: name,
            update_p50_us: us(&hh, 0.5),
            update_p99_us: us(&hh, 0.99),
            updates: hh.len(),
            predict_p50_us: p50,
            nmse,
            memory_bytes: b.bytes(),
            ratio_to_lsogp: Some(us(&hh, 0.5) / tree_p50),
            note,
        });
    }
    Ok(rows)
}

/// The markdown table of rows.
pub fn table(rows: &[Row]) -> String {
    let mut s = String::from(
        "| target | T | learner | update p50 µs | update p99 µs | updates | predict p50 µs | nMSE | memory MiB | ×LSOGP update | note |\n| --- | ---: | --- | ---: | ---: | ---: | ---: | ---: | ---: | ---: | --- |\n",
    );
    let f = |v: f64| {
        if v.is_nan() {
            "—".to_string()
        } else if v >= 100.0 {
            format!("{v:.0}")
        } else {
            format!("{v:.2}")
        }
    };
    for r in rows {
        s += &format!(
            "| {:?} | {} | {} | {} | {} | {} | {} | {} | {} | {} | {} |\n",
            r.target,
            r.t,
            r.learner,
            f(r.update_p50_us),
            f(r.update_p99_us),
            r.updates,
            f(r.predict_p50_us),
            if r.nmse.is_nan() {
                "—".into()
            } else {
                format!("{:.2e}", r.nmse)
            },
            if r.memory_bytes == 0 {
                "—".into()
            } else {
                format!("{:.1}", r.memory_bytes as f64 / 1048576.0)
            },
            r.ratio_to_lsogp.map_or("—".into(), |v| format!("{v:.1}")),
            r.note
        );
    }
    s
}

fn write_outputs(a: &Args, rows: &[Row]) -> Result<()> {
    std::fs::write(a.out.join("scaling.md"), table(rows))?;
    write_json(&a.out.join("scaling.json"), rows)?;
    for &target in &a.targets {
        let mine: Vec<&Row> = rows
            .iter()
            .filter(|r| r.target == target && !r.learner.contains("same samples"))
            .collect();
        let mut names: Vec<&str> = mine.iter().map(|r| r.learner.as_str()).collect();
        names.dedup();
        names.sort_unstable();
        names.dedup();
        let series = |f: &dyn Fn(&Row) -> f64| -> Vec<(String, Vec<(f64, f64)>)> {
            names
                .iter()
                .map(|n| {
                    let pts = mine
                        .iter()
                        .filter(|r| r.learner == *n)
                        .map(|r| (r.t as f64, f(r)))
                        .filter(|p| p.1.is_finite() && p.1 > 0.0)
                        .collect();
                    (n.to_string(), pts)
                })
                .collect()
        };
        let name = format!("{target:?}").to_lowercase();
        plot::loglog(
            &a.out.join(format!("update-{name}.png")),
            &format!("{name}: update time (p50) vs samples seen"),
            "samples seen T",
            "update [µs]",
            &series(&|r| r.update_p50_us),
        )?;
        plot::loglog(
            &a.out.join(format!("nmse-{name}.png")),
            &format!("{name}: nMSE on held-out points vs samples seen"),
            "samples seen T",
            "nMSE",
            &series(&|r| r.nmse),
        )?;
    }
    Ok(())
}

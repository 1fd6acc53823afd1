//! Run outputs: `iterations.csv`, `summary.json`, `latency.hgrm` and the PNG plots.

use std::io::Write;
use std::path::Path;

use anyhow::{Context, Result};

use crate::plot;
use crate::runner::{Parts, RunResult};

/// Latency percentiles in µs.
#[derive(Debug, Clone, Copy, serde::Serialize, serde::Deserialize, PartialEq)]
pub struct LatencyUs {
    /// Median.
    pub p50: f64,
    /// 90th percentile.
    pub p90: f64,
    /// 99th percentile.
    pub p99: f64,
    /// 99.9th percentile.
    pub p999: f64,
    /// Maximum.
    pub max: f64,
}

impl LatencyUs {
    /// Percentiles of a histogram of nanoseconds.
    pub fn of(h: &hdrhistogram::Histogram<u64>) -> Self {
        let us = |v: u64| v as f64 / 1000.0;
        Self {
            p50: us(h.value_at_quantile(0.5)),
            p90: us(h.value_at_quantile(0.9)),
            p99: us(h.value_at_quantile(0.99)),
            p999: us(h.value_at_quantile(0.999)),
            max: us(h.max()),
        }
    }
}

/// Per-part latency percentiles (see [`crate::runner::Iteration`] for the parts).
#[derive(Debug, Clone, Copy, serde::Serialize, serde::Deserialize, PartialEq)]
pub struct PartsUs {
    /// `learn` (publish over IPC).
    pub learn: LatencyUs,
    /// Waiting for the sample to be learned.
    pub wait: LatencyUs,
    /// The rest of the Jacobian query.
    pub jacobian: LatencyUs,
    /// The controller step.
    pub control: LatencyUs,
}

impl PartsUs {
    /// Percentiles of each part.
    pub fn of(p: &Parts) -> Self {
        Self {
            learn: LatencyUs::of(&p.learn),
            wait: LatencyUs::of(&p.wait),
            jacobian: LatencyUs::of(&p.jacobian),
            control: LatencyUs::of(&p.control),
        }
    }
}

/// `summary.json`.
#[derive(Debug, Clone, serde::Serialize, serde::Deserialize, PartialEq)]
pub struct Summary {
    /// `mecanum` or `arm`.
    pub task: String,
    /// The seed.
    pub seed: u64,
    /// Whether the goal was reached.
    pub reached: bool,
    /// Iterations until the (first) goal was reached, or all iterations run if it was not.
    pub iterations: usize,
    /// Distance to the goal at the end.
    pub final_error: f64,
    /// The goal.
    pub goal: [f64; 3],
    /// Per-iteration time, from taking the sample to applying the control.
    pub latency_us: LatencyUs,
    /// Its parts.
    pub latency_parts_us: PartsUs,
    /// Leaves at the end.
    pub leaves: usize,
    /// Basis points at the end.
    pub basis_points: usize,
    /// Relative Frobenius error of the learned Jacobian at the last answered iteration.
    pub final_jacobian_error: f64,
    /// With a plant change (`--change-at`): the goal that followed it.
    #[serde(skip_serializing_if = "Option::is_none")]
    pub after_change: Option<crate::change::AfterChange>,
    /// The learner's surprise gauge at the end of the run (`lsogp::Surprise`: how well it
    /// predicted its samples, and the forgetting steps it took), if it reports one.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub surprise: Option<lsogp::Surprise>,
}

impl Summary {
    /// `"; after the plant change at iteration N: the next goal reached in M iterations, mean
    /// Jacobian error E"` (empty without a change), for the binaries' one-line reports.
    pub fn change_note(&self) -> String {
        self.after_change.map_or_else(String::new, |c| {
            format!(
                "; after the plant change at iteration {}: the next goal {} in {} iterations, mean Jacobian error {}",
                c.at,
                if c.reached { "reached" } else { "NOT reached" },
                c.iterations,
                c.jacobian_error.map_or("— (no answer)".into(), |e| format!("{e:.3}"))
            )
        })
    }

    /// Summarise a run.
    pub fn of(task: &str, seed: u64, r: &RunResult) -> Self {
        let last = r.iterations.last();
        Self {
            after_change: r.after_change,
            surprise: r.surprise,
            task: task.to_string(),
            seed,
            reached: r.reached,
            iterations: r.first_goal_iterations,
            final_error: r.final_error,
            goal: r.goal.to_array(),
            latency_us: LatencyUs::of(&r.latency),
            latency_parts_us: PartsUs::of(&r.parts),
            leaves: last.map_or(0, |i| i.leaves),
            basis_points: last.map_or(0, |i| i.basis_points),
            final_jacobian_error: r
                .iterations
                .iter()
                .rev()
                .find(|i| i.answered)
                .map_or(f64::NAN, |i| i.jacobian_error),
        }
    }
}

/// Write the histogram in HdrHistogram's standard percentile-distribution text format (what
/// `HistogramLogProcessor` and the HdrHistogram plotter read), values in µs.
pub fn write_hgrm(h: &hdrhistogram::Histogram<u64>, w: &mut impl Write) -> std::io::Result<()> {
    let scale = 1000.0; // ns → µs
    writeln!(
        w,
        "{:>12} {:>14} {:>10} {:>14}\n",
        "Value", "Percentile", "TotalCount", "1/(1-Percentile)"
    )?;
    let mut total = 0u64;
    for v in h.iter_quantiles(5) {
        total += v.count_since_last_iteration();
        let q = v.quantile_iterated_to();
        let value = v.value_iterated_to() as f64 / scale;
        if q < 1.0 {
            writeln!(
                w,
                "{value:12.3} {q:2.12} {total:10} {:14.2}",
                1.0 / (1.0 - q)
            )?;
        } else {
            writeln!(w, "{value:12.3} {q:2.12} {total:10}")?;
        }
    }
    writeln!(
        w,
        "#[Mean    = {:12.3}, StdDeviation   = {:12.3}]",
        h.mean() / scale,
        h.stdev() / scale
    )?;
    writeln!(
        w,
        "#[Max     = {:12.3}, Total count    = {:12}]",
        h.max() as f64 / scale,
        h.len()
    )?;
    writeln!(
        w,
        "#[Buckets = {:12}, SubBuckets     = {:12}]",
        h.buckets(),
        h.distinct_values()
    )?;
    Ok(())
}

/// One row of `iterations.csv`: an [`Iteration`](crate::runner::Iteration) with the state
/// in three columns and the times rounded to nanoseconds.
#[derive(serde::Serialize)]
struct CsvRow {
    iter: usize,
    time: f64,
    s0: f64,
    s1: f64,
    s2: f64,
    distance: f64,
    jacobian_error: f64,
    learn_us: f64,
    wait_us: f64,
    jacobian_us: f64,
    control_us: f64,
    total_us: f64,
    late_us: f64,
    answered: u8,
    goal_index: usize,
    leaves: usize,
    basis_points: usize,
}

/// Write `value` as pretty JSON (with a final newline) to `path`, creating its folder.
pub fn write_json<T: serde::Serialize + ?Sized>(path: &Path, value: &T) -> Result<()> {
    if let Some(dir) = path.parent().filter(|d| !d.as_os_str().is_empty()) {
        std::fs::create_dir_all(dir).with_context(|| format!("cannot create {}", dir.display()))?;
    }
    std::fs::write(path, serde_json::to_string_pretty(value)? + "\n")
        .with_context(|| format!("cannot write {}", path.display()))
}

/// One row of `iterations.csv` (the csv crate writes the header from the row type's fields).
pub fn write_iterations(path: &Path, r: &RunResult) -> Result<()> {
    let mut csv = csv::Writer::from_path(path)
        .with_context(|| format!("cannot create {}", path.display()))?;
    let ns = |us: f64| (us * 1e3).round() / 1e3;
    for i in &r.iterations {
        csv.serialize(CsvRow {
            iter: i.iter,
            time: i.time,
            s0: i.state[0],
            s1: i.state[1],
            s2: i.state[2],
            distance: i.distance,
            jacobian_error: i.jacobian_error,
            learn_us: ns(i.learn_us),
            wait_us: ns(i.wait_us),
            jacobian_us: ns(i.jacobian_us),
            control_us: ns(i.control_us),
            total_us: ns(i.total_us),
            late_us: ns(i.late_us),
            answered: u8::from(i.answered),
            goal_index: i.goal_index,
            leaves: i.leaves,
            basis_points: i.basis_points,
        })?;
    }
    csv.flush()?;
    Ok(())
}

/// Write a histogram to `path` in the `.hgrm` text format ([`write_hgrm`]).
pub fn write_hgrm_file(path: &Path, h: &hdrhistogram::Histogram<u64>) -> Result<()> {
    let mut w = std::io::BufWriter::new(
        std::fs::File::create(path).with_context(|| format!("cannot create {}", path.display()))?,
    );
    write_hgrm(h, &mut w)?;
    w.flush()?;
    Ok(())
}

/// Write the files every run has into `dir` (created if needed): `iterations.csv`,
/// `latency.hgrm` (the whole iteration) and `latency-{learn,wait,jacobian,control}.hgrm`,
/// and with `plots` the PNGs of [`plot::run_plots`]. `summary.json` is the caller's.
pub fn write_common(dir: &Path, task: &str, r: &RunResult, plots: bool) -> Result<()> {
    std::fs::create_dir_all(dir).with_context(|| format!("cannot create {}", dir.display()))?;
    write_iterations(&dir.join("iterations.csv"), r)?;
    write_hgrm_file(&dir.join("latency.hgrm"), &r.latency)?;
    for (name, h) in [
        ("learn", &r.parts.learn),
        ("wait", &r.parts.wait),
        ("jacobian", &r.parts.jacobian),
        ("control", &r.parts.control),
    ] {
        write_hgrm_file(&dir.join(format!("latency-{name}.hgrm")), h)?;
    }
    if plots {
        plot::run_plots(dir, task, r)?;
    }
    Ok(())
}

/// Write every output of an in-process run into `dir` (created if needed).
pub fn write_run(dir: &Path, task: &str, seed: u64, r: &RunResult, plots: bool) -> Result<Summary> {
    write_common(dir, task, r, plots)?;
    let summary = Summary::of(task, seed, r);
    write_json(&dir.join("summary.json"), &summary)?;
    Ok(summary)
}

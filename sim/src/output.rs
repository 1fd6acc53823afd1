//! Run outputs: `iterations.csv`, `summary.json`, `latency.hgrm` and the PNG plots.

use std::io::Write;
use std::path::Path;

use anyhow::{Context, Result};

use crate::plot;
use crate::runner::RunResult;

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

/// `summary.json`.
#[derive(Debug, Clone, serde::Serialize, serde::Deserialize, PartialEq)]
pub struct Summary {
    /// `mecanum` or `arm`.
    pub task: String,
    /// The seed.
    pub seed: u64,
    /// Whether the goal was reached.
    pub reached: bool,
    /// Iterations run (the iteration that reached the goal, if it was reached).
    pub iterations: usize,
    /// Distance to the goal at the end.
    pub final_error: f64,
    /// The goal.
    pub goal: [f64; 3],
    /// Per-iteration time (learn + jacobian + control).
    pub latency_us: LatencyUs,
    /// Leaves at the end.
    pub leaves: usize,
    /// Basis points at the end.
    pub basis_points: usize,
    /// Relative Frobenius error of the learned Jacobian at the last iteration.
    pub final_jacobian_error: f64,
}

impl Summary {
    /// Summarise a run.
    pub fn of(task: &str, seed: u64, r: &RunResult) -> Self {
        let last = r.iterations.last();
        Self {
            task: task.to_string(),
            seed,
            reached: r.reached,
            iterations: r.iterations.len(),
            final_error: r.final_error,
            goal: r.goal.to_array(),
            latency_us: LatencyUs::of(&r.latency),
            leaves: last.map_or(0, |i| i.leaves),
            basis_points: last.map_or(0, |i| i.basis_points),
            final_jacobian_error: last.map_or(f64::NAN, |i| i.jacobian_error),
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

/// Write every output of a run into `dir` (created if needed).
pub fn write_run(dir: &Path, task: &str, seed: u64, r: &RunResult, plots: bool) -> Result<Summary> {
    std::fs::create_dir_all(dir).with_context(|| format!("cannot create {}", dir.display()))?;
    let mut csv = std::io::BufWriter::new(
        std::fs::File::create(dir.join("iterations.csv")).context("iterations.csv")?,
    );
    writeln!(
        csv,
        "iter,time,s0,s1,s2,distance,jacobian_error,learn_us,jacobian_us,control_us,total_us,leaves,basis_points"
    )?;
    for i in &r.iterations {
        writeln!(
            csv,
            "{},{},{},{},{},{},{},{:.3},{:.3},{:.3},{:.3},{},{}",
            i.iter,
            i.time,
            i.state[0],
            i.state[1],
            i.state[2],
            i.distance,
            i.jacobian_error,
            i.learn_us,
            i.jacobian_us,
            i.control_us,
            i.total_us,
            i.leaves,
            i.basis_points
        )?;
    }
    csv.flush()?;
    let summary = Summary::of(task, seed, r);
    std::fs::write(
        dir.join("summary.json"),
        serde_json::to_string_pretty(&summary)? + "\n",
    )?;
    let mut hgrm = std::io::BufWriter::new(std::fs::File::create(dir.join("latency.hgrm"))?);
    write_hgrm(&r.latency, &mut hgrm)?;
    hgrm.flush()?;
    if plots {
        plot::run_plots(dir, task, r)?;
    }
    Ok(summary)
}

//! `lsogp-bench`: end-to-end benchmark harness and data replay for the `lsogp` learner.
//!
//! Subcommands:
//! - `replay` learns a CSV training file one sample at a time, predicts a CSV test file, writes
//!   the predictions, and prints a JSON summary (nMSE, update and predict latency) as its last
//!   line. `--single` runs one SOGP (Algorithm 1), `--exact` the exact batch GP reference.
//! - `fit` fits the kernel's precision (ARD or isotropic), signal variance and noise to a
//!   samples CSV by maximum marginal likelihood (`lsogp::fit`) and writes a complete
//!   parameter TOML that `lsogp-service --config` reads.
//! - `refit` starts `lsogp-service` with a poor kernel and `--fit-after N` under a fixed-rate
//!   stream and a fixed-rate predict client: the predict round trips before, during and after
//!   the fit and the swap (`.hgrm`, a plot), and the nMSE with the fit against without it.
//! - `drift` learns the arm, changes it (longer links, recalibrated joints) and learns on, and
//!   tests on the changed arm: LSOGP and the exact GP on everything and on the post-change
//!   samples only (the baseline a forgetting learner must beat).
//! - `per-leaf` compares one global fit with a fit per leaf region of the split tree (exact
//!   local GPs on the same partition and samples), the paper's per-leaf suggestion.
//! - `stream` streams a synthetic 7-D → 3-D trajectory (10⁶ samples by default) through the
//!   learner and reports per-sample learn / predict / jacobian latency at checkpoints, to show
//!   that the cost per sample stays flat as the stream grows.
//! - `scaling` streams 10³ … 10⁶ samples through LSOGP (nearest and mixture), one SOGP, and,
//!   built in batch at 10³ … 10⁴, the exact GP refit, the full online GP and `friedrich`:
//!   update and predict time, nMSE and memory against T, a table and log-log plots.
//! - `accuracy`: nMSE over the exact GP's for r_max ∈ {100, 200, 400, 800}, exploration and
//!   trajectory streams, with the update time beside it; with `--fit-points N` also with the
//!   hyperparameters fitted on each stream (`--fit-only`: the fits alone, their cost).
//! - `report` runs the three at a size that fits 15 minutes and writes bench/RESULTS.md.
//! - `latency` spawns `lsogp-service` (spin and event) and measures predict, jacobian and
//!   1000-point batch round trips over iceoryx2 at fixed request rates (100 Hz, 1 kHz, 10 kHz,
//!   back to back), idle and while a 1 kHz sample stream is learned, against the same calls in
//!   process; writes `.hgrm` files, a table and percentile plots.
//! - `soak` runs the service under two 1 kHz streams, a 1 kHz query client and a 10 Hz batch
//!   client for a long time, kills it with SIGKILL and restarts it from its snapshot every
//!   minute, and reports drops, probe answers after each restart, RSS and latency.
//! - `journal` runs one service per journal policy (none, `never`, `interval:100`, `always`)
//!   under a 1 kHz stream and a 1 kHz control loop: samples learned per second, the predict
//!   and acknowledgement round trips, and acknowledged ingest rows per second, side by side.
//! - `fairness` saturates one service with batch clients, then with ingest clients, beside a
//!   1 kHz control loop: each client's share of the answers and its wait, and the control
//!   loop's predict round trip against the unloaded one.
//!
//! Timing uses `std::time::Instant` around each call and hdrhistogram for percentiles; paced
//! loads run on `lsogp_sim::clock::Scheduler` (catching up, not skipping); one exact GP
//! (`exact.rs`, faer) is the reference of every comparison (`baselines::ExactRefit` refits
//! it); CSV files are read by `lsogp_service::dataset` and written with the csv crate. Kernel
//! micro-benchmarks are criterion benches in `benches/kernels.rs` (the hand-written symmetric
//! kernels against nalgebra's symmetric calls and faer).

mod accuracy;
mod baselines;
mod data;
mod drift;
mod exact;
mod fairness;
mod fit;
mod invdyn;
mod journal;
mod latency;
mod perleaf;
mod refit;
mod replay;
mod report;
mod scaling;
mod soak;
mod stream;
#[cfg(feature = "zenoh")]
mod zlatency;

use clap::{Parser, Subcommand};

/// Benchmarks and data replay for the lsogp learner.
#[derive(Parser)]
#[command(version, about)]
struct Cli {
    #[command(subcommand)]
    cmd: Cmd,
}

#[derive(Subcommand)]
enum Cmd {
    /// Learn TRAIN.csv sample by sample, predict TEST.csv, write PRED.csv and a JSON summary.
    Replay(replay::Args),
    /// Fit the kernel's precision, signal variance and noise to a samples CSV (maximum
    /// marginal likelihood) and write a parameter TOML for `lsogp-service --config`.
    Fit(fit::Args),
    /// A service with a poor kernel and `--fit-after N` under a fixed-rate stream: predict
    /// round trips before, during and after the fit and swap, and the nMSE it ends with.
    Refit(refit::Args),
    /// A plant that changes under the learner: old samples, then changed ones, tested on the
    /// changed plant, against a fresh model and the exact GP.
    Drift(drift::Args),
    /// Per-leaf hyperparameters against one global fit, on the split tree's partition.
    PerLeaf(perleaf::Args),
    /// Stream a long synthetic trajectory and report per-sample cost at checkpoints.
    Stream(stream::Args),
    /// Spawn lsogp-service and measure predict/jacobian round trips over IPC.
    Latency(latency::Args),
    /// Round trips over Zenoh against iceoryx2, and a Zenoh sample stream (feature `zenoh`).
    #[cfg(feature = "zenoh")]
    ZenohLatency(zlatency::Args),
    /// Update/predict time, nMSE and memory as T grows: LSOGP against SOGP, the exact GP,
    /// the full online GP and friedrich, in one process.
    Scaling(scaling::Args),
    /// nMSE of the bounded learners for several r_max against the exact GP, with update time.
    Accuracy(accuracy::Args),
    /// Run scaling, accuracy and latency at report size and write bench/RESULTS.md.
    Report(report::Args),
    /// The service under load for a long time, killed and restarted from its snapshot:
    /// drops, probe answers, RSS and latency.
    Soak(soak::Args),
    /// What the sample journal costs: learned samples per second, predict and
    /// acknowledgement round trips and ingest throughput, one service per journal policy.
    Journal(journal::Args),
    /// Saturating batch and ingest clients beside a 1 kHz control loop: each client's share
    /// of the answers and its longest wait, and the control loop's predict round trip.
    Fairness(fairness::Args),
}

/// The machine's cores (what an offline fit uses by default).
fn cores() -> usize {
    std::thread::available_parallelism().map_or(1, |n| n.get())
}

fn main() -> anyhow::Result<()> {
    let cli = Cli::parse();
    lsogp_client::quiet_iceoryx2_logs();
    match cli.cmd {
        Cmd::Replay(a) => replay::run(a),
        Cmd::Fit(a) => fit::run(a),
        Cmd::Refit(a) => refit::run(a),
        Cmd::PerLeaf(a) => perleaf::run(a),
        Cmd::Drift(a) => drift::run(a),
        Cmd::Stream(a) => stream::run(a),
        Cmd::Latency(a) => latency::run(a).map(|_| ()),
        #[cfg(feature = "zenoh")]
        Cmd::ZenohLatency(a) => zlatency::run(a),
        Cmd::Scaling(a) => scaling::run(&a).map(|_| ()),
        Cmd::Accuracy(a) => accuracy::run(&a).map(|_| ()),
        Cmd::Report(a) => report::run(&a),
        Cmd::Soak(a) => soak::run(&a),
        Cmd::Journal(a) => journal::run(&a),
        Cmd::Fairness(a) => fairness::run(&a),
    }
}

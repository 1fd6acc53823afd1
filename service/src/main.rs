//! `lsogp-service`: the learner process, and `lsogp-service ctl` for operators.

use std::sync::atomic::AtomicBool;
use std::time::Duration;

use anyhow::{bail, Context, Result};
use clap::{Parser, Subcommand, ValueEnum};
use lsogp::{Estimate, Learner, Params};
use lsogp_client::Client;

/// The LSOGP learner service: owns the model, learns the samples streamed to `NAME/samples`
/// and answers predict/jacobian/stats requests on `NAME/query` over iceoryx2 shared memory.
#[derive(Parser)]
#[command(version, about)]
struct Cli {
    #[command(subcommand)]
    cmd: Option<Cmd>,
    #[command(flatten)]
    serve: ServeArgs,
}

#[derive(clap::Args)]
struct ServeArgs {
    /// Model name N: the service opens N/samples and N/query.
    #[arg(long, default_value = "lsogp")]
    name: String,
    /// Table I preset: `mecanum` (d_x 4, d_y 3, σ_ε 0.05) or `arm` (d_x 7, d_y 3, σ_ε 0.01).
    #[arg(long, value_enum, default_value = "arm", conflicts_with = "config")]
    preset: Preset,
    /// Learner parameters from a TOML file instead of a preset (keys as in `lsogp::Params`,
    /// kebab-case: `input-dim`, `output-dim`, `precision`, `signal-var`, `noise-std`, `nu`,
    /// `r-max`, `max-children`, `prune-after`, `prediction`, …; see service/README.md).
    #[arg(long)]
    config: Option<std::path::PathBuf>,
    /// Waiting strategy: `event` sleeps on an iceoryx2 WaitSet until a client notifies (near
    /// 0 % CPU idle); `spin` busy-polls (lowest latency, takes a core).
    #[arg(long, value_enum, default_value = "event")]
    wait: Wait,
    /// Snapshot file: restored at start if it exists (refused if its dimensions differ from
    /// the preset's), written periodically, on `ctl snapshot` and on SIGINT/SIGTERM.
    #[arg(long)]
    snapshot: Option<std::path::PathBuf>,
    /// Period of the automatic snapshots, seconds (0: only on request and at exit).
    #[arg(long, default_value_t = 10.0)]
    snapshot_every: f64,
    /// Client streams whose progress is kept (read-your-writes, gap counting, snapshots); a
    /// new stream past this many evicts the one that sent least recently.
    #[arg(long, default_value_t = lsogp_service::DEFAULT_MAX_STREAMS,
          value_parser = clap::builder::RangedU64ValueParser::<usize>::new().range(1..))]
    max_streams: usize,
}

#[derive(Clone, Copy, ValueEnum)]
enum Preset {
    Mecanum,
    Arm,
}

#[derive(Clone, Copy, ValueEnum)]
enum Wait {
    /// Sleep until a client notifies the `N/wake` event service.
    Event,
    /// Busy-poll both ports with exponential backoff.
    Spin,
}

#[derive(Subcommand)]
enum Cmd {
    /// Talk to a running service and print JSON.
    Ctl {
        /// Model name of the running service.
        #[arg(long, default_value = "lsogp")]
        name: String,
        /// Timeout of each call, ms.
        #[arg(long, default_value_t = 1000)]
        timeout_ms: u64,
        /// What to do.
        #[command(subcommand)]
        op: CtlOp,
    },
}

#[derive(Subcommand)]
enum CtlOp {
    /// Service statistics.
    Stats,
    /// Forget everything learned.
    Reset,
    /// Write a snapshot now.
    Snapshot,
    /// Predict at a point: comma-separated input.
    Predict {
        /// The input, e.g. `0.1,0.2,0.3,0.4`.
        #[arg(allow_hyphen_values = true)]
        x: String,
    },
    /// Mean, variance and the mean's Jacobian (`d_y × d_x`, row-major) at a point.
    Jacobian {
        /// The input, e.g. `0.1,0.2,0.3,0.4`.
        #[arg(allow_hyphen_values = true)]
        x: String,
    },
}

fn ctl(name: &str, timeout: Duration, op: CtlOp) -> Result<()> {
    let mut c = Client::connect(name, timeout)?;
    let jac = matches!(op, CtlOp::Jacobian { .. });
    match op {
        CtlOp::Stats => {
            let s = c.stats()?;
            let j = serde_json::json!({
                "received": s.received, "learned": s.learned, "rejected": s.rejected,
                "dropped": s.dropped, "duplicates": s.duplicates,
                "evicted_streams": s.evicted_streams,
                "requests": s.requests, "bad_requests": s.bad_requests,
                "leaves": s.leaves, "basis_points": s.basis_points, "depth": s.depth,
                "uptime_s": s.uptime_ns as f64 * 1e-9,
                "input_dim": s.input_dim, "output_dim": s.output_dim,
                "request_us": {
                    "p50": s.request_p50_ns as f64 / 1e3,
                    "p99": s.request_p99_ns as f64 / 1e3,
                    "max": s.request_max_ns as f64 / 1e3,
                },
            });
            println!("{j}");
        }
        CtlOp::Reset => {
            c.reset()?;
            println!("{}", serde_json::json!({"reset": true}));
        }
        CtlOp::Snapshot => {
            c.snapshot()?;
            println!("{}", serde_json::json!({"snapshot": true}));
        }
        CtlOp::Predict { x: text } | CtlOp::Jacobian { x: text } => {
            let x: Vec<f64> = text
                .split(',')
                .map(|v| v.trim().parse::<f64>())
                .collect::<Result<_, _>>()
                .context("x must be comma-separated numbers")?;
            let (dx, dy) = c.dims();
            if x.len() != dx {
                bail!("the running model takes {dx} inputs, got {}", x.len());
            }
            let mut est = Estimate::new(dx, dy);
            if jac {
                c.jacobian(&x, None, &mut est)?;
                println!(
                    "{}",
                    serde_json::json!({"mean": est.mean, "var": est.var, "jacobian": est.jacobian})
                );
            } else {
                c.predict(&x, None, &mut est)?;
                println!("{}", serde_json::json!({"mean": est.mean, "var": est.var}));
            }
        }
    }
    Ok(())
}

fn main() -> Result<()> {
    lsogp_client::quiet_iceoryx2_logs();
    lsogp_service::init_logging();
    let cli = Cli::parse();
    if let Some(Cmd::Ctl {
        name,
        timeout_ms,
        op,
    }) = cli.cmd
    {
        return ctl(&name, Duration::from_millis(timeout_ms), op);
    }
    let a = cli.serve;
    let params = match &a.config {
        Some(path) => {
            let text = std::fs::read_to_string(path)
                .with_context(|| format!("cannot read {}", path.display()))?;
            toml::from_str::<Params>(&text)
                .with_context(|| format!("{}: not a valid learner configuration", path.display()))?
        }
        None => match a.preset {
            Preset::Mecanum => Params::mecanum(),
            Preset::Arm => Params::arm(),
        },
    }
    .check()
    .context("invalid learner parameters")?;
    if !(a.snapshot_every.is_finite() && a.snapshot_every >= 0.0) {
        bail!("--snapshot-every must be a non-negative number of seconds");
    }
    let cfg = lsogp_service::Config {
        name: a.name,
        params,
        snapshot: a.snapshot,
        snapshot_every: (a.snapshot_every > 0.0).then(|| Duration::from_secs_f64(a.snapshot_every)),
        max_streams: a.max_streams,
        wait: match a.wait {
            Wait::Event => lsogp_service::Wait::Event,
            Wait::Spin => lsogp_service::Wait::Spin,
        },
    };
    let stop = AtomicBool::new(false);
    lsogp_service::run(&cfg, &stop)?;
    Ok(())
}

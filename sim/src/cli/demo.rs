//! `lsogp-sim demo`: both tasks, each at two rates, against a learner service this process
//! starts and stops.

use std::path::PathBuf;
use std::time::Duration;

use anyhow::{Context, Result};
use lsogp_client::wire::WaitMode;
use lsogp_client::Client;
use lsogp_sim::clock::SPIN_MARGIN;
use lsogp_sim::demo::ServiceChild;
use lsogp_sim::output::write_json;
use lsogp_sim::runner::Until;
use lsogp_sim::stream::{closed_loop, StreamConfig, StreamSummary};
use lsogp_sim::Plant;

use super::{bar, describe, tables, timeout_for, write_stream};

/// `lsogp-sim demo`.
#[derive(clap::Args)]
pub struct DemoArgs {
    /// Output folder (default: out/demo).
    #[arg(long)]
    out: Option<PathBuf>,
    /// Rate of the first run of each task.
    #[arg(long, default_value_t = 100.0)]
    rate_hz: f64,
    /// Rate of the fast run of each task.
    #[arg(long, default_value_t = 1000.0)]
    fast_rate_hz: f64,
    /// The service's waiting strategy.
    #[arg(long, default_value = "event")]
    wait: WaitMode,
    /// Seed of the runs.
    #[arg(long, default_value_t = 0)]
    seed: u64,
    /// Iteration budget per run (default: the paper's, 250 mecanum and 500 arm); a small
    /// number gives a quick check.
    #[arg(long)]
    max_iterations: Option<usize>,
    /// Skip the PNG plots.
    #[arg(long)]
    no_plots: bool,
}

/// One row of the demo's table.
#[derive(serde::Serialize)]
pub(crate) struct DemoRow {
    pub(crate) run: String,
    pub(crate) summary: StreamSummary,
    pub(crate) paper_iterations: usize,
}

/// `lsogp-sim demo`.
pub fn demo(a: DemoArgs) -> Result<()> {
    let out = a.out.clone().unwrap_or_else(|| PathBuf::from("out/demo"));
    std::fs::create_dir_all(&out).with_context(|| format!("cannot create {}", out.display()))?;
    let exe = std::env::current_exe().context("locating the lsogp-sim binary")?;
    let removed = lsogp_client::cleanup_dead_nodes();
    if removed > 0 {
        eprintln!("removed the iceoryx2 resources of {removed} dead processes");
    }
    let base = format!("lsogp-demo-{}", std::process::id());
    let mut rows: Vec<DemoRow> = Vec::new();
    let mut interrupted = false;
    'plants: for plant in [Plant::Mecanum, Plant::Arm] {
        let name = format!("{base}-{}", plant.name());
        let log = out.join(format!("{}-service.log", plant.name()));
        let mut child = ServiceChild::spawn(&exe, &name, plant, a.wait, &log)?;
        eprintln!(
            "started the {} learner service {name:?} (pid {}, --wait {}, log {})",
            plant.name(),
            child.pid().unwrap_or(0),
            a.wait.name(),
            log.display()
        );
        let mut client = Client::connect(&name, Duration::from_secs(10))
            .with_context(|| format!("the service did not come up; see {}", log.display()))?;
        for rate in [a.rate_hz, a.fast_rate_hz] {
            client.reset().context("resetting the model")?;
            let max_iterations = a
                .max_iterations
                .unwrap_or_else(|| plant.default_max_iterations());
            let cfg = StreamConfig {
                change: None,
                plant,
                rate_hz: rate,
                until: Until::Goal { max_iterations },
                seed: a.seed,
                goal: None,
                timeout: timeout_for(rate, None)?,
                spin: SPIN_MARGIN,
            };
            let pb = bar(max_iterations as u64, true);
            pb.set_message(format!("{} at {rate} Hz", plant.name()));
            let r = closed_loop(&mut client, &cfg, &mut |_| pb.inc(1))?;
            pb.finish_and_clear();
            let label = format!("{}-{}hz", plant.name(), rate);
            let s = write_stream(
                &out.join(&label),
                &r,
                &cfg,
                &name,
                a.wait.name(),
                lsogp_sim::remote::Transport::Ipc,
                !a.no_plots,
            )?;
            eprintln!("{}", describe(&s));
            let stop = s.interrupted;
            rows.push(DemoRow {
                run: label,
                summary: s,
                paper_iterations: plant.default_max_iterations(),
            });
            if stop {
                interrupted = true;
                break 'plants;
            }
        }
        drop(client);
        let status = child.stop(Duration::from_secs(5))?;
        if !status.success() {
            eprintln!(
                "the {} service exited with {status}; see {}",
                plant.name(),
                log.display()
            );
        }
    }
    print!("{}", tables::demo(&rows));
    write_json(&out.join("demo.json"), &rows)?;
    eprintln!(
        "{}plots and summaries in {}",
        if interrupted { "interrupted; " } else { "" },
        out.display()
    );
    Ok(())
}

//! `lsogp-bench report`: `scaling`, `accuracy` and `latency` (spin and event) at sizes that
//! finish within about 15 minutes on the 2-core project machine, written to bench/RESULTS.md
//! with the exact command and the machine, so a later run can be compared line by line.

use std::path::PathBuf;
use std::time::Instant;

use anyhow::Result;

use crate::{accuracy, latency, scaling};

/// Arguments of `report`.
#[derive(clap::Args, Clone, Debug)]
pub struct Args {
    /// The markdown file written.
    #[arg(long, default_value = "bench/RESULTS.md")]
    pub file: PathBuf,
    /// Folder of the tables, plots and histograms (relative links from the file).
    #[arg(long, default_value = "bench/results/report")]
    pub out: PathBuf,
    /// Stream length of the online learners in `scaling`.
    #[arg(long, default_value_t = 100_000)]
    pub max_t: usize,
    /// Samples per stream in `accuracy`.
    #[arg(long, default_value_t = 10_000)]
    pub accuracy_samples: usize,
    /// Skip the IPC latency part (no service binary needed).
    #[arg(long)]
    pub no_latency: bool,
}

fn read(path: &str) -> String {
    std::fs::read_to_string(path).unwrap_or_default()
}

/// The machine: CPU model, cores, memory, kernel.
pub fn machine() -> String {
    let cpu = read("/proc/cpuinfo")
        .lines()
        .find(|l| l.starts_with("model name"))
        .and_then(|l| l.split(':').nth(1))
        .map_or("unknown CPU".to_string(), |s| s.trim().to_string());
    let cores = std::thread::available_parallelism().map_or(0, |n| n.get());
    let mem_kib: u64 = read("/proc/meminfo")
        .lines()
        .find(|l| l.starts_with("MemTotal"))
        .and_then(|l| l.split_whitespace().nth(1))
        .and_then(|v| v.parse().ok())
        .unwrap_or(0);
    let kernel = read("/proc/sys/kernel/osrelease").trim().to_string();
    let virt = if read("/proc/cpuinfo").contains(" hypervisor") {
        ", virtualised"
    } else {
        ""
    };
    format!(
        "{cpu}, {cores} cores{virt}, {:.1} GiB, Linux {kernel}",
        mem_kib as f64 / 1048576.0
    )
}

/// Run everything and write the report.
pub fn run(a: &Args) -> Result<()> {
    let started = Instant::now();
    let command = std::env::args().collect::<Vec<_>>().join(" ");
    let sc = scaling::Args {
        max_t: a.max_t,
        checkpoints: vec![1000, 3000, 10_000, 30_000, 100_000, 300_000, 1_000_000],
        batch_at: vec![1000, 3000, 10_000],
        friedrich_max_t: 3000,
        updates: 20,
        refit_budget_s: 20.0,
        memory_mib: 4096,
        targets: vec![crate::data::Target::Arm, crate::data::Target::Smooth],
        inputs: crate::data::Inputs::Trajectory,
        r_max: 200,
        topology: lsogp::Topology::Tree,
        mixture_k: 4,
        test_points: 1000,
        timed_points: 200,
        seed: 1,
        out: a.out.join("scaling"),
    };
    let scaling_rows = scaling::run(&sc)?;
    let ac = accuracy::Args {
        samples: a.accuracy_samples,
        r_max: vec![100, 200, 400],
        inputs: vec![
            crate::data::Inputs::Exploration,
            crate::data::Inputs::Trajectory,
        ],
        target: vec![
            accuracy::AccuracyTarget::Arm,
            accuracy::AccuracyTarget::InverseDynamics,
        ],
        topology: vec![
            lsogp::Topology::Tree,
            lsogp::Topology::Split,
            lsogp::Topology::Single,
        ],
        split_direction: accuracy::DirectionArg::Widest,
        child_init: accuracy::InitArg::Project,
        overlap: 0.2,
        split_budget: 3,
        min_residual: None,
        nu: None,
        prune_after: None,
        mixture_k: 4,
        max_basis_points: None,
        test_points: 1000,
        fit_points: None,
        fit_only: false,
        fit_threads: None,
        fit_subset: "random".into(),
        seed: 1,
        out: a.out.join("accuracy"),
    };
    let accuracy_rows = accuracy::run(&ac)?;
    let lat_out = a.out.join("latency");
    let lat = if a.no_latency {
        None
    } else {
        Some(latency::run(latency::Args {
            calls: 5000,
            seconds: 2.0,
            warmup: 5000,
            stream_hz: 1000.0,
            rates: vec![100.0, 1000.0, 10_000.0, 0.0],
            out: lat_out.clone(),
            service: None,
            wait: vec!["spin".into(), "event".into()],
        })?)
    };
    let rel = |p: &std::path::Path| -> String {
        let base = a.file.parent().unwrap_or(std::path::Path::new("."));
        p.strip_prefix(base).unwrap_or(p).display().to_string()
    };
    let mut md = String::new();
    md += "# lsogp benchmark report\n\n";
    md += &format!(
        "Written by `{command}` in {:.0} s on {} (one run; numbers are this run's, ratios are taken within it).\n\n",
        started.elapsed().as_secs_f64(),
        machine()
    );
    md += "## Scaling: cost per update as the stream grows\n\n";
    md += &format!(
        "`lsogp-bench scaling --max-t {} --refit-budget-s 20`, control-like trajectories, r_max = 200, mixture of 4. The batch learners are built at T and then take {} samples one by one, interleaved with copies of LSOGP and SOGP on the same samples (the `×LSOGP update` column).\n\n",
        a.max_t, sc.updates
    );
    md += &scaling::table(&scaling_rows);
    for t in ["arm", "smooth"] {
        md += &format!(
            "\n![update time, {t}]({}) ![nMSE, {t}]({})\n",
            rel(&sc.out.join(format!("update-{t}.png"))),
            rel(&sc.out.join(format!("nmse-{t}.png")))
        );
    }
    md += "\n## Accuracy: the price of bounded cost\n\n";
    md += &format!(
        "`lsogp-bench accuracy --samples {} --r-max 100,200,400 --target arm,inverse-dynamics`: the paper's tree (LSOGP), the split tree and one SOGP on the spiral arm's kinematics (exploration, trajectories) and inverse dynamics (interleaved and fresh held-out samples), noise-free targets; the exact GP has the same samples and kernel, its update is one fit on all samples.\n\n",
        a.accuracy_samples
    );
    md += &accuracy::table(&accuracy_rows);
    if let Some(m) = &lat {
        md += "\n## IPC round trips against the same calls in process\n\n`lsogp-bench latency` (arm preset, 5000 samples learned first; a service per wait mode; paced calls sleep between deadlines as a control loop does, and only the call is timed):\n\n";
        md += m;
        for wait in ["spin", "event"] {
            md += &format!(
                "\n![predict percentiles, --wait {wait}]({})\n",
                rel(&lat_out.join(format!("predict-{wait}.png")))
            );
        }
    }
    if let Some(p) = a.file.parent() {
        std::fs::create_dir_all(p)?;
    }
    std::fs::write(&a.file, md)?;
    eprintln!(
        "report written to {} in {:.0} s",
        a.file.display(),
        started.elapsed().as_secs_f64()
    );
    Ok(())
}

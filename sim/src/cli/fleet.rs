//! `lsogp-sim fleet`: K robots closing their own loops at once through one shared model, or
//! through one model each, over iceoryx2 or Zenoh ([`lsogp_sim::fleet`] has the robot's life);
//! with `--spawn` the command starts the learner services itself (one, or K).
//!
//! Robots are threads, each with its own client: to the service they are K robots (own
//! stream ids, own iceoryx2 node or Zenoh session and TCP connection), and one command owns
//! the run, its seeds, its outputs and its table. K processes would add only a launcher.

use std::path::{Path, PathBuf};
use std::time::Duration;

use anyhow::{bail, Context, Result};
use lsogp_sim::demo::{ServiceChild, WaitMode};
use lsogp_sim::fleet::{robot, FleetConfig, Gate, RobotRun};
use lsogp_sim::output::write_json;
use lsogp_sim::remote::Transport;
use lsogp_sim::Plant;

use super::transport::{with_remote, TransportArgs};
use super::{bar, secs, timeout_for, write_stream};

/// Which models the fleet learns with.
#[derive(Debug, Clone, Copy, PartialEq, Eq, clap::ValueEnum, serde::Serialize)]
#[serde(rename_all = "lowercase")]
pub enum Models {
    /// One model for all robots (service NAME).
    Shared,
    /// One model per robot (services NAME-0 … NAME-(K−1)).
    Separate,
    /// Both, one after the other, with the same seeds and goals, and the table side by side.
    Both,
}

/// `lsogp-sim fleet`.
#[derive(clap::Args)]
pub struct FleetArgs {
    /// Which plant every robot is: `mecanum` or `arm`.
    plant: Plant,
    /// K, the number of robots.
    #[arg(long, default_value_t = 4)]
    robots: usize,
    /// The learner service's model name (shared: NAME; separate: NAME-0 … NAME-(K−1)).
    /// With --spawn, the base of the started services' names (default: lsogp-fleet-PID).
    #[arg(long)]
    service: Option<String>,
    #[command(flatten)]
    to: TransportArgs,
    /// Start the learner services as children (`lsogp-sim serve`, the plant's preset; over
    /// Zenoh each listens on a free loopback port), and stop them at the end.
    #[arg(long)]
    spawn: bool,
    /// With --spawn: the services' wait strategy.
    #[arg(long, default_value = "event", requires = "spawn")]
    wait: WaitMode,
    /// `shared`, `separate` or `both`.
    #[arg(long, value_enum, default_value = "both")]
    models: Models,
    /// Iterations per second of every robot.
    #[arg(long, default_value_t = 100.0)]
    rate_hz: f64,
    /// Base seed: robot k of run r has seed + r·K + k (the same in both modes).
    #[arg(long, default_value_t = 0)]
    seed: u64,
    /// Fleet runs per mode (every model is reset before each).
    #[arg(long, default_value_t = 1)]
    runs: usize,
    /// Robot k starts k × this many seconds after robot 0.
    #[arg(long, default_value_t = 1.0)]
    stagger_s: f64,
    /// Each robot's iteration budget (default: 250 mecanum, 500 arm).
    #[arg(long)]
    max_iterations: Option<usize>,
    /// Per-call timeout of the Jacobian query, ms (default: one period, at least 1 ms).
    #[arg(long)]
    timeout_ms: Option<f64>,
    /// Stop sleeping this long before each deadline and yield instead, µs.
    #[arg(long, default_value_t = 100)]
    spin_us: u64,
    /// How long each robot waits for its service at start, s.
    #[arg(long, default_value_t = 10.0)]
    connect_timeout: f64,
    /// Output folder (default: out/fleet-<plant>).
    #[arg(long)]
    out: Option<PathBuf>,
    /// Skip the PNG plots.
    #[arg(long)]
    no_plots: bool,
}

/// One robot's outcome, a row of fleet.json.
#[derive(Debug, Clone, serde::Serialize)]
pub struct FleetRow {
    /// `shared` or `separate`.
    pub models: Models,
    /// The fleet run.
    pub run: usize,
    /// The robot's index k.
    pub robot: usize,
    /// Its seed.
    pub seed: u64,
    /// Its goal.
    pub goal: [f64; 3],
    /// Whether it reached its goal within the budget.
    pub reached: bool,
    /// Iterations to the goal (the budget if not reached).
    pub iterations: usize,
    /// When it started after robot 0, s.
    pub started_after_s: f64,
    /// Iterations without an answer from the model.
    pub model_unavailable_iterations: u64,
    /// Iterations that started more than a period late.
    pub deadline_misses: u64,
    /// Iteration latency p99, µs.
    pub latency_p99_us: f64,
    /// Iteration latency max, µs.
    pub latency_max_us: f64,
}

/// The learner services of one mode: started children (if any) and where robot k goes.
struct Services {
    _children: Vec<ServiceChild>,
    names: Vec<String>,
    to: Vec<TransportArgs>,
}

/// `n` distinct loopback ports free a moment ago (all held open until every one is chosen).
fn free_ports(n: usize) -> Result<Vec<u16>> {
    let held = (0..n)
        .map(|_| std::net::TcpListener::bind("127.0.0.1:0"))
        .collect::<std::io::Result<Vec<_>>>()?;
    held.iter().map(|l| Ok(l.local_addr()?.port())).collect()
}

/// The services of `models` for `a`: started with --spawn, else named after --service.
fn services(a: &FleetArgs, models: Models, base: &str, out: &Path) -> Result<Services> {
    let k = a.robots;
    let names: Vec<String> = match models {
        Models::Shared => vec![base.to_string(); k],
        _ => (0..k).map(|i| format!("{base}-{i}")).collect(),
    };
    if !a.spawn {
        return Ok(Services {
            _children: Vec::new(),
            names,
            to: vec![a.to.clone(); k],
        });
    }
    let exe = std::env::current_exe().context("locating the lsogp-sim binary")?;
    let mut unique: Vec<String> = names.clone();
    unique.dedup();
    let ports = match a.to.transport {
        Transport::Zenoh => free_ports(unique.len())?,
        Transport::Ipc => Vec::new(),
    };
    let (mut children, mut endpoints) = (Vec::new(), Vec::new());
    for (i, name) in unique.iter().enumerate() {
        let mut extra = Vec::new();
        if let Some(p) = ports.get(i) {
            let e = format!("tcp/127.0.0.1:{p}");
            extra = vec!["--zenoh-listen".to_string(), e.clone()];
            endpoints.push(e);
        }
        let log = out.join(format!("{name}.log"));
        let child = ServiceChild::spawn_with(&exe, name, a.plant, a.wait, &log, &extra)?;
        eprintln!(
            "started the learner service {name:?} (pid {}, log {})",
            child.pid().unwrap_or(0),
            log.display()
        );
        children.push(child);
    }
    let to = (0..k)
        .map(|i| TransportArgs {
            transport: a.to.transport,
            connect: match a.to.transport {
                Transport::Ipc => Vec::new(),
                Transport::Zenoh => vec![endpoints[if unique.len() == 1 { 0 } else { i }].clone()],
            },
            zenoh_config: None,
        })
        .collect();
    Ok(Services {
        _children: children,
        names,
        to,
    })
}

/// One fleet run: K threads, robot k connecting to its service and living
/// [`lsogp_sim::fleet::robot`]; robot 0 (shared) or every robot (separate) resets first.
fn one_run(
    svc: &Services,
    cfg: &FleetConfig,
    run: usize,
    shared: bool,
    timeout: Duration,
    pb: &indicatif::ProgressBar,
) -> Vec<Result<RobotRun>> {
    let gate = Gate::new(cfg.robots);
    let progress = || pb.inc(1);
    let results: Vec<Result<RobotRun>> = std::thread::scope(|s| {
        let handles: Vec<_> = (0..cfg.robots)
            .map(|k| {
                // Arrives not ready if dropped before `robot` takes it (a failed connect, a
                // panic), so the others never wait for this robot in vain.
                let ticket = gate.ticket();
                let progress = &progress;
                let (name, to) = (&svc.names[k], &svc.to[k]);
                let rcfg = cfg.robot(run, k);
                let stagger = cfg.stagger;
                // A thread that cannot be started drops its closure, and with it the ticket.
                std::thread::Builder::new().spawn_scoped(s, move || -> Result<RobotRun> {
                    with_remote!(to, name, timeout, |client| {
                        let mut client = client;
                        robot(
                            &mut client,
                            k,
                            &rcfg,
                            stagger,
                            !shared || k == 0,
                            ticket,
                            progress,
                        )
                    })
                })
            })
            .collect();
        handles
            .into_iter()
            .map(|h| match h {
                Ok(h) => h
                    .join()
                    .unwrap_or_else(|_| Err(anyhow::anyhow!("a robot thread panicked"))),
                Err(e) => Err(anyhow::anyhow!("cannot start a robot thread: {e}")),
            })
            .collect()
    });
    results
}

/// `lsogp-sim fleet`.
pub fn fleet(a: FleetArgs) -> Result<()> {
    if a.robots == 0 || a.robots > 64 {
        bail!("--robots must be 1 to 64, got {}", a.robots);
    }
    if a.runs == 0 {
        bail!("--runs must be at least 1");
    }
    if !(a.stagger_s.is_finite() && (0.0..1e6).contains(&a.stagger_s)) {
        bail!(
            "--stagger-s must be a number of seconds ≥ 0, got {}",
            a.stagger_s
        );
    }
    if a.spawn && a.robots > lsogp_client::wire::settings::DEFAULT_MAX_CLIENTS {
        bail!(
            "--spawn starts services for {} clients: at most that many --robots",
            lsogp_client::wire::settings::DEFAULT_MAX_CLIENTS
        );
    }
    if a.to.transport == Transport::Zenoh && !cfg!(feature = "zenoh") {
        bail!("this lsogp-sim was built without the feature zenoh (cargo build -p lsogp-sim --features zenoh)");
    }
    if a.spawn && (!a.to.connect.is_empty() || a.to.zenoh_config.is_some()) {
        bail!("--spawn starts the services on loopback: no --connect or --zenoh-config");
    }
    if !a.spawn {
        a.to.endpoints()?;
    }
    let out = a
        .out
        .clone()
        .unwrap_or_else(|| PathBuf::from("out").join(format!("fleet-{}", a.plant.name())));
    std::fs::create_dir_all(&out).with_context(|| format!("cannot create {}", out.display()))?;
    let base = match (&a.service, a.spawn) {
        (Some(s), _) => s.clone(),
        (None, true) => format!("lsogp-fleet-{}", std::process::id()),
        (None, false) => bail!("--service NAME is needed unless --spawn starts the services"),
    };
    if a.spawn && a.to.transport == Transport::Ipc {
        let removed = lsogp_client::cleanup_dead_nodes();
        if removed > 0 {
            eprintln!("removed the iceoryx2 resources of {removed} dead processes");
        }
    }
    let max_iterations = a
        .max_iterations
        .unwrap_or_else(|| a.plant.default_max_iterations());
    let cfg = FleetConfig {
        plant: a.plant,
        robots: a.robots,
        rate_hz: a.rate_hz,
        seed: a.seed,
        stagger: Duration::from_secs_f64(a.stagger_s),
        max_iterations,
        timeout: timeout_for(a.rate_hz, a.timeout_ms)?,
        spin: Duration::from_micros(a.spin_us),
    };
    let timeout = secs("--connect-timeout", a.connect_timeout)?;
    let modes: &[Models] = match a.models {
        Models::Both => &[Models::Shared, Models::Separate],
        Models::Shared => &[Models::Shared],
        Models::Separate => &[Models::Separate],
    };
    let mut rows = Vec::new();
    let mut errors: Vec<String> = Vec::new();
    let mut interrupted = false;
    'modes: for &models in modes {
        let svc = match services(&a, models, &base, &out) {
            Ok(svc) => svc,
            Err(e) => {
                errors.push(format!("starting the {models:?} services: {e:#}"));
                break 'modes;
            }
        };
        let mode = if models == Models::Shared {
            "shared"
        } else {
            "separate"
        };
        let pb = bar((a.runs * a.robots * max_iterations) as u64, true);
        pb.set_message(format!("{mode} models"));
        for run in 0..a.runs {
            let mut runs = Vec::new();
            for r in one_run(&svc, &cfg, run, models == Models::Shared, timeout, &pb) {
                match r {
                    Ok(r) => runs.push(r),
                    Err(e) => errors.push(format!("{mode} run {run}: {e:#}")),
                }
            }
            for r in &runs {
                let dir = out
                    .join(mode)
                    .join(format!("run-{run}"))
                    .join(format!("robot-{}", r.robot));
                let s = match write_stream(
                    &dir,
                    &r.result,
                    &r.cfg,
                    &svc.names[r.robot],
                    &r.service_wait,
                    a.to.transport,
                    !a.no_plots,
                ) {
                    Ok(s) => s,
                    Err(e) => {
                        errors.push(format!("writing {}: {e:#}", dir.display()));
                        continue;
                    }
                };
                interrupted |= s.interrupted;
                let g = r.cfg.goal.unwrap_or_default();
                rows.push(FleetRow {
                    models,
                    run,
                    robot: r.robot,
                    seed: r.cfg.seed,
                    goal: g.to_array(),
                    reached: s.base.reached,
                    iterations: s.base.iterations,
                    started_after_s: r.started_after.as_secs_f64(),
                    model_unavailable_iterations: s.model_unavailable_iterations,
                    deadline_misses: s.deadline_misses,
                    latency_p99_us: s.base.latency_us.p99,
                    latency_max_us: s.base.latency_us.max,
                });
            }
            if interrupted || !errors.is_empty() {
                break 'modes;
            }
        }
        pb.finish_and_clear();
    }
    let table = super::tables::fleet(
        &format!(
            "{} × {} at {} Hz over {}, {} run(s), robot k starts k × {} s after robot 0; iterations to the goal (the budget if missed)",
            a.robots,
            a.plant.name(),
            a.rate_hz,
            a.to.transport,
            a.runs,
            a.stagger_s
        ),
        a.robots,
        &rows,
    );
    print!("{table}");
    write_json(
        &out.join("fleet.json"),
        &serde_json::json!({
            "plant": a.plant.name(), "robots": a.robots, "transport": a.to.transport,
            "rate_hz": a.rate_hz, "runs": a.runs, "stagger_s": a.stagger_s,
            "max_iterations": max_iterations, "seed": a.seed, "interrupted": interrupted,
            "errors": errors, "rows": rows,
        }),
    )?;
    std::fs::write(out.join("fleet.md"), &table)?;
    eprintln!(
        "{}outputs in {}",
        if interrupted { "interrupted; " } else { "" },
        out.display()
    );
    if !errors.is_empty() {
        bail!("the fleet stopped: {}", errors.join("; "));
    }
    Ok(())
}

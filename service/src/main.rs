//! `lsogp-service`: the learner process, and `lsogp-service ctl` for operators.

use std::sync::atomic::AtomicBool;
use std::time::Duration;

use anyhow::{bail, Context, Result};
use clap::{Parser, Subcommand, ValueEnum};
use lsogp::{Estimate, Learner, Params};
use lsogp_client::wire::WaitMode;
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
    /// When a restored snapshot's parameters differ from `--config`'s (refused by default,
    /// naming each key): rebuild the model under `--config` from the snapshot's reservoir of
    /// raw samples, keeping each stream's progress.
    #[arg(long, requires = "config", conflicts_with = "snapshot_wins")]
    config_wins: bool,
    /// When a restored snapshot's parameters differ from `--config`'s: keep the snapshot's.
    #[arg(long, requires = "config")]
    snapshot_wins: bool,
    /// Memory budget of the model in basis points (every leaf's together): at the budget the
    /// model makes room by merging its coldest leaf into its sibling (TOML `reclaim`), so it
    /// keeps learning new regions in bounded memory. 0: unbounded. Default: the TOML's
    /// `max-basis-points` if it sets one, else 35 000 (at `r_max = 200` and the arm preset,
    /// a model of at most 224 MiB; see service/README.md); the paper's tree
    /// (`topology = "tree"`) takes no budget. A model restored from a snapshot keeps the
    /// budget it was saved with (a warning says so when it differs).
    #[arg(long, value_name = "N")]
    max_basis_points: Option<usize>,
    /// Waiting strategy: `event` sleeps on an iceoryx2 WaitSet until a client notifies (near
    /// 0 % CPU idle); `spin` busy-polls (lowest latency, takes a core).
    #[arg(long, default_value = "event")]
    wait: WaitMode,
    /// Snapshot file: restored at start if it exists (refused if its dimensions differ from
    /// the preset's), written periodically, on `ctl snapshot` and on SIGINT/SIGTERM.
    #[arg(long)]
    snapshot: Option<std::path::PathBuf>,
    /// The sample journal's folder: every sample accepted is appended there before it is
    /// learned, and a restart replays what the last snapshot does not hold (default, with
    /// `--snapshot PATH`: `PATH.journal`; the `--config` key `journal` sets it too, the flag
    /// wins). Needs `--snapshot`.
    #[arg(long, value_name = "DIR", requires = "snapshot")]
    journal: Option<std::path::PathBuf>,
    /// When the journal is flushed to disk, and so when acknowledgements (ingest answers,
    /// `min_learned_seq` answers) are sent: `always` (after each flush, one flush covering
    /// every record appended before it), `interval:MS` (every MS milliseconds, 1–60000),
    /// `never` (once written to the kernel: a service crash loses nothing acknowledged, a
    /// machine crash what the kernel had not written). Default `interval:100`; the `--config` key
    /// `journal-fsync` sets it too, the flag wins.
    #[arg(long, value_name = "POLICY",
          value_parser = str::parse::<lsogp_service::journal::Fsync>)]
    journal_fsync: Option<lsogp_service::journal::Fsync>,
    /// Start despite a corrupt journal: keep the records before the bad one and move the
    /// rest aside (`SEGMENT.seg.corrupt-OFFSET`, never deleted).
    #[arg(long)]
    journal_recover: bool,
    /// No journal beside the snapshot: a crash loses what was learned since the last
    /// snapshot, and acknowledgements are sent once the samples are learned.
    #[arg(long, conflicts_with_all = ["journal", "journal_recover"])]
    no_journal: bool,
    /// Period of the automatic snapshots, seconds (0: only on request and at exit).
    #[arg(long, default_value_t = 10.0)]
    snapshot_every: f64,
    /// Client streams whose progress is kept (read-your-writes, gap counting, snapshots); a
    /// new stream past this many evicts the one that sent least recently.
    #[arg(long, default_value_t = lsogp_service::DEFAULT_MAX_STREAMS,
          value_parser = clap::builder::RangedU64ValueParser::<usize>::new().range(1..))]
    max_streams: usize,
    /// Clients that may stream and query at once: publishers on N/samples, clients on
    /// N/query, N/batch and N/ingest (`ctl` has 2 slots of its own beyond them). The next
    /// client fails to connect with "the service accepts at most …".
    #[arg(long, default_value_t = lsogp_client::wire::settings::DEFAULT_MAX_CLIENTS,
          value_parser = clap::builder::RangedU64ValueParser::<usize>::new().range(1..=4096))]
    max_clients: usize,
    /// Fit the kernel's precision, signal variance and noise (maximum marginal likelihood)
    /// once N samples have been learned, on a helper thread, then rebuild the model with the
    /// fitted parameters from the reservoir and swap it in; the configured parameters serve
    /// until then. Skipped when the restored snapshot's parameters were already fitted.
    #[arg(long, value_name = "N",
          value_parser = clap::builder::RangedU64ValueParser::<u64>::new().range(2..))]
    fit_after: Option<u64>,
    /// Raw samples kept for fits (a uniform sample of everything learned; 0: none, and no
    /// fit is possible).
    #[arg(long, default_value_t = lsogp_service::refit::DEFAULT_RESERVOIR,
          value_parser = clap::builder::RangedU64ValueParser::<usize>::new().range(0..=1_000_000))]
    reservoir: usize,
    /// Samples of the reservoir a fit uses at most (its time grows with the cube, its memory
    /// with the square: about 1.4 GB at the maximum, 5000; a fit that would not fit in the
    /// memory left is refused, `Failed`). Larger fits: `lsogp-bench fit` offline.
    #[arg(long, default_value_t = lsogp::fit::FitSettings::default().max_points,
          value_parser = clap::builder::RangedU64ValueParser::<usize>::new()
              .range(2..=lsogp_service::refit::MAX_FIT_POINTS as u64))]
    fit_points: usize,
    /// Fit one precision for all inputs instead of one per input (ARD).
    #[arg(long)]
    fit_isotropic: bool,
    /// Fit one noise level for all outputs instead of one per output.
    #[arg(long)]
    fit_shared_noise: bool,
    /// Serve over Zenoh too, listening on this endpoint (`tcp/HOST:PORT`; repeatable):
    /// `lsogp/N/samples`, `lsogp/N/query` and `lsogp/N/batch` (README.md, "Beyond one machine").
    #[cfg(feature = "zenoh")]
    #[arg(long, value_name = "ENDPOINT")]
    zenoh_listen: Vec<String>,
    /// Serve over Zenoh too, connecting to this endpoint (a router or a peer; repeatable).
    #[cfg(feature = "zenoh")]
    #[arg(long, value_name = "ENDPOINT")]
    zenoh_connect: Vec<String>,
    /// A full Zenoh configuration (JSON5: access control, scouting, …); the endpoints above,
    /// when given, replace its own.
    #[cfg(feature = "zenoh")]
    #[arg(long, value_name = "FILE.json5")]
    zenoh_config: Option<std::path::PathBuf>,
}

impl ServeArgs {
    /// The Zenoh settings, if any was given.
    fn zenoh(&self) -> Option<lsogp_client::Endpoints> {
        #[cfg(feature = "zenoh")]
        {
            let e = lsogp_client::Endpoints {
                listen: self.zenoh_listen.clone(),
                connect: self.zenoh_connect.clone(),
                config: self.zenoh_config.clone(),
            };
            (!e.is_empty()).then_some(e)
        }
        #[cfg(not(feature = "zenoh"))]
        None
    }
}

#[derive(Clone, Copy, ValueEnum)]
enum Preset {
    Mecanum,
    Arm,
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
        /// Reach the service over Zenoh at this endpoint (`tcp/HOST:PORT`) instead of
        /// iceoryx2 (stats, predict, jacobian, snapshot, reset).
        #[cfg(feature = "zenoh")]
        #[arg(long, value_name = "ENDPOINT")]
        zenoh_connect: Option<String>,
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
    /// Refit the hyperparameters on the service's reservoir now (on its helper thread; the
    /// parameters in force serve until the rebuilt model is swapped in: see `params`).
    Fit,
    /// The parameters in force as JSON (the TOML's keys, plus `"fitted": true|false`).
    Params,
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
    /// Learn a recorded log, every row acknowledged (nothing dropped), and print the counts
    /// and the rate.
    Learn {
        /// CSV with a header row `x0,…,x{d-1},y0,…,y{m-1}` (the bench's format), one sample
        /// per row.
        #[arg(long)]
        data: std::path::PathBuf,
        /// Rows per request (at most 1024).
        #[arg(long, default_value_t = 256,
              value_parser = clap::builder::RangedU64ValueParser::<usize>::new().range(1..=1024))]
        rows: usize,
        /// Skip the first N data rows (those an earlier run acknowledged, as its error said)
        /// and learn the rest.
        #[arg(long, value_name = "N", default_value_t = 0)]
        resume_from: u64,
        /// Send rows as they are read, without reading the whole file first (for files too
        /// large to read twice): a bad row then stops the run after the rows before it were
        /// learned, and the error says how to resume.
        #[arg(long)]
        stream: bool,
    },
}

/// What `ctl learn` was asked to do.
struct LearnJob<'a> {
    path: &'a std::path::Path,
    rows: usize,
    resume_from: u64,
    stream: bool,
}

/// `ctl learn`'s first pass (unless `--stream`): every row of the file is read and checked
/// before the first is sent, so a bad row sends nothing. Returns the data rows.
fn validate_file(path: &std::path::Path) -> Result<u64> {
    let mut r = lsogp_service::dataset::SamplesCsv::open(path, false)?;
    let (mut xs, mut ys, mut n) = (Vec::new(), Vec::new(), 0u64);
    while r
        .next_row(&mut xs, &mut ys)
        .with_context(|| format!("{}: nothing was sent", path.display()))?
    {
        xs.clear();
        ys.clear();
        n += 1;
    }
    Ok(n)
}

/// `ctl learn`: read the file a block of rows at a time and learn each block acknowledged.
fn ctl_learn(c: &mut Client, job: &LearnJob<'_>) -> Result<serde_json::Value> {
    let (path, rows) = (job.path, job.rows);
    let file_rows = if job.stream {
        None
    } else {
        Some(validate_file(path)?)
    };
    if let Some(n) = file_rows {
        if job.resume_from > n {
            bail!(
                "--resume-from {} is past the end of {} ({n} data rows)",
                job.resume_from,
                path.display()
            );
        }
    }
    // Non-finite values are passed on: the service refuses and counts them.
    let mut r = lsogp_service::dataset::SamplesCsv::open(path, false)?;
    let (dx, dy) = r.dims();
    let (mdx, mdy) = c.dims();
    if (dx, dy) != (mdx, mdy) {
        bail!(
            "{} has {dx} inputs and {dy} outputs, the running model takes {mdx} and {mdy}",
            path.display()
        );
    }
    let (mut xs, mut ys) = (Vec::with_capacity(rows * dx), Vec::with_capacity(rows * dy));
    let mut total = lsogp_client::IngestReport::default();
    let skip = job.resume_from;
    let start = std::time::Instant::now();
    // Adds a report to the total; returns the rows acknowledged so far.
    let mut add = |rep: &lsogp_client::IngestReport| {
        total.rows += rep.rows;
        total.learned += rep.learned;
        total.rejected += rep.rejected;
        total.duplicates += rep.duplicates;
        total.resent += rep.resent;
        if rep.learned_total > 0 {
            total.learned_total = rep.learned_total;
        }
        total.rows
    };
    // One block, resumed after a request that got no answer (its rows keep their seqs, so
    // none is learned twice), at most three times.
    // Returns the rows acknowledged so far.
    let mut flush = |c: &mut Client, xs: &mut Vec<f64>, ys: &mut Vec<f64>| -> Result<u64> {
        let (mut done, mut resumes) = (0usize, 0u32);
        while done * dx < xs.len() {
            match c.learn_batch(&xs[done * dx..], &ys[done * dy..]) {
                Ok(rep) => {
                    add(&rep);
                    break;
                }
                Err(lsogp_client::ClientError::IngestIncomplete { report, cause })
                    if resumes < 3 && matches!(*cause, lsogp_client::ClientError::Timeout(_)) =>
                {
                    add(&report);
                    done += report.rows as usize;
                    resumes += 1;
                }
                Err(e) => {
                    let acked = match &e {
                        lsogp_client::ClientError::IngestIncomplete { report, .. } => add(report),
                        _ => add(&lsogp_client::IngestReport::default()),
                    };
                    let done = skip + acked;
                    return Err(anyhow::Error::new(e).context(format!(
                        "the first {done} data rows of {} were acknowledged (learned, \
                         rejected or duplicates); run again with --resume-from {done} to learn \
                         the rest without learning those twice",
                        path.display()
                    )));
                }
            }
        }
        xs.clear();
        ys.clear();
        Ok(add(&lsogp_client::IngestReport::default()))
    };
    let mut read = 0u64;
    loop {
        let whole = (xs.len(), ys.len());
        let more = match r.next_row(&mut xs, &mut ys) {
            Ok(more) => more,
            Err(e) => {
                // The bad row's values read before its bad field are not sent.
                xs.truncate(whole.0);
                ys.truncate(whole.1);
                // Only with --stream (the file was checked first otherwise): what was
                // acknowledged before the bad row, and how to go on.
                let done = skip + flush(c, &mut xs, &mut ys)?;
                return Err(anyhow::Error::new(e).context(format!(
                    "the first {done} data rows of {} were acknowledged; fix the row and run \
                     again with --resume-from {done}",
                    path.display()
                )));
            }
        };
        if !more {
            break;
        }
        read += 1;
        if read <= skip {
            xs.clear();
            ys.clear();
            continue;
        }
        if xs.len() == rows * dx {
            flush(c, &mut xs, &mut ys)?;
        }
    }
    flush(c, &mut xs, &mut ys)?;
    let secs = start.elapsed().as_secs_f64();
    Ok(serde_json::json!({
        "skipped": skip.min(read),
        "rows": total.rows, "learned": total.learned, "rejected": total.rejected,
        "duplicates": total.duplicates, "resent": total.resent,
        "learned_total": total.learned_total,
        "seconds": secs, "rows_per_s": total.rows as f64 / secs.max(1e-9),
    }))
}

fn ctl(name: &str, timeout: Duration, op: CtlOp) -> Result<()> {
    // A control connection: it publishes nothing and has slots of its own, so it works while
    // every client slot is taken.
    let mut c = Client::connect_control(name, timeout)?;
    let jac = matches!(op, CtlOp::Jacobian { .. });
    match op {
        CtlOp::Learn {
            data,
            rows,
            resume_from,
            stream,
        } => {
            let job = LearnJob {
                path: &data,
                rows,
                resume_from,
                stream,
            };
            println!("{}", ctl_learn(&mut c, &job)?)
        }
        CtlOp::Stats => println!("{}", stats_json(&c.stats()?)),
        CtlOp::Reset => {
            c.reset()?;
            println!("{}", serde_json::json!({"reset": true}));
        }
        CtlOp::Snapshot => {
            c.snapshot()?;
            println!("{}", serde_json::json!({"snapshot": true}));
        }
        CtlOp::Fit => {
            c.fit()?;
            println!("{}", serde_json::json!({"fit_started": true}));
        }
        CtlOp::Params => println!("{}", c.params_json()?),
        CtlOp::Predict { x: text } | CtlOp::Jacobian { x: text } => {
            println!("{}", ctl_point(&mut c, jac, &text)?)
        }
    }
    Ok(())
}

/// The longest `--snapshot-every`: a day.
const MAX_SNAPSHOT_EVERY_S: f64 = 86_400.0;

/// The service's own keys in a `--config` file, beside the learner's parameters.
#[derive(Debug, Default, PartialEq)]
struct JournalKeys {
    /// `journal = "DIR"`.
    dir: Option<std::path::PathBuf>,
    /// `journal-fsync = "always" | "interval:MS" | "never"`.
    fsync: Option<lsogp_service::journal::Fsync>,
}

/// Read `journal` and `journal-fsync` from a config file's keys, refusing a bad value by key
/// and value.
fn journal_keys(keys: &toml::Table) -> Result<JournalKeys> {
    let text = |key: &str| -> Result<Option<&str>> {
        keys.get(key)
            .map(|v| {
                v.as_str()
                    .with_context(|| format!("key {key} = {v}: must be a string"))
            })
            .transpose()
    };
    let dir = text("journal")?.map(std::path::PathBuf::from);
    let fsync = text("journal-fsync")?
        .map(|s| {
            s.parse::<lsogp_service::journal::Fsync>()
                .map_err(|e| anyhow::anyhow!("key journal-fsync = \"{s}\": {e}"))
        })
        .transpose()?;
    Ok(JournalKeys { dir, fsync })
}

/// The journal the service keeps: beside `--snapshot` unless `--journal` or the config's
/// `journal` says where, flushed under `--journal-fsync`, else the config's
/// `journal-fsync`, else `interval:100`; none without `--snapshot` or with `--no-journal`.
fn journal_config(
    a: &ServeArgs,
    toml_journal: JournalKeys,
) -> Result<Option<lsogp_service::JournalConfig>> {
    if let (Some(d), None) = (&toml_journal.dir, &a.snapshot) {
        bail!(
            "key journal = \"{}\" needs --snapshot (the journal holds what the snapshot does not)",
            d.display()
        );
    }
    let dir = a.journal.as_ref().or(toml_journal.dir.as_ref());
    Ok(match (&a.snapshot, dir, a.no_journal) {
        (Some(_), _, true) | (None, _, _) => None,
        (Some(snap), dir, false) => {
            let mut j = lsogp_service::JournalConfig::beside(snap);
            if let Some(d) = dir {
                j.dir = d.clone();
            }
            j.fsync = a
                .journal_fsync
                .or(toml_journal.fsync)
                .unwrap_or(lsogp_service::journal::DEFAULT_FSYNC);
            j.recover = a.journal_recover;
            Some(j)
        }
    })
}

/// The model's budget: `--max-basis-points` if given, else the TOML's if it sets one, else
/// [`lsogp_service::DEFAULT_MAX_BASIS_POINTS`] (none on the paper's tree, which takes none).
fn resolve_budget(params: &Params, flag: Option<usize>, in_toml: bool) -> usize {
    match flag {
        Some(n) => n,
        None if in_toml => params.max_basis_points,
        None if params.topology == lsogp::Topology::Tree => {
            tracing::warn!(
                "the paper's tree (topology \"tree\") takes no memory budget: the model's memory grows with the regions it visits"
            );
            0
        }
        None => lsogp_service::DEFAULT_MAX_BASIS_POINTS,
    }
}

/// `ctl stats`'s JSON (the same over every transport).
fn stats_json(s: &lsogp_client::wire::WireStats) -> serde_json::Value {
    serde_json::json!({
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
        "surprise": {
            "recent": s.surprise_recent, "long": s.surprise_long,
            "last": s.surprise_last, "worst_leaf": s.surprise_worst_leaf,
            "surprised_leaves": s.surprised_leaves,
            "forgetting_steps": s.forgetting_steps,
            "model_forgets": s.model_forgets,
        },
        "budget": {
            "max_basis_points": s.max_basis_points,
            "basis_points": s.basis_points,
            "reclaimed": s.reclaimed,
            "reclaimed_points": s.reclaimed_points,
        },
        "journal": {
            "bytes": s.journal_bytes,
            "records": s.journal_records,
            "fsyncs": s.journal_fsyncs,
            "fsync_p99_us": s.journal_fsync_p99_ns as f64 / 1e3,
            "since_fsync_ms": (s.journal_since_fsync_ns != u64::MAX)
                .then(|| s.journal_since_fsync_ns as f64 / 1e6),
        },
        "snapshots": {
            "written": s.snapshots,
            "stall_us": {
                "p50": s.snapshot_stall_p50_ns as f64 / 1e3,
                "p99": s.snapshot_stall_p99_ns as f64 / 1e3,
                "max": s.snapshot_stall_max_ns as f64 / 1e3,
            },
        },
    })
}

/// `ctl predict X` / `ctl jacobian X` through any learner: parse `text`, query, the JSON.
fn ctl_point<L: Learner>(c: &mut L, jac: bool, text: &str) -> Result<serde_json::Value>
where
    L::QueryError: Send + Sync,
{
    let x: Vec<f64> = text
        .split(',')
        .map(|v| v.trim().parse::<f64>())
        .collect::<Result<_, _>>()
        .context("x must be comma-separated numbers")?;
    let (dx, dy) = (c.input_dim(), c.output_dim());
    if x.len() != dx {
        bail!("the running model takes {dx} inputs, got {}", x.len());
    }
    let mut est = Estimate::new(dx, dy);
    Ok(if jac {
        c.jacobian(&x, None, &mut est)?;
        serde_json::json!({"mean": est.mean, "var": est.var, "jacobian": est.jacobian})
    } else {
        c.predict(&x, None, &mut est)?;
        serde_json::json!({"mean": est.mean, "var": est.var})
    })
}

/// `ctl --zenoh-connect ENDPOINT`: the same answers over Zenoh (stats, predict, jacobian,
/// snapshot, reset).
#[cfg(feature = "zenoh")]
fn ctl_zenoh(name: &str, endpoint: &str, timeout: Duration, op: CtlOp) -> Result<()> {
    let endpoints = lsogp_client::Endpoints::connect(endpoint);
    let mut c = lsogp_client::ZenohClient::connect(name, &endpoints, timeout)?;
    match op {
        CtlOp::Stats => println!("{}", stats_json(&c.stats()?)),
        CtlOp::Reset => {
            c.reset()?;
            println!("{}", serde_json::json!({"reset": true}));
        }
        CtlOp::Snapshot => {
            c.snapshot()?;
            println!("{}", serde_json::json!({"snapshot": true}));
        }
        CtlOp::Predict { x } => println!("{}", ctl_point(&mut c, false, &x)?),
        CtlOp::Jacobian { x } => println!("{}", ctl_point(&mut c, true, &x)?),
        CtlOp::Fit | CtlOp::Params | CtlOp::Learn { .. } => {
            bail!("over Zenoh, ctl answers stats, predict, jacobian, snapshot and reset")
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
        #[cfg(feature = "zenoh")]
        zenoh_connect,
    }) = cli.cmd
    {
        #[cfg(feature = "zenoh")]
        if let Some(endpoint) = zenoh_connect {
            return ctl_zenoh(&name, &endpoint, Duration::from_millis(timeout_ms), op);
        }
        return ctl(&name, Duration::from_millis(timeout_ms), op);
    }
    let a = cli.serve;
    let (mut params, budget_in_toml, toml_journal) = match &a.config {
        Some(path) => {
            let text = std::fs::read_to_string(path)
                .with_context(|| format!("cannot read {}", path.display()))?;
            let read = lsogp::config::params_from_toml(&text, &["journal", "journal-fsync"], None)
                .with_context(|| {
                    format!("{}: not a valid learner configuration", path.display())
                })?;
            let journal =
                journal_keys(&read.extra).with_context(|| format!("{}", path.display()))?;
            let budget_given = read.given.iter().any(|k| k == "max-basis-points");
            (read.params, budget_given, journal)
        }
        None => match a.preset {
            Preset::Mecanum => (Params::mecanum(), false, JournalKeys::default()),
            Preset::Arm => (Params::arm(), false, JournalKeys::default()),
        },
    };
    params.max_basis_points = resolve_budget(&params, a.max_basis_points, budget_in_toml);
    let params = params.check().context("invalid learner parameters")?;
    if a.fit_after.is_some() && a.reservoir < 2 {
        bail!("--fit-after needs a reservoir of at least 2 samples (--reservoir)");
    }
    let snapshot_every = match Duration::try_from_secs_f64(a.snapshot_every) {
        Ok(d) if a.snapshot_every <= MAX_SNAPSHOT_EVERY_S => (!d.is_zero()).then_some(d),
        _ => bail!(
            "--snapshot-every {}: must be a number of seconds from 0 to {MAX_SNAPSHOT_EVERY_S}",
            a.snapshot_every
        ),
    };
    let zenoh = a.zenoh();
    let journal = journal_config(&a, toml_journal)?;
    let on_mismatch = a.config.is_some().then_some(if a.config_wins {
        lsogp_service::OnMismatch::ConfigWins
    } else if a.snapshot_wins {
        lsogp_service::OnMismatch::SnapshotWins
    } else {
        lsogp_service::OnMismatch::Refuse
    });
    let cfg = lsogp_service::Config {
        journal,
        on_mismatch,
        zenoh,
        name: a.name,
        params,
        snapshot: a.snapshot,
        snapshot_every,
        max_streams: a.max_streams,
        capacity: lsogp_client::wire::settings::Capacity {
            max_clients: a.max_clients,
        },
        wait: a.wait,
        fit: lsogp_service::FitConfig {
            after: a.fit_after,
            reservoir: a.reservoir,
            settings: lsogp::fit::FitSettings {
                max_points: a.fit_points,
                ard: !a.fit_isotropic,
                noise_per_output: !a.fit_shared_noise,
                ..Default::default()
            },
        },
    };
    let stop = AtomicBool::new(false);
    lsogp_service::run(&cfg, &stop)?;
    Ok(())
}

#[cfg(test)]
mod tests {
    #![allow(clippy::unwrap_used, clippy::expect_used)]
    use super::*;
    use lsogp_service::journal::Fsync;

    fn keys(text: &str) -> Result<JournalKeys> {
        journal_keys(&toml::from_str::<toml::Table>(text).unwrap())
    }

    #[test]
    fn journal_keys_are_read_from_the_config_and_bad_values_refused_by_key_and_value() {
        assert_eq!(keys("r-max = 50").unwrap(), JournalKeys::default());
        let k = keys("journal = \"/tmp/j\"\njournal-fsync = \"always\"").unwrap();
        assert_eq!(k.dir, Some("/tmp/j".into()));
        assert_eq!(k.fsync, Some(Fsync::Always));
        assert_eq!(
            keys("journal-fsync = \"interval:250\"").unwrap().fsync,
            Some(Fsync::Interval(Duration::from_millis(250)))
        );
        for (text, key, value) in [
            (
                "journal-fsync = \"sometimes\"",
                "journal-fsync",
                "sometimes",
            ),
            (
                "journal-fsync = \"interval:0\"",
                "journal-fsync",
                "interval:0",
            ),
            ("journal-fsync = 100", "journal-fsync", "100"),
            ("journal = 3", "journal", "3"),
        ] {
            let e = format!("{:#}", keys(text).unwrap_err());
            assert!(e.contains(key) && e.contains(value), "{text}: {e}");
        }
    }
}

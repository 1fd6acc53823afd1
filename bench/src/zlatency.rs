//! `lsogp-bench zenoh-latency` (feature `zenoh`): the service over Zenoh against iceoryx2 on
//! one machine. One `lsogp-service --wait spin --zenoh-listen tcp/127.0.0.1:PORT` child, a
//! warm-up through the acknowledged ingest, then predict and jacobian round trips over each
//! transport, paced (100 Hz, 1 kHz) and back to back; and the rate a Zenoh sample stream
//! sustains, published back to back, with nothing dropped. Writes `.hgrm` files,
//! `zenoh-latency.json` and `zenoh-latency.md`.

use std::path::PathBuf;
use std::process::{Command, Stdio};
use std::time::{Duration, Instant};

use anyhow::{Context, Result};
use lsogp::{Estimate, Learner};
use lsogp_client::{Client, Endpoints, ZenohClient};
use lsogp_sim::output::LatencyUs;

use crate::latency::{service_exe, time_calls_at, warm_up, write_hgrm, Child9};
use crate::stream::Trajectory;

/// Arguments of `zenoh-latency`.
#[derive(clap::Args)]
pub struct Args {
    /// Calls per row.
    #[arg(long, default_value_t = 5000)]
    calls: usize,
    /// Samples learned before timing (through the acknowledged ingest).
    #[arg(long, default_value_t = 5000)]
    warmup: usize,
    /// Rates, Hz (0 = back to back).
    #[arg(long, value_delimiter = ',', default_value = "100,1000,0")]
    rates: Vec<f64>,
    /// Samples of the back-to-back Zenoh stream.
    #[arg(long, default_value_t = 100_000)]
    stream_samples: u64,
    /// Loopback TCP port of the service's Zenoh listener (0: one the OS picks).
    #[arg(long, default_value_t = 0)]
    port: u16,
    /// The lsogp-service binary, built with `--features zenoh` (default: next to this one).
    #[arg(long)]
    service: Option<PathBuf>,
    /// Over Zenoh's TLS transport with mutual authentication (feature `zenoh-tls`): a folder
    /// with `ca.pem`, `server.pem`, `server-key.pem`, `robot.pem` and `robot-key.pem` (such as
    /// service/tests/fixtures/tls); the service and the client get Zenoh config files for them.
    #[arg(long, value_name = "DIR")]
    tls: Option<PathBuf>,
    /// Output folder.
    #[arg(long, default_value = "bench/results/zenoh-latency")]
    out: PathBuf,
}

/// The service's and the client's Zenoh config files for TLS with mutual authentication on
/// `endpoint` (`tls/…`), written into `out`; scouting off on both.
fn tls_configs(
    dir: &std::path::Path,
    endpoint: &str,
    out: &std::path::Path,
) -> Result<(PathBuf, PathBuf)> {
    let dir = dir
        .canonicalize()
        .with_context(|| format!("--tls {}", dir.display()))?;
    let f = |n: &str| dir.join(n).display().to_string();
    let write = |file: &str, endpoints: String, tls: String| -> Result<PathBuf> {
        let path = out.join(file);
        std::fs::write(
            &path,
            format!(
                "{{ mode: \"peer\", {endpoints}, scouting: {{ multicast: {{ enabled: false }}, gossip: {{ enabled: false }} }}, transport: {{ link: {{ tls: {{ {tls} }} }} }} }}\n"
            ),
        )?;
        Ok(path)
    };
    let service = write(
        "zenoh-tls-service.json5",
        format!("listen: {{ endpoints: [{endpoint:?}] }}"),
        format!(
            "root_ca_certificate: {:?}, listen_certificate: {:?}, listen_private_key: {:?}, enable_mtls: true",
            f("ca.pem"),
            f("server.pem"),
            f("server-key.pem")
        ),
    )?;
    let client = write(
        "zenoh-tls-client.json5",
        format!("connect: {{ endpoints: [{endpoint:?}] }}, listen: {{ endpoints: [] }}"),
        format!(
            "root_ca_certificate: {:?}, enable_mtls: true, connect_certificate: {:?}, connect_private_key: {:?}",
            f("ca.pem"),
            f("robot.pem"),
            f("robot-key.pem")
        ),
    )?;
    Ok((service, client))
}

#[derive(serde::Serialize)]
struct Row {
    transport: &'static str,
    call: &'static str,
    rate_hz: f64,
    calls: u64,
    us: LatencyUs,
}

/// Run `zenoh-latency`.
pub fn run(a: Args) -> Result<()> {
    std::fs::create_dir_all(&a.out)?;
    let exe = service_exe(a.service.as_deref())?;
    let port = match a.port {
        0 => std::net::TcpListener::bind("127.0.0.1:0")?
            .local_addr()?
            .port(),
        p => p,
    };
    let name = format!("lsogp-bench-zenoh-{}", std::process::id());
    let (zenoh_args, endpoints, label) = match &a.tls {
        None => {
            let endpoint = format!("tcp/127.0.0.1:{port}");
            (
                vec!["--zenoh-listen".to_string(), endpoint.clone()],
                Endpoints::connect(&endpoint),
                "zenoh",
            )
        }
        Some(dir) => {
            let (service, client) = tls_configs(dir, &format!("tls/127.0.0.1:{port}"), &a.out)?;
            (
                vec!["--zenoh-config".to_string(), service.display().to_string()],
                Endpoints {
                    config: Some(client),
                    ..Endpoints::default()
                },
                "zenoh-tls",
            )
        }
    };
    let _svc = Child9(
        Command::new(&exe)
            .args(["--name", &name, "--preset", "arm", "--wait", "spin"])
            .args(&zenoh_args)
            .stdout(Stdio::null())
            .stderr(Stdio::null())
            .spawn()
            .with_context(|| format!("cannot start {}", exe.display()))?,
    );
    let mut ipc = Client::connect(&name, Duration::from_secs(10))?;
    let mut z = ZenohClient::connect(&name, &endpoints, Duration::from_secs(10)).context(
        "the service answers no Zenoh query: is it built with --features zenoh (zenoh-tls for --tls)?",
    )?;
    let mut traj = warm_up(&mut ipc, a.warmup)?;
    let mut held = Trajectory::new(8, false);
    let xs: Vec<[f64; 7]> = (0..1000).map(|_| held.next_sample().0).collect();
    let mut rows = Vec::new();
    let mut md = format!(
        "Service `--wait spin --preset arm`, {} samples learned; one run, this machine.\n\n| transport | call | rate | calls | p50 µs | p99 µs | p99.9 µs | max µs |\n| --- | --- | --- | ---: | ---: | ---: | ---: | ---: |\n",
        a.warmup
    );
    let timeout = Duration::from_secs(1);
    ipc.set_timeout(timeout);
    z.set_call_timeout(timeout);
    for &rate in &a.rates {
        let hz = (rate > 0.0).then_some(rate);
        for (call, jac) in [("predict", false), ("jacobian", true)] {
            for transport in ["iceoryx2", label] {
                let h = match transport {
                    "iceoryx2" => time_calls_at(&mut ipc, &xs, a.calls, jac, hz)?,
                    _ => time_calls_at(&mut z, &xs, a.calls, jac, hz)?,
                };
                let tag = format!(
                    "{transport}-{call}-{}",
                    if rate > 0.0 {
                        format!("{rate}hz")
                    } else {
                        "b2b".into()
                    }
                );
                write_hgrm(&a.out, &tag, &h)?;
                let us = LatencyUs::of(&h);
                md += &format!(
                    "| {transport} | {call} | {} | {} | {:.1} | {:.1} | {:.1} | {:.1} |\n",
                    if rate > 0.0 {
                        format!("{rate} Hz")
                    } else {
                        "back to back".into()
                    },
                    h.len(),
                    us.p50,
                    us.p99,
                    us.p999,
                    us.max
                );
                rows.push(Row {
                    transport,
                    call,
                    rate_hz: rate,
                    calls: h.len(),
                    us,
                });
            }
        }
    }
    // The sample stream: published back to back, then the time until the last is learned.
    let before = z.stats()?;
    let t0 = Instant::now();
    let mut last = 0;
    for _ in 0..a.stream_samples {
        let (x, y) = traj.next_sample();
        last = z.learn(&x, &y)?;
    }
    let published = t0.elapsed();
    let mut e = Estimate::new(7, 3);
    z.set_call_timeout(Duration::from_secs(60));
    z.predict(&xs[0], Some(last), &mut e)?;
    let learned_in = t0.elapsed();
    let after = z.stats()?;
    let (learned, dropped, rejected) = (
        after.learned - before.learned,
        after.dropped - before.dropped,
        after.rejected - before.rejected,
    );
    md += &format!(
        "\nZenoh sample stream, back to back: {} samples published in {:.2} s ({:.0}/s), all learned after {:.2} s ({:.0}/s); learned {learned}, dropped {dropped}, rejected {rejected}.\n",
        a.stream_samples,
        published.as_secs_f64(),
        a.stream_samples as f64 / published.as_secs_f64(),
        learned_in.as_secs_f64(),
        a.stream_samples as f64 / learned_in.as_secs_f64(),
    );
    std::fs::write(a.out.join("zenoh-latency.md"), &md)?;
    lsogp_sim::output::write_json(
        &a.out.join("zenoh-latency.json"),
        &serde_json::json!({
            "rows": rows,
            "stream": {
                "samples": a.stream_samples, "published_s": published.as_secs_f64(),
                "learned_s": learned_in.as_secs_f64(), "learned": learned,
                "dropped": dropped, "rejected": rejected,
            }
        }),
    )?;
    println!("{md}");
    Ok(())
}

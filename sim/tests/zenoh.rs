//! The simulator over Zenoh (feature `zenoh`; loopback TCP, a unique port per case): `stream
//! --transport zenoh` gives the in-process trajectory bit for bit, stops cleanly on SIGTERM
//! with its outputs written, and `fleet --transport zenoh --spawn` runs its robots through
//! Zenoh services. Real processes, unique names, a watchdog, every child reaped, no latency
//! asserted.
#![cfg(feature = "zenoh")]
#![allow(clippy::unwrap_used, clippy::expect_used, clippy::panic, missing_docs)]

use std::path::{Path, PathBuf};
use std::process::{Child, Command, Stdio};
use std::time::Duration;

use lsogp::LocalLearner;
use lsogp_sim::demo::{ServiceChild, WaitMode};
use lsogp_sim::runner::run;
use lsogp_sim::Plant;
use lsogp_testkit::process::{json_file, temp_dir, unique, wait_with_deadline, watchdog};

const EXE: &str = env!("CARGO_BIN_EXE_lsogp-sim");

fn free_port() -> u16 {
    std::net::TcpListener::bind("127.0.0.1:0")
        .unwrap()
        .local_addr()
        .unwrap()
        .port()
}

/// `lsogp-sim serve` for `plant`, over iceoryx2 and Zenoh on `port`.
fn service(name: &str, plant: Plant, port: u16, dir: &Path) -> ServiceChild {
    ServiceChild::spawn_with(
        Path::new(EXE),
        name,
        plant,
        WaitMode::Spin,
        &dir.join(format!("{name}.log")),
        &["--zenoh-listen".into(), format!("tcp/127.0.0.1:{port}")],
    )
    .unwrap()
}

fn sim(sub: &str, args: &str, dir: &Path) -> Child {
    std::fs::create_dir_all(dir.parent().unwrap()).unwrap();
    Command::new(EXE)
        .arg(sub)
        .args(args.split_whitespace())
        .arg("--out")
        .arg(dir)
        .stdout(Stdio::null())
        .stderr(std::fs::File::create(dir.with_extension("log")).unwrap())
        .spawn()
        .unwrap()
}

fn csv_column(path: &Path, name: &str) -> Vec<f64> {
    let s = std::fs::read_to_string(path).unwrap();
    let mut lines = s.lines();
    let head: Vec<&str> = lines.next().unwrap().split(',').collect();
    let c = head.iter().position(|h| *h == name).unwrap();
    lines
        .map(|l| l.split(',').nth(c).unwrap().parse().unwrap())
        .collect()
}

/// A child killed (if still running) and reaped on drop, whatever the test did.
struct Reaped(Child);

impl Drop for Reaped {
    fn drop(&mut self) {
        if matches!(self.0.try_wait(), Ok(None)) {
            let _ = self.0.kill();
        }
        let _ = self.0.wait();
    }
}

fn tmp(tag: &str) -> PathBuf {
    temp_dir(&unique(tag))
}

#[test]
fn zenoh_stream_gives_the_in_process_trajectory_for_the_same_seed() {
    let _w = watchdog(180);
    let dir = tmp("zsame");
    for (plant, seed) in [(Plant::Mecanum, 3u64), (Plant::Arm, 1)] {
        let name = unique(plant.name());
        let port = free_port();
        let mut svc = service(&name, plant, port, &dir);
        let out = dir.join(plant.name());
        // A generous timeout, so that a stall of this shared VM cannot turn an answer into a
        // held command (which would rightly change the trajectory).
        let args = format!(
            "{} --service {name} --transport zenoh --connect tcp/127.0.0.1:{port} --rate-hz 200 \
             --seed {seed} --until-goal --timeout-ms 5000 --reset --no-plots",
            plant.name()
        );
        let mut s = sim("stream", &args, &out);
        assert!(wait_with_deadline(&mut s, Duration::from_secs(90), "stream").success());
        svc.stop(Duration::from_secs(5)).unwrap();

        let mut learner = LocalLearner::new(plant.learner_params().check().unwrap());
        let mut task = plant.task(seed, None);
        let cfg = plant.run_config(seed, plant.default_max_iterations());
        let local = run(&mut learner, &mut task, &cfg).unwrap();

        let summary = json_file(&out.join("summary.json"));
        assert_eq!(summary["transport"], "zenoh");
        assert_eq!(summary["model_unavailable_iterations"], 0);
        assert_eq!(summary["reached"], local.reached);
        assert_eq!(summary["iterations"], local.iterations.len());
        let csv = out.join("iterations.csv");
        for (k, col) in ["s0", "s1", "s2"].iter().enumerate() {
            let got = csv_column(&csv, col);
            assert_eq!(got.len(), local.iterations.len());
            for (g, l) in got.iter().zip(&local.iterations) {
                assert_eq!(g.to_bits(), l.state[k].to_bits(), "{col} at {}", l.iter);
            }
        }
        let jerr = csv_column(&csv, "jacobian_error");
        for (g, l) in jerr.iter().zip(&local.iterations) {
            assert_eq!(
                g.to_bits(),
                l.jacobian_error.to_bits(),
                "iteration {}",
                l.iter
            );
        }
    }
}

#[test]
fn zenoh_stream_stops_on_sigterm_with_its_outputs_written() {
    let _w = watchdog(120);
    let dir = tmp("zstop");
    let name = unique("zstop");
    let port = free_port();
    let mut svc = service(&name, Plant::Mecanum, port, &dir);
    let out = dir.join("run");
    let args = format!(
        "mecanum --service {name} --transport zenoh --connect tcp/127.0.0.1:{port} \
         --rate-hz 100 --duration 60 --no-plots"
    );
    let mut s = Reaped(sim("stream", &args, &out));
    // Once the loop runs (the service has learned from it, so the stream connected and took
    // over SIGINT/SIGTERM before its first sample), ask it to stop.
    let mut watcher = lsogp_client::ZenohClient::connect(
        &name,
        &lsogp_client::Endpoints::connect(&format!("tcp/127.0.0.1:{port}")),
        Duration::from_secs(30),
    )
    .unwrap();
    let mut learned = 0;
    for _ in 0..300 {
        learned = watcher.stats().map(|st| st.learned).unwrap_or(0);
        if learned > 0 {
            break;
        }
        std::thread::sleep(Duration::from_millis(100));
    }
    assert!(learned > 0, "the stream never streamed");
    lsogp_testkit::process::sigterm(&s.0);
    assert!(wait_with_deadline(&mut s.0, Duration::from_secs(20), "stream").success());
    svc.stop(Duration::from_secs(5)).unwrap();
    let summary = json_file(&out.join("summary.json"));
    assert_eq!(summary["interrupted"], true);
    let n = summary["total_iterations"].as_u64().unwrap();
    assert!(n > 0 && n < 6000, "ran {n} iterations");
}

#[test]
fn zenoh_fleet_spawns_its_services_and_shares_the_model() {
    let _w = watchdog(240);
    let dir = tmp("zfleet");
    let out = dir.join("fleet");
    let mut f = sim(
        "fleet",
        "mecanum --robots 2 --spawn --transport zenoh --models both --runs 1 --stagger-s 0.5 \
         --max-iterations 120 --timeout-ms 2000 --no-plots",
        &out,
    );
    assert!(wait_with_deadline(&mut f, Duration::from_secs(200), "fleet").success());
    let j = json_file(&out.join("fleet.json"));
    assert_eq!(j["transport"], "zenoh");
    let rows = j["rows"].as_array().unwrap();
    assert_eq!(rows.len(), 4, "2 modes × 2 robots");
    for r in rows {
        assert_eq!(r["model_unavailable_iterations"], 0, "{r}");
    }
    // Robot 1 starts after robot 0 has streamed for half a second: with the shared model its
    // first Jacobian is already learned (error below the empty model's 1), with its own model
    // it is the prior's (error exactly 1).
    let first = |mode: &str| {
        csv_column(
            &out.join(mode)
                .join("run-0")
                .join("robot-1")
                .join("iterations.csv"),
            "jacobian_error",
        )[0]
    };
    assert!(first("shared") < 0.9, "shared: {}", first("shared"));
    assert_eq!(first("separate"), 1.0);
}

//! The simulator as a separate process against a learner service in another process (both
//! the real `lsogp-sim` binary: `serve` is the service, `stream` and `demo` the simulator),
//! with unique service names, a watchdog, every child reaped, and no latency asserted.
#![allow(clippy::unwrap_used, clippy::expect_used, clippy::panic, missing_docs)]

use std::collections::BTreeSet;
use std::path::{Path, PathBuf};
use std::process::{Child, Command, ExitStatus, Stdio};
use std::time::{Duration, Instant};

use lsogp::LocalLearner;
use lsogp_sim::demo::{ServiceChild, WaitMode};
use lsogp_sim::runner::run;
use lsogp_sim::Plant;
use lsogp_testkit::process::{json_file, temp_dir, unique, wait_with_deadline, watchdog};

const EXE: &str = env!("CARGO_BIN_EXE_lsogp-sim");

fn tmp(tag: &str) -> PathBuf {
    temp_dir(&unique(tag))
}

fn wait_for(child: &mut Child, secs: u64, what: &str) -> ExitStatus {
    wait_with_deadline(child, Duration::from_secs(secs), what)
}

fn service(name: &str, plant: Plant, wait: WaitMode, dir: &Path) -> ServiceChild {
    ServiceChild::spawn(
        Path::new(EXE),
        name,
        plant,
        wait,
        &dir.join(format!("{name}.log")),
    )
    .unwrap()
}

/// `lsogp-sim stream ARGS --out DIR` (ARGS split at spaces).
fn stream(args: &str, dir: &Path) -> Child {
    Command::new(EXE)
        .arg("stream")
        .args(args.split_whitespace())
        .arg("--out")
        .arg(dir)
        .stdout(Stdio::null())
        .stderr(std::fs::File::create(dir.with_extension("stream.log")).unwrap())
        .spawn()
        .unwrap()
}

fn csv_rows(path: &Path) -> (Vec<String>, Vec<Vec<String>>) {
    let s = std::fs::read_to_string(path).unwrap();
    let mut lines = s.lines();
    let head = lines.next().unwrap().split(',').map(String::from).collect();
    let rows = lines
        .map(|l| l.split(',').map(String::from).collect())
        .collect();
    (head, rows)
}

fn col(head: &[String], name: &str) -> usize {
    head.iter().position(|h| h == name).unwrap()
}

/// The iceoryx2 files in /dev/shm and /tmp/iceoryx2, except the machine-wide management file
/// that iceoryx2 creates on first use and keeps by design.
fn ipc_files() -> BTreeSet<PathBuf> {
    fn walk(d: &Path, out: &mut BTreeSet<PathBuf>) {
        if let Ok(rd) = std::fs::read_dir(d) {
            for e in rd.flatten() {
                let p = e.path();
                if p.is_dir() {
                    walk(&p, out);
                } else if p.to_string_lossy().contains("iox2")
                    && !p.to_string_lossy().ends_with("global_mgmt")
                {
                    out.insert(p);
                }
            }
        }
    }
    let mut s = BTreeSet::new();
    walk(Path::new("/dev/shm"), &mut s);
    walk(Path::new("/tmp/iceoryx2"), &mut s);
    s
}

/// Processes whose command line contains `needle` (other than this test process).
fn processes_with(needle: &str) -> Vec<String> {
    let mut found = Vec::new();
    for e in std::fs::read_dir("/proc").unwrap().flatten() {
        let Ok(pid) = e.file_name().to_string_lossy().parse::<u32>() else {
            continue;
        };
        if pid == std::process::id() {
            continue;
        }
        if let Ok(c) = std::fs::read(e.path().join("cmdline")) {
            let c = String::from_utf8_lossy(&c).replace('\0', " ");
            if c.contains(needle) {
                found.push(format!("{pid}: {c}"));
            }
        }
    }
    found
}

#[test]
fn ipc_stream_gives_the_in_process_trajectory_for_the_same_seed() {
    let _w = watchdog(120);
    let dir = tmp("same");
    for (plant, seed) in [(Plant::Mecanum, 3u64), (Plant::Arm, 1)] {
        let name = unique(plant.name());
        let mut svc = service(&name, plant, WaitMode::Spin, &dir);
        let out = dir.join(plant.name());
        // A generous timeout, so that a stall of this shared VM cannot turn an answer into a
        // held command (which would rightly change the trajectory).
        let args = format!(
            "{} --service {name} --rate-hz 400 --seed {seed} --until-goal --timeout-ms 5000 \
             --reset --no-plots",
            plant.name()
        );
        let mut s = stream(&args, &out);
        assert!(wait_for(&mut s, 60, "stream").success());
        svc.stop(Duration::from_secs(5)).unwrap();

        let mut learner = LocalLearner::new(plant.learner_params().check().unwrap());
        let mut task = plant.task(seed, None);
        let cfg = plant.run_config(seed, plant.default_max_iterations());
        let local = run(&mut learner, &mut task, &cfg).unwrap();

        let summary = json_file(&out.join("summary.json"));
        assert_eq!(summary["model_unavailable_iterations"], 0);
        assert_eq!(summary["reached"], local.reached);
        assert_eq!(summary["iterations"], local.iterations.len());
        let (head, rows) = csv_rows(&out.join("iterations.csv"));
        assert_eq!(rows.len(), local.iterations.len());
        let (s0, dist, jerr) = (
            col(&head, "s0"),
            col(&head, "distance"),
            col(&head, "jacobian_error"),
        );
        for (r, l) in rows.iter().zip(&local.iterations) {
            // Written by the csv crate in the shortest round-trip form: parsed, the same bits.
            for k in 0..3 {
                assert_eq!(
                    r[s0 + k].parse::<f64>().unwrap().to_bits(),
                    l.state[k].to_bits(),
                    "{} iteration {}",
                    plant.name(),
                    l.iter
                );
            }
            assert_eq!(
                r[dist].parse::<f64>().unwrap().to_bits(),
                l.distance.to_bits()
            );
            assert_eq!(
                r[jerr].parse::<f64>().unwrap().to_bits(),
                l.jacobian_error.to_bits()
            );
        }
        assert!(!lsogp_client::service_exists(&name));
    }
}

#[test]
fn a_plant_change_over_ipc_gives_the_in_process_outcome() {
    let _w = watchdog(120);
    let dir = tmp("change");
    let (plant, seed) = (Plant::Arm, 1u64);
    let name = unique("change");
    let mut svc = service(&name, plant, WaitMode::Spin, &dir);
    let args = format!(
        "arm --service {name} --rate-hz 400 --seed {seed} --until-goal --timeout-ms 5000 \
         --reset --no-plots --change-at 60 --change link-scale:1.3"
    );
    let mut s = stream(&args, &dir.join("ipc"));
    assert!(wait_for(&mut s, 60, "stream").success());
    svc.stop(Duration::from_secs(5)).unwrap();
    let local = Command::new(EXE)
        .args([
            "run",
            "arm",
            "--seed",
            "1",
            "--no-plots",
            "--change-at",
            "60",
        ])
        .args(["--change", "link-scale:1.3", "--out"])
        .arg(dir.join("local"))
        .output()
        .unwrap();
    assert!(
        local.status.success(),
        "{}",
        String::from_utf8_lossy(&local.stderr)
    );
    let (ipc, local) = (
        json_file(&dir.join("ipc/summary.json")),
        json_file(&dir.join("local/summary.json")),
    );
    assert_eq!(ipc["model_unavailable_iterations"], 0);
    assert_eq!(ipc["after_change"]["at"], 60);
    assert_eq!(ipc["after_change"], local["after_change"]);
    assert_eq!(ipc["iterations"], local["iterations"]);
}

#[test]
fn stream_holds_its_command_while_the_service_is_gone_and_resumes_after_a_restart() {
    let _w = watchdog(120);
    let dir = tmp("restart");
    let name = unique("restart");
    let mut svc = service(&name, Plant::Arm, WaitMode::Event, &dir);
    let out = dir.join("run");
    let mut s = stream(
        &format!("arm --service {name} --rate-hz 200 --duration 6 --timeout-ms 50 --no-plots"),
        &out,
    );
    // Wait until the stream is under way (the model has learned its first samples).
    let mut probe = lsogp_client::Client::connect(&name, Duration::from_secs(10)).unwrap();
    let end = Instant::now() + Duration::from_secs(20);
    while probe.stats().map_or(0, |s| s.learned) < 200 && Instant::now() < end {
        std::thread::sleep(Duration::from_millis(20));
    }
    drop(probe);
    svc.kill().unwrap(); // SIGKILL, reaped: the stream sees a dead node
    std::thread::sleep(Duration::from_millis(1500));
    assert!(
        s.try_wait().unwrap().is_none(),
        "the stream must keep going"
    );
    let mut svc2 = service(&name, Plant::Arm, WaitMode::Event, &dir);
    let status = wait_for(&mut s, 60, "stream");
    svc2.stop(Duration::from_secs(5)).unwrap();
    assert!(status.success());

    let summary = json_file(&out.join("summary.json"));
    let total = summary["total_iterations"].as_u64().unwrap();
    let unavailable = summary["model_unavailable_iterations"].as_u64().unwrap();
    // 6 s at 200 Hz, less what deadline misses skipped; about 1.5 s of it without a model.
    assert!(total > 600, "{total} iterations");
    assert!(
        unavailable > 50 && unavailable < total / 2,
        "{unavailable}/{total}"
    );
    let (head, rows) = csv_rows(&out.join("iterations.csv"));
    let answered = col(&head, "answered");
    let n = rows.len();
    // The first 200 samples were answered, then a gap, and the last second is answered again.
    assert!(rows[..150].iter().filter(|r| r[answered] == "1").count() > 140);
    assert!(
        rows[n - 150..]
            .iter()
            .filter(|r| r[answered] == "1")
            .count()
            > 140
    );
    assert!(rows.iter().any(|r| r[answered] == "0"));
    // Held iterations keep the command: the arm does not move while the model is away, so
    // consecutive unanswered iterations observe the same state.
    let s0 = col(&head, "s0");
    let held: Vec<usize> = (1..n)
        .filter(|&i| rows[i][answered] == "0" && rows[i - 1][answered] == "0")
        .collect();
    assert!(!held.is_empty());
    for i in held {
        assert_eq!(rows[i][s0], rows[i - 1][s0], "iteration {i}");
    }
    assert!(!lsogp_client::service_exists(&name));
}

#[test]
fn open_loop_streams_every_sample_into_the_model() {
    let _w = watchdog(60);
    let dir = tmp("open");
    let name = unique("open");
    let mut svc = service(&name, Plant::Mecanum, WaitMode::Event, &dir);
    let out = dir.join("run");
    let mut s = stream(
        &format!("mecanum --service {name} --rate-hz 500 --duration 1 --open-loop"),
        &out,
    );
    assert!(wait_for(&mut s, 30, "open-loop stream").success());
    svc.stop(Duration::from_secs(5)).unwrap();
    let summary = json_file(&out.join("summary.json"));
    let n = summary["samples"].as_u64().unwrap();
    assert!(n > 100, "{n} samples");
    assert_eq!(summary["service_learned"].as_u64().unwrap(), n);
    assert_eq!(summary["service_dropped"], 0);
    assert!(out.join("publish.hgrm").exists());
}

#[test]
fn stream_refuses_a_service_of_the_other_plant() {
    let _w = watchdog(60);
    let dir = tmp("dims");
    let name = unique("dims");
    let mut svc = service(&name, Plant::Arm, WaitMode::Event, &dir);
    let out = dir.join("run");
    let mut s = stream(&format!("mecanum --service {name} --rate-hz 100"), &out);
    let status = wait_for(&mut s, 30, "stream");
    svc.stop(Duration::from_secs(5)).unwrap();
    assert!(!status.success());
    let log = std::fs::read_to_string(out.with_extension("stream.log")).unwrap();
    assert!(log.contains("d_x = 7"), "{log}");
}

fn demo(dir: &Path, extra: &[&str]) -> Child {
    Command::new(EXE)
        .args(["demo", "--out"])
        .arg(dir)
        .args(extra)
        .stdout(std::fs::File::create(dir.with_extension("stdout")).unwrap())
        .stderr(std::fs::File::create(dir.with_extension("stderr")).unwrap())
        .spawn()
        .unwrap()
}

fn assert_nothing_left(pid: u32, before: &BTreeSet<PathBuf>) {
    let base = format!("lsogp-demo-{pid}-");
    // Give a child that is stopping a moment, then insist.
    let end = Instant::now() + Duration::from_secs(5);
    while !processes_with(&base).is_empty() && Instant::now() < end {
        std::thread::sleep(Duration::from_millis(20));
    }
    assert_eq!(processes_with(&base), Vec::<String>::new());
    for p in ["mecanum", "arm"] {
        assert!(!lsogp_client::service_exists(&format!("{base}{p}")));
    }
    let after = ipc_files();
    let new: Vec<_> = after.difference(before).collect();
    assert!(new.is_empty(), "iceoryx2 files left behind: {new:?}");
}

#[test]
fn demo_runs_both_tasks_through_a_child_service_and_leaves_nothing_behind() {
    let _w = watchdog(120);
    let before = ipc_files();
    let dir = tmp("demo");
    let mut d = demo(&dir, &["--max-iterations", "30", "--rate-hz", "200"]);
    let pid = d.id();
    assert!(wait_for(&mut d, 90, "demo").success());
    let rows = json_file(&dir.join("demo.json"));
    let rows = rows.as_array().unwrap();
    assert_eq!(rows.len(), 4);
    for (r, (task, rate)) in rows.iter().zip([
        ("mecanum", 200.0),
        ("mecanum", 1000.0),
        ("arm", 200.0),
        ("arm", 1000.0),
    ]) {
        let s = &r["summary"];
        assert_eq!(s["task"], task);
        assert_eq!(s["rate_hz"].as_f64().unwrap(), rate);
        let it = s["iterations"].as_u64().unwrap();
        assert!((1..=30).contains(&it), "{it}");
        assert!(s["latency_us"]["p50"].as_f64().unwrap() > 0.0);
        assert!(
            s["latency_us"]["max"].as_f64().unwrap() >= s["latency_us"]["p99"].as_f64().unwrap()
        );
        assert!(s["deadline_misses"].is_u64());
        assert_eq!(s["interrupted"], false);
        let run = dir.join(r["run"].as_str().unwrap());
        for f in [
            "iterations.csv",
            "latency.hgrm",
            "percentiles.png",
            "trajectory.png",
            "time.png",
            "distance.png",
        ] {
            assert!(run.join(f).exists(), "{}", run.join(f).display());
        }
    }
    let table = std::fs::read_to_string(dir.with_extension("stdout")).unwrap();
    assert!(table.contains("| mecanum at 200 Hz |"), "{table}");
    assert!(table.contains("| arm at 1000 Hz |"), "{table}");
    assert_nothing_left(pid, &before);
}

#[test]
fn demo_interrupted_or_killed_leaves_no_orphan_and_no_stale_service() {
    let _w = watchdog(120);
    let before = ipc_files();
    for signal in ["-INT", "-KILL"] {
        let dir = tmp("demo-signal");
        // At 20 Hz the first run takes seconds, so the signal lands in the middle of it.
        let mut d = demo(&dir, &["--no-plots", "--rate-hz", "20"]);
        let pid = d.id();
        // Wait until the first run is under way (its service is up), then signal the parent.
        let end = Instant::now() + Duration::from_secs(30);
        while processes_with(&format!("lsogp-demo-{pid}-")).is_empty() && Instant::now() < end {
            std::thread::sleep(Duration::from_millis(20));
        }
        std::thread::sleep(Duration::from_millis(700));
        let k = Command::new("kill")
            .args([signal, &pid.to_string()])
            .status()
            .unwrap();
        assert!(k.success());
        wait_for(&mut d, 30, "signalled demo");
        if signal == "-INT" {
            let err = std::fs::read_to_string(dir.with_extension("stderr")).unwrap();
            assert!(err.contains("interrupted"), "{err}");
        } else {
            // A killed parent cannot clean up its own iceoryx2 node: the next run's start
            // (the demo's and the service's) removes dead nodes; do what it does.
            lsogp_client::cleanup_dead_nodes();
        }
        assert_nothing_left(pid, &before);
    }
}

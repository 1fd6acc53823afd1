//! `lsogp-sim fleet` over iceoryx2 with the services it starts itself: the robots share one
//! model (a later robot's first Jacobian is already learned) or have one each (the prior's),
//! with the same seeds and goals in both modes. Without the feature
//! `zenoh`, `--transport zenoh` is refused with a message. Real processes, a watchdog, no
//! latency asserted.
#![allow(clippy::unwrap_used, clippy::expect_used, clippy::panic, missing_docs)]

use std::path::Path;
use std::process::{Command, Stdio};
use std::time::Duration;

use lsogp_testkit::process::{json_file, temp_dir, unique, wait_with_deadline, watchdog};

const EXE: &str = env!("CARGO_BIN_EXE_lsogp-sim");

fn first_jacobian_error(csv: &Path) -> f64 {
    let s = std::fs::read_to_string(csv).unwrap();
    let mut lines = s.lines();
    let head: Vec<&str> = lines.next().unwrap().split(',').collect();
    let c = head.iter().position(|h| *h == "jacobian_error").unwrap();
    lines
        .next()
        .unwrap()
        .split(',')
        .nth(c)
        .unwrap()
        .parse()
        .unwrap()
}

#[test]
fn fleet_shares_one_model_or_gives_each_robot_its_own() {
    let _w = watchdog(240);
    let dir = temp_dir(&unique("fleet"));
    let out = dir.join("out");
    let mut f = Command::new(EXE)
        .args(
            "fleet mecanum --robots 3 --spawn --models both --runs 2 --stagger-s 0.3 \
             --max-iterations 80 --timeout-ms 2000 --no-plots"
                .split_whitespace(),
        )
        .arg("--out")
        .arg(&out)
        .stdout(Stdio::null())
        .stderr(std::fs::File::create(dir.join("fleet.log")).unwrap())
        .spawn()
        .unwrap();
    assert!(wait_with_deadline(&mut f, Duration::from_secs(200), "fleet").success());
    let j = json_file(&out.join("fleet.json"));
    assert_eq!(j["transport"], "ipc");
    let rows = j["rows"].as_array().unwrap();
    assert_eq!(rows.len(), 2 * 2 * 3, "2 modes × 2 runs × 3 robots");
    // The same seeds and goals in both modes; a seed of its own for every robot and run.
    let key = |r: &serde_json::Value| (r["run"].clone(), r["robot"].clone());
    let (shared, separate): (Vec<_>, Vec<_>) = rows.iter().partition(|r| r["models"] == "shared");
    assert_eq!(shared.len(), separate.len());
    for s in &shared {
        let p = separate.iter().find(|p| key(p) == key(s)).unwrap();
        assert_eq!((&s["seed"], &s["goal"]), (&p["seed"], &p["goal"]));
        assert_eq!(s["model_unavailable_iterations"], 0, "{s}");
        assert!(s["started_after_s"].as_f64().unwrap() >= 0.3 * s["robot"].as_f64().unwrap());
    }
    let mut seeds: Vec<u64> = shared.iter().map(|r| r["seed"].as_u64().unwrap()).collect();
    seeds.sort_unstable();
    seeds.dedup();
    assert_eq!(seeds.len(), 6);
    for run in 0..2 {
        for robot in 0..3 {
            let csv = |mode: &str| {
                first_jacobian_error(
                    &out.join(mode)
                        .join(format!("run-{run}"))
                        .join(format!("robot-{robot}"))
                        .join("iterations.csv"),
                )
            };
            // Every model starts empty (each run resets it): robot 0's first Jacobian, and
            // every robot's with its own model, is the prior's (error exactly 1); a later
            // robot with the shared model finds it trained by the ones before.
            assert_eq!(csv("separate"), 1.0, "run {run} robot {robot}");
            if robot == 0 {
                assert_eq!(csv("shared"), 1.0, "run {run}");
            } else {
                assert!(
                    csv("shared") < 0.9,
                    "run {run} robot {robot}: {}",
                    csv("shared")
                );
            }
        }
    }
    let table = std::fs::read_to_string(out.join("fleet.md")).unwrap();
    assert_eq!(table.lines().filter(|l| l.starts_with("| ")).count(), 2 + 3);
}

#[test]
fn a_robot_that_cannot_connect_stops_the_fleet_with_its_error_written() {
    let _w = watchdog(120);
    let dir = temp_dir(&unique("fleetfail"));
    let out = dir.join("out");
    let o = Command::new(EXE)
        .args(["fleet", "mecanum", "--robots", "3", "--models", "shared"])
        .args([
            "--service",
            &unique("nobody"),
            "--connect-timeout",
            "1",
            "--no-plots",
        ])
        .arg("--out")
        .arg(&out)
        .output()
        .unwrap();
    assert!(!o.status.success());
    let err = String::from_utf8_lossy(&o.stderr);
    assert!(err.contains("the fleet stopped"), "{err}");
    let j = json_file(&out.join("fleet.json"));
    assert_eq!(j["rows"].as_array().unwrap().len(), 0, "no robot ran");
    let errors = j["errors"].as_array().unwrap();
    // Each robot failed to connect; none started.
    assert_eq!(errors.len(), 3, "{errors:?}");
    assert!(errors
        .iter()
        .all(|e| e.as_str().unwrap().contains("connecting")));
}

#[cfg(not(feature = "zenoh"))]
#[test]
fn zenoh_transport_is_refused_without_the_feature() {
    let _w = watchdog(60);
    let o = Command::new(EXE)
        .args(
            "stream mecanum --service nobody --rate-hz 100 --transport zenoh --connect tcp/127.0.0.1:9"
                .split_whitespace(),
        )
        .output()
        .unwrap();
    assert!(!o.status.success());
    let err = String::from_utf8_lossy(&o.stderr);
    assert!(err.contains("without the feature zenoh"), "{err}");
    // Zenoh settings without --transport zenoh are refused too.
    let o = Command::new(EXE)
        .args(
            "stream mecanum --service nobody --rate-hz 100 --connect tcp/127.0.0.1:9"
                .split_whitespace(),
        )
        .output()
        .unwrap();
    assert!(!o.status.success());
    assert!(String::from_utf8_lossy(&o.stderr).contains("are for --transport zenoh"));
}

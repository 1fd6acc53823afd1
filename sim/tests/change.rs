//! Plant changes: a run changes its plant at the given iteration, replaces the goal,
//! and reports the goal that followed the change; the changed plant's Jacobian is the one the
//! error is measured against; changes a plant has no part for are refused, before the run on
//! the command line.
#![allow(clippy::unwrap_used, clippy::expect_used, clippy::panic, missing_docs)]

use std::process::Command;

use lsogp::LocalLearner;
use lsogp_sim::change::{ChangeError, PlantChange};
use lsogp_sim::clock::Clock;
use lsogp_sim::control::Task;
use lsogp_sim::runner::{drive, OnError, Plan, RunError, Until};
use lsogp_sim::Plant;
use lsogp_testkit::process::{assert_keys, succeeded, temp_dir};
use rand::SeedableRng;

fn changed_run(
    plant: Plant,
    seed: u64,
    at: usize,
    c: PlantChange,
    budget: usize,
) -> Result<lsogp_sim::runner::RunResult, RunError> {
    let mut learner = LocalLearner::new(plant.learner_params().check().unwrap());
    let mut task = plant.task(seed, None);
    let cfg = plant.run_config(seed, budget);
    let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(seed);
    let plan = Plan {
        until: Until::Goal {
            max_iterations: budget,
        },
        clock: Clock::Immediate,
        on_error: OnError::Stop,
        next_goal: &mut |s| plant.next_goal(s, &mut rng),
        progress: &mut |_| {},
        change: Some((at, c)),
    };
    drive(&mut learner, &mut task, &cfg, plan).map(|r| r.run)
}

#[test]
fn a_run_changes_its_plant_at_the_iteration_and_reports_the_goal_after_it() {
    for (plant, c) in [
        (Plant::Arm, PlantChange::LinkScale(1.3)),
        (Plant::Arm, PlantChange::JointOffset(0.4)),
        (Plant::Mecanum, PlantChange::WheelRadius(0.7)),
    ] {
        let r = changed_run(plant, 3, 120, c, 1200).unwrap();
        let a = r.after_change.expect("the change happened");
        assert_eq!(a.at, 120, "{c:?}");
        assert!(
            a.reached,
            "{plant:?} {c:?}: the goal after the change was not reached"
        );
        // The run ended at that goal: the change's iteration plus the iterations after it.
        assert_eq!(r.iterations.len(), 120 + a.iterations, "{c:?}");
        let e = a
            .jacobian_error
            .expect("answered iterations after the change");
        assert!(e.is_finite() && e > 0.0);
        // A new goal was set at the change.
        assert!(
            r.iterations[120].goal_index > r.iterations[119].goal_index,
            "{c:?}"
        );
    }
}

#[test]
fn the_changed_plant_has_another_jacobian_and_wrong_changes_are_refused() {
    let x = [0.3, -0.2, 0.5, 0.1, -0.4, 0.2, 0.6];
    for c in [PlantChange::LinkScale(1.3), PlantChange::JointOffset(0.4)] {
        let mut arm = Plant::Arm.task(1, None);
        let before = arm.true_jacobian(&x);
        arm.change(c).unwrap();
        let after = arm.true_jacobian(&x);
        let diff: f64 = before
            .iter()
            .zip(&after)
            .map(|(a, b)| (a - b).powi(2))
            .sum();
        assert!(diff > 1e-4, "{c:?} left the Jacobian as it was");
    }
    let mut base = Plant::Mecanum.task(1, None);
    let before = base.true_jacobian(&[0.0; 4]);
    base.change(PlantChange::WheelRadius(0.5)).unwrap();
    let after = base.true_jacobian(&[0.0; 4]);
    for (a, b) in before.iter().zip(&after) {
        assert_eq!(*b, 0.5 * a);
    }
    assert!(matches!(
        Plant::Mecanum
            .task(1, None)
            .change(PlantChange::LinkScale(1.2)),
        Err(ChangeError::Unsupported {
            plant: "mecanum",
            ..
        })
    ));
    assert!(matches!(
        Plant::Arm
            .task(1, None)
            .change(PlantChange::WheelRadius(1.2)),
        Err(ChangeError::Unsupported { plant: "arm", .. })
    ));
    assert!(matches!(
        changed_run(Plant::Mecanum, 0, 5, PlantChange::JointOffset(0.1), 50),
        Err(RunError::Change(_))
    ));
    // A change at 0 or at or past the budget is refused, not lost.
    for at in [0, 50, 80] {
        assert!(matches!(
            changed_run(Plant::Mecanum, 0, at, PlantChange::WheelRadius(0.8), 50),
            Err(RunError::Config { .. })
        ));
    }
}

#[test]
fn run_with_change_writes_after_change_and_refuses_a_wrong_one_before_running() {
    let d = temp_dir("sim-change");
    let out = Command::new(env!("CARGO_BIN_EXE_lsogp-sim"))
        .args([
            "run",
            "arm",
            "--seed",
            "2",
            "--change-at",
            "100",
            "--change",
            "joint-offset:0.4",
        ])
        .args(["--out"])
        .arg(&d)
        .output()
        .unwrap();
    succeeded(out, "lsogp-sim run --change");
    let s: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(d.join("summary.json")).unwrap()).unwrap();
    assert_keys(
        &s["after_change"],
        &["at", "reached", "iterations", "jacobian_error"],
    );
    assert_eq!(s["after_change"]["at"], 100);
    assert!(d.join("distance.png").exists());
    let out = Command::new(env!("CARGO_BIN_EXE_lsogp-sim"))
        .args([
            "run",
            "mecanum",
            "--change-at",
            "10",
            "--change",
            "link-scale:1.2",
            "--no-plots",
        ])
        .args(["--out"])
        .arg(d.join("bad"))
        .output()
        .unwrap();
    assert!(!out.status.success());
    let err = String::from_utf8_lossy(&out.stderr);
    assert!(err.contains("cannot take the change"), "{err}");
    assert!(!d.join("bad").join("summary.json").exists());
    // --change needs --change-at and the other way round.
    let out = Command::new(env!("CARGO_BIN_EXE_lsogp-sim"))
        .args(["run", "arm", "--change", "link-scale:1.2"])
        .output()
        .unwrap();
    assert!(!out.status.success());
}

#[test]
fn run_with_the_nominal_prior_starts_from_the_prior_and_mecanum_has_none() {
    let d = temp_dir("sim-prior");
    let out = Command::new(env!("CARGO_BIN_EXE_lsogp-sim"))
        .args([
            "run",
            "arm",
            "--seed",
            "0",
            "--prior",
            "nominal",
            "--no-plots",
            "--out",
        ])
        .arg(&d)
        .output()
        .unwrap();
    succeeded(out, "lsogp-sim run arm --prior nominal");
    // Before any sample the Jacobian is the prior's: ±10 % link errors, a small error; without
    // the prior the untrained model's Jacobian is zero (relative error 1).
    let csv = std::fs::read_to_string(d.join("iterations.csv")).unwrap();
    let mut lines = csv.lines();
    let head: Vec<&str> = lines.next().unwrap().split(',').collect();
    let col = head.iter().position(|h| *h == "jacobian_error").unwrap();
    let first: f64 = lines
        .next()
        .unwrap()
        .split(',')
        .nth(col)
        .unwrap()
        .parse()
        .unwrap();
    assert!(first < 0.2, "first Jacobian error with the prior: {first}");
    let out = Command::new(env!("CARGO_BIN_EXE_lsogp-sim"))
        .args([
            "run",
            "mecanum",
            "--prior",
            "nominal",
            "--no-plots",
            "--out",
        ])
        .arg(d.join("mecanum"))
        .output()
        .unwrap();
    assert!(!out.status.success());
    let err = String::from_utf8_lossy(&out.stderr);
    assert!(err.contains("does not fit this plant"), "{err}");
}

#[test]
fn run_with_forgetting_or_a_fresh_model_reports_the_gauge_and_forgets() {
    let d = temp_dir("sim-forgetting");
    let run = |extra: &[&str], dir: &str| -> serde_json::Value {
        let out = Command::new(env!("CARGO_BIN_EXE_lsogp-sim"))
            .args(["run", "arm", "--seed", "0", "--change-at", "300"])
            .args(["--change", "joint-offset:0.4", "--no-plots"])
            .args(extra)
            .args(["--out"])
            .arg(d.join(dir))
            .output()
            .unwrap();
        succeeded(out, "lsogp-sim run --change");
        serde_json::from_str(&std::fs::read_to_string(d.join(dir).join("summary.json")).unwrap())
            .unwrap()
    };
    let none = run(&[], "none");
    let auto = run(&["--forgetting", "auto"], "auto");
    let fresh = run(&["--fresh-at-change"], "fresh");
    for s in [&none, &auto, &fresh] {
        assert_keys(
            &s["surprise"],
            &[
                "recent",
                "long",
                "last",
                "worst_leaf",
                "surprised_leaves",
                "forgetting_steps",
                "model_forgets",
            ],
        );
        assert!(s["surprise"]["recent"].as_f64().unwrap() > 0.0, "{s}");
    }
    assert_eq!(none["surprise"]["forgetting_steps"], 0);
    // Seed 0: the recalibration shows in the model's surprise, and the model forgets.
    assert!(
        auto["surprise"]["model_forgets"].as_u64().unwrap() >= 1,
        "{auto}"
    );
    // The fresh model starts over at the change: one basis point after the first iteration
    // of the changed plant (iter 301 in iterations.csv), where the others keep theirs.
    let points_at_301 = |dir: &str| -> u64 {
        let csv = std::fs::read_to_string(d.join(dir).join("iterations.csv")).unwrap();
        let mut lines = csv.lines();
        let head: Vec<&str> = lines.next().unwrap().split(',').collect();
        let col = head.iter().position(|h| *h == "basis_points").unwrap();
        let row = lines.find(|l| l.starts_with("301,")).unwrap();
        row.split(',').nth(col).unwrap().parse().unwrap()
    };
    assert_eq!(points_at_301("fresh"), 1);
    assert!(points_at_301("none") > 1);
    // --fresh-at-change needs a change.
    let out = Command::new(env!("CARGO_BIN_EXE_lsogp-sim"))
        .args(["run", "arm", "--fresh-at-change"])
        .output()
        .unwrap();
    assert!(!out.status.success());
}

//! Closed-loop targets over seeds, determinism, and the `lsogp-sim` command line (the real
//! binary, in temporary folders).
#![allow(clippy::unwrap_used, clippy::expect_used, clippy::panic, missing_docs)]

use std::process::Command;

use lsogp::LocalLearner;
use lsogp_sim::runner::{run, RunResult};
use lsogp_sim::Plant;
use lsogp_testkit::process::{assert_keys, succeeded, temp_dir};

fn run_seed(plant: Plant, seed: u64) -> RunResult {
    let mut learner = LocalLearner::new(plant.learner_params().check().unwrap());
    let mut task = plant.task(seed, None);
    let cfg = plant.run_config(seed, plant.default_max_iterations());
    run(&mut learner, &mut task, &cfg).unwrap()
}

fn success(plant: Plant, budget: usize) -> (usize, Vec<usize>) {
    let mut its = Vec::new();
    let mut ok = 0;
    for seed in 0..20 {
        let r = run_seed(plant, seed);
        if r.reached {
            ok += 1;
            assert!(r.iterations.len() <= budget);
            its.push(r.iterations.len());
        }
        // Success is judged on the true state: the recorded (true) distance at the end is within
        // the tolerance (arm: 0.02 m; mecanum: 0.05 m and 0.05 rad, so at most 0.05·√2).
        let last = r.iterations.last().unwrap();
        if r.reached {
            let tol = if plant == Plant::Arm {
                0.02
            } else {
                0.05 * 2f64.sqrt()
            };
            assert!(last.distance <= tol, "seed {seed}: {}", last.distance);
        } else {
            assert_eq!(r.iterations.len(), budget);
        }
    }
    (ok, its)
}

#[test]
fn mecanum_reaches_the_paper_goal_for_19_of_20_seeds_within_250_iterations() {
    let (ok, its) = success(Plant::Mecanum, 250);
    assert!(ok >= 19, "only {ok}/20 reached (iterations {its:?})");
}

#[test]
fn arm_touches_19_of_20_random_goals_within_500_iterations() {
    let (ok, its) = success(Plant::Arm, 500);
    assert!(ok >= 19, "only {ok}/20 reached (iterations {its:?})");
}

#[test]
fn runs_are_deterministic_for_a_seed() {
    for plant in [Plant::Mecanum, Plant::Arm] {
        let (a, b) = (run_seed(plant, 7), run_seed(plant, 7));
        assert_eq!(a.iterations.len(), b.iterations.len());
        for (x, y) in a.iterations.iter().zip(&b.iterations) {
            assert_eq!(x.state, y.state);
            assert_eq!(x.jacobian_error.to_bits(), y.jacobian_error.to_bits());
            assert_eq!((x.leaves, x.basis_points), (y.leaves, y.basis_points));
        }
        let c = run_seed(plant, 8);
        assert_ne!(
            a.iterations[5].state, c.iterations[5].state,
            "seeds must differ"
        );
    }
}

fn bin() -> Command {
    Command::new(env!("CARGO_BIN_EXE_lsogp-sim"))
}

#[test]
fn run_writes_csv_json_hgrm_and_plots() {
    for plant in ["mecanum", "arm"] {
        let d = temp_dir(&format!("sim-{plant}"));
        let out = bin()
            .args(["run", plant, "--seed", "3", "--out", d.to_str().unwrap()])
            .output()
            .unwrap();
        succeeded(out, plant);
        let s: serde_json::Value =
            serde_json::from_str(&std::fs::read_to_string(d.join("summary.json")).unwrap())
                .unwrap();
        assert_keys(
            &s,
            &[
                "reached",
                "iterations",
                "final_error",
                "latency_us",
                "leaves",
                "basis_points",
            ],
        );
        for k in ["p50", "p99", "max"] {
            assert!(s["latency_us"][k].as_f64().unwrap() > 0.0);
        }
        let n = s["iterations"].as_u64().unwrap() as usize;
        let csv = std::fs::read_to_string(d.join("iterations.csv")).unwrap();
        assert_eq!(csv.lines().count(), n + 1);
        assert!(csv.starts_with("iter,time,s0,s1,s2,distance,jacobian_error,learn_us"));
        let hgrm = std::fs::read_to_string(d.join("latency.hgrm")).unwrap();
        assert!(hgrm.contains("Percentile") && hgrm.contains(&format!("Total count    = {n:12}")));
        for png in ["trajectory.png", "distance.png", "time.png"] {
            let bytes = std::fs::read(d.join(png)).unwrap();
            assert!(bytes.len() > 1000 && bytes.starts_with(b"\x89PNG"), "{png}");
        }
        let _ = std::fs::remove_dir_all(&d);
    }
}

#[test]
fn batch_prints_a_table() {
    let d = temp_dir("sim-batch");
    let out = bin()
        .args([
            "run",
            "arm",
            "--seeds",
            "3",
            "--no-plots",
            "--out",
            d.to_str().unwrap(),
        ])
        .output()
        .unwrap();
    assert!(out.status.success());
    let text = String::from_utf8_lossy(&out.stdout);
    assert!(
        text.contains("| seed | first goal reached | iterations |"),
        "{text}"
    );
    assert!(text.contains("/3 reached"), "{text}");
    assert!(d.join("batch.json").exists() && d.join("seed-2/summary.json").exists());
    let _ = std::fs::remove_dir_all(&d);
}

#[test]
fn bad_arguments_fail_with_a_message() {
    for (args, want) in [
        (vec!["run", "tricycle"], "invalid value 'tricycle'"),
        (
            vec!["run", "arm", "--goal", "1,2"],
            "expected three finite numbers",
        ),
        (
            vec!["run", "arm", "--goal", "a,b,c"],
            "expected three finite numbers",
        ),
        (
            vec!["run", "mecanum", "--max-iterations", "0", "--no-plots"],
            "at least 1",
        ),
        (
            vec!["run", "mecanum", "--max-iterations=-5"],
            "invalid value '-5'",
        ),
        (vec!["run", "arm", "--seeds", "0"], "at least 1"),
    ] {
        let out = bin().args(&args).output().unwrap();
        let err = String::from_utf8_lossy(&out.stderr);
        assert!(!out.status.success(), "{args:?} succeeded");
        assert!(err.contains(want), "{args:?}: {err}");
    }
}

#[test]
fn learned_jacobian_approaches_the_analytic_one_with_local_data() {
    use lsogp::{Estimate, Learner};
    use lsogp_sim::plants::SpiralArm;
    use rand::{Rng, SeedableRng};
    let arm = SpiralArm::standard();
    let q0 = [0.2, -0.3, 0.5, 0.1, -0.6, 0.4, 0.3];
    let mut learner = LocalLearner::new(Plant::Arm.learner_params().check().unwrap());
    let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(1);
    let mut est = Estimate::new(7, 3);
    let mut errors = Vec::new();
    for n in 1..=2000 {
        let q: [f64; 7] = std::array::from_fn(|i| q0[i] + rng.random_range(-0.3..0.3));
        let p = arm.fk(&q);
        let y = [p.x, p.y, p.z].map(|v| v + rng.random_range(-0.01..0.01));
        learner.learn(&q, &y).unwrap();
        if n % 500 == 0 {
            learner.jacobian(&q0, None, &mut est).unwrap();
            let jt = arm.jacobian(&q0);
            let num: f64 = est
                .jacobian
                .iter()
                .zip(&jt)
                .map(|(a, b)| (a - b).powi(2))
                .sum();
            let den: f64 = jt.iter().map(|b| b * b).sum();
            errors.push((num / den).sqrt());
        }
    }
    assert!(
        *errors.last().unwrap() < 0.15,
        "relative Jacobian error {errors:?}"
    );
}

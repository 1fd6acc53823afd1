//! Black-box tests of `lsogp-bench scaling` and `accuracy` at toy sizes: the real binary runs,
//! writes its tables, JSON and plots, and the figures it reports are consistent (the online GP,
//! friedrich and the exact GP agree on the error). Nothing here asserts a time.
#![allow(clippy::unwrap_used, clippy::expect_used, clippy::panic, missing_docs)]

use std::path::PathBuf;
use std::process::Command;

use lsogp_testkit::process::{json_file, succeeded, temp_dir};

fn rows(p: PathBuf) -> Vec<serde_json::Value> {
    json_file(&p).as_array().unwrap().clone()
}

/// `lsogp-bench ARGS --out OUT`: its output (not yet checked for success).
fn bench(args: &[&str], out: &std::path::Path) -> std::process::Output {
    Command::new(env!("CARGO_BIN_EXE_lsogp-bench"))
        .args(args)
        .arg("--out")
        .arg(out)
        .output()
        .unwrap()
}

#[test]
fn scaling_writes_its_table_and_the_batch_learners_agree() {
    let d = temp_dir("harness-scaling");
    let out = bench(
        &[
            "scaling",
            "--max-t",
            "1200",
            "--checkpoints",
            "400,1200",
            "--batch-at",
            "400",
            "--updates",
            "3",
            "--test-points",
            "100",
            "--timed-points",
            "5",
            "--targets",
            "arm",
        ],
        &d,
    );
    succeeded(out, "lsogp-bench");
    for f in ["scaling.md", "update-arm.png", "nmse-arm.png"] {
        assert!(d.join(f).exists(), "{f}");
    }
    let rows = rows(d.join("scaling.json"));
    let find = |t: u64, l: &str| {
        rows.iter()
            .find(|r| r["t"] == t && r["learner"] == l)
            .unwrap_or_else(|| panic!("no row {t} {l}"))
            .clone()
    };
    let (ogp, exact, fr) = (
        find(400, "OGP (full)"),
        find(400, "exact GP (refit)"),
        find(400, "friedrich"),
    );
    // The three are the same GP: the same error on the same held-out points.
    let e = exact["nmse"].as_f64().unwrap();
    for r in [&ogp, &fr] {
        assert!((r["nmse"].as_f64().unwrap() - e).abs() < 1e-6 * e.max(1.0));
        assert_eq!(r["updates"], 3);
    }
    for l in ["LSOGP nearest", "LSOGP mixture", "SOGP"] {
        let r = find(1200, l);
        assert_eq!(r["updates"], 800);
        assert!(r["nmse"].as_f64().unwrap().is_finite());
        assert!(r["memory_bytes"].as_u64().unwrap() > 0);
    }
}

#[test]
fn accuracy_reports_every_r_max_against_the_exact_gp() {
    let d = temp_dir("harness-accuracy");
    let out = bench(
        &[
            "accuracy",
            "--samples",
            "600",
            "--r-max",
            "20,50",
            "--test-points",
            "100",
        ],
        &d,
    );
    succeeded(out, "lsogp-bench");
    let rows = rows(d.join("accuracy.json"));
    // Per input stream: the exact GP, and per r_max the tree (nearest, mixture), the split
    // tree (blend, nearest, mixture) and one SOGP.
    assert_eq!(rows.len(), 2 * (1 + 2 * 6));
    for r in &rows {
        let ratio = r["ratio_to_exact"].as_f64().unwrap();
        assert!(ratio.is_finite() && ratio > 0.0, "{r}");
    }
    assert!(std::fs::read_to_string(d.join("accuracy.md"))
        .unwrap()
        .contains("| Exploration | preset | LSOGP mixture | 50 |"));
    assert!(rows.iter().any(|r| r["learner"] == "Split blend"));
}

#[test]
fn accuracy_with_fit_points_runs_the_fitted_parameters_beside_the_preset() {
    let d = temp_dir("harness-accuracy-fit");
    let out = bench(
        &[
            "accuracy",
            "--samples",
            "300",
            "--r-max",
            "30",
            "--test-points",
            "50",
            "--inputs",
            "exploration",
            "--topology",
            "split",
            "--fit-points",
            "120",
        ],
        &d,
    );
    succeeded(out, "lsogp-bench");
    let table = rows(d.join("accuracy.json"));
    // The exact GP and the three split-tree rules, once with each parameter set.
    assert_eq!(table.len(), 2 * 4);
    for label in ["preset", "fitted"] {
        assert_eq!(table.iter().filter(|r| r["params"] == label).count(), 4);
    }
    for r in &table {
        assert!(r["nmse"].as_f64().unwrap().is_finite(), "{r}");
    }
    let fits = rows(d.join("fit.json"));
    assert_eq!(fits.len(), 1);
    assert_eq!(fits[0]["points"], 120);
    assert_eq!(fits[0]["length_scales"].as_array().unwrap().len(), 7);
    assert_eq!(fits[0]["noise_std"].as_array().unwrap().len(), 3);
    assert!(fits[0]["log_likelihood"].as_f64().unwrap().is_finite());
    // --fit-only: the fits alone.
    let only = temp_dir("harness-accuracy-fit-only");
    let out = bench(
        &[
            "accuracy",
            "--samples",
            "300",
            "--inputs",
            "exploration",
            "--fit-points",
            "100",
            "--fit-only",
        ],
        &only,
    );
    succeeded(out, "lsogp-bench");
    assert!(!only.join("accuracy.json").exists());
    assert_eq!(rows(only.join("fit.json"))[0]["points"], 100);
}

#[test]
fn drift_tests_every_learner_on_the_changed_arm() {
    let d = temp_dir("harness-drift");
    let small = [
        "drift",
        "--before",
        "400",
        "--after",
        "300",
        "--test-points",
        "100",
    ];
    let out = bench(&[&small[..], &["--told", "0.8"]].concat(), &d);
    succeeded(out, "lsogp-bench drift");
    let all = rows(d.join("drift.json"));
    assert_eq!(all.len(), 6);
    let row = |learner: &str, on: &str| {
        all.iter()
            .find(|r| r["learner"] == learner && r["trained_on"].as_str().unwrap().starts_with(on))
            .unwrap()
            .clone()
    };
    let nmse = |learner: &str, on: &str| row(learner, on)["nmse_mean"].as_f64().unwrap();
    let (none, auto) = (
        "LSOGP (split blend), forgetting none",
        "LSOGP (split blend), forgetting auto",
    );
    // Old data that contradicts the changed arm does harm: the model of the new samples alone
    // is the better one; forgetting takes back part of the harm, and so does being told.
    assert!(nmse("exact GP", "the post") < nmse("exact GP", "everything"));
    assert!(nmse(none, "the post") < nmse(none, "everything"));
    assert!(nmse(auto, "everything") < nmse(none, "everything"));
    assert!(nmse(none, "everything, told") < nmse(none, "everything"));
    assert!(row(auto, "everything")["forgets"].as_u64().unwrap() > 0);
    assert_eq!(row(none, "everything")["forgets"].as_u64(), Some(0));
    for r in &all {
        assert!(r["nmse_mean"].as_f64().unwrap().is_finite(), "{r}");
    }
    // Nothing changes: auto takes no step and answers as without forgetting.
    let s = d.join("stationary");
    let out = bench(&[&small[..], &["--stationary"]].concat(), &s);
    succeeded(out, "lsogp-bench drift --stationary");
    let rows = rows(s.join("drift.json"));
    let of = |learner: &str| {
        rows.iter()
            .find(|r| r["learner"] == learner && r["trained_on"] == "everything")
            .unwrap()
    };
    assert_eq!(of(auto)["forgets"].as_u64(), Some(0));
    assert_eq!(of(auto)["nmse"], of(none)["nmse"]);
    // A change the arm has no part for is refused.
    let out = Command::new(env!("CARGO_BIN_EXE_lsogp-bench"))
        .args(["drift", "--change", "wheel-radius:0.5", "--out"])
        .arg(d.join("bad"))
        .output()
        .unwrap();
    assert!(!out.status.success());
}

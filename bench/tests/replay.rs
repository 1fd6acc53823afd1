//! Black-box tests of `lsogp-bench replay`: the real binary on small generated CSV files.
#![allow(clippy::unwrap_used, clippy::expect_used, clippy::panic, missing_docs)]

use std::path::{Path, PathBuf};
use std::process::{Command, Output};

use lsogp_testkit::process::{assert_keys, temp_dir};

fn bin() -> Command {
    Command::new(env!("CARGO_BIN_EXE_lsogp-bench"))
}

/// A fresh directory, unique per test.
fn dir(name: &str) -> PathBuf {
    temp_dir(&format!("replay-{name}"))
}

fn write(path: &Path, text: &str) {
    std::fs::write(path, text).unwrap();
}

/// `n` rows of a smooth 2-D → 2-D function on a deterministic grid-like sequence.
fn data(n: usize, offset: f64) -> String {
    let mut s = String::from("x0,x1,y0,y1\n");
    for i in 0..n {
        let a = ((i as f64) * 0.618 + offset).fract() * 4.0 - 2.0;
        let b = ((i as f64) * 0.414 + offset).fract() * 4.0 - 2.0;
        s += &format!("{a},{b},{},{}\n", a.sin() * b.cos(), 0.5 * a - b * b * 0.1);
    }
    s
}

fn run(args: &[&str]) -> Output {
    bin().args(args).output().unwrap()
}

/// `lsogp-bench replay --train TRAIN --test TEST --out OUT`.
fn replay(train: &Path, test: &Path, out: &Path) -> Output {
    let p = |x: &Path| x.to_str().unwrap().to_string();
    run(&[
        "replay",
        "--train",
        &p(train),
        "--test",
        &p(test),
        "--out",
        &p(out),
    ])
}

fn summary(out: &Output) -> serde_json::Value {
    assert!(
        out.status.success(),
        "stderr: {}",
        String::from_utf8_lossy(&out.stderr)
    );
    let stdout = String::from_utf8(out.stdout.clone()).unwrap();
    serde_json::from_str(stdout.lines().last().unwrap()).unwrap()
}

#[test]
fn replay_learns_predicts_and_reports() {
    let d = dir("ok");
    let (train, test, pred) = (d.join("train.csv"), d.join("test.csv"), d.join("pred.csv"));
    write(&train, &data(400, 0.0));
    write(&test, &data(50, 0.37));
    let p = |x: &PathBuf| x.to_str().unwrap().to_string();
    let base = [
        "replay",
        "--train",
        &p(&train),
        "--test",
        &p(&test),
        "--out",
        &p(&pred),
    ];
    let mut outs = Vec::new();
    for extra in [
        vec!["--noise", "0.01", "--precision", "1,2"],
        vec![
            "--predict",
            "mixture:3",
            "--r-max",
            "20",
            "--prune-after",
            "10",
        ],
        vec!["--single", "--r-max", "30"],
        vec!["--exact"],
    ] {
        let args: Vec<&str> = base.iter().copied().chain(extra.iter().copied()).collect();
        let s = summary(&run(&args));
        assert_keys(
            &s,
            &[
                "train",
                "test",
                "leaves",
                "basis_points",
                "nmse",
                "update_us",
                "predict_us",
            ],
        );
        for key in ["p50", "p99", "max"] {
            assert!(s["update_us"][key].as_f64().unwrap() > 0.0);
            assert!(s["predict_us"][key].as_f64().unwrap() > 0.0);
        }
        assert_eq!(s["train"], 400);
        assert_eq!(s["test"], 50);
        let nmse: Vec<f64> = s["nmse"]
            .as_array()
            .unwrap()
            .iter()
            .map(|v| v.as_f64().unwrap())
            .collect();
        assert_eq!(nmse.len(), 2);
        let text = std::fs::read_to_string(&pred).unwrap();
        let mut lines = text.lines();
        assert_eq!(lines.next(), Some("mean0,mean1,var0,var1"));
        assert_eq!(lines.count(), 50);
        outs.push((extra.join(" "), nmse, s["leaves"].as_u64().unwrap()));
    }
    // The smooth function is learnable: every learner does far better than the mean.
    for (what, nmse, _) in &outs {
        assert!(nmse.iter().all(|&e| e < 0.1), "{what}: nmse {nmse:?}");
    }
    assert!(outs[1].2 > 1, "r_max 20 must grow a tree");
    assert_eq!(outs[2].2, 1, "--single is one model");
    let _ = std::fs::remove_dir_all(&d);
}

#[test]
fn bad_files_fail_with_file_and_line() {
    let d = dir("bad");
    let good = d.join("good.csv");
    write(&good, &data(20, 0.0));
    let cases: Vec<(&str, String, &str)> = vec![
        ("ragged", "x0,x1,y0\n1,2,3\n1,2\n".into(), "ragged.csv:3"),
        (
            "nan-text",
            "x0,x1,y0\n1,2,3\n1,abc,3\n".into(),
            "nan-text.csv:3",
        ),
        (
            "noy",
            "x0,x1\n1,2\n".into(),
            "noy.csv:1: the header must be",
        ),
        ("header", "a,b,c\n1,2,3\n".into(), "header.csv:1"),
        ("empty", "".into(), "empty.csv:1: the header must be"),
        ("inf", "x0,y0\n1,inf\n".into(), "inf.csv:2"),
    ];
    for (name, text, want) in &cases {
        let f = d.join(format!("{name}.csv"));
        write(&f, text);
        let out = replay(&f, &good, &d.join("o.csv"));
        let err = String::from_utf8_lossy(&out.stderr);
        assert!(!out.status.success(), "{name} accepted");
        assert!(err.contains(want), "{name}: stderr {err:?} lacks {want:?}");
    }
    // Missing file, and a test file whose dimensions differ from the training file.
    let out = replay(Path::new("/nonexistent/t.csv"), &good, Path::new("/tmp/x"));
    assert!(!out.status.success());
    assert!(String::from_utf8_lossy(&out.stderr).contains("/nonexistent/t.csv"));
    let other = d.join("other.csv");
    write(&other, "x0,x1,x2,y0,y1\n1,2,3,4,5\n");
    let out = replay(&good, &other, &d.join("o.csv"));
    let err = String::from_utf8_lossy(&out.stderr);
    assert!(!out.status.success() && err.contains("other.csv"), "{err}");
    let _ = std::fs::remove_dir_all(&d);
}

#[test]
fn a_config_file_sets_the_parameters_and_flags_beside_it_override_it() {
    let d = dir("config");
    let (train, test, pred) = (d.join("train.csv"), d.join("test.csv"), d.join("pred.csv"));
    write(&train, &data(300, 0.0));
    write(&test, &data(40, 0.37));
    let cfg = d.join("p.toml");
    let p = lsogp::Params {
        r_max: 30,
        max_children: 30,
        topology: lsogp::Topology::Single,
        ..lsogp::Params::new(2, 2)
    };
    write(&cfg, &toml::to_string(&p).unwrap());
    let s = |x: &Path| x.to_str().unwrap().to_string();
    let base = [
        "replay",
        "--train",
        &s(&train),
        "--test",
        &s(&test),
        "--out",
        &s(&pred),
    ];
    let with = |extra: &[&str]| {
        let mut args: Vec<&str> = base.to_vec();
        args.extend_from_slice(extra);
        run(&args)
    };
    let cfg_s = s(&cfg);
    let from_file = summary(&with(&["--config", &cfg_s]));
    assert_eq!(from_file["leaves"], 1);
    assert_eq!(from_file["basis_points"], 30, "{from_file}");
    let overridden = summary(&with(&["--config", &cfg_s, "--r-max", "12"]));
    assert_eq!(overridden["basis_points"], 12, "{overridden}");
    // A configuration for other dimensions is refused.
    write(&cfg, &toml::to_string(&lsogp::Params::new(3, 2)).unwrap());
    let out = with(&["--config", &cfg_s]);
    assert!(!out.status.success());
    let err = String::from_utf8_lossy(&out.stderr);
    assert!(err.contains("(3, 2)") && err.contains("(2, 2)"), "{err}");
    // A partial configuration takes its dimensions from the data.
    write(&cfg, "topology = \"single\"\nr-max = 20\n");
    let partial = summary(&with(&["--config", &cfg_s]));
    assert_eq!(
        (partial["leaves"].as_u64(), partial["basis_points"].as_u64()),
        (Some(1), Some(20)),
        "{partial}"
    );
    // A typo is refused with its line and the key meant.
    write(&cfg, "topology = \"single\"\nr_max = 20\n");
    let out = with(&["--config", &cfg_s]);
    assert!(!out.status.success());
    let err = String::from_utf8_lossy(&out.stderr);
    assert!(
        err.contains("line 2: unknown key `r_max`; did you mean `r-max`?"),
        "{err}"
    );
    let _ = std::fs::remove_dir_all(&d);
}

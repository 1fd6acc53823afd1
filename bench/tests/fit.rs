//! Black-box tests of `lsogp-bench fit`: the real binary fits a generated CSV and writes a
//! complete parameter TOML that reads back to the same `Params` (what `lsogp-service
//! --config` reads); bad data fails with a clear error and writes nothing. No time asserted.
#![allow(clippy::unwrap_used, clippy::expect_used, clippy::panic, missing_docs)]

use std::path::Path;
use std::process::{Command, Output};

use lsogp::{Params, Precision};
use lsogp_testkit::process::{succeeded, temp_dir};

fn fit(data: &Path, out: &Path, extra: &[&str]) -> Output {
    Command::new(env!("CARGO_BIN_EXE_lsogp-bench"))
        .arg("fit")
        .arg("--data")
        .arg(data)
        .arg("--out")
        .arg(out)
        .args(["--restarts", "1", "--max-iters", "40"])
        .args(extra)
        .output()
        .unwrap()
}

/// `n` rows of a smooth 2 → 1 target with a little deterministic "noise".
fn csv(n: usize) -> String {
    let mut s = String::from("x0,x1,y0\n");
    for i in 0..n {
        let a = ((i as f64) * 0.618).fract() * 4.0 - 2.0;
        let b = ((i as f64) * 0.414).fract() * 4.0 - 2.0;
        let e = 0.05 * ((i as f64) * 12.9898).sin();
        s += &format!("{a},{b},{}\n", (1.3 * a).sin() + 0.2 * b + e);
    }
    s
}

#[test]
fn fit_writes_a_toml_that_reads_back_to_the_same_params() {
    let d = temp_dir("fit-ok");
    let data = d.join("data.csv");
    std::fs::write(&data, csv(150)).unwrap();
    for (extra, isotropic) in [
        (&[][..], false),
        (&["--isotropic", "--shared-noise"][..], true),
    ] {
        let out = d.join("params.toml");
        let o = succeeded(fit(&data, &out, extra), "lsogp-bench fit");
        let summary: serde_json::Value =
            serde_json::from_str(String::from_utf8_lossy(&o.stdout).trim()).unwrap();
        assert_eq!(summary["points"], 150);
        assert!(summary["log_likelihood"].as_f64().unwrap().is_finite());
        let text = std::fs::read_to_string(&out).unwrap();
        let p: Params = toml::from_str(&text).unwrap();
        assert!(p.check().is_ok(), "{text}");
        assert_eq!(
            toml::to_string(&p).unwrap(),
            text,
            "the TOML does not round-trip"
        );
        assert_eq!((p.input_dim, p.output_dim), (2, 1));
        match (&p.precision, isotropic) {
            (Precision::Diagonal(v), false) => assert_eq!(v.len(), 2),
            (Precision::Isotropic(_), true) => {}
            (other, _) => panic!("precision {other:?} for isotropic = {isotropic}"),
        }
        // The rest is the defaults': a complete configuration.
        let defaults = Params::new(2, 1);
        assert_eq!((p.r_max, p.topology), (defaults.r_max, defaults.topology));
        std::fs::remove_file(&out).unwrap();
    }
    let _ = std::fs::remove_dir_all(&d);
}

#[test]
fn bad_data_fails_clearly_and_writes_nothing() {
    let d = temp_dir("fit-bad");
    let cases = [
        (
            "ragged",
            "x0,x1,y0\n1,2,3\n1,2\n4,5,6\n".to_string(),
            "ragged.csv:3",
        ),
        (
            "nan",
            "x0,x1,y0\n1,2,3\n1,nan,3\n4,5,6\n".to_string(),
            "nan.csv:3",
        ),
        (
            "constant",
            "x0,x1,y0\n1,2,3\n2,1,3\n4,5,3\n".to_string(),
            "output 0 is constant",
        ),
        ("one", "x0,x1,y0\n1,2,3\n".to_string(), "at least 2"),
    ];
    for (name, text, want) in cases {
        let data = d.join(format!("{name}.csv"));
        std::fs::write(&data, text).unwrap();
        let out = d.join(format!("{name}.toml"));
        let o = fit(&data, &out, &[]);
        let err = String::from_utf8_lossy(&o.stderr);
        assert!(!o.status.success(), "{name} accepted");
        assert!(err.contains(want), "{name}: {err}");
        assert!(!out.exists(), "{name}: a file was written");
    }
    let _ = std::fs::remove_dir_all(&d);
}

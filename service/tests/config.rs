//! `lsogp-service --config`, black-box: a configuration with a typo, a value of the wrong type
//! or out of range is refused at start with a message naming the key as the file spells it,
//! its line and, for a typo, the key meant; the service's own keys are read beside the
//! learner's. `lsogp_service::run` refuses what the flags refuse for a `Config` built in code.
#![allow(clippy::unwrap_used, clippy::expect_used, clippy::panic, missing_docs)]

mod common;
use common::*;

/// Start the service on `config` (it must refuse it) and return its stderr.
fn refused(test: &str, config: &str) -> String {
    let dir = process::temp_dir(test);
    let path = dir.join("c.toml");
    std::fs::write(&path, config).unwrap();
    let out = std::process::Command::new(env!("CARGO_BIN_EXE_lsogp-service"))
        .args(["--name", &process::unique(test), "--config"])
        .arg(&path)
        .output()
        .unwrap();
    let _ = std::fs::remove_dir_all(&dir);
    assert!(!out.status.success(), "{config:?} was taken");
    String::from_utf8_lossy(&out.stderr).into_owned()
}

#[test]
fn a_bad_configuration_is_refused_naming_the_key_its_line_and_the_key_meant() {
    let _w = watchdog(60);
    let base = "input-dim = 7\noutput-dim = 3\n";
    for (config, wanted) in [
        (
            format!("{base}r_max = 400\n"),
            "line 3: unknown key `r_max`; did you mean `r-max`?",
        ),
        (
            format!("{base}nosie-std = [0.5]\n"),
            "line 3: unknown key `nosie-std`; did you mean `noise-std`?",
        ),
        // The service's own keys are suggested like the learner's.
        (
            format!("{base}journal-fsnyc = \"always\"\n"),
            "did you mean `journal-fsync`?",
        ),
        (format!("{base}\nr-max = \"many\"\n"), "line 4: `r-max`: "),
        // A value out of range is named as the file spells its key.
        (
            format!("{base}min-residual = 2.0\n"),
            "`min-residual` must be in (0, 1)",
        ),
        (
            format!("{base}journal-fsync = \"sometimes\"\n"),
            "journal-fsync",
        ),
    ] {
        let err = refused("cfg-bad", &config);
        assert!(err.contains(wanted), "{config:?}: {err}");
    }
}

#[test]
fn run_refuses_what_the_flags_refuse_for_a_config_built_in_code() {
    let _w = watchdog(60);
    let dir = process::temp_dir("cfg-run");
    let cfg = |fit_points: usize, snapshot: Option<std::path::PathBuf>| lsogp_service::Config {
        name: process::unique("cfg-run"),
        params: lsogp::Params::arm().check().unwrap(),
        snapshot,
        snapshot_every: None,
        max_streams: lsogp_service::DEFAULT_MAX_STREAMS,
        capacity: lsogp_client::wire::settings::Capacity::default(),
        fit: lsogp_service::FitConfig {
            settings: lsogp::fit::FitSettings {
                max_points: fit_points,
                ..Default::default()
            },
            ..Default::default()
        },
        zenoh: None,
        wait: lsogp_service::Wait::Event,
        journal: None,
        on_mismatch: None,
    };
    let stop = std::sync::atomic::AtomicBool::new(true);
    let e = lsogp_service::run(&cfg(30_000, None), &stop).unwrap_err();
    assert!(e.to_string().starts_with("--fit-points 30000: "), "{e}");
    // A folder where the snapshot file should be.
    let e = lsogp_service::run(&cfg(1000, Some(dir.clone())), &stop).unwrap_err();
    assert!(e.to_string().contains("not a regular file"), "{e}");
    let _ = std::fs::remove_dir_all(&dir);
}

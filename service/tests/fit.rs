//! Hyperparameters fitted while serving (`--fit-after`, `ctl fit`, `ctl params`): the swap
//! fails no request, the swapped-in model answers bit for bit what a model built directly with
//! the fitted parameters on the same samples answers, a snapshot taken after the swap restores
//! the fitted model, and a poor kernel ends at least 2× better in nMSE with `--fit-after`.
#![allow(clippy::unwrap_used, clippy::expect_used, clippy::panic)]

mod common;

use std::sync::atomic::{AtomicBool, AtomicU64, Ordering};
use std::sync::Arc;
use std::time::{Duration, Instant};

use common::*;
use lsogp::{Estimate, Learner, Lsogp, Params, Precision, Workspace};
use lsogp_client::Client;

/// A kernel far too narrow for the data (length-scale 0.2 on inputs spread over [-1.5, 1.5]).
fn poor_config(dir: &std::path::Path) -> std::path::PathBuf {
    let p = Params {
        precision: Precision::Isotropic(25.0),
        r_max: 100,
        ..Params::arm()
    };
    let path = dir.join("poor.toml");
    std::fs::write(&path, toml::to_string(&p).unwrap()).unwrap();
    path
}

fn learn_all(c: &mut Client, rows: &[([f64; 7], [f64; 3])]) {
    let xs: Vec<f64> = rows.iter().flat_map(|r| r.0).collect();
    let ys: Vec<f64> = rows.iter().flat_map(|r| r.1).collect();
    let rep = c.learn_batch(&xs, &ys).unwrap();
    assert_eq!(rep.learned, rows.len() as u64);
}

/// `ctl params` as JSON, and its parameters.
fn params_of(name: &str) -> (serde_json::Value, Params) {
    let v = ctl_json(name, &["params"]);
    let p: Params = serde_json::from_value(v.clone()).unwrap();
    (v, p)
}

/// Poll `ctl params` until `"fitted": true` (120 s at most).
fn until_fitted(name: &str) -> Params {
    let end = Instant::now() + Duration::from_secs(120);
    loop {
        let (v, p) = params_of(name);
        if v["fitted"] == true {
            return p;
        }
        assert!(Instant::now() < end, "never fitted: {v}");
        std::thread::sleep(Duration::from_millis(200));
    }
}

fn nmse(c: &mut Client, test: &[([f64; 7], [f64; 3])]) -> f64 {
    let mut est = Estimate::new(7, 3);
    let (mut err, mut var) = ([0.0; 3], [0.0; 3]);
    let mean: Vec<f64> = (0..3)
        .map(|j| test.iter().map(|t| t.1[j]).sum::<f64>() / test.len() as f64)
        .collect();
    for (x, y) in test {
        c.predict(x, None, &mut est).unwrap();
        for j in 0..3 {
            err[j] += (est.mean[j] - y[j]).powi(2);
            var[j] += (y[j] - mean[j]).powi(2);
        }
    }
    (0..3).map(|j| err[j] / var[j]).sum::<f64>() / 3.0
}

#[test]
fn fit_after_swaps_without_failing_a_request_and_a_snapshot_keeps_the_fitted_model() {
    let _w = watchdog(300);
    let dir = process::temp_dir("fit-swap");
    let config = poor_config(&dir);
    let snap = dir.join("model.snap");
    let name = process::unique("fit-swap");
    let (cfg, snap_s) = (config.to_string_lossy(), snap.to_string_lossy());
    let mut svc = Service::start_with(
        &name,
        &[
            "--config",
            &cfg,
            "--fit-after",
            "400",
            "--fit-points",
            "400",
            "--snapshot",
            &snap_s,
            "--snapshot-every",
            "0",
        ],
    );
    let mut c = svc.client();
    let (v, before) = params_of(&name);
    assert_eq!(v["fitted"], false);
    assert_eq!(before.precision, Precision::Isotropic(25.0));
    // A second client queries without pause from before the fit until after the swap.
    let stop = Arc::new(AtomicBool::new(false));
    let (answers, failures) = (Arc::new(AtomicU64::new(0)), Arc::new(AtomicU64::new(0)));
    let querier = {
        let (stop, answers, failures) = (stop.clone(), answers.clone(), failures.clone());
        let name = name.clone();
        std::thread::spawn(move || {
            let mut q = Client::connect(&name, Duration::from_secs(5)).unwrap();
            let mut est = Estimate::new(7, 3);
            let mut i = 0u64;
            while !stop.load(Ordering::Relaxed) {
                i += 1;
                let x: [f64; 7] = std::array::from_fn(|k| ((i + k as u64) as f64 * 0.37).sin());
                match q.jacobian(&x, None, &mut est) {
                    Ok(()) => answers.fetch_add(1, Ordering::Relaxed),
                    Err(_) => failures.fetch_add(1, Ordering::Relaxed),
                };
            }
        })
    };
    let data = samples(900, 31);
    // The 400th sample starts the fit; the next 500 arrive while it runs (or after).
    learn_all(&mut c, &data[..400]);
    for chunk in data[400..].chunks(50) {
        learn_all(&mut c, chunk);
    }
    let fitted = until_fitted(&name);
    std::thread::sleep(Duration::from_millis(200));
    stop.store(true, Ordering::Relaxed);
    querier.join().unwrap();
    let (ok, failed) = (
        answers.load(Ordering::Relaxed),
        failures.load(Ordering::Relaxed),
    );
    assert_eq!(failed, 0, "{failed} of {} requests failed", ok + failed);
    assert!(ok > 0);
    assert!(
        matches!(&fitted.precision, Precision::Diagonal(p) if p.len() == 7),
        "{:?}",
        fitted.precision
    );
    // The reservoir held every sample, in order: the swapped-in model is the direct build.
    let mut direct = Lsogp::new(fitted.clone().check().unwrap());
    for (x, y) in &data {
        direct.learn(x, y).unwrap();
    }
    let mut ws = Workspace::new(&direct);
    let test = samples(40, 32);
    let compare = |c: &mut Client, direct: &Lsogp, ws: &mut Workspace| {
        let (mut got, mut want) = (Estimate::new(7, 3), Estimate::new(7, 3));
        for (x, _) in &test {
            c.jacobian(x, None, &mut got).unwrap();
            direct
                .jacobian(
                    x,
                    ws,
                    &mut want.mean,
                    &mut want.var,
                    &mut want.jacobian,
                    &mut want.var_grad,
                )
                .unwrap();
            assert_eq!(got.mean, want.mean);
            assert_eq!(got.var, want.var);
            assert_eq!(got.jacobian, want.jacobian);
        }
    };
    compare(&mut c, &direct, &mut ws);
    assert_eq!(c.stats().unwrap().learned, 900);
    // A snapshot after the swap restores the fitted model and its flag.
    ctl_json(&name, &["snapshot"]);
    drop(c);
    assert!(svc.terminate().success());
    let name2 = process::unique("fit-swap-restored");
    let _svc2 = Service::start_with(&name2, &["--config", &cfg, "--snapshot", &snap_s]);
    let mut c2 = Client::connect(&name2, Duration::from_secs(5)).unwrap();
    let (v2, restored) = params_of(&name2);
    assert_eq!(v2["fitted"], true);
    assert_eq!(restored, fitted);
    compare(&mut c2, &direct, &mut ws);
    // The reservoir came back with the snapshot: a refit has every sample to work on.
    c2.fit().unwrap();
}

#[test]
fn ctl_fit_refits_on_the_reservoir_and_is_refused_without_samples() {
    let _w = watchdog(300);
    let dir = process::temp_dir("fit-ctl");
    let config = poor_config(&dir);
    let name = process::unique("fit-ctl");
    let cfg = config.to_string_lossy();
    let _svc = Service::start_with(&name, &["--config", &cfg, "--fit-points", "300"]);
    let mut c = Client::connect(&name, Duration::from_secs(5)).unwrap();
    // Nothing learned yet: nothing to fit on.
    let out = std::process::Command::new(env!("CARGO_BIN_EXE_lsogp-service"))
        .args(["ctl", "--name", &name, "fit"])
        .output()
        .unwrap();
    assert!(
        !out.status.success(),
        "a fit on an empty reservoir was accepted"
    );
    assert!(matches!(
        c.fit(),
        Err(lsogp_client::ClientError::Rejected { .. })
    ));
    learn_all(&mut c, &samples(300, 41));
    assert_eq!(ctl_json(&name, &["fit"])["fit_started"], true);
    let p = until_fitted(&name);
    assert_ne!(p.precision, Precision::Isotropic(25.0));
    // The Rust client reads the same text.
    let v: serde_json::Value = serde_json::from_str(&c.params_json().unwrap()).unwrap();
    assert_eq!(v, ctl_json(&name, &["params"]));
    for key in [
        "input-dim",
        "output-dim",
        "precision",
        "signal-var",
        "noise-std",
        "r-max",
    ] {
        assert!(v.get(key).is_some(), "no {key} in {v}");
    }
}

#[test]
fn fit_after_1000_on_a_poor_kernel_ends_at_least_twice_as_accurate() {
    let _w = watchdog(300);
    let dir = process::temp_dir("fit-gain");
    let config = poor_config(&dir);
    let cfg = config.to_string_lossy();
    let (fit_name, plain_name) = (process::unique("fit-gain"), process::unique("fit-plain"));
    let _fit = Service::start_with(&fit_name, &["--config", &cfg, "--fit-after", "1000"]);
    let _plain = Service::start_with(&plain_name, &["--config", &cfg]);
    let data = samples(3000, 51);
    // Held out, another seed: never tuned on.
    let test = samples(500, 52);
    let (mut a, mut b) = (
        Client::connect(&fit_name, Duration::from_secs(5)).unwrap(),
        Client::connect(&plain_name, Duration::from_secs(5)).unwrap(),
    );
    for chunk in data.chunks(500) {
        learn_all(&mut a, chunk);
        learn_all(&mut b, chunk);
    }
    until_fitted(&fit_name);
    let (with, without) = (nmse(&mut a, &test), nmse(&mut b, &test));
    eprintln!("nMSE on 500 held-out points: --fit-after 1000 {with:.4e}, without {without:.4e}, ratio {:.1}", without / with);
    assert!(
        without >= 2.0 * with,
        "--fit-after 1000: nMSE {with} against {without} without"
    );
}

#[test]
fn fit_points_above_the_bound_are_refused_and_fits_start_at_most_once_a_second() {
    let _w = watchdog(120);
    let out = std::process::Command::new(env!("CARGO_BIN_EXE_lsogp-service"))
        .args(["--name", &process::unique("fit-bound"), "--preset", "arm"])
        .args(["--fit-points", "30000"])
        .output()
        .unwrap();
    let err = String::from_utf8_lossy(&out.stderr);
    assert!(!out.status.success(), "--fit-points 30000 was taken");
    assert!(
        err.contains("--fit-points") && err.contains("30000") && err.contains("5000"),
        "{err}"
    );
    // A client asking for fit after fit: the first starts, none of those in the next half
    // second does (refused as running, or as asked for within a second of the last start),
    // and the flood writes one warning line, not one per request.
    let dir = process::temp_dir("fit-soon");
    let config = poor_config(&dir);
    let cfg = config.to_string_lossy();
    let name = process::unique("fit-soon");
    let _svc = Service::start_with(&name, &["--config", &cfg, "--fit-points", "20"]);
    let mut c = Client::connect(&name, Duration::from_secs(5)).unwrap();
    learn_all(&mut c, &samples(40, 61));
    c.fit().unwrap();
    let t0 = Instant::now();
    let mut refused = 0;
    while t0.elapsed() < Duration::from_millis(500) {
        if c.fit().is_err() {
            refused += 1;
        } else {
            panic!("a second fit started {:?} after the first", t0.elapsed());
        }
    }
    assert!(refused > 10, "{refused} fit requests in 0.5 s");
    let log = std::fs::read_to_string(std::env::temp_dir().join(format!("{name}.log"))).unwrap();
    let lines = log.matches("fit request refused").count();
    assert!(
        (1..=2).contains(&lines),
        "{lines} log lines for {refused} refused fits:\n{log}"
    );
    // Once the fit has ended and a second has passed, the next one starts.
    until_fitted(&name);
    std::thread::sleep(Duration::from_millis(1100).saturating_sub(t0.elapsed()));
    c.fit().unwrap();
}

#[test]
fn sigterm_stops_the_service_during_a_fit_and_a_long_ingest() {
    let _w = watchdog(300);
    let dir = process::temp_dir("fit-term");
    let config = poor_config(&dir);
    let (cfg, snap) = (
        config.to_string_lossy().to_string(),
        dir.join("m.snap").to_string_lossy().to_string(),
    );
    let name = process::unique("fit-term");
    let mut svc = Service::start_with(
        &name,
        &[
            "--config",
            &cfg,
            "--fit-points",
            "2000",
            "--snapshot",
            &snap,
        ],
    );
    let mut c = Client::connect(&name, Duration::from_secs(5)).unwrap();
    learn_all(&mut c, &samples(3000, 71));
    c.fit().unwrap();
    // A second client streams a long log through the acknowledged ingest meanwhile.
    let stop = Arc::new(AtomicBool::new(false));
    let ingest = {
        let (name, stop) = (name.clone(), Arc::clone(&stop));
        std::thread::spawn(move || {
            let mut c = Client::connect(&name, Duration::from_secs(5)).unwrap();
            let rows = samples(20_000, 72);
            let xs: Vec<f64> = rows.iter().flat_map(|r| r.0).collect();
            let ys: Vec<f64> = rows.iter().flat_map(|r| r.1).collect();
            while !stop.load(Ordering::Relaxed) {
                if c.learn_batch(&xs, &ys).is_err() {
                    break; // the service went away mid-ingest
                }
            }
        })
    };
    std::thread::sleep(Duration::from_millis(500));
    let (v, _) = params_of(&name);
    assert_eq!(
        v["fitted"], false,
        "the fit of 2000 points ended too soon to test"
    );
    let t0 = Instant::now();
    let status = svc.terminate();
    let took = t0.elapsed();
    stop.store(true, Ordering::Relaxed);
    ingest.join().unwrap();
    eprintln!("SIGTERM during a 2000-point fit and an ingest: stopped in {took:?}");
    assert!(status.success(), "{status:?}");
    // It wrote its snapshot on the way out, and the snapshot restores.
    let model = lsogp_service::read_snapshot(std::path::Path::new(&snap), 7, 3).unwrap();
    assert!(model.learned() >= 3000, "{}", model.learned());
}

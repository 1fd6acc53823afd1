//! The service's memory budget and its snapshots under load, over real iceoryx2 shared memory
//! (the service binary spawned under a unique name, with a watchdog, reaped at the end): the
//! budget's flag, TOML key, default and counters; a snapshot taken while learning goes on
//! equals the model at the moment it was asked for; a kill -9 while a snapshot is being
//! written leaves the previous one restorable. No test asserts a latency.
#![allow(clippy::unwrap_used, clippy::expect_used, clippy::panic, missing_docs)]

use std::path::PathBuf;
use std::process::Command;
use std::time::{Duration, Instant};

use lsogp::{Estimate, Learner, LocalLearner, Params};

mod common;
use common::*;

fn temp(test: &str, ext: &str) -> PathBuf {
    let p = std::env::temp_dir().join(format!("lsogp-test-{}-{test}.{ext}", std::process::id()));
    let _ = std::fs::remove_file(&p);
    p
}

/// Wait until `path`'s modification time differs from `before` (a snapshot replaced it).
fn wait_replaced(path: &std::path::Path, before: Option<std::time::SystemTime>) {
    let end = Instant::now() + Duration::from_secs(20);
    while std::fs::metadata(path).and_then(|m| m.modified()).ok() == before {
        assert!(Instant::now() < end, "{} was not written", path.display());
        std::thread::sleep(Duration::from_millis(5));
    }
}

#[test]
fn the_budget_is_the_default_a_flag_or_a_toml_key_and_is_reported() {
    let _w = watchdog(120);
    // The default bounds memory.
    let svc = Service::start("budget-default");
    let j = ctl_json(&svc.name, &["stats"]);
    assert_eq!(
        j["budget"]["max_basis_points"],
        lsogp_service::DEFAULT_MAX_BASIS_POINTS
    );
    drop(svc);
    // A small budget on the arm preset (five full leaves of r_max = 200) over samples from
    // all over the input space: the model makes room, stays within the budget and says so.
    let name = format!("lsogp-test-{}-budget-small", std::process::id());
    let svc = Service::start_with(&name, &["--max-basis-points", "1000"]);
    let mut c = svc.client();
    let mut last = 0;
    for (x, y) in samples(4000, 31) {
        last = c.learn(&x, &y).unwrap();
    }
    let mut e = Estimate::new(7, 3);
    c.predict(&[0.0; 7], Some(last), &mut e).unwrap();
    let j = ctl_json(&name, &["stats"]);
    let b = &j["budget"];
    assert_eq!(b["max_basis_points"], 1000, "{j}");
    assert!(b["basis_points"].as_u64().unwrap() <= 1000, "{j}");
    assert!(b["reclaimed"].as_u64().unwrap() > 0, "{j}");
    assert_eq!(j["learned"], 4000, "{j}");
    // The Rust client's stats carry the same figures.
    let st = c.stats().unwrap();
    assert_eq!(st.max_basis_points, 1000);
    assert!(st.reclaimed > 0 && st.basis_points <= 1000, "{st:?}");
    drop(c);
    drop(svc);
    // The TOML key, and a flag that overrides it.
    let cfg = temp("budget", "toml");
    std::fs::write(
        &cfg,
        "input-dim = 7\noutput-dim = 3\nnoise-std = [0.01]\nr-max = 50\nmax-basis-points = 150\n",
    )
    .unwrap();
    let cfg_s = cfg.to_str().unwrap();
    let name = format!("lsogp-test-{}-budget-toml", std::process::id());
    let svc = Service::start_with(&name, &["--config", cfg_s]);
    assert_eq!(
        ctl_json(&name, &["stats"])["budget"]["max_basis_points"],
        150
    );
    drop(svc);
    let svc = Service::start_with(&name, &["--config", cfg_s, "--max-basis-points", "0"]);
    assert_eq!(ctl_json(&name, &["stats"])["budget"]["max_basis_points"], 0);
    drop(svc);
    // A budget below one full leaf is refused, naming the value and r_max.
    let out = Command::new(env!("CARGO_BIN_EXE_lsogp-service"))
        .args(["--name", &format!("{name}-bad"), "--config", cfg_s])
        .args(["--max-basis-points", "49"])
        .output()
        .unwrap();
    assert!(!out.status.success());
    let err = String::from_utf8_lossy(&out.stderr);
    assert!(err.contains("49") && err.contains("50"), "{err}");
    let _ = std::fs::remove_file(&cfg);
}

#[test]
fn a_snapshot_taken_while_learning_goes_on_is_the_model_at_the_request() {
    let _w = watchdog(120);
    let snap = temp("snap-moment", "snap");
    let name = format!("lsogp-test-{}-snap-moment", std::process::id());
    let snap_s = snap.to_str().unwrap();
    let svc = Service::start_with(
        &name,
        &[
            "--snapshot",
            snap_s,
            "--snapshot-every",
            "0",
            "--max-basis-points",
            "600",
        ],
    );
    let mut c = svc.client();
    let mut local = LocalLearner::new(
        Params {
            max_basis_points: 600,
            ..Params::arm()
        }
        .check()
        .unwrap(),
    );
    let data = samples(3000, 32);
    let mut e = Estimate::new(7, 3);
    for (x, y) in &data[..2000] {
        let seq = c.learn(x, y).unwrap();
        local.learn(x, y).unwrap();
        if seq == 2000 {
            c.predict(&[0.0; 7], Some(seq), &mut e).unwrap();
        }
    }
    // The request is answered once the copy is taken; learning goes on at once, while the
    // writer encodes and writes the copy.
    c.snapshot().unwrap();
    for (x, y) in &data[2000..] {
        c.learn(x, y).unwrap();
    }
    wait_replaced(&snap, None);
    let (saved, streams) = lsogp_service::read_snapshot_with_streams(&snap, 7, 3).unwrap();
    assert_eq!(saved.learned(), 2000);
    assert_eq!(saved.to_bytes(), local.model().to_bytes());
    assert!(streams.contains(&(c.stream_id(), 2000)), "{streams:?}");
    drop(c);
    drop(svc);
    let _ = std::fs::remove_file(&snap);
}

#[test]
fn a_kill_9_while_a_snapshot_is_written_leaves_the_previous_one_restorable() {
    let _w = watchdog(240);
    let snap = temp("snap-kill", "snap");
    let name = format!("lsogp-test-{}-snap-kill", std::process::id());
    let snap_s = snap.to_str().unwrap();
    let args = ["--snapshot", snap_s, "--snapshot-every", "0"];
    let mut svc = Service::start_with(&name, &args);
    let data = samples(4000, 33);
    let mut c = svc.client();
    for (x, y) in &data[..2000] {
        c.learn(x, y).unwrap();
    }
    let mut e = Estimate::new(7, 3);
    c.predict(&[0.0; 7], Some(2000), &mut e).unwrap();
    c.snapshot().unwrap();
    wait_replaced(&snap, None);
    drop(c);
    // Each round: more samples, a snapshot request, then SIGKILL a few milliseconds later,
    // while the new snapshot is encoded or written (or just after). The restarted service
    // must restore whichever complete snapshot the file holds: the previous one or the new.
    let mut sent = 2000u64;
    for (round, delay_ms) in [0u64, 1, 2, 4, 8, 16].into_iter().enumerate() {
        let mut c = svc.client();
        let before = c.stats().unwrap();
        let restored = c.last_response().learned_total;
        let mut last = 0;
        for (x, y) in &data[2000 + round * 300..2000 + (round + 1) * 300] {
            last = c.learn(x, y).unwrap();
        }
        let wanted = restored + 300;
        c.predict(&[0.0; 7], Some(last), &mut e).unwrap();
        assert_eq!(c.last_response().learned_total, wanted, "{before:?}");
        c.snapshot().unwrap();
        std::thread::sleep(Duration::from_millis(delay_ms));
        svc.kill9();
        drop(c);
        let model = lsogp_service::read_snapshot(&snap, 7, 3)
            .unwrap_or_else(|e| panic!("round {round}: the snapshot does not restore: {e}"));
        assert!(
            [restored, wanted].contains(&model.learned()),
            "round {round}: the file holds {} samples, not {restored} or {wanted}",
            model.learned()
        );
        svc = Service::start_with(&name, &args);
        let mut c = svc.client();
        c.predict(&[0.0; 7], None, &mut e).unwrap();
        assert_eq!(c.last_response().learned_total, model.learned());
        sent += 300;
    }
    assert_eq!(sent, 3800);
    // The restarted service removed what an interrupted write left beside the file.
    drop(svc);
    let dir = snap.parent().unwrap();
    let stem = snap.file_name().unwrap().to_string_lossy().into_owned();
    let leftovers: Vec<String> = std::fs::read_dir(dir)
        .unwrap()
        .flatten()
        .map(|e| e.file_name().to_string_lossy().into_owned())
        .filter(|n| n.starts_with(&format!(".{stem}.")))
        .collect();
    assert!(leftovers.is_empty(), "{leftovers:?}");
    let _ = std::fs::remove_file(&snap);
}

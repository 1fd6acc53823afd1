//! Black-box tests of `lsogp-service` over real iceoryx2 shared memory: the service binary is
//! spawned as a child process under a unique name, with a watchdog, and reaped at the end.
//! No test asserts a latency.
#![allow(clippy::unwrap_used, clippy::expect_used, clippy::panic, missing_docs)]

use std::process::{Command, Stdio};
use std::time::{Duration, Instant};

use lsogp::{Estimate, InputError, Learner, LocalLearner, Params, Which};
use lsogp_client::wire::{Kind, Request, Sample, Status, PROTOCOL_VERSION};
use lsogp_client::{Client, ClientError};

mod common;
use common::*;

#[test]
fn ipc_answers_equal_the_in_process_model_bit_for_bit() {
    let _w = watchdog(60);
    for wait in ["event", "spin"] {
        let name = format!("lsogp-test-{}-equal-{wait}", std::process::id());
        let svc = Service::start_with(&name, &["--wait", wait]);
        equal_to_in_process(&svc);
    }
}

fn equal_to_in_process(svc: &Service) {
    let mut remote = svc.client();
    assert_eq!(remote.dims(), (7, 3));
    let mut local = LocalLearner::new(Params::arm().check().unwrap());
    let data = samples(600, 1);
    let (mut er, mut el) = (Estimate::new(7, 3), Estimate::new(7, 3));
    for (i, (x, y)) in data.iter().enumerate() {
        let seq = remote.learn(x, y).unwrap();
        assert_eq!(seq, i as u64 + 1);
        local.learn(x, y).unwrap();
        if i % 50 == 49 {
            // Read-your-writes: the answer reflects every sample up to `seq`.
            remote.jacobian(x, Some(seq), &mut er).unwrap();
            local.jacobian(x, None, &mut el).unwrap();
            assert!(remote.last_response().stream_seq >= seq);
            assert_eq!(remote.last_response().learned_total, seq);
            let bits = |v: &[f64]| v.iter().map(|f| f.to_bits()).collect::<Vec<_>>();
            assert_eq!(bits(&er.mean), bits(&el.mean));
            assert_eq!(bits(&er.var), bits(&el.var));
            assert_eq!(bits(&er.jacobian), bits(&el.jacobian));
            assert_eq!(bits(&er.var_grad), bits(&el.var_grad));
        }
    }
    let st = remote.stats().unwrap();
    assert_eq!(
        (st.received, st.learned, st.rejected, st.dropped),
        (600, 600, 0, 0)
    );
    assert_eq!(st.basis_points as usize, local.model().basis_points());
    assert_eq!(st.leaves as usize, local.model().leaf_count());
}

/// A raw request (no client-side checks) for `x` in the arm's 7 inputs.
fn raw_request(kind: Kind, x: &[f64], stream: u64, seq: u64, wait: Duration) -> Request {
    let mut r = Request {
        version: PROTOCOL_VERSION,
        kind: kind as u32,
        dx: x.len() as u32,
        stream_id: stream,
        min_learned_seq: seq,
        wait_ns: wait.as_nanos() as u64,
        ..Request::default()
    };
    r.x[..x.len()].copy_from_slice(x);
    r
}

#[test]
fn bad_input_is_refused_and_the_model_is_unchanged() {
    let _w = watchdog(60);
    let name = format!("lsogp-test-{}-bad", std::process::id());
    let svc = Service::start_with(&name, &["--wait", "spin"]);
    let mut c = svc.client();
    for (x, y) in samples(100, 2) {
        c.learn(&x, &y).unwrap();
    }
    let probe = [0.1; 7];
    let mut before = Estimate::new(7, 3);
    c.predict(&probe, Some(100), &mut before).unwrap();
    // The client runs the model's input check before anything is sent: the same typed
    // errors as in process, and a refused sample takes no sequence number …
    let mut e = Estimate::new(7, 3);
    let r = c.predict(&[0.0; 3], None, &mut e);
    assert!(
        matches!(
            r,
            Err(ClientError::Input(InputError::Dimension {
                which: Which::Input,
                expected: 7,
                got: 3,
            }))
        ),
        "{r:?}"
    );
    assert!(matches!(
        c.learn(&[0.0; 7], &[0.0; 2]),
        Err(ClientError::Input(InputError::Dimension {
            which: Which::Output,
            ..
        }))
    ));
    let nan = [f64::NAN, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0];
    assert!(matches!(
        c.predict(&nan, None, &mut e),
        Err(ClientError::Input(InputError::NotFinite { index: 0, .. }))
    ));
    assert!(matches!(
        c.learn(&nan, &[0.0; 3]),
        Err(ClientError::Input(InputError::NotFinite { index: 0, .. }))
    ));
    // … and the service refuses them too when a raw client sends them anyway: a query with a
    // status, a sample counted as rejected and not learned.
    let raw = Raw::open(&name);
    let a = raw.request(&raw_request(
        Kind::Predict,
        &nan,
        0,
        0,
        Duration::from_secs(1),
    ));
    assert_eq!(Status::from_u32(a.status), Some(Status::BadInput));
    let a = raw.request(&raw_request(
        Kind::Predict,
        &[0.0; 3],
        0,
        0,
        Duration::from_secs(1),
    ));
    assert_eq!(Status::from_u32(a.status), Some(Status::DimensionMismatch));
    let mut bad = Sample {
        version: PROTOCOL_VERSION,
        dx: 7,
        dy: 3,
        stream_id: 77,
        seq: 1,
        ..Sample::default()
    };
    bad.x[..7].copy_from_slice(&nan);
    raw.sample(&bad);
    // Held until stream 77's sample is processed (a refused sample is processed too): the
    // model answers as before it.
    let a = raw.request(&raw_request(
        Kind::Predict,
        &probe,
        77,
        1,
        Duration::from_secs(10),
    ));
    assert_eq!(Status::from_u32(a.status), Some(Status::Ok));
    assert_eq!(
        (a.mean[..3].to_vec(), a.var[..3].to_vec()),
        (before.mean.clone(), before.var.clone()),
        "a rejected sample must not change the model"
    );
    let a = raw.request(&raw_request(Kind::Stats, &[], 0, 0, Duration::from_secs(1)));
    assert_eq!((a.stats.learned, a.stats.rejected), (100, 1));
    assert!(a.stats.bad_requests >= 2);
}

#[test]
fn two_clients_stream_and_query_at_once() {
    let _w = watchdog(60);
    let svc = Service::start("two");
    let name = svc.name.clone();
    let other = std::thread::spawn(move || {
        let mut c = Client::connect(&name, Duration::from_secs(5)).unwrap();
        let mut e = Estimate::new(7, 3);
        for (x, y) in samples(300, 3) {
            let seq = c.learn(&x, &y).unwrap();
            c.predict(&x, Some(seq), &mut e).unwrap();
            assert!(c.last_response().stream_seq >= seq);
        }
    });
    let mut c = svc.client();
    let mut e = Estimate::new(7, 3);
    for (x, y) in samples(300, 4) {
        let seq = c.learn(&x, &y).unwrap();
        c.jacobian(&x, Some(seq), &mut e).unwrap();
    }
    other.join().unwrap();
    let st = c.stats().unwrap();
    assert_eq!(st.learned, 600);
}

#[test]
fn a_killed_service_gives_timeout_not_a_hang() {
    let _w = watchdog(60);
    let mut svc = Service::start("kill");
    let mut c = svc.client();
    c.set_timeout(Duration::from_millis(300));
    for (x, y) in samples(50, 5) {
        c.learn(&x, &y).unwrap();
    }
    let mut e = Estimate::new(7, 3);
    c.predict(&[0.0; 7], Some(50), &mut e).unwrap();
    svc.kill9();
    let t = Instant::now();
    assert!(matches!(
        c.predict(&[0.0; 7], None, &mut e),
        Err(ClientError::Timeout(_))
    ));
    assert!(
        t.elapsed() < Duration::from_secs(5),
        "the call must return, not hang"
    );
    drop(c);
    lsogp_service::cleanup_dead_nodes();
}

#[test]
fn connecting_to_a_missing_service_says_so() {
    let _w = watchdog(30);
    let name = format!("lsogp-test-{}-missing", std::process::id());
    assert!(matches!(
        Client::connect(&name, Duration::from_millis(200)),
        Err(ClientError::ServiceNotFound { .. })
    ));
}

#[test]
fn sigterm_writes_a_snapshot_and_a_restarted_service_answers_identically() {
    let _w = watchdog(60);
    let (snap, name, args) = with_snapshot("term");
    let args: Vec<&str> = args.iter().map(String::as_str).collect();
    let mut svc = Service::start_with(&name, &args);
    let mut c = svc.client();
    let mut last = 0;
    for (x, y) in samples(400, 6) {
        last = c.learn(&x, &y).unwrap();
    }
    let probe = [0.2, -0.1, 0.4, 0.0, 0.3, -0.5, 0.1];
    let mut before = Estimate::new(7, 3);
    c.jacobian(&probe, Some(last), &mut before).unwrap();
    drop(c);
    let status = svc.terminate();
    assert!(
        snap.exists(),
        "SIGTERM must write the snapshot (exit status {status:?})"
    );
    let svc2 = Service::start_with(&name, &args);
    let mut c2 = svc2.client();
    let mut after = Estimate::new(7, 3);
    c2.jacobian(&probe, None, &mut after).unwrap();
    assert_eq!(before, after);
    assert_eq!(c2.last_response().learned_total, 400);
    drop(c2);
    drop(svc2);
    // A snapshot of other dimensions is refused with a clear error.
    let out = Command::new(env!("CARGO_BIN_EXE_lsogp-service"))
        .args([
            "--name",
            &format!("{name}-m"),
            "--preset",
            "mecanum",
            "--snapshot",
            snap.to_str().unwrap(),
        ])
        .output()
        .unwrap();
    assert!(!out.status.success());
    let err = String::from_utf8_lossy(&out.stderr);
    assert!(err.contains("dimensions"), "{err}");
    let _ = std::fs::remove_file(&snap);
}

#[test]
fn after_kill_9_a_restarted_service_serves_the_same_client_objects() {
    let _w = watchdog(120);
    // With the journal (the default) nothing is lost; without, what came after the snapshot.
    for journal in [true, false] {
        restarted_after_kill_9(journal);
    }
}

fn restarted_after_kill_9(journal: bool) {
    let snap = snapshot_path(&format!("restart-{journal}"));
    let name = format!("lsogp-test-{}-restart-{journal}", std::process::id());
    let _ = std::fs::remove_dir_all(format!("{}.journal", snap.display()));
    let mut args = vec![
        "--snapshot",
        snap.to_str().unwrap(),
        "--snapshot-every",
        "0",
    ];
    if !journal {
        args.push("--no-journal");
    }
    let mut svc = Service::start_with(&name, &args);
    let mut c = svc.client();
    c.set_timeout(Duration::from_millis(500));
    let data = samples(200, 7);
    for (x, y) in &data[..150] {
        c.learn(x, y).unwrap();
    }
    c.snapshot().unwrap();
    // The snapshot is written from a copy on a helper thread: wait for the file.
    let t = Instant::now();
    while !snap.exists() && t.elapsed() < Duration::from_secs(5) {
        std::thread::sleep(Duration::from_millis(10));
    }
    for (x, y) in &data[150..] {
        c.learn(x, y).unwrap();
    }
    let mut e = Estimate::new(7, 3);
    c.predict(&[0.0; 7], Some(200), &mut e).unwrap();
    svc.kill9();
    assert!(matches!(
        c.predict(&[0.0; 7], None, &mut e),
        Err(ClientError::Timeout(_))
    ));
    // Restart from the snapshot: the same client object is served again.
    let svc2 = Service::start_with(&name, &args);
    let t = Instant::now();
    let mut served = false;
    while t.elapsed() < Duration::from_secs(10) {
        if c.predict(&[0.0; 7], None, &mut e).is_ok() {
            served = true;
            break;
        }
    }
    assert!(served, "the restarted service must answer the old client");
    // With the journal the 50 samples after the snapshot were replayed; without, they are
    // lost, and stats say so once the stream continues.
    let (kept, lost) = if journal { (200, 0) } else { (150, 50) };
    assert_eq!(c.last_response().learned_total, kept);
    let seq = c.learn(&data[0].0, &data[0].1).unwrap();
    c.predict(&[0.0; 7], Some(seq), &mut e).unwrap();
    let st = c.stats().unwrap();
    assert_eq!(st.dropped, lost, "{st:?}");
    assert_eq!(c.last_response().learned_total, kept + 1);
    drop(c);
    drop(svc2); // writes its own snapshot on the way out
    let _ = std::fs::remove_file(&snap);
    let _ = std::fs::remove_dir_all(format!("{}.journal", snap.display()));
}

#[test]
fn config_file_and_ctl_stats() {
    let _w = watchdog(60);
    let cfg = std::env::temp_dir().join(format!("lsogp-test-{}-cfg.toml", std::process::id()));
    std::fs::write(
        &cfg,
        "input-dim = 5\noutput-dim = 2\nnoise-std = [0.02]\nr-max = 50\n\
         precision = { diagonal = [1, 2, 3, 4, 5] }\nprediction = { mixture = { k = 3 } }\n",
    )
    .unwrap();
    let name = format!("lsogp-test-{}-cfg", std::process::id());
    let child = Command::new(env!("CARGO_BIN_EXE_lsogp-service"))
        .args(["--name", &name, "--config", cfg.to_str().unwrap()])
        .stdout(Stdio::null())
        .stderr(Stdio::null())
        .spawn()
        .unwrap();
    let _svc = Service {
        child,
        name: name.clone(),
        reaped: false,
    };
    let mut c = Client::connect(&name, Duration::from_secs(5)).unwrap();
    assert_eq!(c.dims(), (5, 2));
    let seq = c.learn(&[0.1, 0.2, 0.3, 0.4, 0.5], &[1.0, 2.0]).unwrap();
    let mut e = Estimate::new(5, 2);
    c.predict(&[0.1, 0.2, 0.3, 0.4, 0.5], Some(seq), &mut e)
        .unwrap();
    let j = ctl_json(&name, &["stats"]);
    for k in [
        "received",
        "learned",
        "rejected",
        "dropped",
        "leaves",
        "basis_points",
        "requests",
        "uptime_s",
        "request_us",
    ] {
        assert!(j.get(k).is_some(), "ctl stats lacks {k}: {j}");
    }
    assert_eq!(j["learned"], 1);
    assert_eq!(j["duplicates"], 0);
    assert_eq!(j["evicted_streams"], 0);
    // A configuration that does not validate is refused with a message.
    std::fs::write(&cfg, "input-dim = 5\noutput-dim = 2\nnu = -1\n").unwrap();
    let out = Command::new(env!("CARGO_BIN_EXE_lsogp-service"))
        .args([
            "--name",
            &format!("{name}-bad"),
            "--config",
            cfg.to_str().unwrap(),
        ])
        .output()
        .unwrap();
    assert!(!out.status.success());
    assert!(String::from_utf8_lossy(&out.stderr).contains("nu"));
    // A period too long for a duration is refused by flag and value, not a panic.
    let out = Command::new(env!("CARGO_BIN_EXE_lsogp-service"))
        .args([
            "--name",
            &format!("{name}-every"),
            "--snapshot-every",
            "1e20",
        ])
        .output()
        .unwrap();
    let err = String::from_utf8_lossy(&out.stderr);
    assert_eq!(out.status.code(), Some(1), "{err}");
    assert!(
        err.contains("--snapshot-every 100000000000000000000"),
        "{err}"
    );
    // A snapshot path that is no regular file (a folder, a FIFO) is refused at once, naming
    // the flag and the path, instead of hanging on the FIFO's first read.
    let fifo = std::env::temp_dir().join(format!("lsogp-test-{}-cfg.fifo", std::process::id()));
    let _ = std::fs::remove_file(&fifo);
    assert!(Command::new("mkfifo")
        .arg(&fifo)
        .status()
        .unwrap()
        .success());
    for bad in [std::env::temp_dir(), fifo.clone()] {
        let out = Command::new(env!("CARGO_BIN_EXE_lsogp-service"))
            .args(["--name", &format!("{name}-fifo"), "--snapshot"])
            .arg(&bad)
            .output()
            .unwrap();
        let err = String::from_utf8_lossy(&out.stderr);
        assert_eq!(out.status.code(), Some(1), "{err}");
        assert!(
            err.contains(&format!("--snapshot {}: not a regular file", bad.display())),
            "{err}"
        );
    }
    let _ = std::fs::remove_file(&fifo);
    // The journal's keys in the config: its folder and its policy (`never`: no flush).
    let dir = std::env::temp_dir().join(format!("lsogp-test-{}-cfg-journal", std::process::id()));
    let snap = std::env::temp_dir().join(format!("lsogp-test-{}-cfg.snap", std::process::id()));
    let _ = std::fs::remove_dir_all(&dir);
    let _ = std::fs::remove_file(&snap);
    std::fs::write(
        &cfg,
        format!(
            "input-dim = 5\noutput-dim = 2\njournal = \"{}\"\njournal-fsync = \"never\"\n",
            dir.display()
        ),
    )
    .unwrap();
    let jname = format!("{name}-journal");
    let child = Command::new(env!("CARGO_BIN_EXE_lsogp-service"))
        .args(["--name", &jname, "--config", cfg.to_str().unwrap()])
        .args(["--snapshot", snap.to_str().unwrap()])
        .stdout(Stdio::null())
        .stderr(Stdio::null())
        .spawn()
        .unwrap();
    let _svc = Service {
        child,
        name: jname.clone(),
        reaped: false,
    };
    let mut c = Client::connect(&jname, Duration::from_secs(5)).unwrap();
    let seq = c.learn(&[0.1, 0.2, 0.3, 0.4, 0.5], &[1.0, 2.0]).unwrap();
    c.predict(&[0.1, 0.2, 0.3, 0.4, 0.5], Some(seq), &mut e)
        .unwrap();
    let j = ctl_json(&jname, &["stats"]);
    assert_eq!(j["journal"]["records"], 1, "{j}");
    assert_eq!(j["journal"]["fsyncs"], 0, "{j}");
    assert!(std::fs::read_dir(&dir).unwrap().count() >= 1);
    drop(c);
    drop(_svc);
    let _ = std::fs::remove_dir_all(&dir);
    let _ = std::fs::remove_file(&snap);
    let _ = std::fs::remove_file(&cfg);
}

#[test]
fn batch_predict_equals_single_predictions() {
    let _w = watchdog(60);
    let svc = Service::start("batch");
    let mut c = svc.client();
    let mut last = 0;
    for (x, y) in samples(300, 9) {
        last = c.learn(&x, &y).unwrap();
    }
    let mut e = Estimate::new(7, 3);
    c.predict(&[0.0; 7], Some(last), &mut e).unwrap();
    let pts = samples(1024, 10);
    let xs: Vec<f64> = pts.iter().flat_map(|(x, _)| x.iter().copied()).collect();
    let (mut means, mut vars) = (vec![0.0; 1024 * 3], vec![0.0; 1024 * 3]);
    c.predict_batch(&xs, &mut means, &mut vars).unwrap();
    for (i, (x, _)) in pts.iter().enumerate().step_by(97) {
        c.predict(x, None, &mut e).unwrap();
        assert_eq!(&means[i * 3..i * 3 + 3], e.mean.as_slice());
        assert_eq!(&vars[i * 3..i * 3 + 3], e.var.as_slice());
    }
    // Ragged input and over-long batches are refused by the client.
    assert!(c
        .predict_batch(&xs[..10], &mut means[..3], &mut vars[..3])
        .is_err());
    let too_many = vec![0.0; 1025 * 7];
    let (mut m2, mut v2) = (vec![0.0; 1025 * 3], vec![0.0; 1025 * 3]);
    assert!(c.predict_batch(&too_many, &mut m2, &mut v2).is_err());
}

/// Not a test of its own: the child process of
/// `a_client_dying_mid_request_does_not_disturb_the_service` (the test binary re-runs itself
/// with this filter and an environment variable; without the variable it returns at once).
/// It connects, sends a request the service must hold (it waits for a sample that never
/// comes), and blocks on it until it is killed.
#[test]
fn helper_child_holding_a_request() {
    let Ok(name) = std::env::var("LSOGP_TEST_CHILD_SERVICE") else {
        return; // only meaningful when spawned by the test below
    };
    let mut c = Client::connect(&name, Duration::from_secs(5)).unwrap();
    c.set_timeout(Duration::from_secs(30));
    let mut e = Estimate::new(7, 3);
    println!("sending");
    let _ = c.jacobian(&[0.0; 7], Some(1_000_000), &mut e);
}

#[test]
fn a_client_dying_mid_request_does_not_disturb_the_service() {
    let _w = watchdog(60);
    let svc = Service::start("dying");
    let mut c = svc.client();
    let mut child = Command::new(std::env::current_exe().unwrap())
        .args(["--exact", "helper_child_holding_a_request", "--nocapture"])
        .args(["--test-threads", "1"])
        .env("LSOGP_TEST_CHILD_SERVICE", &svc.name)
        .stdout(Stdio::piped())
        .stderr(Stdio::null())
        .spawn()
        .unwrap();
    // Wait until the child is about to send its request, give it time to be held, then kill
    // the child mid-request.
    let mut out = std::io::BufReader::new(child.stdout.take().unwrap());
    let mut line = String::new();
    while !line.contains("sending") {
        line.clear();
        if std::io::BufRead::read_line(&mut out, &mut line).unwrap() == 0 {
            panic!("child exited before sending its request");
        }
    }
    std::thread::sleep(Duration::from_millis(200));
    let _ = child.kill();
    let _ = child.wait();
    let before = c.stats().unwrap().requests;
    // The service goes on serving.
    let mut e = Estimate::new(7, 3);
    for (x, y) in samples(50, 11) {
        let seq = c.learn(&x, &y).unwrap();
        c.predict(&x, Some(seq), &mut e).unwrap();
    }
    let st = c.stats().unwrap();
    assert_eq!(st.learned, 50);
    assert!(st.requests > before + 50);
    drop(c);
    lsogp_service::cleanup_dead_nodes();
}

#[test]
fn benign_signals_leave_the_service_answering_in_both_wait_modes() {
    let _w = watchdog(90);
    for wait in ["event", "spin"] {
        let name = format!("lsogp-test-{}-signals-{wait}", std::process::id());
        let mut svc = Service::start_with(&name, &["--wait", wait]);
        let mut c = svc.client();
        let mut last = 0;
        for (x, y) in samples(100, 11) {
            last = c.learn(&x, &y).unwrap();
        }
        let probe = [0.1, 0.2, -0.3, 0.0, 0.4, -0.2, 0.1];
        let mut before = Estimate::new(7, 3);
        c.jacobian(&probe, Some(last), &mut before).unwrap();
        let pid = svc.child.id().to_string();
        // Stop and continue (a debugger or `strace -p` attaching does the same), then signals
        // whose default action is to be ignored, then one iceoryx2 fetches but that asks for
        // no termination, then SIGHUP, which the service logs and ignores.
        for sigs in [
            &["STOP", "CONT"][..],
            &["URG"],
            &["WINCH"],
            &["USR1"],
            &["HUP"],
        ] {
            for sig in sigs {
                let ok = Command::new("kill")
                    .args([&format!("-{sig}"), &pid])
                    .status()
                    .unwrap();
                assert!(ok.success(), "kill -{sig}");
                std::thread::sleep(Duration::from_millis(100));
            }
            // Longer than the event loop's 10 ms wait and the spin loop's signal check.
            std::thread::sleep(Duration::from_millis(300));
            assert!(
                svc.child.try_wait().unwrap().is_none(),
                "{wait}: SIG{sigs:?} ended the service"
            );
            let mut after = Estimate::new(7, 3);
            c.jacobian(&probe, None, &mut after)
                .unwrap_or_else(|e| panic!("{wait}: after SIG{sigs:?}: {e}"));
            assert_eq!(before, after, "{wait}: after SIG{sigs:?}");
        }
        drop(c);
        // A termination request still stops it, cleanly, even when another signal follows at
        // once (systemd and `timeout` send SIGCONT right after SIGTERM; iceoryx2 alone keeps
        // only the last signal).
        for sig in ["TERM", "CONT", "URG"] {
            Command::new("kill")
                .args([&format!("-{sig}"), &pid])
                .status()
                .unwrap();
        }
        let status = wait_with_deadline(&mut svc.child, Duration::from_secs(10));
        svc.reaped = true;
        assert!(status.success(), "{wait}: SIGTERM+CONT exit {status:?}");
    }
}

#[test]
fn a_corrupt_snapshot_is_refused_by_name_and_left_as_it_was() {
    use std::os::unix::fs::PermissionsExt;
    let _w = watchdog(60);
    let (snap, name, args) = with_snapshot("corrupt");
    let args: Vec<&str> = args.iter().map(String::as_str).collect();
    let mut svc = Service::start_with(&name, &args);
    let mut c = svc.client();
    for (x, y) in samples(200, 12) {
        c.learn(&x, &y).unwrap();
    }
    drop(c);
    assert!(svc.terminate().success());
    let mode = std::fs::metadata(&snap).unwrap().permissions().mode() & 0o777;
    assert_eq!(mode, 0o600, "snapshot mode {mode:o}");
    // Eight bytes overwritten in the middle, as a hostile client's reproduction did.
    let mut bytes = std::fs::read(&snap).unwrap();
    let mid = bytes.len() / 2;
    for b in &mut bytes[mid..mid + 8] {
        *b ^= 0x5A;
    }
    std::fs::write(&snap, &bytes).unwrap();
    let log = std::env::temp_dir().join(format!("{name}-2.log"));
    let mut child = Command::new(env!("CARGO_BIN_EXE_lsogp-service"))
        .args(["--name", &format!("{name}-2"), "--preset", "arm"])
        .args(args)
        .stdout(Stdio::null())
        .stderr(std::fs::File::create(&log).unwrap())
        .spawn()
        .unwrap();
    let status = wait_with_deadline(&mut child, Duration::from_secs(20));
    assert!(!status.success(), "a corrupt snapshot was restored");
    let err = std::fs::read_to_string(&log).unwrap();
    let _ = std::fs::remove_file(&log);
    assert!(
        err.contains("checksum") && err.contains(snap.to_str().unwrap()),
        "{err}"
    );
    assert_eq!(std::fs::read(&snap).unwrap(), bytes, "the file was changed");
    let _ = std::fs::remove_file(&snap);
}

#[test]
fn an_invalid_request_naming_a_stream_is_answered_at_once_not_held() {
    let _w = watchdog(60);
    let name = format!("lsogp-test-{}-invalid-held", std::process::id());
    let svc = Service::start_with(&name, &["--wait", "spin"]);
    let mut c = svc.client();
    let mut last = 0;
    for (x, y) in samples(20, 13) {
        last = c.learn(&x, &y).unwrap();
    }
    // A query naming a sample this client never sent is refused by the client at once …
    let mut e = Estimate::new(7, 3);
    let r = c.predict(&[0.1; 7], Some(last + 1_000_000), &mut e);
    assert!(matches!(r, Err(ClientError::SequenceAhead { .. })), "{r:?}");
    // … and by the service when a raw client sends it with an input the service must refuse:
    // the refusal comes at once (before, the request was held for its whole wait and
    // answered `Timeout`).
    let raw = Raw::open(&svc.name);
    let nan = [f64::NAN, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0];
    let stream = c.stream_id();
    let req = raw_request(
        Kind::Predict,
        &nan,
        stream,
        last + 1_000_000,
        Duration::from_secs(20),
    );
    let a = raw.request(&req);
    // Held, it would have been answered `Timeout` after its 20 s.
    assert_eq!(Status::from_u32(a.status), Some(Status::BadInput));
    // A valid request for the same unreached sample is still held, and times out.
    let req = raw_request(
        Kind::Predict,
        &[0.1; 7],
        stream,
        last + 1_000_000,
        Duration::from_millis(300),
    );
    let a = raw.request(&req);
    assert_eq!(Status::from_u32(a.status), Some(Status::Timeout));
}

//! The stream rules and the service's limits over real IPC: acknowledged ingest
//! (`Client::learn_batch`, `ctl learn`), duplicates, and the `--max-clients` capacity with its
//! control slots. Each test spawns its own service under a unique name, with a watchdog; no
//! test asserts a latency.
#![allow(clippy::unwrap_used, clippy::expect_used, clippy::panic, missing_docs)]

mod common;
use common::{watchdog, Service};

use std::process::Command;
use std::time::Duration;

use iceoryx2::prelude::*;
use lsogp::{Estimate, Learner};
use lsogp_client::wire::{self, IngestHeader, Status, MAX_BATCH, PROTOCOL_VERSION};
use lsogp_client::{Access, Client, ClientError};

/// A service with a small model (d_x 4, d_y 3, r_max 20), so that 10⁵ samples learn fast in
/// any build.
fn small_service(test: &str, extra: &[&str]) -> (Service, std::path::PathBuf) {
    let cfg = std::env::temp_dir().join(format!("lsogp-test-{}-{test}.toml", std::process::id()));
    std::fs::write(
        &cfg,
        "input-dim = 4\noutput-dim = 3\nnoise-std = [0.05]\nr-max = 20\n",
    )
    .unwrap();
    let name = format!("lsogp-test-{}-{test}", std::process::id());
    let mut args = vec!["--config", cfg.to_str().unwrap()];
    args.extend_from_slice(extra);
    let args: Vec<String> = args.into_iter().map(String::from).collect();
    let args: Vec<&str> = args.iter().map(String::as_str).collect();
    // `start_with` passes `--preset arm`, which `--config` conflicts with: start it here.
    let child = Command::new(env!("CARGO_BIN_EXE_lsogp-service"))
        .args(["--name", &name])
        .args(&args)
        .stdout(std::process::Stdio::null())
        .stderr(std::fs::File::create(std::env::temp_dir().join(format!("{name}.log"))).unwrap())
        .spawn()
        .unwrap();
    (
        Service {
            child,
            name,
            reaped: false,
        },
        cfg,
    )
}

fn rows(n: usize, seed: u64) -> (Vec<f64>, Vec<f64>) {
    let (mut xs, mut ys) = (Vec::with_capacity(n * 4), Vec::with_capacity(n * 3));
    let mut z = seed;
    let mut next = || {
        // A small LCG is enough for inputs; the values only need to vary.
        z = z
            .wrapping_mul(6_364_136_223_846_793_005)
            .wrapping_add(1_442_695_040_888_963_407);
        ((z >> 11) as f64 / (1u64 << 53) as f64) * 3.0 - 1.5
    };
    for _ in 0..n {
        let x = [next(), next(), next(), next()];
        ys.extend_from_slice(&[x[0].sin() + x[1], x[2] * x[3], (x[0] - x[3]).cos()]);
        xs.extend_from_slice(&x);
    }
    (xs, ys)
}

#[test]
fn an_ingest_of_100000_samples_learns_exactly_100000_while_queries_are_answered() {
    let _w = watchdog(300);
    let (svc, cfg) = small_service("ingest-1e5", &["--wait", "event"]);
    let mut c = Client::connect(&svc.name, Duration::from_secs(10)).unwrap();
    // A second client queries the whole time: the ingest never stops the service answering.
    let stop = std::sync::Arc::new(std::sync::atomic::AtomicBool::new(false));
    let (stop2, name2) = (stop.clone(), svc.name.clone());
    let querier = std::thread::spawn(move || -> (u64, u64) {
        let mut q = Client::connect(&name2, Duration::from_secs(10)).unwrap();
        let mut e = Estimate::new(4, 3);
        let (mut ok, mut failed) = (0, 0);
        while !stop2.load(std::sync::atomic::Ordering::Relaxed) {
            match q.predict(&[0.1, 0.2, 0.3, 0.4], None, &mut e) {
                Ok(()) => ok += 1,
                Err(_) => failed += 1,
            }
        }
        (ok, failed)
    });
    let (xs, ys) = rows(100_000, 1);
    let r = c.learn_batch(&xs, &ys).unwrap();
    stop.store(true, std::sync::atomic::Ordering::Relaxed);
    let (ok, failed) = querier.join().unwrap();
    assert_eq!(r.rows, 100_000);
    assert_eq!(r.learned, 100_000, "{r:?}");
    assert_eq!((r.rejected, r.duplicates, r.resent), (0, 0, 0), "{r:?}");
    assert_eq!(r.learned_total, 100_000);
    let s = c.stats().unwrap();
    assert_eq!(
        (s.learned, s.received, s.dropped, s.duplicates),
        (100_000, 100_000, 0, 0)
    );
    assert!(ok > 0, "the querier got no answer during the ingest");
    assert_eq!(failed, 0, "{failed} queries failed during the ingest");
    let _ = std::fs::remove_file(cfg);
}

/// Ingest rows from inputs (4 each) and outputs (3 each): each row's inputs, then its outputs.
fn interleave(xs: &[f64], ys: &[f64]) -> Vec<f64> {
    xs.chunks(4)
        .zip(ys.chunks(3))
        .flat_map(|(x, y)| x.iter().chain(y).copied())
        .collect()
}

/// Raw ports on `N/ingest`: what a client the Rust `Client` cannot imitate sends.
fn raw_ingest(
    node: &Node<ipc::Service>,
    name: &str,
) -> iceoryx2::port::client::Client<ipc::Service, [f64], IngestHeader, IngestHeader, ()> {
    let f = lsogp_client::open_ingest(node, name, Access::Open).unwrap();
    f.client_builder()
        .initial_max_slice_len(MAX_BATCH * 8)
        .create()
        .unwrap()
}

fn send(
    port: &iceoryx2::port::client::Client<ipc::Service, [f64], IngestHeader, IngestHeader, ()>,
    h: IngestHeader,
    payload: &[f64],
) -> IngestHeader {
    let mut req = port.loan_slice_uninit(payload.len()).unwrap();
    *req.user_header_mut() = h;
    let pending = req.write_from_slice(payload).send().unwrap();
    let end = std::time::Instant::now() + Duration::from_secs(20);
    loop {
        if let Some(r) = pending.receive().unwrap() {
            return *r.payload();
        }
        assert!(std::time::Instant::now() < end, "no answer to {h:?}");
        std::thread::sleep(Duration::from_micros(200));
    }
}

#[test]
fn a_request_sent_again_is_not_learned_twice_and_bad_requests_are_refused_at_once() {
    let _w = watchdog(120);
    let (svc, cfg) = small_service("ingest-again", &["--wait", "spin"]);
    let mut c = Client::connect(&svc.name, Duration::from_secs(10)).unwrap();
    let node = NodeBuilder::new().create::<ipc::Service>().unwrap();
    let port = raw_ingest(&node, &svc.name);
    let (xs, ys) = rows(50, 2);
    let payload = interleave(&xs, &ys);
    let h = IngestHeader {
        version: PROTOCOL_VERSION,
        n: 50,
        dx: 4,
        dy: 3,
        stream_id: 77,
        first_seq: 1,
        ..IngestHeader::default()
    };
    let first = send(&port, h, &payload);
    assert_eq!(first.status, Status::Ok as u32);
    assert_eq!(
        (first.learned, first.rejected, first.duplicates),
        (50, 0, 0)
    );
    // The same request again (its answer lost, say): every row is a duplicate.
    let again = send(&port, h, &payload);
    assert_eq!(again.status, Status::Ok as u32);
    assert_eq!((again.learned, again.duplicates), (0, 50));
    // Overlapping seqs 26..=75: 25 duplicates, 25 learned.
    let (xs2, ys2) = rows(50, 3);
    let payload2 = interleave(&xs2, &ys2);
    let overlap = send(&port, IngestHeader { first_seq: 26, ..h }, &payload2);
    assert_eq!((overlap.learned, overlap.duplicates), (25, 25));
    assert_eq!(overlap.learned_total, 75);
    // Refused at once, nothing learned: a bad version, wrong dimensions, too many rows, a
    // payload that is not n·(dx+dy) values.
    let bad = [
        (
            IngestHeader {
                version: PROTOCOL_VERSION + 1,
                ..h
            },
            Status::BadVersion,
        ),
        (IngestHeader { dx: 5, ..h }, Status::DimensionMismatch),
        (
            IngestHeader {
                n: MAX_BATCH as u32 + 1,
                ..h
            },
            Status::DimensionMismatch,
        ),
        (IngestHeader { n: 49, ..h }, Status::DimensionMismatch),
    ];
    for (hb, want) in bad {
        let r = send(&port, hb, &payload);
        assert_eq!(r.status, want as u32, "{hb:?}");
        assert_eq!(r.learned + r.duplicates + r.rejected, 0);
    }
    // n = 0 is a valid, empty request.
    let empty = send(&port, IngestHeader { n: 0, ..h }, &[]);
    assert_eq!((empty.status, empty.learned), (Status::Ok as u32, 0));
    let s = c.stats().unwrap();
    assert_eq!((s.learned, s.duplicates, s.bad_requests), (75, 75, 4));
    let _ = std::fs::remove_file(cfg);
}

#[test]
fn duplicate_and_backward_seqs_over_ipc_are_counted_not_learned() {
    let _w = watchdog(60);
    let (svc, cfg) = small_service("dup-ipc", &["--wait", "spin"]);
    let mut c = Client::connect(&svc.name, Duration::from_secs(10)).unwrap();
    let node = NodeBuilder::new().create::<ipc::Service>().unwrap();
    let publisher = lsogp_client::open_samples(&node, &svc.name, Access::Open)
        .unwrap()
        .publisher_builder()
        .create()
        .unwrap();
    let (xs, ys) = rows(6, 4);
    // seq 1, 2, 2 (repeat), 1 (backwards), 0 (never valid on a named stream), 3.
    for (i, seq) in [1u64, 2, 2, 1, 0, 3].into_iter().enumerate() {
        let mut s = publisher.loan().unwrap();
        let p = s.payload_mut();
        p.version = PROTOCOL_VERSION;
        p.dx = 4;
        p.dy = 3;
        p.stream_id = 991;
        p.seq = seq;
        p.x[..4].copy_from_slice(&xs[i * 4..i * 4 + 4]);
        p.y[..3].copy_from_slice(&ys[i * 3..i * 3 + 3]);
        s.send().unwrap();
    }
    let end = std::time::Instant::now() + Duration::from_secs(20);
    let s = loop {
        let s = c.stats().unwrap();
        if s.received == 6 || std::time::Instant::now() > end {
            break s;
        }
        std::thread::sleep(Duration::from_millis(5));
    };
    assert_eq!(
        (s.received, s.learned, s.duplicates, s.dropped),
        (6, 3, 3, 0)
    );
    let _ = std::fs::remove_file(cfg);
}

#[test]
fn capacity_limits_give_clear_errors_and_ctl_keeps_working() {
    let _w = watchdog(120);
    let (svc, cfg) = small_service("capacity", &["--wait", "event", "--max-clients", "2"]);
    let a = Client::connect(&svc.name, Duration::from_secs(10)).unwrap();
    let mut b = Client::connect(&svc.name, Duration::from_secs(5)).unwrap();
    let third = Client::connect(&svc.name, Duration::from_secs(5));
    match &third {
        Err(ClientError::CapacityExceeded { what, max }) => {
            assert_eq!(*max, 2);
            assert!(what.contains("publishers"), "{what}");
        }
        other => panic!("expected CapacityExceeded, got {other:?}"),
    }
    let text = third.unwrap_err().to_string();
    assert!(
        text.contains("at most 2") && text.contains("--max-clients"),
        "{text}"
    );
    // `ctl` is a control connection, with slots of its own: it still works.
    assert_eq!(common::ctl_json(&svc.name, &["stats"])["input_dim"], 4);
    // Two control connections at once, and no third.
    let mut k1 = Client::connect_control(&svc.name, Duration::from_secs(5)).unwrap();
    let k2 = Client::connect_control(&svc.name, Duration::from_secs(5)).unwrap();
    match Client::connect_control(&svc.name, Duration::from_secs(5)) {
        Err(ClientError::CapacityExceeded { what, max }) => {
            assert_eq!(max, 2 + wire::settings::CONTROL_CONNECTIONS);
            assert!(what.contains("N/query"), "{what}");
        }
        other => panic!("expected CapacityExceeded, got {other:?}"),
    }
    // A control connection queries and ingests, but does not publish.
    let mut e = Estimate::new(4, 3);
    k1.predict(&[0.0; 4], None, &mut e).unwrap();
    assert!(matches!(
        k1.learn(&[0.0; 4], &[0.0; 3]),
        Err(ClientError::ControlConnection(_))
    ));
    let (xs, ys) = rows(10, 5);
    assert_eq!(k1.learn_batch(&xs, &ys).unwrap().learned, 10);
    // A freed client slot can be taken again.
    drop(a);
    let mut again = Client::connect(&svc.name, Duration::from_secs(5)).unwrap();
    let seq = again.learn(&[0.1; 4], &[0.0; 3]).unwrap();
    again.predict(&[0.1; 4], Some(seq), &mut e).unwrap();
    assert_eq!(b.stats().unwrap().learned, 11);
    drop((k2, again));
    let _ = std::fs::remove_file(cfg);
}

#[test]
fn ctl_learn_reads_a_csv_log_and_learns_every_row() {
    let _w = watchdog(120);
    let (svc, cfg) = small_service("ctl-learn", &["--wait", "event"]);
    let mut c = Client::connect(&svc.name, Duration::from_secs(10)).unwrap();
    let (xs, ys) = rows(3000, 6);
    let csv = std::env::temp_dir().join(format!("lsogp-test-{}-log.csv", std::process::id()));
    let mut text = String::from("x0,x1,x2,x3,y0,y1,y2\n");
    for i in 0..3000 {
        let v: Vec<String> = xs[i * 4..i * 4 + 4]
            .iter()
            .chain(&ys[i * 3..i * 3 + 3])
            .map(|v| format!("{v:?}"))
            .collect();
        text += &v.join(",");
        text += "\n";
    }
    std::fs::write(&csv, &text).unwrap();
    let ctl = |args: &[&str]| {
        Command::new(env!("CARGO_BIN_EXE_lsogp-service"))
            .args(["ctl", "--name", &svc.name, "--timeout-ms", "10000"])
            .args(args)
            .output()
            .unwrap()
    };
    let j = common::ctl_json(&svc.name, &["learn", "--data", csv.to_str().unwrap()]);
    assert_eq!(j["rows"], 3000);
    assert_eq!(j["learned"], 3000);
    assert!(j["rows_per_s"].as_f64().unwrap() > 0.0);
    let s = c.stats().unwrap();
    assert_eq!((s.learned, s.dropped), (3000, 0));
    // The model equals one that learned the same rows in process.
    let mut local = lsogp::LocalLearner::new(
        toml::from_str::<lsogp::Params>(&std::fs::read_to_string(&cfg).unwrap())
            .unwrap()
            .check()
            .unwrap(),
    );
    for i in 0..3000 {
        local
            .learn(&xs[i * 4..i * 4 + 4], &ys[i * 3..i * 3 + 3])
            .unwrap();
    }
    let (mut e1, mut e2) = (Estimate::new(4, 3), Estimate::new(4, 3));
    c.predict(&[0.3, -0.2, 0.1, 0.9], None, &mut e1).unwrap();
    local
        .predict(&[0.3, -0.2, 0.1, 0.9], None, &mut e2)
        .unwrap();
    assert_eq!(e1.mean, e2.mean);
    // A bad row in the middle: the whole file is checked first and nothing is sent.
    let good: Vec<&str> = text.lines().collect();
    let mut lines = good.clone();
    lines[1001] = "0.1,0.2,oops,0.4,1,2,3";
    std::fs::write(&csv, lines.join("\n") + "\n").unwrap();
    let learned = |c: &mut Client| c.stats().unwrap().learned;
    let before = learned(&mut c);
    let out = ctl(&["learn", "--data", csv.to_str().unwrap()]);
    let err = String::from_utf8_lossy(&out.stderr).into_owned();
    assert!(!out.status.success());
    assert!(
        err.contains("nothing was sent") && err.contains("1002"),
        "{err}"
    );
    assert_eq!(learned(&mut c), before);
    // Streamed: the rows before it are learned, and the error says how to resume.
    let out = ctl(&["learn", "--data", csv.to_str().unwrap(), "--stream"]);
    let err = String::from_utf8_lossy(&out.stderr).into_owned();
    assert!(!out.status.success());
    assert!(err.contains("--resume-from 1000"), "{err}");
    assert_eq!(learned(&mut c), before + 1000);
    // Fixed and resumed: the other 2000 rows, each once.
    std::fs::write(&csv, good.join("\n") + "\n").unwrap();
    let j = common::ctl_json(
        &svc.name,
        &[
            "learn",
            "--data",
            csv.to_str().unwrap(),
            "--resume-from",
            "1000",
        ],
    );
    assert_eq!(
        (j["skipped"].as_u64(), j["rows"].as_u64()),
        (Some(1000), Some(2000))
    );
    assert_eq!(learned(&mut c), before + 3000);
    let out = ctl(&[
        "learn",
        "--data",
        csv.to_str().unwrap(),
        "--resume-from",
        "3001",
    ]);
    assert!(String::from_utf8_lossy(&out.stderr).contains("past the end"));
    // A file of another model, or a bad header, is refused by name.
    std::fs::write(&csv, "x0,x1,y0\n1,2,3\n").unwrap();
    let out = ctl(&["learn", "--data", csv.to_str().unwrap()]);
    assert!(!out.status.success());
    assert!(String::from_utf8_lossy(&out.stderr).contains("running model takes"));
    std::fs::write(&csv, "a,b\n1,2\n").unwrap();
    let out = ctl(&["learn", "--data", csv.to_str().unwrap()]);
    assert!(!out.status.success());
    assert!(String::from_utf8_lossy(&out.stderr).contains("header"));
    let _ = std::fs::remove_file(csv);
    let _ = std::fs::remove_file(cfg);
}

#[test]
fn a_timed_out_learn_batch_resumed_learns_every_row_exactly_once() {
    let _w = watchdog(120);
    let name = format!("lsogp-test-{}-ingest-resume", std::process::id());
    let svc = Service::start_with(&name, &["--wait", "spin"]);
    let mut c = svc.client();
    let rows: Vec<([f64; 7], [f64; 3])> = common::samples(3000, 21);
    let xs: Vec<f64> = rows.iter().flat_map(|r| r.0).collect();
    let ys: Vec<f64> = rows.iter().flat_map(|r| r.1).collect();
    // A timeout no answer can meet: every attempt of the first request gives up, while the
    // service goes on learning the one it took.
    c.set_timeout(Duration::from_micros(1));
    let (mut done, mut timeouts, mut total) = (0usize, 0u32, lsogp_client::IngestReport::default());
    loop {
        if timeouts >= 5 {
            c.set_timeout(Duration::from_secs(20));
        }
        match c.learn_batch(&xs[done * 7..], &ys[done * 3..]) {
            Ok(r) => {
                total.learned += r.learned;
                total.duplicates += r.duplicates;
                break;
            }
            Err(ClientError::IngestIncomplete { report, cause }) => {
                assert!(matches!(*cause, ClientError::Timeout(_)), "{cause}");
                timeouts += 1;
                total.learned += report.learned;
                total.duplicates += report.duplicates;
                done += report.rows as usize;
            }
            Err(e) => panic!("{e}"),
        }
    }
    assert!(
        timeouts >= 5,
        "the first attempts were answered within 1 µs"
    );
    c.set_timeout(Duration::from_secs(20));
    let s = c.stats().unwrap();
    // Every row learned once: none lost with the timed-out requests, none learned twice by
    // their resends (which found them processed and counted them as duplicates).
    assert_eq!(s.learned, 3000, "{s:?}");
    assert_eq!(s.rejected, 0);
    assert_eq!(s.dropped, 0);
    assert_eq!(s.received, s.learned + s.duplicates);
    assert!(total.learned <= 3000);
}

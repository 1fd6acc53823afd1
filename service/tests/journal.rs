//! The sample journal, black-box: a real service (spawned under a unique name, with a
//! watchdog, reaped at the end) streamed to over iceoryx2 from raw ports, killed with
//! SIGKILL at seeded points, restarted, and streamed to again from the first sample not
//! acknowledged. The restarted model must answer exactly as an in-process model that learned
//! the same samples in the same order. No test asserts a latency.
#![allow(clippy::unwrap_used, clippy::expect_used, clippy::panic, missing_docs)]

use std::time::Duration;

use lsogp::{Estimate, Learner, LocalLearner, Params};
use lsogp_client::wire::{Kind, Request, Response, Sample, Status, PROTOCOL_VERSION};
use rand::{Rng, SeedableRng};

mod common;
use common::*;

fn request(kind: Kind, x: &[f64; 7], stream: u64, seq: u64) -> Request {
    let mut r = Request {
        version: PROTOCOL_VERSION,
        kind: kind as u32,
        dx: 7,
        stream_id: stream,
        min_learned_seq: seq,
        wait_ns: 20_000_000_000,
        ..Request::default()
    };
    r.x[..7].copy_from_slice(x);
    r
}

fn publish(raw: &Raw, stream: u64, seq: u64, (x, y): &([f64; 7], [f64; 3])) {
    let mut s = Sample {
        version: PROTOCOL_VERSION,
        dx: 7,
        dy: 3,
        stream_id: stream,
        seq,
        ..Sample::default()
    };
    s.x[..7].copy_from_slice(x);
    s.y[..3].copy_from_slice(y);
    raw.sample(&s);
}

fn bits(v: &[f64]) -> Vec<u64> {
    v.iter().map(|f| f.to_bits()).collect()
}

/// The answer's mean, variance, Jacobian and variance gradient, as bits.
fn answer_bits(r: &Response) -> Vec<u64> {
    [
        bits(&r.mean[..3]),
        bits(&r.var[..3]),
        bits(&r.jacobian[..21]),
        bits(&r.var_grad[..21]),
    ]
    .concat()
}

#[test]
fn a_service_killed_at_any_point_and_restarted_equals_an_uninterrupted_run() {
    let _w = watchdog(300);
    let snap = std::env::temp_dir().join(format!("lsogp-test-{}-journal.snap", std::process::id()));
    let journal = std::path::PathBuf::from(format!("{}.journal", snap.display()));
    let _ = std::fs::remove_file(&snap);
    let _ = std::fs::remove_dir_all(&journal);
    let name = format!("lsogp-test-{}-journal", std::process::id());
    let snap_s = snap.to_str().unwrap();
    // Snapshots (and so journal rotations) every 50 ms: kills land before, during and after
    // snapshot writes and rotations.
    let args = [
        "--wait",
        "spin",
        "--snapshot",
        snap_s,
        "--snapshot-every",
        "0.05",
        "--journal-fsync",
        "always",
    ];
    let data = samples(2400, 41);
    let stream = 0x5eed_0001;
    let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(41);
    let probe = [0.1, -0.2, 0.3, 0.05, -0.4, 0.25, 0.0];
    let mut svc = Service::start_with(&name, &args);
    let _ = svc.client(); // waits until the service is up
    let mut raw = Raw::open(&name);
    let (mut acked, mut next) = (0u64, 1u64);
    let mut kills = 0;
    while next <= data.len() as u64 {
        let upto = (next + rng.random_range(150..450)).min(data.len() as u64);
        for seq in next..=upto {
            publish(&raw, stream, seq, &data[seq as usize - 1]);
        }
        // The acknowledgement: an answer held until the stream is processed up to `upto`
        // and journaled durably.
        let r = raw.request(&request(Kind::Predict, &probe, stream, upto));
        assert_eq!(r.status, Status::Ok as u32, "acknowledging {upto}");
        assert!(r.stream_seq >= upto);
        acked = upto;
        if upto == data.len() as u64 {
            break;
        }
        // Some samples more, not acknowledged, then SIGKILL at once (or after a moment).
        let extra = rng.random_range(0..40u64).min(data.len() as u64 - upto);
        for seq in upto + 1..=upto + extra {
            publish(&raw, stream, seq, &data[seq as usize - 1]);
        }
        std::thread::sleep(Duration::from_millis(rng.random_range(0..20)));
        svc.kill9();
        kills += 1;
        drop(raw);
        svc = Service::start_with(&name, &args);
        let _ = svc.client();
        raw = Raw::open(&name);
        // Nothing acknowledged was lost; resend from the first seq not acknowledged (those
        // the service still has are counted as duplicates and not learned again).
        let r = raw.request(&request(Kind::Predict, &probe, stream, 0));
        assert!(
            r.stream_seq >= acked,
            "kill {kills}: the restarted service has the stream at {}, {acked} were acknowledged",
            r.stream_seq
        );
        next = acked + 1;
    }
    assert!(kills >= 4, "{kills} kills");
    // The same samples in the same order, in process, with the service's parameters (the
    // arm preset and the service's default budget).
    let mut local = LocalLearner::new(
        Params {
            max_basis_points: lsogp_service::DEFAULT_MAX_BASIS_POINTS,
            ..Params::arm()
        }
        .check()
        .unwrap(),
    );
    for (x, y) in &data {
        local.learn(x, y).unwrap();
    }
    let mut e = Estimate::new(7, 3);
    for (i, (x, _)) in samples(20, 42).iter().enumerate() {
        let r = raw.request(&request(Kind::Jacobian, x, stream, acked));
        assert_eq!(r.status, Status::Ok as u32);
        assert_eq!(r.learned_total, data.len() as u64);
        local.jacobian(x, None, &mut e).unwrap();
        let want = [
            bits(&e.mean),
            bits(&e.var),
            bits(&e.jacobian),
            bits(&e.var_grad),
        ]
        .concat();
        assert_eq!(answer_bits(&r), want, "probe {i}");
    }
    drop(raw);
    drop(svc);
    let _ = std::fs::remove_file(&snap);
    let _ = std::fs::remove_dir_all(&journal);
}

#[test]
fn a_snapshot_request_is_answered_once_the_file_is_durable_and_covers_the_journal() {
    let _w = watchdog(120);
    let snap = std::env::temp_dir().join(format!(
        "lsogp-test-{}-journal-snap.snap",
        std::process::id()
    ));
    let journal = std::path::PathBuf::from(format!("{}.journal", snap.display()));
    let _ = std::fs::remove_file(&snap);
    let _ = std::fs::remove_dir_all(&journal);
    let name = format!("lsogp-test-{}-journal-snap", std::process::id());
    let args = [
        "--snapshot",
        snap.to_str().unwrap(),
        "--snapshot-every",
        "0",
    ];
    let mut svc = Service::start_with(&name, &args);
    let mut c = svc.client();
    let mut last = 0;
    for (x, y) in samples(1500, 43) {
        last = c.learn(&x, &y).unwrap();
    }
    let mut e = Estimate::new(7, 3);
    c.predict(&[0.0; 7], Some(last), &mut e).unwrap();
    // Answered Ok: the file is there and restores, now; a kill right after loses nothing.
    c.snapshot().unwrap();
    svc.kill9();
    let model = lsogp_service::read_snapshot(&snap, 7, 3).unwrap();
    assert_eq!(model.learned(), 1500);
    // The snapshot covers the journal: the segments before it are deleted once it is
    // durable (at most the one it starts and the one the restarted service starts remain).
    let svc2 = Service::start_with(&name, &args);
    let mut c2 = svc2.client();
    let st = c2.stats().unwrap();
    assert_eq!(st.learned, 0, "nothing to replay after the snapshot");
    assert_eq!(c2.last_response().learned_total, 1500);
    drop(c2);
    let segments = std::fs::read_dir(&journal).unwrap().count();
    assert!(segments <= 2, "{segments} segments");
    drop(c);
    drop(svc2);
    let _ = std::fs::remove_file(&snap);
    let _ = std::fs::remove_dir_all(&journal);
}

#[test]
fn an_acknowledged_ingest_survives_a_kill_right_after_it_under_every_policy() {
    let _w = watchdog(240);
    let data = samples(1200, 44);
    let (mut xs, mut ys) = (Vec::new(), Vec::new());
    for (x, y) in &data {
        xs.extend_from_slice(x);
        ys.extend_from_slice(y);
    }
    // The same rows in process, with the service's parameters.
    let mut local = LocalLearner::new(
        Params {
            max_basis_points: lsogp_service::DEFAULT_MAX_BASIS_POINTS,
            ..Params::arm()
        }
        .check()
        .unwrap(),
    );
    for (x, y) in &data {
        local.learn(x, y).unwrap();
    }
    for policy in ["always", "interval:100", "never"] {
        let tag = policy.replace(':', "-");
        let snap = std::env::temp_dir().join(format!(
            "lsogp-test-{}-journal-ingest-{tag}.snap",
            std::process::id()
        ));
        let journal = std::path::PathBuf::from(format!("{}.journal", snap.display()));
        let _ = std::fs::remove_file(&snap);
        let _ = std::fs::remove_dir_all(&journal);
        let name = format!("lsogp-test-{}-journal-ingest-{tag}", std::process::id());
        // No snapshot but the one at start: only the journal holds the rows.
        let args = [
            "--snapshot",
            snap.to_str().unwrap(),
            "--snapshot-every",
            "0",
            "--journal-fsync",
            policy,
        ];
        let mut svc = Service::start_with(&name, &args);
        let mut c = svc.client();
        let report = c.learn_batch(&xs, &ys).unwrap();
        assert_eq!(report.rows, data.len() as u64, "{policy}");
        // Acknowledged: a SIGKILL right after it loses none of the rows.
        svc.kill9();
        drop(c);
        let svc = Service::start_with(&name, &args);
        let mut c = svc.client();
        let mut e = Estimate::new(7, 3);
        let mut want = Estimate::new(7, 3);
        for (i, (x, _)) in samples(10, 45).iter().enumerate() {
            c.jacobian(x, None, &mut e).unwrap();
            assert_eq!(
                c.last_response().learned_total,
                data.len() as u64,
                "{policy}"
            );
            local.jacobian(x, None, &mut want).unwrap();
            for (got, want) in [
                (&e.mean, &want.mean),
                (&e.var, &want.var),
                (&e.jacobian, &want.jacobian),
                (&e.var_grad, &want.var_grad),
            ] {
                assert_eq!(bits(got), bits(want), "{policy}, probe {i}");
            }
        }
        drop(c);
        drop(svc);
        let _ = std::fs::remove_file(&snap);
        let _ = std::fs::remove_dir_all(&journal);
    }
}

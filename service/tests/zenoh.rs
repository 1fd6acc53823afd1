//! The service over Zenoh (feature `zenoh`; loopback TCP only, a unique port per case): the
//! transport conformance suite with `ZenohClient` against the real `lsogp-service`
//! (`--zenoh-listen tcp/127.0.0.1:PORT`), samples from both transports landing in one model,
//! and bad bytes on every key. Test names: `conformance::zenoh::<case>`, `zenoh_*`.
#![cfg(feature = "zenoh")]
#![allow(clippy::unwrap_used, clippy::expect_used, clippy::panic, missing_docs)]

mod common;

use std::time::Duration;

use lsogp_client::{Endpoints, ZenohClient};

fn endpoint(port: u16) -> String {
    format!("tcp/127.0.0.1:{port}")
}

/// A service serving Zenoh on `port` as well as iceoryx2.
fn start(name: &str, port: u16) -> common::Service {
    common::Service::start_with(name, &["--zenoh-listen", &endpoint(port)])
}

fn connect(name: &str, port: u16, timeout: Duration) -> ZenohClient {
    ZenohClient::connect(name, &Endpoints::connect(&endpoint(port)), timeout)
        .unwrap_or_else(|e| panic!("zenoh connect to {name} on {port}: {e}"))
}

mod conformance {
    use std::time::Duration;

    use lsogp::{Params, ValidParams};
    use lsogp_client::ZenohClient;
    use lsogp_testkit::conformance::{Fixture, Outage};
    use lsogp_testkit::process::{unique, watchdog, Watchdog};

    use crate::common::Service;

    pub struct Zenoh {
        client: ZenohClient,
        service: Service,
        port: u16,
        _watchdog: Watchdog,
    }

    const TIMEOUT: Duration = Duration::from_millis(1500);

    impl Fixture for Zenoh {
        type L = ZenohClient;

        fn params(&self) -> ValidParams {
            Params::arm().check().unwrap()
        }

        fn learner(&mut self) -> &mut ZenohClient {
            &mut self.client
        }
    }

    impl Outage for Zenoh {
        fn take_down(&mut self) {
            self.service.kill9();
        }

        fn bring_back(&mut self) {
            self.service = super::start(&self.service.name, self.port);
        }
    }

    pub fn zenoh(_case: &str) -> Zenoh {
        let watchdog = watchdog(180);
        let port = crate::common::free_port();
        let service = super::start(&unique("zconf"), port);
        let client = super::connect(&service.name, port, TIMEOUT.max(Duration::from_secs(10)));
        let mut z = Zenoh {
            client,
            service,
            port,
            _watchdog: watchdog,
        };
        lsogp::Learner::set_call_timeout(&mut z.client, TIMEOUT);
        z
    }

    lsogp_testkit::conformance_suite!(zenoh, super::zenoh, outage);
}

#[test]
fn zenoh_and_iceoryx2_samples_land_in_one_model_and_keep_their_seqs() {
    use lsogp::{Estimate, Learner};
    let _w = common::watchdog(180);
    let port = common::free_port();
    let svc = start(&lsogp_testkit::process::unique("zmix"), port);
    let mut ipc = svc.client();
    let mut z = connect(&svc.name, port, Duration::from_secs(10));
    let mut reference = lsogp::LocalLearner::new(lsogp::Params::arm().check().unwrap());
    let mut e = Estimate::new(7, 3);
    for i in 0..100u32 {
        let x: Vec<f64> = (0..7)
            .map(|d| (f64::from(i) * 0.1 + d as f64).sin())
            .collect();
        let y = [x[0].cos(), x[1] * 0.5, x[2].sin()];
        // Alternately over each transport, each waiting for its own sample before the next
        // goes out, so the service learns them in this order.
        let seq = if i % 2 == 0 {
            let s = ipc.learn(&x, &y).unwrap();
            ipc.predict(&x, Some(s), &mut e).unwrap();
            s
        } else {
            let s = z.learn(&x, &y).unwrap();
            z.predict(&x, Some(s), &mut e).unwrap();
            s
        };
        assert_eq!(
            seq,
            u64::from(i / 2 + 1),
            "each stream counts its own samples"
        );
        reference.learn(&x, &y).unwrap();
    }
    let s = z.stats().unwrap();
    assert_eq!((s.learned, s.received), (100, 100));
    // The one model answers over both transports as the reference fed the same samples.
    let (mut a, mut b, mut r) = (
        Estimate::new(7, 3),
        Estimate::new(7, 3),
        Estimate::new(7, 3),
    );
    for k in 0..10 {
        let q: Vec<f64> = (0..7)
            .map(|d| (k as f64 * 0.37 - d as f64 * 0.2).cos())
            .collect();
        ipc.jacobian(&q, None, &mut a).unwrap();
        z.jacobian(&q, None, &mut b).unwrap();
        reference.jacobian(&q, None, &mut r).unwrap();
        for (got, want) in [(&a, &r), (&b, &r)] {
            assert_eq!(got.mean, want.mean);
            assert_eq!(got.jacobian, want.jacobian);
        }
    }
}

#[test]
fn zenoh_bad_bytes_get_an_error_reply_or_are_counted_and_change_nothing() {
    use lsogp::{Estimate, Learner};
    use lsogp_client::zenoh::lib::Wait;
    let _w = common::watchdog(180);
    let port = common::free_port();
    let svc = start(&lsogp_testkit::process::unique("zbad"), port);
    let mut z = connect(&svc.name, port, Duration::from_secs(10));
    let x = [0.1; 7];
    let seq = z.learn(&x, &[0.2, 0.3, 0.4]).unwrap();
    let mut before = Estimate::new(7, 3);
    z.jacobian(&x, Some(seq), &mut before).unwrap();
    let s0 = z.stats().unwrap();
    let session = z.session().clone();
    // Queries that are no request: an error reply each, counted as bad requests.
    for bytes in [vec![], vec![7u8; 5], vec![0u8; 4000]] {
        let replies = session
            .get(lsogp_client::zenoh::query_key(&svc.name))
            .payload(bytes)
            .timeout(Duration::from_secs(5))
            .wait()
            .unwrap();
        let reply = replies.recv().unwrap();
        assert!(reply.result().is_err(), "bad bytes got a normal reply");
    }
    // A query without a payload at all, on both queryables.
    for key in [
        lsogp_client::zenoh::query_key(&svc.name),
        lsogp_client::zenoh::batch_key(&svc.name),
    ] {
        let replies = session
            .get(key)
            .timeout(Duration::from_secs(5))
            .wait()
            .unwrap();
        assert!(replies.recv().unwrap().result().is_err());
    }
    // Batch queries that are no batch (shorter than the header, or not whole f64s after it):
    // an error reply each, counted as bad requests.
    for bytes in [vec![1u8; 5], vec![0u8; 40 + 7]] {
        let replies = session
            .get(lsogp_client::zenoh::batch_key(&svc.name))
            .payload(bytes)
            .timeout(Duration::from_secs(5))
            .wait()
            .unwrap();
        assert!(replies.recv().unwrap().result().is_err());
    }
    // Batch headers that do not fit (another version; fewer values than n · dx): a status
    // reply each, counted as bad requests.
    let bad = |version: u32, n: u32, values: usize| {
        let h = lsogp_client::wire::BatchHeader {
            version,
            n,
            dx: 7,
            ..Default::default()
        };
        let replies = session
            .get(lsogp_client::zenoh::batch_key(&svc.name))
            .payload(lsogp_client::zenoh::encode_batch(&h, &vec![0.1; values]))
            .timeout(Duration::from_secs(5))
            .wait()
            .unwrap();
        let bytes = replies
            .recv()
            .unwrap()
            .result()
            .unwrap()
            .payload()
            .to_bytes()
            .into_owned();
        let mut vals = Vec::new();
        let h = lsogp_client::zenoh::decode_batch(&bytes, &mut vals).unwrap();
        (h.status, vals.len())
    };
    use lsogp_client::wire::Status;
    assert_eq!(bad(3, 1, 7), (Status::BadVersion as u32, 0));
    assert_eq!(
        bad(lsogp_client::wire::PROTOCOL_VERSION, 2, 7),
        (Status::DimensionMismatch as u32, 0)
    );
    // Samples that are no sample: counted as received and rejected.
    let key = lsogp_client::zenoh::samples_key(&svc.name);
    for bytes in [vec![1u8; 3], vec![0u8; 1000]] {
        session.put(&key, bytes).wait().unwrap();
    }
    // A sample of the right size from another protocol version: rejected too.
    let mut old = lsogp_client::wire::Sample {
        version: 3,
        dx: 7,
        dy: 3,
        ..Default::default()
    };
    old.x[..7].copy_from_slice(&x);
    session
        .put(&key, lsogp_client::zenoh::encode(&old))
        .wait()
        .unwrap();
    // The client's own next sample comes after them on the same session, so once it is
    // learned they have been processed.
    let seq = z.learn(&x, &[0.2, 0.3, 0.4]).unwrap();
    let mut after = Estimate::new(7, 3);
    z.jacobian(&x, Some(seq), &mut after).unwrap();
    let s1 = z.stats().unwrap();
    assert_eq!(s1.bad_requests - s0.bad_requests, 9);
    assert_eq!(s1.rejected - s0.rejected, 3);
    assert_eq!(s1.learned - s0.learned, 1);
    // The model learned only the good samples: the same as a reference fed them.
    let mut r = lsogp::LocalLearner::new(lsogp::Params::arm().check().unwrap());
    r.learn(&x, &[0.2, 0.3, 0.4]).unwrap();
    r.learn(&x, &[0.2, 0.3, 0.4]).unwrap();
    let mut want = Estimate::new(7, 3);
    r.jacobian(&x, None, &mut want).unwrap();
    assert_eq!(after.mean, want.mean);
    assert_eq!(after.jacobian, want.jacobian);
    drop(before);
}

#[test]
fn zenoh_batch_equals_the_in_process_model_bit_for_bit() {
    use lsogp::{Estimate, Learner};
    let _w = common::watchdog(180);
    let port = common::free_port();
    let svc = start(&lsogp_testkit::process::unique("zbatch"), port);
    let mut z = connect(&svc.name, port, Duration::from_secs(10));
    let mut ipc = svc.client();
    let mut reference = lsogp::LocalLearner::new(lsogp::Params::arm().check().unwrap());
    let mut seq = 0;
    for i in 0..300u32 {
        let x: Vec<f64> = (0..7)
            .map(|d| (f64::from(i) * 0.05 + d as f64 * 0.7).sin() * 2.0)
            .collect();
        let y = [x[0].cos() + x[3], x[1] * x[2], x[4].sin()];
        seq = z.learn(&x, &y).unwrap();
        reference.learn(&x, &y).unwrap();
    }
    let mut e = Estimate::new(7, 3);
    z.predict(&[0.0; 7], Some(seq), &mut e).unwrap();
    // Batches of 1, 5 and the largest, 1024 points (predicted a few per pass).
    for n in [1usize, 5, lsogp_client::wire::MAX_BATCH] {
        let xs: Vec<f64> = (0..n * 7)
            .map(|k| ((k as f64) * 0.013).cos() * 2.5)
            .collect();
        let (mut m, mut v) = (vec![0.0; n * 3], vec![0.0; n * 3]);
        z.predict_batch(&xs, &mut m, &mut v).unwrap();
        let (mut mi, mut vi) = (vec![0.0; n * 3], vec![0.0; n * 3]);
        ipc.predict_batch(&xs, &mut mi, &mut vi).unwrap();
        assert_eq!(
            (&m, &v),
            (&mi, &vi),
            "Zenoh and iceoryx2 batches differ, n = {n}"
        );
        for i in 0..n {
            reference
                .predict(&xs[i * 7..(i + 1) * 7], None, &mut e)
                .unwrap();
            assert_eq!(
                &m[i * 3..(i + 1) * 3],
                &e.mean[..],
                "mean of point {i} of {n}"
            );
            assert_eq!(
                &v[i * 3..(i + 1) * 3],
                &e.var[..],
                "variance of point {i} of {n}"
            );
        }
    }
    // Shapes refused before anything is sent.
    let (mut m, mut v) = (vec![0.0; 3], vec![0.0; 3]);
    assert!(matches!(
        z.predict_batch(&[0.0; 6], &mut m, &mut v),
        Err(lsogp_client::ClientError::DimensionMismatch { .. })
    ));
}

#[test]
fn zenoh_batches_beyond_the_queue_are_refused_as_busy_and_counted() {
    use lsogp::{Estimate, Learner};
    use lsogp_client::zenoh::lib::Wait;
    let _w = common::watchdog(180);
    let port = common::free_port();
    let svc = start(&lsogp_testkit::process::unique("zbusy"), port);
    let mut z = connect(&svc.name, port, Duration::from_secs(10));
    let mut seq = 0;
    for (x, y) in common::samples(200, 3) {
        seq = z.learn(&x, &y).unwrap();
    }
    let mut e = Estimate::new(7, 3);
    z.predict(&[0.0; 7], Some(seq), &mut e).unwrap();
    let s0 = z.stats().unwrap();
    // 100 batches of 1024 points sent at once by one client (no attachment): the service
    // predicts one at a time (about 1024 predictions each) with 4 of the client's waiting, so
    // most are refused.
    let h = lsogp_client::wire::BatchHeader {
        version: lsogp_client::wire::PROTOCOL_VERSION,
        n: 1024,
        dx: 7,
        ..Default::default()
    };
    let xs: Vec<f64> = (0..1024 * 7).map(|k| (k as f64 * 0.01).sin()).collect();
    let payload = lsogp_client::zenoh::encode_batch(&h, &xs);
    let key = lsogp_client::zenoh::batch_key(&svc.name);
    let pending: Vec<_> = (0..100)
        .map(|_| {
            z.session()
                .get(&key)
                .payload(payload.clone())
                .timeout(Duration::from_secs(60))
                .wait()
                .unwrap()
        })
        .collect();
    let (mut ok, mut busy) = (0u64, 0u64);
    for replies in pending {
        match replies.recv().unwrap().result() {
            Ok(sample) => {
                let mut vals = Vec::new();
                let bytes = sample.payload().to_bytes();
                let h = lsogp_client::zenoh::decode_batch(&bytes, &mut vals).unwrap();
                assert_eq!((h.status, vals.len()), (0, 1024 * 2 * 3));
                ok += 1;
            }
            Err(err) => {
                let text = String::from_utf8_lossy(&err.payload().to_bytes()).into_owned();
                assert!(text.starts_with("busy"), "{text}");
                busy += 1;
            }
        }
    }
    assert_eq!(ok + busy, 100);
    // At least the 4 a client may have waiting are answered.
    assert!(busy > 0 && ok >= 4, "ok {ok}, busy {busy}");
    let s1 = z.stats().unwrap();
    assert_eq!(s1.bad_requests - s0.bad_requests, busy);
    assert_eq!(s1.learned, 200);
}

#[test]
fn zenoh_batch_clients_take_turns_and_one_that_floods_refuses_only_its_own() {
    use lsogp::Learner;
    use lsogp_client::zenoh::lib::Wait;
    use std::sync::atomic::{AtomicBool, Ordering};
    use std::sync::Arc;
    let _w = common::watchdog(180);
    let port = common::free_port();
    let svc = start(&lsogp_testkit::process::unique("zfair"), port);
    let mut z = connect(&svc.name, port, Duration::from_secs(10));
    for (x, y) in common::samples(200, 5) {
        z.learn(&x, &y).unwrap();
    }
    let stop = Arc::new(AtomicBool::new(false));
    // Every client connects before any sends, so all share the same window.
    let ready = Arc::new(std::sync::Barrier::new(5));
    let xs: Vec<f64> = (0..256 * 7).map(|k| (k as f64 * 0.01).sin()).collect();
    // Three clients send one 256-point batch after another.
    let honest: Vec<_> = (0..3)
        .map(|_| {
            let (name, stop, xs) = (svc.name.clone(), Arc::clone(&stop), xs.clone());
            let ready = Arc::clone(&ready);
            std::thread::spawn(move || {
                let mut c = connect(&name, port, Duration::from_secs(30));
                ready.wait();
                let (mut m, mut v) = (vec![0.0; 256 * 3], vec![0.0; 256 * 3]);
                let (mut ok, mut failed) = (0u64, Vec::new());
                while !stop.load(Ordering::Relaxed) {
                    match c.predict_batch(&xs, &mut m, &mut v) {
                        Ok(()) => ok += 1,
                        Err(e) => failed.push(e.to_string()),
                    }
                }
                (ok, failed)
            })
        })
        .collect();
    // A fourth keeps 32 batches in flight at once, all the time.
    let flood = {
        let (name, stop, xs) = (svc.name.clone(), Arc::clone(&stop), xs.clone());
        let ready = Arc::clone(&ready);
        std::thread::spawn(move || {
            let c = connect(&name, port, Duration::from_secs(30));
            ready.wait();
            let h = lsogp_client::wire::BatchHeader {
                version: lsogp_client::wire::PROTOCOL_VERSION,
                n: 256,
                dx: 7,
                ..Default::default()
            };
            let payload = lsogp_client::zenoh::encode_batch(&h, &xs);
            let key = lsogp_client::zenoh::batch_key(&name);
            let (mut ok, mut busy) = (0u64, 0u64);
            while !stop.load(Ordering::Relaxed) {
                let pending: Vec<_> = (0..32)
                    .map(|_| {
                        c.session()
                            .get(&key)
                            .payload(payload.clone())
                            .attachment(vec![7u8; 16])
                            .timeout(Duration::from_secs(60))
                            .wait()
                            .unwrap()
                    })
                    .collect();
                for replies in pending {
                    match replies.recv().unwrap().result() {
                        Ok(_) => ok += 1,
                        Err(_) => busy += 1,
                    }
                }
            }
            (ok, busy)
        })
    };
    ready.wait();
    std::thread::sleep(Duration::from_secs(4));
    stop.store(true, Ordering::Relaxed);
    let honest: Vec<(u64, Vec<String>)> = honest.into_iter().map(|t| t.join().unwrap()).collect();
    let (flood_ok, flood_busy) = flood.join().unwrap();
    let counts: Vec<(u64, usize)> = honest.iter().map(|h| (h.0, h.1.len())).collect();
    eprintln!("(answered, refused): honest {counts:?}, flood ({flood_ok}, {flood_busy})");
    let total = flood_ok + honest.iter().map(|h| h.0).sum::<u64>();
    assert!(
        flood_busy > 0,
        "the flood was never refused: {flood_ok} answered"
    );
    for (ok, failed) in &honest {
        // None of the clients with one batch in flight is refused, and each gets at least
        // 1/(2N) of the answers.
        assert!(
            failed.is_empty(),
            "{} refused: {:?}",
            failed.len(),
            failed.first()
        );
        assert!(*ok * 8 >= total, "{ok} of {total} answers");
    }
}

#[test]
fn zenoh_ctl_prints_what_ctl_prints_over_iceoryx2() {
    use lsogp::Learner;
    let _w = common::watchdog(180);
    let port = common::free_port();
    let svc = start(&lsogp_testkit::process::unique("zctl"), port);
    let mut z = connect(&svc.name, port, Duration::from_secs(10));
    let mut seq = 0;
    for i in 0..50u32 {
        let x: Vec<f64> = (0..7)
            .map(|d| (f64::from(i) * 0.3 + d as f64).cos())
            .collect();
        seq = z.learn(&x, &[x[0], x[1], x[2]]).unwrap();
    }
    let mut e = lsogp::Estimate::new(7, 3);
    z.predict(&[0.0; 7], Some(seq), &mut e).unwrap();
    let at = endpoint(port);
    let over = |args: &[&str]| {
        let zargs: Vec<&str> = [&["--zenoh-connect", at.as_str()][..], args].concat();
        (
            common::ctl_json(&svc.name, args),
            common::ctl_json(&svc.name, &zargs),
        )
    };
    for op in ["predict", "jacobian"] {
        let (ipc, zen) = over(&[op, "0.1,0.2,0.3,-0.4,0.5,0.6,0.7"]);
        assert_eq!(ipc, zen, "{op}");
        assert!(ipc["mean"].as_array().unwrap().len() == 3);
    }
    let (ipc, zen) = over(&["stats"]);
    for key in [
        "learned",
        "received",
        "rejected",
        "leaves",
        "basis_points",
        "input_dim",
        "surprise",
    ] {
        assert_eq!(ipc[key], zen[key], "{key}");
    }
    assert_eq!(zen["learned"], 50);
    // Reset over Zenoh empties the model.
    let (_, zen) = over(&["reset"]);
    assert_eq!(zen["reset"], true);
    assert_eq!(common::ctl_json(&svc.name, &["stats"])["basis_points"], 0);
    // What ctl does not do over Zenoh is refused.
    let out = std::process::Command::new(env!("CARGO_BIN_EXE_lsogp-service"))
        .args([
            "ctl",
            "--name",
            &svc.name,
            "--zenoh-connect",
            &endpoint(port),
            "params",
        ])
        .output()
        .unwrap();
    assert!(!out.status.success());
}

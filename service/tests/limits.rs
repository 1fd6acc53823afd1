//! What a client can make the service do, bounded, black-box (a real service under a unique
//! name, with a watchdog): snapshot requests coalesced and rate-limited, requests served
//! round-robin so saturating clients each get a fair share, the log and the journal bounded
//! under a flood of every request kind, and SIGTERM stopping the service while a large
//! snapshot is being written. No test asserts a latency.
#![allow(clippy::unwrap_used, clippy::expect_used, clippy::panic, missing_docs)]

use std::time::{Duration, Instant};

use lsogp::Learner;
use lsogp_client::wire::{Kind, Request, Sample, PROTOCOL_VERSION};
use lsogp_client::Client;

mod common;
use common::*;

fn svc_client(name: &str) -> Client {
    Client::connect(name, Duration::from_secs(10)).unwrap()
}

fn log_of(name: &str) -> String {
    std::fs::read_to_string(std::env::temp_dir().join(format!("{name}.log"))).unwrap_or_default()
}

#[test]
fn a_flood_of_snapshot_requests_is_coalesced_and_rate_limited() {
    let _w = watchdog(120);
    let (snap, name, args) = with_snapshot("snap-flood");
    let args: Vec<&str> = args.iter().map(String::as_str).collect();
    let _svc = Service::start_with(&name, &args);
    let mut c = svc_client(&name);
    for (x, y) in samples(300, 12) {
        c.learn(&x, &y).unwrap();
    }
    // Four clients ask for snapshots back to back for 6 s: every answer is Ok (the file is
    // durable), but the writes are the burst of 3 and one every 2 s, not one per request.
    let flood = Duration::from_secs(6);
    let t0 = Instant::now();
    let answered: Vec<u64> = std::thread::scope(|s| {
        let handles: Vec<_> = (0..4)
            .map(|_| {
                s.spawn(|| {
                    let mut c = svc_client(&name);
                    let mut n = 0;
                    while t0.elapsed() < flood {
                        c.snapshot().unwrap();
                        n += 1;
                    }
                    n
                })
            })
            .collect();
        handles.into_iter().map(|h| h.join().unwrap()).collect()
    });
    let elapsed = t0.elapsed().as_secs_f64();
    let written = c.stats().unwrap().snapshots;
    let total: u64 = answered.iter().sum();
    eprintln!(
        "{total} snapshot requests answered in {elapsed:.1} s ({answered:?}), {written} written"
    );
    assert!(answered.iter().all(|&n| n >= 1), "{answered:?}");
    let most = 3 + (elapsed / 2.0).ceil() as u64;
    assert!(
        (1..=most).contains(&written),
        "{written} snapshots written in {elapsed:.1} s (at most {most})"
    );
    assert!(
        total > written,
        "{total} requests, {written} writes: none coalesced"
    );
    assert!(lsogp_service::read_snapshot(&snap, 7, 3).is_ok());
    let _ = std::fs::remove_file(&snap);
}

#[test]
fn saturating_batch_and_ingest_clients_each_get_a_fair_share() {
    // N clients sending requests back to back (the next as soon as the last is answered):
    // served round-robin, each gets at least 1/(2N) of the answers. Served in the port's
    // fixed order instead, the first two would take nearly all of them.
    let _w = watchdog(120);
    let svc = Service::start("fair");
    let mut c = svc.client();
    for (x, y) in samples(500, 14) {
        c.learn(&x, &y).unwrap();
    }
    let n = 4;
    let run = |ingest: bool| -> Vec<u64> {
        let stop = std::sync::atomic::AtomicBool::new(false);
        // Every client connects before any sends, so all share the same window.
        let ready = std::sync::Barrier::new(n + 1);
        std::thread::scope(|s| {
            let handles: Vec<_> = (0..n)
                .map(|k| {
                    let (stop, name, ready) = (&stop, &svc.name, &ready);
                    s.spawn(move || {
                        let mut c = svc_client(name);
                        ready.wait();
                        let rows = samples(256, 100 + k as u64);
                        let xs: Vec<f64> = rows.iter().flat_map(|r| r.0).collect();
                        let ys: Vec<f64> = rows.iter().flat_map(|r| r.1).collect();
                        let (mut m, mut v) = (vec![0.0; 256 * 3], vec![0.0; 256 * 3]);
                        let mut answers = 0u64;
                        while !stop.load(std::sync::atomic::Ordering::Relaxed) {
                            if ingest {
                                c.learn_batch(&xs, &ys).unwrap();
                            } else {
                                c.predict_batch(&xs, &mut m, &mut v).unwrap();
                            }
                            answers += 1;
                        }
                        answers
                    })
                })
                .collect();
            ready.wait();
            std::thread::sleep(Duration::from_secs(3));
            stop.store(true, std::sync::atomic::Ordering::Relaxed);
            handles.into_iter().map(|h| h.join().unwrap()).collect()
        })
    };
    for ingest in [false, true] {
        let answers = run(ingest);
        let total: u64 = answers.iter().sum();
        eprintln!("ingest {ingest}: answers per client {answers:?}");
        assert!(total >= 2 * n as u64, "{answers:?}");
        for &a in &answers {
            assert!(
                a * 2 * n as u64 >= total,
                "ingest {ingest}: a client got {a} of {total} answers: {answers:?}"
            );
        }
    }
}

#[test]
fn a_flood_of_every_request_kind_leaves_the_log_and_the_journal_small() {
    // Seven clients, each sending one kind of request that is refused or does nothing new,
    // back to back for 4 s: fits (too few samples), snapshots, resets of an
    // empty model, another protocol version, unknown kinds, params pages past the end, and
    // samples with a NaN. The log takes at most one line a second per kind of refusal and
    // two per snapshot written; the journal takes no record for a reset that changes nothing.
    let _w = watchdog(120);
    let (snap, name, mut args) = with_snapshot("flood-log");
    args.extend(["--wait", "spin"].map(String::from));
    let args: Vec<&str> = args.iter().map(String::as_str).collect();
    let _svc = Service::start_with(&name, &args);
    let mut c = svc_client(&name);
    c.stats().unwrap();
    let journal = std::path::PathBuf::from(format!("{}.journal", snap.display()));
    let journal_bytes = || -> u64 {
        std::fs::read_dir(&journal)
            .map(|d| {
                d.flatten()
                    .filter_map(|e| e.metadata().ok())
                    .map(|m| m.len())
                    .sum()
            })
            .unwrap_or(0)
    };
    let (log0, journal0) = (log_of(&name).len(), journal_bytes());
    let flood = Duration::from_secs(4);
    let t0 = Instant::now();
    let request = |kind: u32, version: u32, x0: f64| Request {
        version,
        kind,
        dx: 7,
        x: {
            let mut x = [0.0; lsogp_client::wire::MAX_DX];
            x[0] = x0;
            x
        },
        ..Request::default()
    };
    let kinds = [
        request(Kind::Fit as u32, PROTOCOL_VERSION, 0.0),
        request(Kind::Snapshot as u32, PROTOCOL_VERSION, 0.0),
        request(Kind::Reset as u32, PROTOCOL_VERSION, 0.0),
        request(Kind::Predict as u32, PROTOCOL_VERSION + 1, 0.0),
        request(99, PROTOCOL_VERSION, 0.0),
        request(Kind::Params as u32, PROTOCOL_VERSION, 1e9),
    ];
    let sent: Vec<u64> = std::thread::scope(|s| {
        let mut handles: Vec<_> = kinds
            .iter()
            .map(|r| {
                let name = &name;
                s.spawn(move || {
                    let raw = Raw::open(name);
                    let mut n = 0u64;
                    while t0.elapsed() < flood {
                        raw.request(r);
                        n += 1;
                    }
                    n
                })
            })
            .collect();
        handles.push(s.spawn(|| {
            let raw = Raw::open(&name);
            let mut bad = Sample {
                version: PROTOCOL_VERSION,
                dx: 7,
                dy: 3,
                ..Sample::default()
            };
            bad.x[0] = f64::NAN;
            let mut n = 0u64;
            while t0.elapsed() < flood {
                raw.sample(&bad);
                n += 1;
                if n % 64 == 0 {
                    std::thread::sleep(Duration::from_micros(200));
                }
            }
            n
        }));
        handles.into_iter().map(|h| h.join().unwrap()).collect()
    });
    let secs = t0.elapsed().as_secs_f64();
    std::thread::sleep(Duration::from_millis(300));
    let log = log_of(&name);
    let grown = log.len().saturating_sub(log0);
    let lines = log[log0.min(log.len())..].lines().count();
    let written = c.stats().unwrap().snapshots;
    eprintln!(
        "sent per kind {sent:?} in {secs:.1} s: the log grew {grown} bytes ({lines} lines), \
         {written} snapshots written, the journal grew {} bytes",
        journal_bytes().saturating_sub(journal0)
    );
    // Each snapshot request waits for its write (a few in 4 s); the others come by thousands.
    assert!(sent[1] >= 2 && sent.iter().all(|&n| n >= 2), "{sent:?}");
    assert!(sent.iter().filter(|&&n| n >= 100).count() >= 5, "{sent:?}");
    // Per second: a line for refused fits, and the snapshots' two lines each (3 at once,
    // then one every 2 s); a few lines more for the seconds begun.
    let most_lines = (secs.ceil() as usize + 1) * 2 + 2 * (3 + (secs / 2.0).ceil() as usize) + 4;
    assert!(
        lines <= most_lines,
        "{lines} lines (at most {most_lines}):\n{}",
        &log[log0..]
    );
    // Well under 1 MB a minute.
    assert!(
        (grown as f64) < 1e6 / 60.0 * secs,
        "{grown} bytes in {secs:.1} s"
    );
    assert!(
        journal_bytes().saturating_sub(journal0) < 64 * 1024,
        "the journal grew {} bytes",
        journal_bytes() - journal0
    );
    let _ = std::fs::remove_file(&snap);
    let _ = std::fs::remove_dir_all(&journal);
}

#[test]
fn sigterm_during_a_large_snapshot_write_stops_the_service_with_a_snapshot_of_everything() {
    let _w = watchdog(300);
    let (snap, name, mut args) = with_snapshot("term-write");
    args.extend(["--wait", "spin"].map(String::from));
    let args: Vec<&str> = args.iter().map(String::as_str).collect();
    let mut svc = Service::start_with(&name, &args);
    let mut c = svc_client(&name);
    let rows = samples(30_000, 91);
    let xs: Vec<f64> = rows.iter().flat_map(|r| r.0).collect();
    let ys: Vec<f64> = rows.iter().flat_map(|r| r.1).collect();
    c.learn_batch(&xs, &ys).unwrap();
    // A snapshot requested by another client; SIGTERM as soon as the service has handed it
    // to its writer.
    let handed = |log: &str| log.matches("snapshot handed to the writer").count();
    let before = handed(&log_of(&name));
    // A query held for a stream that never gets as far, sent before the snapshot request:
    // answered `Timeout` at exit, not left to its own 30 s wait.
    let (sent_tx, sent) = std::sync::mpsc::channel();
    let held = {
        let name = name.clone();
        std::thread::spawn(move || {
            let raw = Raw::open(&name);
            let mut req = raw.query.loan().unwrap();
            *req.payload_mut() = Request {
                version: PROTOCOL_VERSION,
                kind: Kind::Predict as u32,
                dx: 7,
                stream_id: 0xfeed,
                min_learned_seq: 1 << 40,
                wait_ns: 30_000_000_000,
                ..Request::default()
            };
            let pending = req.send().unwrap();
            sent_tx.send(()).unwrap();
            let t0 = Instant::now();
            loop {
                if let Some(a) = pending.receive().unwrap() {
                    return (a.payload().status, t0.elapsed());
                }
                assert!(t0.elapsed() < Duration::from_secs(60), "never answered");
                std::thread::sleep(Duration::from_micros(100));
            }
        })
    };
    sent.recv().unwrap();
    let requester = {
        let name = name.clone();
        std::thread::spawn(move || svc_client(&name).snapshot().map_err(|e| e.to_string()))
    };
    let deadline = Instant::now() + Duration::from_secs(60);
    while handed(&log_of(&name)) == before {
        assert!(
            Instant::now() < deadline,
            "no snapshot started:\n{}",
            log_of(&name)
        );
        std::thread::sleep(Duration::from_millis(1));
    }
    let t0 = Instant::now();
    let status = svc.terminate();
    let took = t0.elapsed();
    let answer = requester.join().unwrap();
    let (held_status, held_for) = held.join().unwrap();
    let log = log_of(&name);
    let abandoned = log.contains("snapshot write abandoned for the final one");
    eprintln!(
        "SIGTERM during a snapshot write: stopped in {took:?}; the write in progress abandoned: \
         {abandoned}; the request's answer: {answer:?}; the held query answered after {held_for:?}"
    );
    assert!(status.success(), "{status:?}\n{log}");
    // The snapshot request was answered `Ok` (the final snapshot covers it, whether or not the
    // write it waited for was abandoned), and the held query `Timeout` before its own wait.
    assert_eq!(answer, Ok(()), "{log}");
    assert_eq!(held_status, lsogp_client::wire::Status::Timeout as u32);
    // The final snapshot holds every sample acknowledged, whichever write got there first.
    let model = lsogp_service::read_snapshot(&snap, 7, 3).unwrap();
    assert_eq!(model.learned(), 30_000);
    let tmp = std::fs::read_dir(snap.parent().unwrap())
        .unwrap()
        .flatten()
        .filter(|e| {
            let n = e.file_name().to_string_lossy().into_owned();
            n.starts_with(&format!(
                ".{}.",
                snap.file_name().unwrap().to_string_lossy()
            ))
        })
        .count();
    assert_eq!(tmp, 0, "a temporary file of the abandoned write is left");
    let _ = std::fs::remove_file(&snap);
    let _ = std::fs::remove_dir_all(format!("{}.journal", snap.display()));
}

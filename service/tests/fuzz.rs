//! A bounded fuzzer over real IPC: random bytes and random field values in `Sample`, `Request`,
//! `BatchHeader` and `IngestHeader` (with random payloads), sent through raw iceoryx2 loans,
//! since the Rust client cannot produce them, to a spinning `lsogp-service`.
//!
//! Every case is checked against a mirror in this process: the protocol's rules written out
//! once more (version, dimensions, finite and bounded values, the duplicate rule, gap
//! counting, holding for a stream) over an in-process model that learns exactly what the
//! service must learn. Each answer's status must equal the mirror's and each successful
//! answer its values, bit for bit; at the end the service must be alive, answer a probe as
//! the mirror does and report the mirror's counters.
//!
//! `LSOGP_FUZZ_CASES` sets the number of cases (default 5000, about a second in a test build);
//! `LSOGP_FUZZ_SEED` the seed. One deviation from "random": `wait_ns` is capped at 2 ms, so a
//! request the service must hold for its stream times out quickly (holding itself, up to
//! the 60 s cap, is tested in ipc.rs).
#![allow(clippy::unwrap_used, clippy::expect_used, clippy::panic, missing_docs)]

mod common;
use common::{watchdog, Raw, Service};

use std::collections::HashMap;
use std::time::{Duration, Instant};

use iceoryx2::prelude::*;
use lsogp::{Lsogp, Params, PredictError, Workspace};
use lsogp_client::wire::{
    BatchHeader, IngestHeader, Kind, Request, Response, Sample, Status, MAX_BATCH, MAX_DX, MAX_DY,
    PROTOCOL_VERSION,
};
use lsogp_client::Access;
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;

const DX: usize = 7;
const DY: usize = 3;
/// Largest payload a fuzzed batch or ingest request carries, f64s.
const MAX_PAYLOAD: usize = 64 * (DX + DY);

type BatchPort =
    iceoryx2::port::client::Client<ipc::Service, [f64], BatchHeader, [f64], BatchHeader>;
type IngestPort =
    iceoryx2::port::client::Client<ipc::Service, [f64], IngestHeader, IngestHeader, ()>;

/// The service's counters, as the mirror expects them.
#[derive(Debug, Default, Clone, Copy, PartialEq, Eq)]
struct Counters {
    received: u64,
    learned: u64,
    rejected: u64,
    dropped: u64,
    duplicates: u64,
    requests: u64,
    bad_requests: u64,
}

/// The protocol's rules over an in-process model.
struct Mirror {
    model: Lsogp,
    ws: Workspace,
    streams: HashMap<u64, u64>,
    c: Counters,
    /// Bytes of the parameters' JSON (PROTOCOL.md, kind 7: the TOML's keys plus "fitted").
    params_len: usize,
}

#[derive(Debug, PartialEq, Eq)]
enum Row {
    Learned,
    Rejected,
    Duplicate,
}

fn finite_bounded(v: &[f64]) -> bool {
    v.iter()
        .all(|v| v.is_finite() && v.abs() <= lsogp::params::MAX_ABS_VALUE)
}

/// The protocol's status for a query the model refused (PROTOCOL.md), written here again so
/// the mirror stays an oracle independent of the service's code.
fn status_of(e: &PredictError) -> Status {
    match e {
        PredictError::Input(lsogp::InputError::Dimension { .. }) => Status::DimensionMismatch,
        PredictError::Input(_) => Status::BadInput,
        _ => Status::Failed,
    }
}

impl Mirror {
    fn new() -> Self {
        let model = Lsogp::new(Params::arm().check().unwrap());
        let mut json = serde_json::to_value(Params::arm()).unwrap();
        json.as_object_mut()
            .unwrap()
            .insert("fitted".into(), false.into());
        Self {
            ws: Workspace::new(&model),
            model,
            streams: HashMap::new(),
            c: Counters::default(),
            params_len: json.to_string().len(),
        }
    }

    fn row(&mut self, stream: u64, seq: u64, row: Option<(&[f64], &[f64])>) -> Row {
        self.c.received = self.c.received.saturating_add(1);
        let last = self.streams.get(&stream).copied().unwrap_or(0);
        if stream != 0 && last >= seq {
            self.c.duplicates += 1;
            return Row::Duplicate;
        }
        let learned = row.is_some_and(|(x, y)| self.model.learn(x, y).is_ok());
        if learned {
            self.c.learned += 1;
        } else {
            self.c.rejected += 1;
        }
        if stream != 0 {
            if seq > last.saturating_add(1) {
                self.c.dropped = self.c.dropped.saturating_add(seq - last - 1);
            }
            self.streams.insert(stream, seq.max(last));
        }
        if learned {
            Row::Learned
        } else {
            Row::Rejected
        }
    }

    fn sample(&mut self, s: &Sample) {
        let ok = s.version == PROTOCOL_VERSION && s.dx as usize == DX && s.dy as usize == DY;
        let (x, y) = (s.x[..DX].to_vec(), s.y[..DY].to_vec());
        self.row(s.stream_id, s.seq, ok.then_some((&x[..], &y[..])));
    }

    fn count(&mut self, status: Status) {
        self.c.requests += 1;
        if status != Status::Ok {
            self.c.bad_requests += 1;
        }
    }

    /// Whether `o` is a whole byte offset within the parameters' text.
    fn params_offset_ok(&self, o: f64) -> bool {
        o >= 0.0 && o.fract() == 0.0 && o <= self.params_len as f64
    }

    /// The status of a request, and the answer of a successful predict or jacobian.
    fn request(&mut self, r: &Request) -> (Status, Option<Response>) {
        let kind = Kind::from_u32(r.kind);
        let refused = r.version != PROTOCOL_VERSION
            || match kind {
                None => true,
                Some(Kind::Predict | Kind::Jacobian) => {
                    r.dx as usize != DX || !finite_bounded(&r.x[..DX])
                }
                Some(Kind::Snapshot) => true, // no snapshot path
                // An offset that is no whole byte within the text.
                Some(Kind::Params) => !self.params_offset_ok(r.x[0]),
                Some(_) => false,
            };
        let stream_seq = self.streams.get(&r.stream_id).copied().unwrap_or(0);
        if r.stream_id != 0 && stream_seq < r.min_learned_seq && !refused {
            self.count(Status::Timeout);
            return (Status::Timeout, None);
        }
        let mut out = Response::default();
        let status = if r.version != PROTOCOL_VERSION {
            Status::BadVersion
        } else {
            match kind {
                None => Status::UnknownKind,
                Some(Kind::Predict | Kind::Jacobian) if r.dx as usize != DX => {
                    Status::DimensionMismatch
                }
                Some(Kind::Predict) => {
                    match self.model.predict(
                        &r.x[..DX],
                        &mut self.ws,
                        &mut out.mean[..DY],
                        &mut out.var[..DY],
                    ) {
                        Ok(()) => Status::Ok,
                        Err(e) => status_of(&e),
                    }
                }
                Some(Kind::Jacobian) => {
                    match self.model.jacobian(
                        &r.x[..DX],
                        &mut self.ws,
                        &mut out.mean[..DY],
                        &mut out.var[..DY],
                        &mut out.jacobian[..DX * DY],
                        &mut out.var_grad[..DX * DY],
                    ) {
                        Ok(()) => Status::Ok,
                        Err(e) => status_of(&e),
                    }
                }
                Some(Kind::Stats) => Status::Ok,
                Some(Kind::Reset) => {
                    self.model.reset();
                    Status::Ok
                }
                Some(Kind::Snapshot) => Status::Failed,
                // The fuzzed service keeps no reservoir (`--reservoir 0`): nothing to fit on.
                Some(Kind::Fit) => Status::Failed,
                // A page from a whole byte offset within the text.
                Some(Kind::Params) => {
                    if self.params_offset_ok(r.x[0]) {
                        Status::Ok
                    } else {
                        Status::BadInput
                    }
                }
            }
        };
        self.count(status);
        let values = matches!(kind, Some(Kind::Predict | Kind::Jacobian)) && status == Status::Ok;
        (status, values.then_some(out))
    }

    fn batch(&mut self, h: &BatchHeader, xs: &[f64]) -> (Status, Vec<f64>) {
        let n = h.n as usize;
        let mut out = vec![0.0; n.min(MAX_BATCH) * 2 * DY];
        let status = if h.version != PROTOCOL_VERSION {
            Status::BadVersion
        } else if h.dx as usize != DX || n > MAX_BATCH || xs.len() != n * DX {
            Status::DimensionMismatch
        } else {
            let mut status = Status::Ok;
            for i in 0..n {
                let (m, v) = out[i * 2 * DY..(i + 1) * 2 * DY].split_at_mut(DY);
                if let Err(e) = self
                    .model
                    .predict(&xs[i * DX..(i + 1) * DX], &mut self.ws, m, v)
                {
                    status = status_of(&e);
                    break;
                }
            }
            status
        };
        self.count(status);
        (status, out)
    }

    fn ingest(&mut self, h: &IngestHeader, p: &[f64]) -> IngestHeader {
        let n = h.n as usize;
        let status = if h.version != PROTOCOL_VERSION {
            Status::BadVersion
        } else if h.dx as usize != DX
            || h.dy as usize != DY
            || n > MAX_BATCH
            || p.len() != n * (DX + DY)
        {
            Status::DimensionMismatch
        } else {
            Status::Ok
        };
        self.count(status);
        let mut a = IngestHeader {
            status: status as u32,
            ..IngestHeader::default()
        };
        if status == Status::Ok {
            for i in 0..n {
                let row = &p[i * (DX + DY)..(i + 1) * (DX + DY)];
                let seq = h.first_seq.saturating_add(i as u64);
                match self.row(h.stream_id, seq, Some(row.split_at(DX))) {
                    Row::Learned => a.learned += 1,
                    Row::Rejected => a.rejected += 1,
                    Row::Duplicate => a.duplicates += 1,
                }
            }
        }
        a
    }
}

/// Random values that matter: valid ones, boundaries, garbage.
struct Gen {
    r: ChaCha8Rng,
    /// Stream ids reused across cases, so that duplicates and gaps happen.
    ids: [u64; 4],
}

impl Gen {
    fn u32_field(&mut self, valid: u32) -> u32 {
        match self.r.random_range(0..10) {
            0..=6 => valid,
            7 => valid.wrapping_add(1),
            8 => 0,
            _ => self.r.random(),
        }
    }

    fn f64_value(&mut self) -> f64 {
        match self.r.random_range(0..40) {
            0 => f64::NAN,
            1 => f64::INFINITY,
            2 => -1e200,
            3 => f64::from_bits(self.r.random()),
            _ => self.r.random_range(-1.5..1.5),
        }
    }

    fn stream(&mut self, streams: &HashMap<u64, u64>) -> u64 {
        match self.r.random_range(0..8) {
            0 => 0,
            1 => self.r.random(),
            i => {
                // A stream that reached seq 2⁶⁴−1 takes no more samples: replace it.
                if streams.get(&self.ids[i % 4]) == Some(&u64::MAX) {
                    self.ids[i % 4] = self.r.random();
                }
                self.ids[i % 4]
            }
        }
    }

    fn seq(&mut self, last: u64) -> u64 {
        match self.r.random_range(0..12) {
            0..=5 => last.saturating_add(1),
            6 => last,
            7 => last.saturating_sub(1),
            8 => 0,
            9 => last.saturating_add(self.r.random_range(2..50)),
            10 if self.r.random_range(0..10) == 0 => u64::MAX,
            10 => last.saturating_add(1),
            _ => self.r.random(),
        }
    }

    fn bytes_mode(&mut self) -> bool {
        self.r.random_range(0..5) == 0
    }

    fn sample(&mut self, streams: &HashMap<u64, u64>) -> Sample {
        let mut s = Sample::default();
        if self.bytes_mode() {
            s.version = self.r.random();
            s.dx = self.r.random();
            s.dy = self.r.random();
            s.reserved = self.r.random();
            s.stream_id = self.r.random();
            s.seq = self.r.random();
            s.timestamp_ns = self.r.random();
            for v in s.x.iter_mut().chain(s.y.iter_mut()) {
                *v = f64::from_bits(self.r.random());
            }
            return s;
        }
        s.version = self.u32_field(PROTOCOL_VERSION);
        s.dx = self.u32_field(DX as u32);
        s.dy = self.u32_field(DY as u32);
        s.stream_id = self.stream(streams);
        s.seq = self.seq(streams.get(&s.stream_id).copied().unwrap_or(0));
        for i in 0..MAX_DX {
            s.x[i] = self.f64_value();
        }
        for i in 0..MAX_DY {
            s.y[i] = self.f64_value();
        }
        s
    }

    fn request(&mut self, streams: &HashMap<u64, u64>) -> Request {
        let mut r = Request::default();
        let bytes = self.bytes_mode();
        if bytes {
            r.version = self.r.random();
            r.kind = self.r.random();
            r.dx = self.r.random();
            r.reserved = self.r.random();
            r.stream_id = self.r.random();
            r.min_learned_seq = self.r.random();
            r.wait_ns = self.r.random();
            for v in r.x.iter_mut() {
                *v = f64::from_bits(self.r.random());
            }
        } else {
            r.version = self.u32_field(PROTOCOL_VERSION);
            // Reset is rare, so the model grows; kinds 0 and 8 are unknown.
            r.kind = match self.r.random_range(0..40) {
                0 => Kind::Reset as u32,
                1 => 0,
                2 => 8,
                3 => Kind::Snapshot as u32,
                4 => Kind::Stats as u32,
                5 => Kind::Fit as u32,
                6 => Kind::Params as u32,
                7..=22 => Kind::Predict as u32,
                _ => Kind::Jacobian as u32,
            };
            r.dx = self.u32_field(DX as u32);
            if self.r.random_range(0..3) == 0 {
                r.stream_id = self.stream(streams);
                let last = streams.get(&r.stream_id).copied().unwrap_or(0);
                r.min_learned_seq = self.seq(last.saturating_sub(1));
            }
            r.wait_ns = self.r.random_range(0..2_000_000);
            for i in 0..MAX_DX {
                r.x[i] = self.f64_value();
            }
        }
        if r.kind == Kind::Params as u32 && !bytes {
            // Offsets in and out of the text, and ones that are not whole bytes.
            r.x[0] = [0.0, 1.0, 64.0, 1e5, -1.0, 0.5, f64::NAN][self.r.random_range(0..7)];
        }
        r.wait_ns = r.wait_ns.min(2_000_000);
        r
    }

    fn payload(&mut self, row: usize, n: u32) -> Vec<f64> {
        let len = match self.r.random_range(0..6) {
            0 => self.r.random_range(0..=MAX_PAYLOAD),
            1 => (n as usize).min(64) * row + 1,
            _ => (n as usize).min(64) * row,
        }
        .min(MAX_PAYLOAD);
        (0..len).map(|_| self.f64_value()).collect()
    }

    fn rows(&mut self) -> u32 {
        match self.r.random_range(0..10) {
            0 => 0,
            1 => MAX_BATCH as u32 + 1,
            2 => self.r.random(),
            _ => self.r.random_range(1..=64),
        }
    }

    fn batch(&mut self) -> (BatchHeader, Vec<f64>) {
        let mut h = BatchHeader::default();
        if self.bytes_mode() {
            h.version = self.r.random();
            h.status = self.r.random();
            h.n = self.r.random();
            h.dx = self.r.random();
            h.dy = self.r.random();
            h.learned_total = self.r.random();
            h.server_ns = self.r.random();
        } else {
            h.version = self.u32_field(PROTOCOL_VERSION);
            h.n = self.rows();
            h.dx = self.u32_field(DX as u32);
        }
        let p = self.payload(DX, h.n);
        (h, p)
    }

    fn ingest(&mut self, streams: &HashMap<u64, u64>) -> (IngestHeader, Vec<f64>) {
        let mut h = IngestHeader::default();
        if self.bytes_mode() {
            h.version = self.r.random();
            h.n = self.r.random();
            h.dx = self.r.random();
            h.dy = self.r.random();
            h.stream_id = self.r.random();
            h.first_seq = self.r.random();
            h.learned = self.r.random();
        } else {
            h.version = self.u32_field(PROTOCOL_VERSION);
            h.n = self.rows();
            h.dx = self.u32_field(DX as u32);
            h.dy = self.u32_field(DY as u32);
            h.stream_id = self.stream(streams);
            h.first_seq = self.seq(streams.get(&h.stream_id).copied().unwrap_or(0));
        }
        let p = self.payload(DX + DY, h.n);
        (h, p)
    }
}

fn wait<T: Copy>(mut poll: impl FnMut() -> Option<T>, what: &str) -> T {
    let end = Instant::now() + Duration::from_secs(30);
    loop {
        if let Some(v) = poll() {
            return v;
        }
        assert!(Instant::now() < end, "no answer to {what}");
        std::hint::spin_loop();
    }
}

fn bits(v: &[f64]) -> Vec<u64> {
    v.iter().map(|v| v.to_bits()).collect()
}

#[test]
fn fuzzed_samples_requests_and_headers_are_handled_as_the_protocol_says() {
    let cases: usize = std::env::var("LSOGP_FUZZ_CASES")
        .ok()
        .and_then(|v| v.parse().ok())
        .unwrap_or(5000);
    let seed: u64 = std::env::var("LSOGP_FUZZ_SEED")
        .ok()
        .and_then(|v| v.parse().ok())
        .unwrap_or(1);
    let _w = watchdog(60 + cases as u64 / 50);
    let name = format!("lsogp-test-{}-fuzz", std::process::id());
    let svc = Service::start_with(
        &name,
        &[
            "--wait",
            "spin",
            "--max-streams",
            "100000000",
            "--reservoir",
            "0",
        ],
    );
    // The Rust client only to wait for the service; everything fuzzed goes through raw ports.
    let _c = svc.client();
    let raw = Raw::open(&name);
    let node = NodeBuilder::new().create::<ipc::Service>().unwrap();
    let batch: BatchPort = lsogp_client::open_batch(&node, &name, Access::Open)
        .unwrap()
        .client_builder()
        .initial_max_slice_len(MAX_PAYLOAD)
        .create()
        .unwrap();
    let ingest: IngestPort = lsogp_client::open_ingest(&node, &name, Access::Open)
        .unwrap()
        .client_builder()
        .initial_max_slice_len(MAX_PAYLOAD)
        .create()
        .unwrap();
    let mut m = Mirror::new();
    // The client's connect asked for stats once.
    m.count(Status::Ok);
    let mut g = Gen {
        r: ChaCha8Rng::seed_from_u64(seed),
        ids: [11, 12, 13, u64::MAX],
    };
    let stats = Request {
        version: PROTOCOL_VERSION,
        kind: Kind::Stats as u32,
        ..Request::default()
    };
    let mut tally = [0usize; 4];
    for case in 0..cases {
        match g.r.random_range(0..4) {
            0 => {
                tally[0] += 1;
                let s = g.sample(&m.streams);
                raw.sample(&s);
                m.sample(&s);
                // Every sample counts in `received` once: ask until it has been processed
                // (a request sent after a sample may be answered before it, unless it names
                // the sample's stream and seq, which a fuzzed sample may not have).
                let end = Instant::now() + Duration::from_secs(10);
                let a = loop {
                    let a = raw.request(&stats);
                    m.count(Status::Ok);
                    if a.stats.received >= m.c.received || Instant::now() > end {
                        break a;
                    }
                };
                assert_eq!(a.stats.received, m.c.received, "case {case}: {s:?}");
                assert_eq!(a.stats.learned, m.c.learned, "case {case}: {s:?}");
            }
            1 => {
                tally[1] += 1;
                let r = g.request(&m.streams);
                let a = raw.request(&r);
                let (want, values) = m.request(&r);
                assert_eq!(a.status, want as u32, "case {case}: {r:?}");
                if let Some(v) = values {
                    assert_eq!(bits(&a.mean[..DY]), bits(&v.mean[..DY]), "case {case}");
                    assert_eq!(bits(&a.var[..DY]), bits(&v.var[..DY]), "case {case}");
                    assert_eq!(
                        bits(&a.jacobian[..DX * DY]),
                        bits(&v.jacobian[..DX * DY]),
                        "case {case}"
                    );
                }
            }
            2 => {
                tally[2] += 1;
                let (h, p) = g.batch();
                let mut req = batch.loan_slice_uninit(p.len()).unwrap();
                *req.user_header_mut() = h;
                let pending = req.write_from_slice(&p).send().unwrap();
                let (status, out) = wait(
                    || {
                        pending.receive().unwrap().map(|a| {
                            let st = a.user_header().status;
                            let v = a.payload();
                            // Copy out what is compared (at most 64 points).
                            let mut buf = [0.0f64; 64 * 2 * DY];
                            let k = v.len().min(buf.len());
                            buf[..k].copy_from_slice(&v[..k]);
                            (st, (k, buf))
                        })
                    },
                    "a batch",
                );
                let (want, values) = m.batch(&h, &p);
                assert_eq!(
                    status,
                    want as u32,
                    "case {case}: {h:?} with {} values",
                    p.len()
                );
                if want == Status::Ok {
                    let (k, buf) = out;
                    assert_eq!(k, values.len(), "case {case}");
                    assert_eq!(bits(&buf[..k]), bits(&values), "case {case}");
                }
            }
            _ => {
                tally[3] += 1;
                let (h, p) = g.ingest(&m.streams);
                let mut req = ingest.loan_slice_uninit(p.len()).unwrap();
                *req.user_header_mut() = h;
                let pending = req.write_from_slice(&p).send().unwrap();
                let a = wait(
                    || pending.receive().unwrap().map(|a| *a.payload()),
                    "an ingest",
                );
                let want = m.ingest(&h, &p);
                assert_eq!(
                    a.status,
                    want.status,
                    "case {case}: {h:?} with {} values",
                    p.len()
                );
                assert_eq!(
                    (a.learned, a.rejected, a.duplicates),
                    (want.learned, want.rejected, want.duplicates),
                    "case {case}: {h:?}"
                );
            }
        }
    }
    // Alive, the same answer at a probe, and the counters add up.
    let probe = Request {
        version: PROTOCOL_VERSION,
        kind: Kind::Jacobian as u32,
        dx: DX as u32,
        x: {
            let mut x = [0.0; MAX_DX];
            x[..DX].copy_from_slice(&[0.1, -0.2, 0.3, 0.05, -0.4, 0.25, 0.0]);
            x
        },
        ..Request::default()
    };
    let a = raw.request(&probe);
    let (want, values) = m.request(&probe);
    assert_eq!(a.status, want as u32);
    let v = values.unwrap();
    assert_eq!(bits(&a.mean[..DY]), bits(&v.mean[..DY]));
    assert_eq!(bits(&a.jacobian[..DX * DY]), bits(&v.jacobian[..DX * DY]));
    let s = raw.request(&stats).stats;
    m.count(Status::Ok);
    let got = Counters {
        received: s.received,
        learned: s.learned,
        rejected: s.rejected,
        dropped: s.dropped,
        duplicates: s.duplicates,
        requests: s.requests,
        bad_requests: s.bad_requests,
    };
    assert_eq!(got, m.c);
    assert_eq!(s.received, s.learned + s.rejected + s.duplicates);
    eprintln!(
        "fuzz: {cases} cases (seed {seed}; samples {}, requests {}, batches {}, ingests {}): {:?}, model {} learned",
        tally[0], tally[1], tally[2], tally[3], got, a.learned_total
    );
}

//! Unit tests of the service state: stream counters and table, gap warnings, and the
//! refit (swap, reset, params pages, no allocation).
#![allow(clippy::unwrap_used, clippy::expect_used, clippy::panic)]
use super::*;

use crate::refit::RefitError;
use crate::snapshot::tests::small;
use lsogp_client::wire::PARAMS_PAGE;

fn state() -> State {
    let (model, _) = small();
    State {
        ws: Workspace::new(&model),
        model,
        streams: HashMap::new(),
        counters: Counters::default(),
        started: Instant::now(),
        snapshot: None,
        writer: None,
        snapshot_stall_ns: hdrhistogram::Histogram::new_with_bounds(1, 60_000_000_000, 3).unwrap(),
        request_ns: hdrhistogram::Histogram::new_with_bounds(1, 60_000_000_000, 3).unwrap(),
        wait_mode: 0,
        gap_log: GapLog::default(),
        max_streams: 3,
        fit: FitConfig::default(),
        reservoir: Reservoir::new(2, 1, 100),
        refit: None,
        fitted: false,
        auto_fit_started: false,
        ended: None,
        params_json: String::new(),
        journal: None,
        replaying: false,
        last_lsn: 0,
        snapshot_wanted: false,
        snapshot_due: false,
        exit_snapshot: None,
        limits: Default::default(),
    }
}

fn sample(stream_id: u64, seq: u64) -> Sample {
    let mut s = Sample {
        version: PROTOCOL_VERSION,
        dx: 2,
        dy: 1,
        stream_id,
        seq,
        ..Sample::default()
    };
    s.x[0] = 0.3;
    s
}

#[test]
fn stream_counters_saturate_instead_of_wrapping() {
    let mut st = state();
    st.on_sample(&sample(5, 1));
    st.on_sample(&sample(5, u64::MAX));
    assert_eq!(st.counters.dropped, u64::MAX - 2);
    assert_eq!(st.streams[&5].seq, u64::MAX);
    // Past the end: no gap can be computed, nothing wraps or panics.
    st.on_sample(&sample(5, u64::MAX));
    st.on_sample(&sample(5, 3));
    st.on_sample(&sample(6, u64::MAX));
    assert_eq!(st.counters.dropped, u64::MAX);
    assert_eq!(st.counters.received, 5);
}

#[test]
fn duplicates_are_counted_and_not_learned() {
    let mut st = state();
    let learned0 = st.model.learned();
    for seq in [1u64, 2, 2, 1, 0, 3, 3] {
        st.on_sample(&sample(5, seq));
    }
    assert_eq!(st.counters.duplicates, 4);
    assert_eq!(st.counters.learned, 3);
    assert_eq!(st.model.learned(), learned0 + 3);
    assert_eq!(st.streams[&5].seq, 3);
    assert_eq!(st.counters.dropped, 0);
    // Stream 0 names no stream: any order is learned.
    for seq in [0u64, 0, 7, 1] {
        st.on_sample(&sample(0, seq));
    }
    assert_eq!((st.counters.duplicates, st.counters.learned), (4, 7));
    assert_eq!(st.counters.received, 11);
    assert_eq!(st.counters_only().duplicates, 4);
}

#[test]
fn the_stream_table_keeps_the_most_recent_streams_within_its_cap() {
    // `state()` caps the table at 3 streams.
    let mut st = state();
    for id in 1..=3u64 {
        st.on_sample(&sample(id, 1));
    }
    st.on_sample(&sample(1, 2)); // stream 1 is now the most recent
    st.on_sample(&sample(4, 1)); // evicts stream 2, the least recent
    assert_eq!(st.streams.len(), 3);
    assert!(!st.streams.contains_key(&2));
    assert_eq!(st.counters.evicted_streams, 1);
    for id in 5..1005u64 {
        st.on_sample(&sample(id, 1));
    }
    assert_eq!(st.streams.len(), 3);
    assert_eq!(st.counters.evicted_streams, 1001);
    let mut kept: Vec<u64> = st.streams.keys().copied().collect();
    kept.sort_unstable();
    assert_eq!(kept, [1002, 1003, 1004]);
    // An evicted stream that sends again starts afresh: not a duplicate, and the samples
    // it sent before its eviction are not counted missing.
    st.on_sample(&sample(2, 1));
    st.on_sample(&sample(1, 9));
    assert_eq!(st.counters.duplicates, 0);
    assert_eq!(st.counters.dropped, 0);
    assert_eq!(st.counters_only().evicted_streams, 1003);
}

/// Allocations are counted per thread (lsogp-testkit), so tests running in parallel do
/// not disturb each other.
#[global_allocator]
static GLOBAL: lsogp_testkit::alloc::Counting = lsogp_testkit::alloc::Counting;

fn row(i: usize) -> ([f64; 2], [f64; 1]) {
    let x = [(i as f64 * 0.61).sin() * 2.0, (i as f64 * 1.37).cos() * 2.0];
    (
        x,
        [(x[0] * 1.3).sin() + 0.5 * x[1] + 0.01 * (i as f64 * 7.7).sin()],
    )
}

/// Poll until the refit swaps or fails (30 s at most).
fn until_done(st: &mut State) {
    let end = Instant::now() + Duration::from_secs(30);
    while st.refit.is_some() {
        st.poll_refit();
        assert!(Instant::now() < end, "the refit did not finish");
        std::thread::sleep(Duration::from_millis(1));
    }
    // The helper thread ends on its own after the swap: until it has, a new fit is `Running`.
    while st.ended.as_ref().is_some_and(|t| !t.is_finished()) {
        assert!(Instant::now() < end, "the refit's helper did not end");
        std::thread::sleep(Duration::from_millis(1));
    }
}

#[test]
fn a_refit_swaps_in_the_model_a_direct_build_with_the_fitted_parameters_gives() {
    let mut st = state();
    st.model = Lsogp::new(
        lsogp::Params {
            r_max: 12,
            precision: lsogp::Precision::Isotropic(30.0),
            ..lsogp::Params::new(2, 1)
        }
        .check()
        .unwrap(),
    );
    st.ws = Workspace::new(&st.model);
    st.fit.settings.restarts = 1;
    let rows: Vec<_> = (0..160).map(row).collect();
    for (i, (x, y)) in rows[..80].iter().enumerate() {
        st.learn_row(1, i as u64 + 1, Some((x, y)));
    }
    st.start_refit().unwrap();
    assert_eq!(st.start_refit(), Err(RefitError::Running));
    // Samples that arrive during the refit are learned by both models.
    for (i, (x, y)) in rows[80..].iter().enumerate() {
        st.learn_row(1, i as u64 + 81, Some((x, y)));
        st.poll_refit();
    }
    until_done(&mut st);
    assert!(st.fitted, "the refit did not swap");
    let fitted: serde_json::Value = serde_json::from_str(&st.params_json).unwrap();
    assert_eq!(fitted["fitted"], true);
    let params: lsogp::Params = serde_json::from_value(fitted).unwrap();
    assert_ne!(params.precision, lsogp::Precision::Isotropic(30.0));
    let mut direct = Lsogp::new(params.check().unwrap());
    for (x, y) in &rows {
        direct.learn(x, y).unwrap();
    }
    assert_eq!(st.model.learned(), 160);
    let mut ws = Workspace::new(&direct);
    for i in 0..25 {
        let q = [(i as f64 * 0.3).sin() * 2.0, (i as f64 * 0.7).cos()];
        let (mut a, mut av, mut b, mut bv) = ([0.0], [0.0], [0.0], [0.0]);
        st.model.predict(&q, &mut st.ws, &mut a, &mut av).unwrap();
        direct.predict(&q, &mut ws, &mut b, &mut bv).unwrap();
        assert_eq!(
            (a[0].to_bits(), av[0].to_bits()),
            (b[0].to_bits(), bv[0].to_bits())
        );
    }
    st.stop_refits();
}

#[test]
fn a_reset_abandons_a_refit_and_empties_the_reservoir() {
    let mut st = state();
    for i in 0..60 {
        let (x, y) = row(i);
        st.learn_row(0, 0, Some((&x, &y)));
    }
    let before = st.model.params().params().clone();
    st.start_refit().unwrap();
    let mut resp = Response::default();
    let reset = Request {
        kind: Kind::Reset as u32,
        ..Request::default()
    };
    st.answer(&reset, 0, &mut resp);
    assert_eq!(resp.status, Status::Ok as u32);
    assert!(st.refit.is_none() && st.reservoir.len() == 0);
    assert_eq!(st.model.params().params(), &before);
    // Nothing to fit on now: refused, as a `Fit` request.
    let fit = Request {
        kind: Kind::Fit as u32,
        ..Request::default()
    };
    st.answer(&fit, 0, &mut resp);
    assert_eq!(resp.status, Status::Failed as u32);
    assert!(!st.fitted);
    st.stop_refits();
}

#[test]
fn params_pages_carry_the_json_and_bad_offsets_are_refused() {
    let mut st = state();
    st.params_json = params_json(&st.model, false);
    let mut got = Vec::new();
    let mut resp = Response::default();
    loop {
        let req = Request {
            kind: Kind::Params as u32,
            x: std::array::from_fn(|i| if i == 0 { got.len() as f64 } else { 0.0 }),
            ..Request::default()
        };
        st.answer(&req, 0, &mut resp);
        assert_eq!(resp.status, Status::Ok as u32);
        let total = resp.text_len as usize;
        let n = (total - got.len()).min(PARAMS_PAGE);
        let bytes: Vec<u8> = resp
            .jacobian
            .iter()
            .chain(resp.var_grad.iter())
            .flat_map(|w| w.to_le_bytes())
            .take(n)
            .collect();
        got.extend(bytes);
        if got.len() >= total {
            break;
        }
    }
    let v: serde_json::Value = serde_json::from_slice(&got).unwrap();
    assert_eq!(
        (v["input-dim"].as_u64(), v["fitted"].as_bool()),
        (Some(2), Some(false))
    );
    for bad in [-1.0, 0.5, f64::NAN, 1e12] {
        let req = Request {
            kind: Kind::Params as u32,
            x: std::array::from_fn(|i| if i == 0 { bad } else { 0.0 }),
            ..Request::default()
        };
        st.answer(&req, 0, &mut resp);
        assert_eq!(resp.status, Status::BadInput as u32, "offset {bad}");
        // Naming a stream that has not got there yet, it is still refused at once, not held
        // until its wait runs out.
        let held = Request {
            stream_id: 77,
            min_learned_seq: 5,
            ..req
        };
        let mut w = Wait::default();
        assert!(!st.hold(&held, &mut w), "offset {bad} held");
    }
    // A good offset waits for the stream like any other request.
    let req = Request {
        kind: Kind::Params as u32,
        stream_id: 77,
        min_learned_seq: 5,
        ..Request::default()
    };
    assert!(st.hold(&req, &mut Wait::default()));
}

#[test]
fn keeping_samples_for_a_refit_does_not_allocate() {
    let mut st = state();
    for i in 0..200 {
        let (x, y) = row(i);
        st.learn_row(0, 0, Some((&x, &y)));
    }
    st.start_refit().unwrap();
    // The refit's helper gathers the rows from a view of the reservoir; until it has, a
    // write copies the chunk it lands in once. Once it has, keeping samples allocates nothing.
    let end = Instant::now() + Duration::from_secs(20);
    while st.reservoir.shared_chunks() > 0 {
        assert!(Instant::now() < end, "the refit never took its rows");
        std::thread::sleep(Duration::from_millis(1));
    }
    let before = lsogp_testkit::alloc::allocs();
    for i in 200..1200 {
        let (x, y) = row(i);
        st.keep(&x, &y);
    }
    assert_eq!(
        lsogp_testkit::alloc::allocs() - before,
        0,
        "reservoir and backlog allocated"
    );
    st.stop_refits();
}

#[test]
fn gap_warnings_are_at_most_one_a_second() {
    let mut log = GapLog::default();
    let logged = (0..100_000u64).filter(|&i| log.note(1, i % 7 + 1)).count();
    assert_eq!(logged, 1, "a flood within a second logs one line");
    assert!(
        log.gaps > 0 && log.missing > 0,
        "the rest is summed for the next line"
    );
    log.rate.age(Duration::from_secs(2));
    assert!(log.note(1, 1));
    assert_eq!((log.gaps, log.missing), (0, 0));
}

#[test]
fn fits_start_at_most_once_a_second() {
    let mut st = state();
    st.fit.settings.restarts = 1;
    for (i, (x, y)) in (0..40).map(row).enumerate() {
        st.learn_row(1, i as u64 + 1, Some((&x, &y)));
    }
    st.start_refit().unwrap();
    until_done(&mut st);
    // The last start a moment ago: refused with the time to wait; a second ago: started.
    st.limits.fit_started = Some(Instant::now());
    assert!(matches!(
        st.start_refit(),
        Err(RefitError::TooSoon { wait_ms }) if (500..=1000).contains(&wait_ms)
    ));
    st.limits.fit_started = Instant::now().checked_sub(Duration::from_millis(1001));
    st.start_refit().unwrap();
    until_done(&mut st);
}

//! The transport conformance suite: every case is a function generic over a [`Fixture`]
//! (a learner under test over an empty model, and the parameters it runs), and compares the
//! learner with an in-process reference ([`lsogp::LocalLearner`] built from the same
//! parameters and fed the same samples). [`conformance_suite!`](crate::conformance_suite)
//! turns the cases into `#[test]`s named `conformance::<transport>::<case>`.
//!
//! What "conforms" means, case by case:
//! - [`answers_are_bit_identical`]: `predict` and `jacobian` (mean, variance, Jacobian,
//!   variance gradient) equal the reference's to the last bit;
//! - [`read_your_writes`]: a query naming the sequence number `learn` just returned sees
//!   that sample, every time;
//! - [`sequence_numbers_count_up_from_one`]: 1, 2, 3, … and a refused sample takes none;
//! - [`bad_input_is_refused_with_the_models_error`]: wrong dimensions, NaN, ±Inf and too large
//!   values in `x` or `y` give [`ErrorKind::Input`] carrying exactly the
//!   [`lsogp::InputError`] of the model's own check, and leave the model unchanged;
//! - [`sequence_ahead_is_refused`]: a `min_learned_seq` never issued is
//!   [`ErrorKind::SequenceAhead`] at once, and nothing is written;
//! - [`empty_model_answers_the_prior`], [`model_size_matches`],
//!   [`timing_stays_within_the_round_trip`];
//! - [`unavailable_model_is_reported_then_picked_up_again`] (transports with an [`Outage`]):
//!   queries while the model is gone fail with [`ErrorKind::Unavailable`] within the call's
//!   timeout (never a hang), [`Learner::available`] turns false, and once a model is back it
//!   turns true, [`Learner::resync`] succeeds and the answers conform again.

use std::time::{Duration, Instant};

use lsogp::{check_input, check_sample, ErrorKind, Estimate, Learner, LearnerError, LocalLearner};
use lsogp::{ModelSize, ValidParams};

/// A learner under test and what the reference needs to mirror it.
pub trait Fixture {
    /// The learner under test.
    type L: Learner;
    /// The parameters the learner's model runs (the reference is built from them).
    fn params(&self) -> ValidParams;
    /// The learner under test; its model is empty when the case starts.
    fn learner(&mut self) -> &mut Self::L;
}

/// A fixture whose model can be taken away and brought back (a learner service).
pub trait Outage: Fixture {
    /// Take the model away abruptly (for a service: `kill -9`).
    fn take_down(&mut self);
    /// Bring a model back, empty, with the same parameters (for a service: start it again).
    fn bring_back(&mut self);
}

/// Deterministic inputs in `[-1.5, 1.5]` and a smooth multi-output target, without a random
/// number crate (splitmix64).
struct Data {
    state: u64,
    dx: usize,
    dy: usize,
}

impl Data {
    fn new(seed: u64, dx: usize, dy: usize) -> Self {
        Self {
            state: seed,
            dx,
            dy,
        }
    }

    fn uniform(&mut self) -> f64 {
        self.state = self.state.wrapping_add(0x9e37_79b9_7f4a_7c15);
        let mut z = self.state;
        z = (z ^ (z >> 30)).wrapping_mul(0xbf58_476d_1ce4_e5b9);
        z = (z ^ (z >> 27)).wrapping_mul(0x94d0_49bb_1331_11eb);
        z ^= z >> 31;
        (z >> 11) as f64 / (1u64 << 53) as f64
    }

    fn x(&mut self) -> Vec<f64> {
        (0..self.dx).map(|_| 3.0 * self.uniform() - 1.5).collect()
    }

    fn y(&self, x: &[f64]) -> Vec<f64> {
        (0..self.dy)
            .map(|j| {
                let s: f64 = x
                    .iter()
                    .enumerate()
                    .map(|(i, v)| v * 0.3 * (i + j + 1) as f64)
                    .sum();
                s.sin() + 0.1 * (j as f64) * x[0]
            })
            .collect()
    }

    fn sample(&mut self) -> (Vec<f64>, Vec<f64>) {
        let x = self.x();
        let y = self.y(&x);
        (x, y)
    }
}

fn dims<F: Fixture>(f: &F) -> (usize, usize) {
    let p = f.params();
    (p.input_dim(), p.output_dim())
}

fn bits(v: &[f64]) -> Vec<u64> {
    v.iter().map(|x| x.to_bits()).collect()
}

fn assert_same(got: &Estimate, want: &Estimate, jac: bool, what: &str) {
    assert_eq!(bits(&got.mean), bits(&want.mean), "{what}: mean");
    assert_eq!(bits(&got.var), bits(&want.var), "{what}: variance");
    if jac {
        assert_eq!(
            bits(&got.jacobian),
            bits(&want.jacobian),
            "{what}: Jacobian"
        );
        assert_eq!(
            bits(&got.var_grad),
            bits(&want.var_grad),
            "{what}: variance gradient"
        );
    }
}

/// Learn `n` samples of `data` on both; returns the last sequence number of the learner.
fn feed<L: Learner>(l: &mut L, reference: &mut LocalLearner, data: &mut Data, n: usize) -> u64 {
    let mut last = 0;
    for _ in 0..n {
        let (x, y) = data.sample();
        last = l
            .learn(&x, &y)
            .unwrap_or_else(|e| panic!("learn refused a valid sample: {e}"));
        reference.learn(&x, &y).unwrap();
    }
    last
}

/// Query the fixture's learner (with `min_learned_seq = after`) and the reference at
/// `probes`, and compare bits.
fn compare<F: Fixture>(
    f: &mut F,
    reference: &mut LocalLearner,
    probes: &[Vec<f64>],
    after: Option<u64>,
    what: &str,
) {
    let (dx, dy) = (reference.input_dim(), reference.output_dim());
    let (mut got, mut want) = (Estimate::new(dx, dy), Estimate::new(dx, dy));
    let l = f.learner();
    for (i, x) in probes.iter().enumerate() {
        l.predict(x, after, &mut got)
            .unwrap_or_else(|e| panic!("{what}: predict at probe {i}: {e}"));
        reference.predict(x, None, &mut want).unwrap();
        assert_same(&got, &want, false, &format!("{what}, predict at probe {i}"));
        l.jacobian(x, after, &mut got)
            .unwrap_or_else(|e| panic!("{what}: jacobian at probe {i}: {e}"));
        reference.jacobian(x, None, &mut want).unwrap();
        assert_same(&got, &want, true, &format!("{what}, jacobian at probe {i}"));
    }
}

/// An error's `Debug` text: compares the variant and every field, NaN values included
/// (`f64`'s `Debug` is exact), where `==` would call two NaN-carrying errors different.
fn debug(e: Option<&lsogp::InputError>) -> String {
    format!("{e:?}")
}

fn reference<F: Fixture>(f: &F) -> LocalLearner {
    LocalLearner::new(f.params())
}

/// After 400 samples, 40 probes answer bit for bit as the reference, with and without
/// `min_learned_seq`.
pub fn answers_are_bit_identical<F: Fixture>(f: &mut F) {
    let (dx, dy) = dims(f);
    let mut r = reference(f);
    let mut data = Data::new(1, dx, dy);
    let last = feed(f.learner(), &mut r, &mut data, 400);
    let probes: Vec<Vec<f64>> = (0..40).map(|_| data.x()).collect();
    compare(f, &mut r, &probes, Some(last), "after 400 samples");
    // Everything is learned now: the same without naming the sequence number.
    compare(f, &mut r, &probes, None, "after 400 samples, no seq");
}

/// Learn one sample, then ask the Jacobian at it naming its sequence number: the answer is
/// the reference's after the same samples, 80 times in a row.
pub fn read_your_writes<F: Fixture>(f: &mut F) {
    let (dx, dy) = dims(f);
    let mut r = reference(f);
    let mut data = Data::new(2, dx, dy);
    for i in 0..80 {
        let (x, y) = data.sample();
        let seq = f.learner().learn(&x, &y).unwrap();
        r.learn(&x, &y).unwrap();
        compare(
            f,
            &mut r,
            std::slice::from_ref(&x),
            Some(seq),
            &format!("read-your-writes at sample {}", i + 1),
        );
    }
}

/// `learn` returns 1, 2, 3, …; a refused sample takes no number.
pub fn sequence_numbers_count_up_from_one<F: Fixture>(f: &mut F) {
    let (dx, dy) = dims(f);
    let mut data = Data::new(3, dx, dy);
    for want in 1..=50u64 {
        if want % 10 == 0 {
            let bad_y = vec![f64::NAN; dy];
            assert!(f.learner().learn(&data.x(), &bad_y).is_err());
        }
        let (x, y) = data.sample();
        assert_eq!(f.learner().learn(&x, &y).unwrap(), want);
    }
}

/// Every kind of bad `x` and `y` gives [`ErrorKind::Input`] with the model's own
/// [`lsogp::InputError`], for `learn`, `predict` and `jacobian`; the model is unchanged.
pub fn bad_input_is_refused_with_the_models_error<F: Fixture>(f: &mut F) {
    let (dx, dy) = dims(f);
    let mut r = reference(f);
    let mut data = Data::new(4, dx, dy);
    let last = feed(f.learner(), &mut r, &mut data, 100);
    let (gx, gy) = data.sample();
    let with = |v: &[f64], i: usize, value: f64| {
        let mut v = v.to_vec();
        v[i] = value;
        v
    };
    let bad_x = vec![
        vec![0.1; dx.saturating_sub(1)],
        vec![0.1; dx + 1],
        vec![],
        with(&gx, dx - 1, f64::NAN),
        with(&gx, 0, f64::INFINITY),
        with(&gx, dx / 2, f64::NEG_INFINITY),
        with(&gx, 0, 1e200),
    ];
    let bad_y = [
        vec![0.1; dy + 1],
        with(&gy, dy - 1, f64::NAN),
        with(&gy, 0, -1e200),
    ];
    let mut cases: Vec<(Vec<f64>, Vec<f64>)> =
        bad_x.iter().map(|x| (x.clone(), gy.clone())).collect();
    cases.extend(bad_y.iter().map(|y| (gx.clone(), y.clone())));
    for (x, y) in &cases {
        let want = check_sample(x, y, dx, dy).expect_err("a bad case");
        let e = f
            .learner()
            .learn(x, y)
            .expect_err(&format!("learn accepted x = {x:?}, y = {y:?}"));
        assert_eq!(e.kind(), ErrorKind::Input, "learn({x:?}, {y:?}): {e}");
        assert_eq!(
            debug(e.input()),
            debug(Some(&want)),
            "learn({x:?}, {y:?}): {e}"
        );
    }
    let mut out = Estimate::new(dx, dy);
    for x in &bad_x {
        let want = check_input(x, dx).expect_err("a bad case");
        for jac in [false, true] {
            let l = f.learner();
            let e = if jac {
                l.jacobian(x, Some(last), &mut out)
            } else {
                l.predict(x, Some(last), &mut out)
            }
            .expect_err(&format!("query accepted x = {x:?}"));
            assert_eq!(e.kind(), ErrorKind::Input, "query({x:?}): {e}");
            assert_eq!(debug(e.input()), debug(Some(&want)), "query({x:?}): {e}");
        }
    }
    // Nothing was learned or numbered: the next sample is `last + 1`, the answers conform.
    let next = feed(f.learner(), &mut r, &mut data, 1);
    assert_eq!(next, last + 1, "a refused sample took a sequence number");
    let probes: Vec<Vec<f64>> = (0..10).map(|_| data.x()).collect();
    compare(f, &mut r, &probes, Some(next), "after the refused samples");
}

/// A `min_learned_seq` that was never issued is refused with
/// [`ErrorKind::SequenceAhead`], and the answer buffers are left as they were.
pub fn sequence_ahead_is_refused<F: Fixture>(f: &mut F) {
    let (dx, dy) = dims(f);
    let mut r = reference(f);
    let mut data = Data::new(5, dx, dy);
    let last = feed(f.learner(), &mut r, &mut data, 20);
    let x = data.x();
    let mut out = Estimate::new(dx, dy);
    out.mean.fill(7.0);
    let before = out.clone();
    for ahead in [last + 1, last + 1000, u64::MAX] {
        // Refused, not held: a held query would end in a timeout, of another kind.
        let e = f
            .learner()
            .jacobian(&x, Some(ahead), &mut out)
            .expect_err("a sequence number never issued was accepted");
        assert_eq!(e.kind(), ErrorKind::SequenceAhead, "{e}");
        assert_eq!(out, before, "a refused query wrote its answer");
    }
    // The sequence number is checked before the input, on every transport.
    let e = f
        .learner()
        .predict(&vec![f64::NAN; dx], Some(last + 1), &mut out)
        .expect_err("a bad query was accepted");
    assert_eq!(e.kind(), ErrorKind::SequenceAhead, "{e}");
}

/// Before any sample, the answer is the prior, as the reference's.
pub fn empty_model_answers_the_prior<F: Fixture>(f: &mut F) {
    let (dx, dy) = dims(f);
    let mut r = reference(f);
    let mut data = Data::new(6, dx, dy);
    let probes: Vec<Vec<f64>> = (0..5).map(|_| data.x()).collect();
    compare(f, &mut r, &probes, None, "empty model");
}

/// [`Learner::fetch_model_size`] reports the reference's leaves and basis points, and
/// [`Learner::model_size`], where the learner knows it without asking, agrees.
pub fn model_size_matches<F: Fixture>(f: &mut F) {
    let (dx, dy) = dims(f);
    let mut r = reference(f);
    let mut data = Data::new(7, dx, dy);
    let last = feed(f.learner(), &mut r, &mut data, 300);
    let mut out = Estimate::new(dx, dy);
    f.learner()
        .predict(&data.x(), Some(last), &mut out)
        .unwrap();
    let want = r.model_size().expect("the in-process model knows its size");
    assert_eq!(want.leaves, r.model().leaf_count());
    let got: Option<ModelSize> = f.learner().fetch_model_size().unwrap();
    assert_eq!(
        got,
        Some(want),
        "the learner's model size against the reference's"
    );
    if let Some(local) = f.learner().model_size() {
        assert_eq!(local, want);
    }
}

/// [`Learner::surprise`], where the learner reports it, equals the reference's gauge bit for
/// bit (the same samples, the same assessments).
pub fn surprise_matches<F: Fixture>(f: &mut F) {
    let (dx, dy) = dims(f);
    let mut r = reference(f);
    let mut data = Data::new(9, dx, dy);
    let last = feed(f.learner(), &mut r, &mut data, 300);
    let mut out = Estimate::new(dx, dy);
    f.learner()
        .predict(&data.x(), Some(last), &mut out)
        .unwrap();
    let want = r.model().surprise();
    assert!(want.recent > 0.0 && want.long > 0.0, "{want:?}");
    let got = f.learner().surprise().unwrap();
    assert_eq!(
        got,
        Some(want),
        "the learner's surprise against the reference's"
    );
}

/// The time a learner reports a query was held is part of the query's own round trip.
pub fn timing_stays_within_the_round_trip<F: Fixture>(f: &mut F) {
    let (dx, dy) = dims(f);
    let mut data = Data::new(8, dx, dy);
    let mut out = Estimate::new(dx, dy);
    for _ in 0..20 {
        let (x, y) = data.sample();
        let seq = f.learner().learn(&x, &y).unwrap();
        let t0 = Instant::now();
        f.learner().jacobian(&x, Some(seq), &mut out).unwrap();
        let rtt = t0.elapsed();
        // The time the query was held for its sample is part of its round trip. (How long
        // learning that sample took is not: it may have been learned before the query left.)
        let t = f.learner().last_timing();
        assert!(
            t.held <= rtt,
            "held {:?} in a round trip of {rtt:?}",
            t.held
        );
    }
}

/// While the model is gone, queries fail with [`ErrorKind::Unavailable`] (not a hang) and
/// [`Learner::available`] turns false; once a model is back, `available` turns true,
/// [`Learner::resync`] succeeds, and the learner conforms again (against a fresh reference,
/// since the model came back empty).
pub fn unavailable_model_is_reported_then_picked_up_again<F: Outage>(f: &mut F) {
    let (dx, dy) = dims(f);
    let mut r = reference(f);
    let mut data = Data::new(9, dx, dy);
    let last = feed(f.learner(), &mut r, &mut data, 50);
    compare(f, &mut r, &[data.x()], Some(last), "before the outage");
    assert!(f.learner().available());
    f.take_down();
    let mut out = Estimate::new(dx, dy);
    let x = data.x();
    let deadline = Instant::now() + Duration::from_secs(30);
    loop {
        // Samples may still be accepted (a publisher does not know its reader is gone), or
        // refused as unavailable; never another kind of error.
        let (sx, sy) = data.sample();
        if let Err(e) = f.learner().learn(&sx, &sy) {
            assert_eq!(
                e.kind(),
                ErrorKind::Unavailable,
                "learn during the outage: {e}"
            );
        }
        let e = f
            .learner()
            .jacobian(&x, None, &mut out)
            .expect_err("a query was answered with the model gone");
        assert_eq!(
            e.kind(),
            ErrorKind::Unavailable,
            "query during the outage: {e}"
        );
        if !f.learner().available() {
            break;
        }
        assert!(Instant::now() < deadline, "available() never turned false");
    }
    f.bring_back();
    let deadline = Instant::now() + Duration::from_secs(30);
    while !f.learner().available() {
        assert!(
            Instant::now() < deadline,
            "available() never turned true again"
        );
        std::thread::sleep(Duration::from_millis(10));
    }
    f.learner()
        .resync()
        .unwrap_or_else(|e| panic!("resync: {e}"));
    let mut fresh = reference(f);
    let last = feed(f.learner(), &mut fresh, &mut data, 50);
    let probes: Vec<Vec<f64>> = (0..10).map(|_| data.x()).collect();
    compare(f, &mut fresh, &probes, Some(last), "after the outage");
}

/// Instantiate the suite for one transport: `conformance_suite!(ipc, make)` inside a module
/// `conformance` gives the tests `conformance::ipc::<case>`, each calling `make("<case>")`
/// for a fresh [`Fixture`] (the case name makes service names unique). Add `outage` for a
/// fixture that is also an [`Outage`], to get its case too.
#[macro_export]
macro_rules! conformance_suite {
    ($transport:ident, $make:path) => {
        $crate::__conformance_module!($transport, $make;);
    };
    ($transport:ident, $make:path, outage) => {
        $crate::__conformance_module!($transport, $make;
            unavailable_model_is_reported_then_picked_up_again);
    };
}

/// The module of one transport: the cases every learner has, then `$extra`.
#[doc(hidden)]
#[macro_export]
macro_rules! __conformance_module {
    ($transport:ident, $make:path; $($extra:ident),*) => {
        mod $transport {
            $crate::__conformance_cases!($make;
                answers_are_bit_identical,
                read_your_writes,
                sequence_numbers_count_up_from_one,
                bad_input_is_refused_with_the_models_error,
                sequence_ahead_is_refused,
                empty_model_answers_the_prior,
                model_size_matches,
                surprise_matches,
                timing_stays_within_the_round_trip,
                $($extra,)*
            );
        }
    };
}

/// One `#[test]` per case (used by [`conformance_suite!`](crate::conformance_suite)).
#[doc(hidden)]
#[macro_export]
macro_rules! __conformance_cases {
    ($make:path; $($case:ident),+ $(,)?) => {
        $(
            #[test]
            fn $case() {
                let mut fixture = $make(stringify!($case));
                $crate::conformance::$case(&mut fixture);
            }
        )+
    };
}

//! The one closed loop (`runner::drive`) against a learner whose queries fail for a while:
//! what each kind of error does under `OnError::Stop` and `OnError::Hold`, and how the loop
//! detaches from an unavailable learner and resyncs when it is back. In process, no timing.
#![allow(clippy::unwrap_used, clippy::expect_used, clippy::panic, missing_docs)]

use std::ops::Range;

use lsogp::{ErrorKind, Estimate, Learner, LearnerError, LocalLearner};
use lsogp_sim::clock::Clock;
use lsogp_sim::runner::{drive, OnError, Plan, RunError, Until};
use lsogp_sim::Plant;

#[derive(Debug, thiserror::Error)]
#[error("injected failure ({0:?})")]
struct Injected(ErrorKind);

impl LearnerError for Injected {
    fn kind(&self) -> ErrorKind {
        self.0
    }
}

/// The in-process learner, except that its Jacobian queries `failing` (counted from 1) fail
/// with `kind`; while one of them fails with `Unavailable`, `available()` says no.
struct Flaky {
    inner: LocalLearner,
    failing: Range<usize>,
    kind: ErrorKind,
    queries: usize,
    resyncs: usize,
    availability_checks: usize,
}

impl Flaky {
    fn new(plant: Plant, failing: Range<usize>, kind: ErrorKind) -> Self {
        Self {
            inner: LocalLearner::new(plant.learner_params().check().unwrap()),
            failing,
            kind,
            queries: 0,
            resyncs: 0,
            availability_checks: 0,
        }
    }

    fn down(&self) -> bool {
        self.kind == ErrorKind::Unavailable && self.failing.contains(&(self.queries + 1))
    }
}

impl Learner for Flaky {
    type LearnError = Injected;
    type QueryError = Injected;

    fn input_dim(&self) -> usize {
        self.inner.input_dim()
    }

    fn output_dim(&self) -> usize {
        self.inner.output_dim()
    }

    fn learn(&mut self, x: &[f64], y: &[f64]) -> Result<u64, Injected> {
        self.inner
            .learn(x, y)
            .map_err(|_| Injected(ErrorKind::Input))
    }

    fn predict(&mut self, x: &[f64], s: Option<u64>, out: &mut Estimate) -> Result<(), Injected> {
        self.inner
            .predict(x, s, out)
            .map_err(|_| Injected(ErrorKind::Other))
    }

    fn jacobian(&mut self, x: &[f64], s: Option<u64>, out: &mut Estimate) -> Result<(), Injected> {
        self.queries += 1;
        if self.failing.contains(&self.queries) {
            return Err(Injected(self.kind));
        }
        self.inner
            .jacobian(x, s, out)
            .map_err(|_| Injected(ErrorKind::Other))
    }

    fn available(&mut self) -> bool {
        self.availability_checks += 1;
        // Coming back takes the loop's queries past the outage: count a check as a query.
        if self.down() {
            self.queries += 1;
            return false;
        }
        true
    }

    fn resync(&mut self) -> Result<(), Injected> {
        self.resyncs += 1;
        Ok(())
    }
}

fn run(learner: &mut Flaky, on_error: OnError) -> Result<lsogp_sim::runner::LoopResult, RunError> {
    let plant = Plant::Mecanum;
    let mut task = plant.task(3, None);
    let cfg = plant.run_config(3, 60);
    let plan = Plan {
        until: Until::Goal { max_iterations: 60 },
        clock: Clock::Immediate,
        on_error,
        next_goal: &mut |g| g,
        progress: &mut |_| {},
        change: None,
    };
    drive(learner, &mut task, &cfg, plan)
}

/// The iterations without an answer.
fn held(r: &lsogp_sim::runner::LoopResult) -> Vec<usize> {
    r.run
        .iterations
        .iter()
        .filter(|i| !i.answered)
        .map(|i| i.iter)
        .collect()
}

#[test]
fn stop_ends_the_run_at_a_refused_query_and_hold_goes_on() {
    let mut l = Flaky::new(Plant::Mecanum, 5..8, ErrorKind::Other);
    match run(&mut l, OnError::Stop) {
        Err(RunError::Jacobian {
            iteration: 5,
            kind: ErrorKind::Other,
            ..
        }) => {}
        other => panic!("expected the run to end at iteration 5, got {other:?}"),
    }
    let mut l = Flaky::new(Plant::Mecanum, 5..8, ErrorKind::Other);
    let r = run(&mut l, OnError::Hold).unwrap();
    assert_eq!(r.model_unavailable_iterations, 3);
    let held = held(&r);
    assert_eq!(held, [5, 6, 7]);
    // A refused request is not an outage: the learner stays attached, nothing to resync.
    assert_eq!((l.availability_checks, l.resyncs), (0, 0));
    assert!(r.last_model_error.unwrap().contains("injected"));
}

#[test]
fn an_unavailable_learner_holds_the_command_even_under_stop_then_is_resynced() {
    for on_error in [OnError::Stop, OnError::Hold] {
        let mut l = Flaky::new(Plant::Mecanum, 5..9, ErrorKind::Unavailable);
        let r = run(&mut l, on_error).unwrap();
        let held = held(&r);
        // The outage spans queries 5..9, a check of `available` counting as the query it
        // replaces: query 5 fails and the check right after says no (6); ticks 6 and 7 check
        // again (7, 8), hold and query nothing; at tick 8 the learner is back: one resync,
        // and the query is answered.
        assert_eq!(held, [5, 6, 7], "{on_error:?}");
        assert_eq!(r.model_unavailable_iterations, 3);
        assert_eq!(l.availability_checks, 4);
        assert_eq!(l.resyncs, 1, "{on_error:?}");
        assert!(r.run.iterations[7..].iter().all(|i| i.answered));
        // Every iteration learned its sample, held or not.
        assert_eq!(l.inner.seq(), r.run.iterations.len() as u64);
    }
}

//! A prior mean over IPC: `WithPrior` around the iceoryx2 `Client` subtracts the prior before
//! publishing and adds it back to the answers, so a service that learns only residuals answers
//! bit for bit what the same wrapper around the in-process learner answers.
#![allow(clippy::unwrap_used, clippy::expect_used, clippy::panic, missing_docs)]

mod common;

use common::*;
use lsogp::{Estimate, FnPrior, Learner, LocalLearner, Params, PriorMean, WithPrior};

fn prior() -> impl PriorMean {
    FnPrior::new(
        7,
        3,
        |x: &[f64], m: &mut [f64]| {
            for (j, mj) in m.iter_mut().enumerate() {
                *mj = 0.5 * x[j].sin() + 0.1 * x[6];
            }
        },
        |x: &[f64], jac: &mut [f64]| {
            jac.fill(0.0);
            for j in 0..3 {
                jac[j * 7 + j] = 0.5 * x[j].cos();
                jac[j * 7 + 6] = 0.1;
            }
        },
    )
}

#[test]
fn the_prior_around_the_ipc_client_answers_as_around_the_local_learner() {
    let _w = watchdog(120);
    let svc = Service::start("prior");
    let mut remote = WithPrior::new(svc.client(), prior()).unwrap();
    let mut local =
        WithPrior::new(LocalLearner::new(Params::arm().check().unwrap()), prior()).unwrap();
    let mut seq = 0;
    for (x, y) in samples(200, 61) {
        seq = remote.learn(&x, &y).unwrap();
        local.learn(&x, &y).unwrap();
    }
    let (mut a, mut b) = (Estimate::new(7, 3), Estimate::new(7, 3));
    for (i, (x, _)) in samples(30, 62).iter().enumerate() {
        // The first query waits for every sample to be learned (read-your-writes).
        remote.jacobian(x, (i == 0).then_some(seq), &mut a).unwrap();
        local.jacobian(x, None, &mut b).unwrap();
        assert_eq!(a.mean, b.mean);
        assert_eq!(a.var, b.var);
        assert_eq!(a.jacobian, b.jacobian);
    }
    // The service holds residuals: its own answer lacks the prior.
    let x = samples(1, 63)[0].0;
    let mut plain = Estimate::new(7, 3);
    remote.inner_mut().predict(&x, None, &mut plain).unwrap();
    remote.predict(&x, None, &mut a).unwrap();
    let mut m = [0.0; 3];
    remote.prior().mean(&x, &mut m);
    for j in 0..3 {
        assert_eq!(a.mean[j].to_bits(), (plain.mean[j] + m[j]).to_bits());
    }
}

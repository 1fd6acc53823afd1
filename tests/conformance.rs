//! The transport conformance suite (lsogp-testkit) for the in-process learner: the reference
//! conforms to itself, which pins the cases' expectations (bit-identical answers,
//! read-your-writes, the model's own input errors, `SequenceAhead`, the model size) to the
//! model's behaviour. The same cases run over iceoryx2 in service/tests/conformance.rs. An
//! in-process model is never unavailable, so the outage case is not instantiated here.

use lsogp::{LocalLearner, Params, ValidParams};
use lsogp_testkit::conformance::Fixture;

pub struct Local {
    params: ValidParams,
    learner: LocalLearner,
}

impl Fixture for Local {
    type L = LocalLearner;

    fn params(&self) -> ValidParams {
        self.params.clone()
    }

    fn learner(&mut self) -> &mut LocalLearner {
        &mut self.learner
    }
}

/// The arm preset (Table I), as the service's `--preset arm` runs.
pub fn local(_case: &str) -> Local {
    let params = Params::arm().check().unwrap();
    Local {
        learner: LocalLearner::new(params.clone()),
        params,
    }
}

lsogp_testkit::conformance_suite!(local, super::local);

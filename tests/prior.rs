//! The prior mean (`WithPrior`): the wrapped model learns exactly the residual `y − m(x)` (bit
//! for bit against a model fed the residuals by hand), answers `m(x)` plus the residual's
//! mean, its Jacobian is the prior's plus the residual's (against central finite differences),
//! and bad input reaches the inner learner's typed error instead of the prior.

use crate::common::*;
use lsogp::{Estimate, FnPrior, InputError, LearnError, Learner, LocalLearner, Params, WithPrior};

/// A deliberately wrong linear-plus-sine model of `smooth` (7 → 3).
fn prior() -> impl lsogp::PriorMean {
    FnPrior::new(
        7,
        3,
        |x: &[f64], m: &mut [f64]| {
            for (j, mj) in m.iter_mut().enumerate() {
                *mj = 0.3 * x[j] + 0.2 * (x[j + 1] * (j as f64 + 1.0)).sin();
            }
        },
        |x: &[f64], jac: &mut [f64]| {
            jac.fill(0.0);
            for j in 0..3 {
                jac[j * 7 + j] = 0.3;
                jac[j * 7 + j + 1] = 0.2 * (j as f64 + 1.0) * (x[j + 1] * (j as f64 + 1.0)).cos();
            }
        },
    )
}

fn learner() -> LocalLearner {
    LocalLearner::new(
        Params {
            r_max: 40,
            ..Params::new(7, 3)
        }
        .check()
        .unwrap(),
    )
}

#[test]
fn the_model_learns_the_residual_and_answers_the_prior_plus_it() {
    let mut wrapped = WithPrior::new(learner(), prior()).unwrap();
    let mut by_hand = learner();
    let p = prior();
    let mut r = rng(3);
    let (mut m, mut resid) = (vec![0.0; 3], vec![0.0; 3]);
    for _ in 0..150 {
        let x = uniform(&mut r, 7, 1.5);
        let y = smooth(&x, 3);
        wrapped.learn(&x, &y).unwrap();
        lsogp::PriorMean::mean(&p, &x, &mut m);
        for j in 0..3 {
            resid[j] = y[j] - m[j];
        }
        by_hand.learn(&x, &resid).unwrap();
    }
    let (mut a, mut b) = (Estimate::new(7, 3), Estimate::new(7, 3));
    for _ in 0..30 {
        let x = uniform(&mut r, 7, 1.5);
        wrapped.jacobian(&x, None, &mut a).unwrap();
        by_hand.jacobian(&x, None, &mut b).unwrap();
        lsogp::PriorMean::mean(&p, &x, &mut m);
        let mut jm = vec![0.0; 21];
        lsogp::PriorMean::jacobian(&p, &x, &mut jm);
        for j in 0..3 {
            assert_eq!(a.mean[j].to_bits(), (b.mean[j] + m[j]).to_bits());
            assert_eq!(a.var[j].to_bits(), b.var[j].to_bits());
        }
        for k in 0..21 {
            assert_eq!(a.jacobian[k].to_bits(), (b.jacobian[k] + jm[k]).to_bits());
        }
        wrapped.predict(&x, None, &mut b).unwrap();
        assert_eq!(a.mean, b.mean);
    }
}

#[test]
fn the_jacobian_with_the_prior_matches_finite_differences() {
    let mut w = WithPrior::new(learner(), prior()).unwrap();
    let mut r = rng(4);
    for _ in 0..120 {
        let x = uniform(&mut r, 7, 1.5);
        w.learn(&x, &smooth(&x, 3)).unwrap();
    }
    let (mut e, mut plus, mut minus) = (
        Estimate::new(7, 3),
        Estimate::new(7, 3),
        Estimate::new(7, 3),
    );
    for _ in 0..10 {
        let x = uniform(&mut r, 7, 1.2);
        w.jacobian(&x, None, &mut e).unwrap();
        for i in 0..7 {
            let h = 1e-6;
            let (mut xp, mut xm) = (x.clone(), x.clone());
            xp[i] += h;
            xm[i] -= h;
            w.predict(&xp, None, &mut plus).unwrap();
            w.predict(&xm, None, &mut minus).unwrap();
            for j in 0..3 {
                let fd = (plus.mean[j] - minus.mean[j]) / (2.0 * h);
                assert!(
                    close(e.jacobian[j * 7 + i], fd, 1e-5, 1e-5),
                    "∂μ{j}/∂x{i}: {} vs fd {fd}",
                    e.jacobian[j * 7 + i]
                );
            }
        }
    }
}

#[test]
fn bad_input_gets_the_inner_learners_error_and_dimensions_must_match() {
    let mut w = WithPrior::new(learner(), prior()).unwrap();
    assert!(matches!(
        w.learn(&[0.0; 6], &[0.0; 3]),
        Err(LearnError::Input(InputError::Dimension { got: 6, .. }))
    ));
    assert!(matches!(
        w.learn(&[0.0; 7], &[0.0; 2]),
        Err(LearnError::Input(InputError::Dimension { got: 2, .. }))
    ));
    assert!(w.learn(&[f64::NAN; 7], &[0.0; 3]).is_err());
    let mut e = Estimate::new(7, 3);
    assert!(w.predict(&[0.0; 5], None, &mut e).is_err());
    assert_eq!(w.inner().model().learned(), 0);
    // A prior of other dimensions is refused.
    let narrow = FnPrior::new(
        6,
        3,
        |_: &[f64], _: &mut [f64]| {},
        |_: &[f64], _: &mut [f64]| {},
    );
    assert!(WithPrior::new(learner(), narrow).is_none());
}

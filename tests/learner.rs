//! The `Learner` trait over the in-process model: sequence numbers count from 1, a query may
//! name any issued sequence number and never a future one, and answers equal the model's own.

use crate::common::*;
use lsogp::{Estimate, Learner, LocalLearner, Lsogp, Params, PredictError, Workspace};

/// A control-loop-shaped function written against the trait only.
fn step<L: Learner>(l: &mut L, x: &[f64], y: &[f64], est: &mut Estimate) -> Result<u64, String> {
    let seq = l.learn(x, y).map_err(|e| e.to_string())?;
    l.jacobian(x, Some(seq), est).map_err(|e| e.to_string())?;
    Ok(seq)
}

#[test]
fn local_learner_sequences_and_answers() {
    let params = Params::arm().check().unwrap();
    let mut l = LocalLearner::new(params.clone());
    let mut m = Lsogp::new(params);
    let mut est = Estimate::new(7, 3);
    let mut r = rng(3);
    for want in 1..=50u64 {
        let x = uniform(&mut r, 7, 1.0);
        let y = smooth(&x, 3);
        assert_eq!(step(&mut l, &x, &y, &mut est).unwrap(), want);
        m.learn(&x, &y).unwrap();
        let mut ws = Workspace::new(&m);
        let (mut mean, mut var, mut jac, mut vg) =
            (vec![0.0; 3], vec![0.0; 3], vec![0.0; 21], vec![0.0; 21]);
        m.jacobian(&x, &mut ws, &mut mean, &mut var, &mut jac, &mut vg)
            .unwrap();
        assert_eq!(
            (mean, var, jac, vg),
            (
                est.mean.clone(),
                est.var.clone(),
                est.jacobian.clone(),
                est.var_grad.clone()
            )
        );
    }
    assert_eq!(l.seq(), 50);
    assert!(l.predict(&[0.0; 7], Some(50), &mut est).is_ok());
    assert_eq!(
        l.predict(&[0.0; 7], Some(51), &mut est),
        Err(PredictError::SequenceAhead {
            requested: 51,
            learned: 50
        })
    );
    assert!(l.learn(&[0.0; 6], &[0.0; 3]).is_err());
    assert_eq!(l.seq(), 50, "a refused sample gets no sequence number");
}

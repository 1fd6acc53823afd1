//! Tree invariants (Algorithm 2) over a seeded sweep of shapes: every leaf holds at most
//! `r_max` points, every parent at most `max_children` children, node centres equal the means
//! of their subtrees' basis points, and both spawn paths (new sibling, split) occur.

use crate::common::*;
use lsogp::{LearnOutcome, Lsogp, Params};

#[test]
fn invariants_hold_over_a_sweep() {
    let mut seed = 0;
    for dx in [2usize, 4, 7] {
        for (r_max, max_children) in [(5usize, 2usize), (8, 3), (20, 5), (40, 40)] {
            seed += 1;
            let mut r = rng(seed);
            let mut m = Lsogp::new(small_tree(dx, 3, r_max, max_children).check().unwrap());
            let mut spawned = 0;
            for t in 0..1500 {
                let x = uniform(&mut r, dx, 3.0);
                let y = smooth(&x, 3);
                if m.learn(&x, &y).unwrap() == LearnOutcome::Spawned {
                    spawned += 1;
                }
                if t % 100 == 99 {
                    m.check_invariants(1e-9).unwrap();
                }
            }
            m.check_invariants(1e-9).unwrap();
            let st = m.stats();
            assert_eq!(st.spawned, spawned);
            assert_eq!(st.leaves as u64, spawned + 1);
            assert!(
                spawned > 0,
                "dx={dx} r_max={r_max}: no leaf was ever spawned"
            );
            assert!(st.max_leaf_points <= r_max);
            if max_children <= 3 {
                // Siblings fill a parent quickly, so full parents force splits below them.
                assert!(
                    st.depth >= 2,
                    "depth {} with max_children {max_children}",
                    st.depth
                );
            }
        }
    }
}

#[test]
fn first_split_makes_the_root_a_parent_with_two_children() {
    let mut m = Lsogp::new(small_tree(2, 1, 3, 3).check().unwrap());
    // Far-apart points are all significant.
    let pts = [[0.0, 0.0], [5.0, 0.0], [0.0, 5.0], [5.0, 5.0], [10.0, 10.0]];
    let mut outcomes = Vec::new();
    for p in pts {
        outcomes.push(m.learn(&p, &[1.0]).unwrap());
    }
    assert_eq!(&outcomes[..3], &[LearnOutcome::Added; 3]);
    assert_eq!(outcomes[3], LearnOutcome::Spawned);
    // (10, 10) is nearest the new leaf, which has room.
    assert_eq!(outcomes[4], LearnOutcome::Added);
    let st = m.stats();
    assert_eq!((st.leaves, st.parents, st.depth), (2, 1, 1));
    m.check_invariants(1e-12).unwrap();
    // Fill the new leaf; its next significant datum gets a sibling (the root has room for 3).
    for p in [[10.0, 5.0], [-20.0, 20.0]] {
        m.learn(&p, &[1.0]).unwrap();
    }
    let st = m.stats();
    assert_eq!((st.leaves, st.parents, st.depth), (3, 1, 1), "{st:?}");
    // The root is full now: the next spawn splits a leaf into a parent, one level deeper.
    for p in [[-20.0, 25.0], [-25.0, 20.0], [-30.0, 30.0]] {
        m.learn(&p, &[1.0]).unwrap();
    }
    let st = m.stats();
    assert_eq!((st.leaves, st.parents, st.depth), (4, 2, 2), "{st:?}");
    m.check_invariants(1e-12).unwrap();
}

#[test]
fn prediction_on_an_empty_model_is_the_prior() {
    let m = Lsogp::new(Params::arm().check().unwrap());
    let mut ws = lsogp::Workspace::new(&m);
    let (mean, var) = predict(&m, &mut ws, &[0.3; 7]);
    assert_eq!(mean, vec![0.0; 3]);
    assert_eq!(var, vec![1.0; 3]);
}

#[test]
fn switching_the_prediction_rule_equals_a_model_built_with_it() {
    use lsogp::{PredictError, PredictionMode, Workspace};
    let base = small_tree(4, 3, 20, 4);
    let mixture = PredictionMode::Mixture { k: 3 };
    let mut a = Lsogp::new(base.check().unwrap());
    let mut b = Lsogp::new(
        Params {
            prediction: mixture,
            ..base.clone()
        }
        .check()
        .unwrap(),
    );
    let mut r = rng(77);
    for _ in 0..800 {
        let x = uniform(&mut r, 4, 3.0);
        let y = smooth(&x, 3);
        a.learn(&x, &y).unwrap();
        b.learn(&x, &y).unwrap();
    }
    assert!(a.leaf_count() > 3);
    let mut old = Workspace::new(&a);
    a.set_prediction(mixture).unwrap();
    let mut x = uniform(&mut r, 4, 3.0);
    let (mut m, mut v) = (vec![0.0; 3], vec![0.0; 3]);
    assert!(matches!(
        a.predict(&x, &mut old, &mut m, &mut v),
        Err(PredictError::Workspace { .. })
    ));
    let (mut wa, mut wb) = (Workspace::new(&a), Workspace::new(&b));
    for _ in 0..200 {
        let (ma, va) = predict(&a, &mut wa, &x);
        let (mb, vb) = predict(&b, &mut wb, &x);
        for j in 0..3 {
            assert_eq!(ma[j].to_bits(), mb[j].to_bits());
            assert_eq!(va[j].to_bits(), vb[j].to_bits());
        }
        x = uniform(&mut r, 4, 3.0);
    }
    assert!(a.set_prediction(PredictionMode::Mixture { k: 0 }).is_err());
    a.set_prediction(PredictionMode::Nearest).unwrap();
}

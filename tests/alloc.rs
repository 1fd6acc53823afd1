//! No heap allocation in `predict`, `jacobian`, and in `learn` once leaves have reached their
//! working size, counted by a global allocator that counts per thread (so parallel tests in
//! this binary do not disturb each other).

use crate::common::*;
use lsogp::{LearnOutcome, Lsogp, Params, PredictionMode, Topology, Workspace};
use rand::Rng;
use rand_chacha::ChaCha8Rng;

#[global_allocator]
static GLOBAL: lsogp_testkit::alloc::Counting = lsogp_testkit::alloc::Counting;

use lsogp_testkit::alloc::allocs;

/// `n` samples of the smooth 7 → 3 target at uniform inputs in [-2, 2], made before counting.
fn fresh_samples(r: &mut ChaCha8Rng, n: usize) -> Vec<(Vec<f64>, Vec<f64>)> {
    (0..n)
        .map(|_| {
            let x = uniform(r, 7, 2.0);
            let y = smooth(&x, 3);
            (x, y)
        })
        .collect()
}

/// Allocations made by `predict` and `jacobian` at every `x` (7 inputs, 3 outputs) into
/// buffers and a workspace made before counting.
fn query_allocations(m: &Lsogp, xs: &[Vec<f64>]) -> u64 {
    let mut ws = Workspace::new(m);
    let (mut mean, mut var) = (vec![0.0; 3], vec![0.0; 3]);
    let (mut jac, mut vg) = (vec![0.0; 21], vec![0.0; 21]);
    let start = allocs();
    for x in xs {
        m.predict(x, &mut ws, &mut mean, &mut var).unwrap();
        m.jacobian(x, &mut ws, &mut mean, &mut var, &mut jac, &mut vg)
            .unwrap();
    }
    allocs() - start
}

#[test]
fn predict_and_jacobian_never_allocate() {
    for mode in [PredictionMode::Nearest, PredictionMode::Mixture { k: 4 }] {
        let p = Params {
            prediction: mode,
            ..small_tree(7, 3, 40, 8)
        };
        let mut m = Lsogp::new(p.check().unwrap());
        feed(&mut m, &mut rng(3), 2000, 2.0, 0.01);
        assert!(m.leaf_count() > 4);
        let xs: Vec<Vec<f64>> = (0..200)
            .map(|i| vec![(i as f64 * 0.1).sin() * 2.0; 7])
            .collect();
        assert_eq!(query_allocations(&m, &xs), 0, "{mode:?}: queries allocated");
    }
}

#[test]
fn learn_never_allocates_at_working_size() {
    // One SOGP at r_max: neither spawning nor growth can happen, so every call must be free.
    let p = Params {
        topology: Topology::Single,
        r_max: 100,
        ..Params::arm()
    };
    let mut m = Lsogp::new(p.check().unwrap());
    let mut r = rng(4);
    feed(&mut m, &mut r, 3000, 2.0, 0.01);
    assert_eq!(m.basis_points(), 100, "warm-up must fill the leaf");
    let samples = fresh_samples(&mut r, 3000);
    let before = m.stats().leaf_counters;
    let start = allocs();
    for (x, y) in &samples {
        m.learn(x, y).unwrap();
    }
    let n = allocs() - start;
    let after = m.stats().leaf_counters;
    assert_eq!(n, 0, "learn allocated {n} times");
    assert!(
        after.added > before.added,
        "the path that adds and removes was exercised"
    );
}

#[test]
fn tree_learn_allocates_only_when_a_leaf_is_created_or_grows() {
    let mut m = Lsogp::new(small_tree(7, 3, 60, 10).check().unwrap());
    let mut r = rng(5);
    feed(&mut m, &mut r, 3000, 2.0, 0.01);
    let (mut free_calls, mut growth_calls) = (0, 0);
    for _ in 0..3000 {
        let x = uniform(&mut r, 7, 2.0);
        let y = smooth(&x, 3);
        let (leaves, heap) = (m.leaf_count(), heap_of(&m));
        let start = allocs();
        m.learn(&x, &y).unwrap();
        let n = allocs() - start;
        if m.leaf_count() == leaves && heap_of(&m) == heap {
            assert_eq!(n, 0, "learn allocated without creating or growing a leaf");
            free_calls += 1;
        } else {
            growth_calls += 1;
        }
    }
    assert!(
        free_calls > 2000,
        "free {free_calls}, growth {growth_calls}"
    );
}

fn heap_of(m: &Lsogp) -> usize {
    (0..m.leaf_count())
        .map(|i| m.leaf(i).map_or(0, |l| l.heap_bytes()))
        .sum()
}

#[test]
fn split_learning_across_splits_and_its_queries_never_allocate_once_leaves_are_reserved() {
    // 64: a power of two, where a full leaf's buffers stop growing at r_max (not r_max + 1).
    for r_max in [40, 64] {
        split_alloc_free(r_max);
    }
}

fn split_alloc_free(r_max: usize) {
    let p = Params {
        topology: Topology::Split,
        prediction: PredictionMode::Blend,
        r_max,
        prune_after: r_max / 2,
        ..Params::new(7, 3)
    };
    let mut m = Lsogp::new(p.check().unwrap());
    let mut r = rng(6);
    feed(&mut m, &mut r, 500, 2.0, 0.01);
    m.reserve_leaves(300);
    let samples = fresh_samples(&mut r, 4000);
    let leaves = m.leaf_count();
    let mut splits = 0;
    let start = allocs();
    for (x, y) in &samples {
        splits += usize::from(m.learn(x, y).unwrap() == LearnOutcome::Split);
    }
    let n = allocs() - start;
    assert_eq!(n, 0, "learn allocated {n} times over {splits} splits");
    assert!(
        splits >= 10 && m.leaf_count() >= leaves + 10,
        "{splits} splits"
    );
    let xs: Vec<Vec<f64>> = (0..200).map(|_| uniform(&mut r, 7, 2.0)).collect();
    for mode in [
        PredictionMode::Blend,
        PredictionMode::Nearest,
        PredictionMode::Mixture { k: 4 },
    ] {
        m.set_prediction(mode).unwrap();
        assert_eq!(query_allocations(&m, &xs), 0, "{mode:?}: queries allocated");
    }
}

#[test]
fn the_prior_wrapper_adds_no_allocation() {
    use lsogp::{Estimate, FnPrior, Learner, LocalLearner, WithPrior};
    let p = Params {
        topology: Topology::Single,
        r_max: 100,
        ..Params::arm()
    };
    let prior = FnPrior::new(
        7,
        3,
        |x: &[f64], m: &mut [f64]| m.iter_mut().zip(x).for_each(|(m, x)| *m = 0.1 * x),
        |_: &[f64], j: &mut [f64]| {
            j.fill(0.0);
            (0..3).for_each(|k| j[k * 7 + k] = 0.1);
        },
    );
    let mut w = WithPrior::new(LocalLearner::new(p.check().unwrap()), prior).unwrap();
    let mut r = rng(9);
    for (x, y) in &fresh_samples(&mut r, 3000) {
        w.learn(x, y).unwrap();
    }
    assert_eq!(
        w.inner().model().basis_points(),
        100,
        "warm-up must fill the leaf"
    );
    let samples = fresh_samples(&mut r, 1000);
    let mut e = Estimate::new(7, 3);
    let start = allocs();
    for (x, y) in &samples {
        w.learn(x, y).unwrap();
        w.predict(x, None, &mut e).unwrap();
        w.jacobian(x, None, &mut e).unwrap();
    }
    let n = allocs() - start;
    assert_eq!(
        n, 0,
        "learn, predict or jacobian through the prior allocated {n} times"
    );
}

#[test]
fn learning_through_a_change_with_forgetting_never_allocates_once_leaves_are_reserved() {
    use lsogp::Forgetting;
    for forgetting in [Forgetting::Auto, Forgetting::BackToPrior] {
        let p = Params {
            r_max: 40,
            prune_after: 20,
            forgetting,
            forget_lambda: 0.995,
            ..Params::new(7, 3)
        };
        let mut m = Lsogp::new(p.check().unwrap());
        let mut r = rng(16);
        feed(&mut m, &mut r, 500, 2.0, 0.01);
        m.reserve_leaves(300);
        let mut samples = fresh_samples(&mut r, 4000);
        // The plant changes half way: every output changes sign.
        for (_, y) in &mut samples[2000..] {
            y.iter_mut().for_each(|v| *v = -*v);
        }
        let start = allocs();
        for (x, y) in &samples {
            m.learn(x, y).unwrap();
        }
        m.forget(0.5);
        let n = allocs() - start;
        let s = m.stats().surprise;
        assert_eq!(n, 0, "{forgetting:?}: learn allocated {n} times ({s:?})");
        assert!(
            s.forgetting_steps > m.leaf_count() as u64,
            "{forgetting:?}: no step"
        );
    }
}

#[test]
fn learning_at_the_memory_budget_never_allocates_once_leaves_are_reserved() {
    // Splits and merges take turns at the budget: every buffer comes from and goes back to the
    // pool, and the arenas keep their capacity.
    for reclaim in [lsogp::Reclaim::Merge, lsogp::Reclaim::Evict] {
        let (r_max, n) = (40, 800);
        let p = Params {
            topology: Topology::Split,
            r_max,
            prune_after: r_max / 2,
            max_basis_points: n,
            reclaim,
            ..Params::new(7, 3)
        };
        let mut m = Lsogp::new(p.check().unwrap());
        let mut r = rng(17);
        m.reserve_leaves(2 * n / r_max + 2);
        // Regions far apart, so that the budget is reached and merges run.
        let mut stream = |m: &mut Lsogp, regions: usize| {
            let mut reclaimed = 0;
            for _ in 0..regions {
                let centre = uniform(&mut r, 7, 20.0);
                for _ in 0..300 {
                    let x: Vec<f64> = centre
                        .iter()
                        .map(|c| c + r.random_range(-1.0..1.0))
                        .collect();
                    let y = smooth(&x, 3);
                    m.learn(&x, &y).unwrap();
                }
                reclaimed = m.stats().budget.reclaimed;
            }
            reclaimed
        };
        let warm = stream(&mut m, 40);
        assert!(warm > 0, "{reclaim:?}: the budget was never reached");
        // The stream's samples are drawn ahead, so only learning is counted.
        let mut samples = Vec::new();
        for _ in 0..20 {
            let centre = uniform(&mut r, 7, 20.0);
            for _ in 0..300 {
                let x: Vec<f64> = centre
                    .iter()
                    .map(|c| c + r.random_range(-1.0..1.0))
                    .collect();
                let y = smooth(&x, 3);
                samples.push((x, y));
            }
        }
        let start = allocs();
        for (x, y) in &samples {
            m.learn(x, y).unwrap();
        }
        let n_alloc = allocs() - start;
        let after = m.stats().budget.reclaimed;
        assert_eq!(
            n_alloc, 0,
            "{reclaim:?}: learn at the budget allocated {n_alloc} times"
        );
        assert!(after > warm, "{reclaim:?}: no room made while counted");
    }
}

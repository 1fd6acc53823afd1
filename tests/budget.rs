//! The memory budget (`Params::max_basis_points`): the points held never exceed it over a
//! stream that keeps visiting new regions, a region merged away and visited again is learned
//! again, a budgeted model's snapshot round-trips bit for bit mid-merge, a copy of the model
//! keeps the state it was taken at while the original learns on, and a budget smaller than one
//! leaf is refused.

use crate::common::*;
use lsogp::{Lsogp, ParamError, Params, PredictionMode, Reclaim, Topology, Workspace};
use rand::Rng;
use rand_chacha::ChaCha8Rng;

fn budgeted(dx: usize, r_max: usize, n: usize, reclaim: Reclaim) -> Params {
    Params {
        topology: Topology::Split,
        prediction: PredictionMode::Blend,
        r_max,
        prune_after: r_max / 2,
        noise_std: vec![0.05],
        max_basis_points: n,
        reclaim,
        ..Params::new(dx, 1)
    }
}

/// A target that keeps changing from region to region, so that no leaf learns another's.
fn target(x: &[f64]) -> f64 {
    x.iter()
        .enumerate()
        .map(|(i, v)| ((i + 1) as f64 * 0.9 * v).sin())
        .sum()
}

/// `n` samples around `centre` (within ±1 in every coordinate), noise 0.05.
fn region(r: &mut ChaCha8Rng, centre: &[f64], n: usize) -> Vec<(Vec<f64>, Vec<f64>)> {
    (0..n)
        .map(|_| {
            let x: Vec<f64> = centre
                .iter()
                .map(|c| c + r.random_range(-1.0..1.0))
                .collect();
            let y = vec![target(&x) + 0.05 * r.random_range(-1.0..1.0)];
            (x, y)
        })
        .collect()
}

/// Mean squared error of `m` at `n` fresh points around `centre`.
fn mse(m: &Lsogp, r: &mut ChaCha8Rng, centre: &[f64], n: usize) -> f64 {
    let mut ws = Workspace::new(m);
    let mut e = 0.0;
    for (x, _) in region(r, centre, n) {
        let (mean, var) = predict(m, &mut ws, &x);
        assert!(
            mean[0].is_finite() && var[0].is_finite(),
            "{mean:?} {var:?}"
        );
        e += (mean[0] - target(&x)).powi(2);
    }
    e / n as f64
}

/// Basis points of `m` within the box of half-width 1 around `centre` (metric = input
/// coordinates: the precision is the identity).
fn points_near(m: &Lsogp, centre: &[f64]) -> usize {
    (0..m.leaf_count())
        .map(|i| {
            let l = m.leaf(i).unwrap();
            (0..l.len())
                .filter(|&p| {
                    let z = l.point_metric(p).unwrap();
                    z.iter().zip(centre).all(|(a, c)| (a - c).abs() <= 1.0)
                })
                .count()
        })
        .sum()
}

#[test]
fn the_points_held_never_exceed_the_budget_over_a_stream_that_keeps_visiting_new_regions() {
    for reclaim in [Reclaim::Merge, Reclaim::Evict] {
        let (r_max, n) = (20, 300);
        let mut m = Lsogp::new(budgeted(3, r_max, n, reclaim).check().unwrap());
        let mut r = rng(11);
        let mut peak = 0;
        for k in 0..80 {
            // A new region every 400 samples, anywhere in [-40, 40]³.
            let centre = uniform(&mut r, 3, 40.0);
            for (x, y) in region(&mut r, &centre, 400) {
                m.learn(&x, &y).unwrap();
                let held = m.points_held();
                peak = peak.max(held);
                assert!(held <= n, "{reclaim:?}: {held} points held > {n}");
                assert!(m.leaf_count() <= 2 * n / r_max, "{reclaim:?}: leaves");
            }
            if k % 10 == 9 {
                m.check_invariants(1e-6).unwrap();
            }
        }
        let b = m.stats().budget;
        assert_eq!(b.max_basis_points, n);
        assert_eq!(b.basis_points, m.points_held());
        assert!(
            b.reclaimed >= 20,
            "{reclaim:?}: room made {} times",
            b.reclaimed
        );
        assert!(
            peak > n - 3 * r_max,
            "{reclaim:?}: the budget was never reached ({peak})"
        );
        // It still learns where it is now.
        let here = uniform(&mut r, 3, 40.0);
        for (x, y) in region(&mut r, &here, 1500) {
            m.learn(&x, &y).unwrap();
        }
        let e = mse(&m, &mut r, &here, 200);
        assert!(e < 0.05, "{reclaim:?}: mse {e} in the region being learned");
        m.check_invariants(1e-6).unwrap();
    }
}

#[test]
fn a_region_merged_away_and_visited_again_is_learned_again() {
    for reclaim in [Reclaim::Merge, Reclaim::Evict] {
        let (r_max, n) = (20, 200);
        let mut m = Lsogp::new(budgeted(2, r_max, n, reclaim).check().unwrap());
        let mut r = rng(12);
        let home = [0.0, 0.0];
        for (x, y) in region(&mut r, &home, 3000) {
            m.learn(&x, &y).unwrap();
        }
        let (before, near_before) = (mse(&m, &mut r, &home, 200), points_near(&m, &home));
        // Elsewhere, far from home, until home's points have been taken for other regions.
        let mut trips = 0;
        while points_near(&m, &home) * 3 > near_before {
            let c = [r.random_range(10.0..60.0), r.random_range(-60.0..60.0)];
            for (x, y) in region(&mut r, &c, 500) {
                m.learn(&x, &y).unwrap();
            }
            trips += 1;
            assert!(trips < 200, "{reclaim:?}: home was never merged away");
        }
        let away = mse(&m, &mut r, &home, 200);
        assert!(
            away > before,
            "{reclaim:?}: losing home's points cost nothing ({away} vs {before})"
        );
        for (x, y) in region(&mut r, &home, 3000) {
            m.learn(&x, &y).unwrap();
        }
        let again = mse(&m, &mut r, &home, 200);
        assert!(
            again <= 2.0 * before + 1e-3 && points_near(&m, &home) * 2 >= near_before,
            "{reclaim:?}: mse {before} → {away} away → {again} back, points {near_before} → {}",
            points_near(&m, &home)
        );
        m.check_invariants(1e-6).unwrap();
    }
}

#[test]
fn a_budgeted_model_restores_bit_for_bit_in_the_middle_of_a_merge() {
    let mut m = Lsogp::new(budgeted(3, 20, 300, Reclaim::Merge).check().unwrap());
    let mut r = rng(13);
    let mut mid_merge = 0;
    for _ in 0..60 {
        let centre = uniform(&mut r, 3, 40.0);
        for (x, y) in region(&mut r, &centre, 300) {
            m.learn(&x, &y).unwrap();
            if !m.merge_in_progress() || mid_merge >= 5 {
                continue;
            }
            mid_merge += 1;
            let back = Lsogp::from_bytes(&m.to_bytes()).unwrap();
            assert!(back == m, "binary round trip");
            let json = Lsogp::from_json(&m.to_json()).unwrap();
            assert!(json == m, "JSON round trip");
            back.check_invariants(1e-9).unwrap();
            // Both go on the same way.
            let (mut a, mut b) = (m.clone(), back);
            let more = region(&mut r, &centre, 300);
            for (x, y) in &more {
                a.learn(x, y).unwrap();
                b.learn(x, y).unwrap();
            }
            assert!(a == b, "diverged after restoring");
            let (mut wa, mut wb) = (Workspace::new(&a), Workspace::new(&b));
            for (x, _) in more.iter().take(20) {
                let (pa, pb) = (predict(&a, &mut wa, x), predict(&b, &mut wb, x));
                assert_eq!(format!("{pa:?}"), format!("{pb:?}"));
            }
        }
    }
    assert_eq!(mid_merge, 5, "too few merges seen");
}

#[test]
fn a_copy_keeps_the_state_it_was_taken_at_while_the_original_learns() {
    // The copy a snapshot encodes on another thread shares the leaves until the original
    // writes them (`Clone` costs a pointer per leaf): it must not see those writes.
    let mut m = Lsogp::new(budgeted(3, 20, 300, Reclaim::Merge).check().unwrap());
    let mut r = rng(14);
    for _ in 0..20 {
        let centre = uniform(&mut r, 3, 40.0);
        for (x, y) in region(&mut r, &centre, 300) {
            m.learn(&x, &y).unwrap();
        }
        let copy = m.clone();
        let bytes = m.to_bytes();
        for (x, y) in region(&mut r, &centre, 100) {
            m.learn(&x, &y).unwrap();
        }
        assert_eq!(copy.to_bytes(), bytes, "the copy changed with the original");
        assert!(m.to_bytes() != bytes, "the original did not learn");
    }
}

#[test]
fn a_budget_below_one_full_leaf_or_on_the_papers_tree_is_refused() {
    let p = budgeted(3, 50, 49, Reclaim::Merge);
    assert_eq!(
        p.check().err(),
        Some(ParamError::BudgetTooSmall {
            max_basis_points: 49,
            r_max: 50
        })
    );
    let msg = p.check().err().unwrap().to_string();
    assert!(
        msg.contains("max-basis-points = 49") && msg.contains("r-max = 50"),
        "{msg}"
    );
    assert!(budgeted(3, 50, 50, Reclaim::Merge).check().is_ok());
    let tree = Params {
        topology: Topology::Tree,
        ..budgeted(3, 50, 500, Reclaim::Merge)
    };
    assert!(matches!(
        tree.check(),
        Err(ParamError::BudgetTopology { .. })
    ));
    // One SOGP is bounded by r_max already.
    let single = Params {
        topology: Topology::Single,
        ..budgeted(3, 50, 50, Reclaim::Merge)
    };
    assert!(single.check().is_ok());
}

#[test]
fn a_budget_of_one_leaf_keeps_learning_as_one_sogp() {
    // Below 3·r_max + 2 the model never splits; it replaces its least significant points.
    let mut m = Lsogp::new(budgeted(2, 20, 40, Reclaim::Merge).check().unwrap());
    let mut r = rng(15);
    for k in 0..10 {
        let c = [k as f64 * 0.5, 0.0];
        for (x, y) in region(&mut r, &c, 300) {
            m.learn(&x, &y).unwrap();
            assert!(m.points_held() <= 40);
        }
    }
    assert_eq!(m.leaf_count(), 1);
    let last = [4.5, 0.0];
    assert!(mse(&m, &mut r, &last, 100) < 0.1);
}

#[test]
fn the_memory_bound_holds_over_a_long_budgeted_stream() {
    let mut m = Lsogp::new(budgeted(3, 20, 300, Reclaim::Merge).check().unwrap());
    let bound = m.memory_bound().unwrap();
    let mut r = rng(16);
    for _ in 0..60 {
        let centre = uniform(&mut r, 3, 40.0);
        for (x, y) in region(&mut r, &centre, 400) {
            m.learn(&x, &y).unwrap();
        }
        let heap = m.stats().heap_bytes;
        assert!(heap <= bound, "heap {heap} > bound {bound}");
    }
    assert!(Lsogp::new(Params::new(3, 1).check().unwrap())
        .memory_bound()
        .is_none());
}

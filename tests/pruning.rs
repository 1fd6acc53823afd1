//! Removal (Eqs. 13, 18, 19): after every removal `Q` equals the inverse of the remaining Gram
//! matrix recomputed from the basis points, and a single SOGP never exceeds `r_max`.

use crate::common::*;
use lsogp::{Lsogp, Params, Topology};
use nalgebra::DMatrix;
use rand::Rng;

fn gram_from_points(m: &Lsogp) -> DMatrix<f64> {
    let leaf = m.leaf(0).unwrap();
    let s2 = m.params().kernel().signal_var();
    let n = leaf.len();
    DMatrix::from_fn(n, n, |i, j| {
        let d: f64 = leaf
            .point_metric(i)
            .unwrap()
            .iter()
            .zip(leaf.point_metric(j).unwrap())
            .map(|(a, b)| (a - b) * (a - b))
            .sum();
        s2 * (-0.5 * d).exp()
    })
}

#[test]
fn q_is_the_inverse_of_the_gram_matrix_after_every_removal() {
    for (seed, dx, r_max) in [(1u64, 2usize, 12usize), (2, 4, 30), (3, 7, 60)] {
        let mut r = rng(seed);
        let params = Params {
            topology: Topology::Single,
            r_max,
            prune_after: r_max / 2,
            nu: 0.02,
            health_every: 0, // test the downdate itself, without refinement
            ..Params::new(dx, 2)
        };
        let mut m = Lsogp::new(params.check().unwrap());
        let mut removals_checked = 0;
        let mut x = vec![0.0f64; dx];
        for _ in 0..3000 {
            for v in &mut x {
                *v += r.random_range(-0.3..0.3);
                *v = v.clamp(-3.0, 3.0);
            }
            let y = smooth(&x, 2);
            let before = m.leaf(0).unwrap().counters();
            m.learn(&x, &y).unwrap();
            let after = m.leaf(0).unwrap().counters();
            assert!(
                m.basis_points() <= r_max,
                "R = {} > r_max",
                m.basis_points()
            );
            if after.pruned + after.forced > before.pruned + before.forced {
                let g = gram_from_points(&m);
                let inv = g.clone().try_inverse().unwrap();
                let q = m.leaf(0).unwrap().q();
                let n = g.nrows();
                let scale = inv.amax().max(1.0);
                for i in 0..n {
                    for j in 0..n {
                        let d = (q[i * n + j] - inv[(i, j)]).abs();
                        assert!(
                            d <= 1e-9 * scale,
                            "Q[{i}][{j}] = {} vs inverse {} (R={n}, scale {scale})",
                            q[i * n + j],
                            inv[(i, j)]
                        );
                    }
                }
                removals_checked += 1;
            }
        }
        assert!(
            removals_checked > 20,
            "only {removals_checked} removals happened"
        );
    }
}

#[test]
fn single_sogp_never_exceeds_r_max_even_when_every_point_is_significant() {
    // ν = 0: every point is significant and no score is below ν, so only forced removal
    // keeps R bounded.
    let params = Params {
        topology: Topology::Single,
        r_max: 25,
        prune_after: 10,
        nu: 0.0,
        ..Params::new(3, 1)
    };
    let mut m = Lsogp::new(params.check().unwrap());
    let mut r = rng(5);
    for _ in 0..500 {
        let x = uniform(&mut r, 3, 4.0);
        let y = smooth(&x, 1);
        m.learn(&x, &y).unwrap();
        assert!(m.basis_points() <= 25);
    }
    let c = m.leaf(0).unwrap().counters();
    assert!(c.forced > 100, "forced removals: {}", c.forced);
    assert_eq!(m.leaf_count(), 1);
}

//! The Jacobian of the mean and the variance gradient against central finite differences, in
//! both prediction modes and for diagonal and full precision matrices. Predictions are exact
//! piecewise: a point whose stencil crosses a border (the set of answering leaves changes) is
//! not a valid finite-difference point, so it is counted and the test requires that almost all
//! points were usable.

use crate::common::*;
use lsogp::{Lsogp, Params, Precision, PredictionMode, Workspace};

pub(crate) fn check(params: Params, seed: u64, n_train: usize) {
    let mut r = rng(seed);
    let dx = params.input_dim;
    let mut m = Lsogp::new(params.check().unwrap());
    feed(&mut m, &mut r, n_train, 1.5, 0.02);
    let mut ws = Workspace::new(&m);
    let h = 1e-5;
    let (mut tested, mut skipped) = (0, 0);
    for _ in 0..60 {
        let x = uniform(&mut r, dx, 1.5);
        let who = m.experts(&x).unwrap();
        let mut stencil_ok = true;
        for i in 0..dx {
            for s in [-h, h] {
                let mut xp = x.clone();
                xp[i] += s;
                stencil_ok &= m.experts(&xp).unwrap() == who;
            }
        }
        if !stencil_ok {
            skipped += 1;
            continue;
        }
        tested += 1;
        assert_gradients_at(&m, &mut ws, &x, h, 1e-6);
    }
    assert!(
        tested >= 50,
        "only {tested} finite-difference points were away from borders ({skipped} skipped)"
    );
}

/// The Jacobian and variance gradient of `m` at `x` against central differences of step `h`,
/// to `1e-6` absolute plus `rtol` relative.
pub(crate) fn assert_gradients_at(m: &Lsogp, ws: &mut Workspace, x: &[f64], h: f64, rtol: f64) {
    let (dx, dy) = (m.input_dim(), m.output_dim());
    let (mut mean, mut var) = (vec![0.0; dy], vec![0.0; dy]);
    let (mut jac, mut vg) = (vec![0.0; dy * dx], vec![0.0; dy * dx]);
    m.jacobian(x, ws, &mut mean, &mut var, &mut jac, &mut vg)
        .unwrap();
    for i in 0..dx {
        let (mut xp, mut xm) = (x.to_vec(), x.to_vec());
        xp[i] += h;
        xm[i] -= h;
        let (mp, vp) = predict(m, ws, &xp);
        let (mm, vm) = predict(m, ws, &xm);
        for j in 0..dy {
            let fd = (mp[j] - mm[j]) / (2.0 * h);
            let fdv = (vp[j] - vm[j]) / (2.0 * h);
            assert!(
                close(jac[j * dx + i], fd, 1e-6, rtol),
                "dμ{j}/dx{i}: analytic {} vs fd {fd} ({} leaves, experts {:?})",
                jac[j * dx + i],
                m.leaf_count(),
                m.experts(x).unwrap()
            );
            assert!(
                close(vg[j * dx + i], fdv, 1e-6, rtol),
                "dσ²{j}/dx{i}: analytic {} vs fd {fdv} (experts {:?})",
                vg[j * dx + i],
                m.experts(x).unwrap()
            );
        }
    }
}

#[test]
fn jacobian_matches_finite_differences_nearest() {
    for (seed, dx) in [(1u64, 3usize), (2, 7)] {
        let p = Params {
            prediction: PredictionMode::Nearest,
            ..small_tree(dx, 3, 30, 4)
        };
        check(p, seed, 400);
    }
}

#[test]
fn jacobian_matches_finite_differences_mixture() {
    for (seed, dx, k) in [(3u64, 3usize, 2usize), (4, 7, 4), (5, 4, 3)] {
        let p = Params {
            prediction: PredictionMode::Mixture { k },
            ..small_tree(dx, 3, 30, 6)
        };
        check(p, seed, 500);
    }
}

#[test]
fn jacobian_matches_finite_differences_full_precision_and_per_output_noise() {
    let dx = 3;
    let p = [1.2, 0.3, -0.1, 0.3, 0.8, 0.2, -0.1, 0.2, 0.5];
    for mode in [PredictionMode::Nearest, PredictionMode::Mixture { k: 3 }] {
        let params = Params {
            precision: Precision::Full(p.to_vec()),
            noise_std: vec![0.02, 0.05, 0.1],
            signal_var: 2.0,
            prediction: mode,
            ..small_tree(dx, 3, 25, 5)
        };
        check(params, 7, 400);
    }
}

#[test]
fn single_leaf_gradient_matches_finite_differences() {
    // The whole model is one leaf: no borders at all, every point must be tested.
    let p = Params {
        r_max: 500,
        ..Params::new(4, 2)
    };
    check(p, 9, 150);
}

#[test]
fn gradient_matches_finite_differences_in_high_dimension() {
    // d_x = 10 > 8 and d_y + n_Ω = 9 take the general (column dot product) gradient path.
    let p = Params {
        noise_std: vec![0.01, 0.02, 0.03, 0.04, 0.05, 0.06, 0.07, 0.08],
        ..small_tree(10, 8, 40, 4)
    };
    check(p, 11, 300);
}

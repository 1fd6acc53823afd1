//! With ν = 0, r_max ≥ T and no pruning, the sparse online GP is the full online GP, whose
//! posterior equals the exact batch GP: check mean and variance against a from-scratch
//! Cholesky solve over a seeded sweep of sizes and dimensions.

use crate::common::*;
use lsogp::{Lsogp, Params, Precision, Topology, Workspace};

fn run(dx: usize, dy: usize, t: usize, seed: u64, noise: Vec<f64>, prec: Vec<f64>) {
    let mut r = rng(seed);
    let params = Params {
        nu: 0.0,
        r_max: t + 1,
        prune_after: t + 1,
        topology: Topology::Single,
        noise_std: noise.clone(),
        precision: Precision::Diagonal(prec.clone()),
        signal_var: 1.3,
        min_residual: 1e-12,
        ..Params::new(dx, dy)
    };
    let mut m = Lsogp::new(params.check().unwrap());
    let mut xs = Vec::new();
    let mut ys = Vec::new();
    for _ in 0..t {
        let x = uniform(&mut r, dx, 2.0);
        let y = smooth(&x, dy);
        m.learn(&x, &y).unwrap();
        xs.push(x);
        ys.push(y);
    }
    assert_eq!(
        m.basis_points(),
        t,
        "every datum must be a basis point with ν = 0"
    );
    let n2: Vec<f64> = (0..dy)
        .map(|j| {
            let s = if noise.len() == 1 { noise[0] } else { noise[j] };
            s * s
        })
        .collect();
    let exact = ExactGp::fit(&xs, &ys, &prec, 1.3, &n2);
    let mut ws = Workspace::new(&m);
    for _ in 0..50 {
        let x = uniform(&mut r, dx, 2.5);
        let (mean, var) = predict(&m, &mut ws, &x);
        for j in 0..dy {
            let (em, ev) = exact[j].predict(&x);
            assert!(
                close(mean[j], em, 1e-10, 1e-8),
                "mean[{j}] {} vs exact {em} (dx={dx} dy={dy} T={t})",
                mean[j]
            );
            assert!(
                close(var[j], ev, 1e-10, 1e-8),
                "var[{j}] {} vs exact {ev} (dx={dx} dy={dy} T={t})",
                var[j]
            );
        }
    }
}

#[test]
fn sogp_equals_exact_gp_single_output() {
    for (seed, &(dx, t)) in [(2, 20), (3, 60), (5, 120), (7, 200)].iter().enumerate() {
        run(dx, 1, t, seed as u64, vec![0.1], vec![0.8; dx]);
    }
}

#[test]
fn sogp_equals_exact_gp_three_outputs_shared_noise() {
    for (seed, &(dx, t)) in [(2, 30), (4, 80), (7, 150)].iter().enumerate() {
        let prec: Vec<f64> = (0..dx).map(|i| 0.5 + 0.2 * i as f64).collect();
        run(dx, 3, t, 10 + seed as u64, vec![0.05], prec);
    }
}

#[test]
fn sogp_equals_exact_gp_three_outputs_per_output_noise() {
    for (seed, &(dx, t)) in [(3, 40), (7, 120)].iter().enumerate() {
        run(
            dx,
            3,
            t,
            20 + seed as u64,
            vec![0.05, 0.1, 0.2],
            vec![1.0; dx],
        );
    }
}

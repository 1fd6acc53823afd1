//! Numerical health over a long stream: 10⁵ updates of one local model on a wandering input,
//! so it keeps adding and removing basis points, keep `max |Q K − I|` below 1e-6 (with `K`
//! recomputed from the basis points by `drift`), and `rebuild` restores `Q` exactly.

use crate::common::*;
use lsogp::{Lsogp, Params, Topology};
use rand::Rng;

fn stream(dx: usize, r_max: usize, n: usize) -> Lsogp {
    let params = Params {
        topology: Topology::Single,
        r_max,
        prune_after: r_max / 2,
        nu: 0.01,
        noise_std: vec![0.05],
        ..Params::new(dx, 3)
    };
    let mut m = Lsogp::new(params.check().unwrap());
    let mut r = rng(42);
    let mut x = vec![0.0f64; dx];
    for _ in 0..n {
        for v in &mut x {
            *v += r.random_range(-0.2..0.2);
            if v.abs() > 4.0 {
                *v *= 0.9;
            }
        }
        let mut y = smooth(&x, 3);
        for v in &mut y {
            *v += 0.05 * r.random_range(-1.0..1.0);
        }
        m.learn(&x, &y).unwrap();
    }
    m
}

#[test]
fn drift_stays_below_1e_6_after_1e5_updates() {
    for (dx, r_max) in [(3usize, 60usize), (7, 120)] {
        let mut m = stream(dx, r_max, 100_000);
        let c = m.leaf(0).unwrap().counters();
        assert!(c.added > 10_000, "stream must keep adding: {c:?}");
        assert!(
            c.pruned + c.forced > 10_000,
            "stream must keep removing: {c:?}"
        );
        assert!(c.pruned > 0, "pruning by score must happen too: {c:?}");
        assert!(c.health_checks > 20_000, "health checks ran: {c:?}");
        let drift = m.drift();
        assert!(
            drift < 1e-6,
            "dx={dx}: drift {drift:e} after 1e5 updates ({c:?})"
        );
        assert!(m.stats().q_residual <= 1e-8);
        assert_eq!(m.rebuild(), 0);
        assert!(m.drift() < 1e-9, "after rebuild: {:e}", m.drift());
    }
}

#[test]
fn health_policy_keeps_drift_near_what_a_rebuild_reaches_on_ill_conditioned_leaves() {
    // A smooth trajectory (as a robot produces) packs basis points closely, so K is badly
    // conditioned and even a fresh inverse has a residual far above 1e-12. The policy must keep
    // the drift (the worst column of the worst leaf) within 1e-6, or 10⁴× of what a rebuild
    // reaches: the policy rebuilds when a checked column is 100× past its post-rebuild value,
    // and columns are checked one at a time, so the worst column can run ahead of the checks.
    // The paper's tree, as this test was written for (its leaves keep their history), with the
    // residual floor lowered from its default so that such leaves form at all.
    let p = Params {
        topology: lsogp::Topology::Tree,
        prediction: lsogp::PredictionMode::Nearest,
        min_residual: 1e-9,
        ..Params::arm()
    };
    let mut m = Lsogp::new(p.check().unwrap());
    let mut r = rng(8);
    let (mut q, mut target) = ([0.0f64; 7], [0.0f64; 7]);
    for t in 0..30_000 {
        if t % 200 == 0 {
            target = std::array::from_fn(|_| r.random_range(-1.5..1.5));
        }
        for i in 0..7 {
            q[i] += 0.05 * (target[i] - q[i]) + 0.01 * r.random_range(-1.0..1.0);
        }
        let y = smooth(&q, 3);
        m.learn(&q, &y).unwrap();
    }
    let st = m.stats();
    assert!(st.leaf_counters.health_checks > 5_000, "{st:?}");
    let drift = m.drift();
    let mut rebuilt = m.clone();
    rebuilt.rebuild();
    let attainable = rebuilt.drift();
    assert!(
        st.repairs_installed > 0,
        "the amortised repair must complete: {st:?}"
    );
    assert!(
        drift <= 1e-6_f64.max(10_000.0 * attainable),
        "drift {drift:e}, a rebuild reaches {attainable:e} ({st:?})"
    );
    assert!(drift.is_finite() && attainable.is_finite());
    eprintln!(
        "drift {drift:e}, attainable {attainable:e}, repairs {} installed / {} abandoned",
        st.repairs_installed, st.repairs_abandoned
    );
}

/// A dense 21-D stream as a robot's inverse dynamics gives one: joint angles moving as sums
/// of sines sampled every 10 ms, with their velocities and accelerations, roughly standardised.
fn dense_trajectory(seed: u64, n: usize) -> Vec<(Vec<f64>, Vec<f64>)> {
    let mut r = rng(seed);
    let mut out = Vec::with_capacity(n);
    let mut sines = Vec::new();
    for i in 0..n {
        if i % 1000 == 0 {
            // Per joint: three (amplitude, angular frequency, phase).
            sines = (0..7)
                .map(|_| {
                    (0..3)
                        .map(|_| {
                            (
                                r.random_range(0.1..0.4),
                                std::f64::consts::TAU * r.random_range(0.05..0.4),
                                r.random_range(0.0..std::f64::consts::TAU),
                            )
                        })
                        .collect::<Vec<(f64, f64, f64)>>()
                })
                .collect::<Vec<_>>();
        }
        let t = (i % 1000) as f64 * 0.01;
        let mut x = vec![0.0; 21];
        for (j, js) in sines.iter().enumerate() {
            for &(a, w, p) in js {
                let (s, c) = (w * t + p).sin_cos();
                x[j] += a * s / 0.4;
                x[7 + j] += a * w * c / 0.8;
                x[14 + j] -= a * w * w * s / 1.6;
            }
        }
        let mut y = smooth(&x[..7], 7);
        for (k, v) in y.iter_mut().enumerate() {
            *v += 0.3 * x[7 + k] + 0.02 * r.random_range(-1.0..1.0);
        }
        out.push((x, y));
    }
    out
}

#[test]
fn dense_21d_trajectories_stay_finite_with_the_default_residual_floor() {
    // With a floor of 1e-9 (the earlier default), K(X_R,X_R) of such a leaf becomes singular to
    // working precision: Q loses every digit, variances clamp and the model answers NaN
    // (bench/README.md, inverse dynamics). The default floor keeps every leaf healthy.
    let data = dense_trajectory(5, 4000);
    let run = |min_residual: f64| {
        let p = Params {
            precision: lsogp::Precision::Isotropic(0.25),
            noise_std: vec![0.02],
            r_max: 100,
            min_residual,
            ..Params::new(21, 7)
        };
        let mut m = Lsogp::new(p.check().unwrap());
        let mut building = 0usize;
        for (i, (x, y)) in data.iter().enumerate() {
            if i % 10 != 9 {
                m.learn(x, y).unwrap();
                building += usize::from(m.split_in_progress());
            }
        }
        eprintln!("calls with a split in progress: {building}");
        // Every 10th sample held out, asked of the final model.
        let mut ws = lsogp::Workspace::new(&m);
        let (mut mu, mut var) = (vec![0.0; 7], vec![0.0; 7]);
        let (mut bad, mut se) = (0usize, 0.0);
        for (x, y) in data.iter().skip(9).step_by(10) {
            m.predict(x, &mut ws, &mut mu, &mut var).unwrap();
            let finite =
                mu.iter().chain(&var).all(|v| v.is_finite()) && var.iter().all(|v| *v >= 0.0);
            bad += usize::from(!finite);
            se += mu.iter().zip(y).map(|(a, b)| (a - b).powi(2)).sum::<f64>();
        }
        (m, bad, se / 400.0 / 7.0)
    };
    let (m, bad, mse) = run(Params::new(21, 7).min_residual);
    let st = m.stats();
    eprintln!("default floor: mse {mse:e}, {st:?}");
    assert!(st.leaves > 1, "the stream must split leaves: {st:?}");
    assert_eq!(bad, 0, "held-out answers not finite: {st:?}");
    assert!(mse < 1e-2, "held-out mean squared error {mse:e} ({st:?})");
    assert_eq!(st.leaf_counters.skipped, 0, "{st:?}");
    assert_eq!(st.leaf_counters.var_clamps, 0, "{st:?}");
    assert!(m.drift() < 1e-1, "drift {:e} ({st:?})", m.drift());
    // The test has teeth: the old floor breaks down on the same stream.
    let (old, old_bad, old_mse) = run(1e-9);
    let so = old.stats();
    eprintln!("1e-9 floor: mse {old_mse:e} bad {old_bad}, {so:?}");
    assert!(
        old_bad > 0 || so.leaf_counters.skipped > 0 || so.leaf_counters.var_clamps > 0,
        "the 1e-9 floor was expected to break down here: {so:?}"
    );
}

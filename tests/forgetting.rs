//! Forgetting and the surprise gauge: the back-to-prior step against its formula, the gauge
//! against a from-scratch recompute, recovery after a step change of the target, no change on
//! stationary streams, parameters checked.

use crate::common::*;
use lsogp::{
    ChildInit, Forgetting, Lsogp, ParamError, Params, PredictionMode, Topology, Workspace,
};
use rand::Rng;

/// The step-change target: `sin(2x)`, plus `jump` times a smooth bump around `x = 1.5` (the
/// change is a step in time, smooth in space, so that a GP can represent both functions).
fn target(x: f64, jump: f64) -> f64 {
    (2.0 * x).sin() + jump * (1.0 + (2.0 * x).tanh()) / 2.0
}

/// One-input model with the library's defaults (split tree, blend) and `forgetting`.
fn model_1d(forgetting: Forgetting) -> Lsogp {
    let p = Params {
        noise_std: vec![0.05],
        r_max: 8,
        prune_after: 4,
        forgetting,
        ..Params::new(1, 1)
    };
    Lsogp::new(p.check().unwrap())
}

/// RMSE of the model against `target(·, jump)` on a grid of the changed region `(0.5, 2.5)`.
fn rmse_changed_region(m: &Lsogp, jump: f64) -> f64 {
    let mut ws = Workspace::new(m);
    let (mut mean, mut var) = ([0.0], [0.0]);
    let n = 200;
    let se: f64 = (1..=n)
        .map(|i| {
            let x = 1.0 + 2.0 * i as f64 / (n + 1) as f64;
            m.predict(&[x], &mut ws, &mut mean, &mut var).unwrap();
            (mean[0] - target(x, jump)).powi(2)
        })
        .sum();
    (se / n as f64).sqrt()
}

/// Learn `n` samples of `target(·, jump)` at uniform inputs in `[-3, 3]`, noise 0.05.
fn stream_1d(m: &mut Lsogp, r: &mut rand_chacha::ChaCha8Rng, n: usize, jump: f64) {
    for _ in 0..n {
        let x = r.random_range(-3.0..3.0);
        let y = target(x, jump) + 0.05 * r.random_range(-1.0..1.0);
        m.learn(&[x], &[y]).unwrap();
    }
}

/// Samples after the change until the changed region's RMSE is back within 1.5× its level
/// before the change (checked every 25 samples, up to `limit`), and that level.
fn recovery(forgetting: Forgetting, seed: u64, limit: usize) -> (Option<usize>, f64, Lsogp) {
    let mut m = model_1d(forgetting);
    let mut r = rng(seed);
    stream_1d(&mut m, &mut r, 3000, 0.0);
    let before = rmse_changed_region(&m, 0.0);
    let mut n = 0;
    while n < limit {
        stream_1d(&mut m, &mut r, 25, 1.0);
        n += 25;
        if rmse_changed_region(&m, 1.0) <= 1.5 * before {
            return (Some(n), before, m);
        }
    }
    (None, before, m)
}

/// The change is found and learned within this many samples (3000 before it; the three
/// seeds took 125, 1150 and 700 when this was written).
const M: usize = 2000;

#[test]
fn after_a_step_change_the_changed_region_recovers_within_m_samples() {
    for seed in [1, 2, 3] {
        let (n, before, m) = recovery(Forgetting::Auto, seed, M);
        assert!(
            n.is_some(),
            "seed {seed}: auto did not recover within {M} (before {before:.4}, now {:.4})",
            rmse_changed_region(&m, 1.0)
        );
        let g = m.stats().surprise;
        assert!(g.forgetting_steps > 0 && g.model_forgets > 0, "{g:?}");
        m.check_invariants(1e-9).unwrap();
        // Without forgetting the old data hold the model halfway between the two functions.
        let (n, before, m) = recovery(Forgetting::None, seed, M);
        let now = rmse_changed_region(&m, 1.0);
        assert!(
            n.is_none() && now > 20.0 * before,
            "seed {seed}: none {now} vs {before}"
        );
        assert_eq!(m.stats().surprise.forgetting_steps, 0);
    }
}

/// nMSE of `m` on 500 fresh points of the stream's function.
fn nmse_smooth(m: &Lsogp, r: &mut rand_chacha::ChaCha8Rng, a: f64) -> f64 {
    let (dx, dy) = (m.input_dim(), m.output_dim());
    let mut ws = Workspace::new(m);
    let (mut mean, mut var) = (vec![0.0; dy], vec![0.0; dy]);
    let (mut se, mut ss) = (0.0, 0.0);
    for _ in 0..500 {
        let x = uniform(r, dx, a);
        let y = smooth(&x, dy);
        m.predict(&x, &mut ws, &mut mean, &mut var).unwrap();
        se += mean
            .iter()
            .zip(&y)
            .map(|(p, t)| (p - t).powi(2))
            .sum::<f64>();
        ss += y.iter().map(|t| t * t).sum::<f64>();
    }
    se / ss
}

#[test]
fn on_stationary_streams_forgetting_changes_nmse_by_at_most_ten_percent() {
    // Uniform inputs (5 → 3) and a trajectory (a slow Lissajous sweep, 3 → 2).
    for (dx, dy, trajectory) in [(5, 3, false), (3, 2, true)] {
        let mut nmse = Vec::new();
        for f in [Forgetting::None, Forgetting::Auto] {
            let p = Params {
                forgetting: f,
                r_max: 60,
                prune_after: 30,
                noise_std: vec![0.02],
                ..Params::new(dx, dy)
            };
            let mut m = Lsogp::new(p.check().unwrap());
            let mut r = rng(21);
            for t in 0..6000 {
                let x: Vec<f64> = if trajectory {
                    (0..dx)
                        .map(|d| 2.0 * (0.0031 * t as f64 * (d + 1) as f64 + d as f64).sin())
                        .collect()
                } else {
                    uniform(&mut r, dx, 2.0)
                };
                let mut y = smooth(&x, dy);
                for v in &mut y {
                    *v += 0.02 * r.random_range(-1.0..1.0);
                }
                m.learn(&x, &y).unwrap();
            }
            nmse.push(nmse_smooth(&m, &mut rng(22), 2.0));
            m.check_invariants(1e-9).unwrap();
        }
        let ratio = nmse[1] / nmse[0];
        assert!(
            (0.9..=1.1).contains(&ratio),
            "dx {dx} trajectory {trajectory}: auto/none nMSE {ratio} ({nmse:?})"
        );
    }
}

#[test]
fn a_back_to_prior_step_moves_answers_by_its_formula() {
    // One leaf, nearest: mean → √λ mean, latent variance → λ v + (1 − λ) s², Jacobian → √λ J.
    for topology in [Topology::Single, Topology::Tree] {
        let p = Params {
            topology,
            prediction: PredictionMode::Nearest,
            signal_var: 1.7,
            r_max: 40,
            max_children: 4,
            noise_std: vec![0.02, 0.03],
            ..Params::new(3, 2)
        };
        let s2 = p.signal_var;
        let mut m = Lsogp::new(p.check().unwrap());
        feed(&mut m, &mut rng(5), 600, 2.0, 0.02);
        let before = m.clone();
        let lambda: f64 = 0.37;
        m.forget(lambda);
        assert_eq!(m.stats().surprise.forgetting_steps, m.leaf_count() as u64);
        let (mut wa, mut wb) = (Workspace::new(&before), Workspace::new(&m));
        let mut r = rng(6);
        for _ in 0..100 {
            let x = uniform(&mut r, 3, 2.5);
            let mut a = [vec![0.0; 2], vec![0.0; 2], vec![0.0; 6], vec![0.0; 6]];
            let mut b = a.clone();
            let [m1, v1, j1, g1] = &mut a;
            before.jacobian(&x, &mut wa, m1, v1, j1, g1).unwrap();
            let [m2, v2, j2, g2] = &mut b;
            m.jacobian(&x, &mut wb, m2, v2, j2, g2).unwrap();
            let close = |got: f64, want: f64| (got - want).abs() <= 1e-12 * (1.0 + want.abs());
            for (g, w) in b[0].iter().zip(&a[0]) {
                assert!(close(*g, lambda.sqrt() * w), "mean {g} vs {w}");
            }
            for (g, w) in b[1].iter().zip(&a[1]) {
                assert!(
                    close(*g, lambda * w + (1.0 - lambda) * s2),
                    "variance {g} vs {w}"
                );
            }
            for (g, w) in b[2].iter().zip(&a[2]) {
                assert!(close(*g, lambda.sqrt() * w), "jacobian {g} vs {w}");
            }
            for (g, w) in b[3].iter().zip(&a[3]) {
                assert!(close(*g, lambda * w), "variance gradient {g} vs {w}");
            }
        }
        // λ = 1 changes nothing; λ = 0 gives the prior.
        let mut same = before.clone();
        same.forget(1.0);
        let mut prior = before.clone();
        prior.forget(0.0);
        let x = [0.3, -0.2, 0.9];
        let (mut mean, mut var) = ([0.0; 2], [0.0; 2]);
        prior
            .predict(&x, &mut Workspace::new(&prior), &mut mean, &mut var)
            .unwrap();
        assert_eq!(mean, [0.0; 2]);
        assert!(var.iter().all(|v| (v - s2).abs() < 1e-12));
        let (mut m1, mut v1) = ([0.0; 2], [0.0; 2]);
        let (mut m2, mut v2) = ([0.0; 2], [0.0; 2]);
        same.predict(&x, &mut Workspace::new(&same), &mut m1, &mut v1)
            .unwrap();
        before
            .predict(&x, &mut Workspace::new(&before), &mut m2, &mut v2)
            .unwrap();
        assert_eq!((m1, v1), (m2, v2));
    }
}

#[test]
fn the_surprise_gauge_equals_a_from_scratch_recompute() {
    // One leaf (SOGP), nearest: each sample's z² from the answer before it is learned, and the
    // gauge's averages recomputed by their definitions.
    let p = Params {
        topology: Topology::Single,
        prediction: PredictionMode::Nearest,
        r_max: 30,
        noise_std: vec![0.05, 0.1],
        surprise_window: 7,
        surprise_reference: 50,
        ..Params::new(2, 2)
    };
    let nv = [0.05f64.powi(2), 0.1f64.powi(2)];
    let (w, big_w) = (7.0, 50.0);
    let mut m = Lsogp::new(p.check().unwrap());
    let mut r = rng(8);
    let mut ws = Workspace::new(&m);
    let (mut recent, mut long) = (0.0, 0.0);
    for n in 1..=400u32 {
        let x = uniform(&mut r, 2, 2.0);
        let y: Vec<f64> = smooth(&x, 2)
            .iter()
            .map(|v| v + 0.05 * r.random_range(-1.0..1.0))
            .collect();
        let (mut mean, mut var) = ([0.0; 2], [0.0; 2]);
        m.predict(&x, &mut ws, &mut mean, &mut var).unwrap();
        let z2 = (0..2)
            .map(|j| (y[j] - mean[j]).powi(2) / (var[j] + nv[j]))
            .sum::<f64>()
            / 2.0;
        m.learn(&x, &y).unwrap();
        let n = f64::from(n);
        recent += (z2 - recent) / n.min(w);
        long += (z2 - long) / n.min(big_w);
        let g = m.stats().surprise;
        let close = |a: f64, b: f64| (a - b).abs() <= 1e-9 * (1.0 + b.abs());
        assert!(close(g.last, z2), "last {} vs {z2}", g.last);
        assert!(close(g.recent, recent) && close(g.long, long), "{g:?}");
        assert_eq!((g.forgetting_steps, g.model_forgets), (0, 0));
    }
}

#[test]
fn forgetting_parameters_are_checked() {
    let base = Params::new(2, 1);
    for (p, name) in [
        (
            Params {
                forget_step: -0.1,
                ..base.clone()
            },
            "forget-step",
        ),
        (
            Params {
                forget_step: f64::NAN,
                ..base.clone()
            },
            "forget-step",
        ),
        (
            Params {
                forget_lambda: 1.5,
                ..base.clone()
            },
            "forget-lambda",
        ),
        (
            Params {
                surprise_threshold: 1.0,
                ..base.clone()
            },
            "surprise-threshold",
        ),
        (
            Params {
                surprise_threshold: f64::INFINITY,
                ..base.clone()
            },
            "surprise-threshold",
        ),
        (
            Params {
                surprise_window: 0,
                ..base.clone()
            },
            "surprise-window",
        ),
        (
            Params {
                surprise_window: 30,
                surprise_reference: 29,
                ..base.clone()
            },
            "surprise-reference",
        ),
    ] {
        match p.check() {
            Err(
                ParamError::Interval { name: got, .. } | ParamError::OutOfRange { name: got, .. },
            ) => {
                assert_eq!(got, name)
            }
            other => panic!("{name}: {other:?}"),
        }
    }
    assert_eq!("auto".parse(), Ok(Forgetting::Auto));
    assert_eq!("none".parse(), Ok(Forgetting::None));
    assert_eq!("back-to-prior".parse(), Ok(Forgetting::BackToPrior));
    assert!("Auto".parse::<Forgetting>().is_err());
    assert_eq!(Params::new(2, 1).forgetting, Forgetting::None);
}

#[test]
fn snapshots_keep_the_forgetting_state_mid_change() {
    let (_, _, m) = recovery(Forgetting::Auto, 1, 100);
    assert!(m.stats().surprise.forgetting_steps > 0);
    for restored in [
        Lsogp::from_bytes(&m.to_bytes()).unwrap(),
        Lsogp::from_json(&m.to_json()).unwrap(),
    ] {
        assert!(restored == m);
        assert_eq!(restored.stats().surprise, m.stats().surprise);
        let (mut a, mut b) = (m.clone(), restored);
        let (mut ra, mut rb) = (rng(40), rng(40));
        // The plant changes back: both forget again, identically.
        stream_1d(&mut a, &mut ra, 800, 0.0);
        stream_1d(&mut b, &mut rb, 800, 0.0);
        assert_eq!(a.to_bytes(), b.to_bytes());
        assert!(a.stats().surprise.forgetting_steps > m.stats().surprise.forgetting_steps);
    }
}

#[test]
fn forgetting_everything_mid_split_answers_the_prior_everywhere() {
    // A model-wide step by 0 in every phase of a split being built (copying, cutting,
    // rebuilding): the children that answer for their parent forget too.
    for init in [ChildInit::Project, ChildInit::Rebuild] {
        let p = Params {
            r_max: 20,
            prune_after: 10,
            child_init: init,
            split_budget: 1,
            noise_std: vec![0.05],
            ..Params::new(2, 1)
        };
        let s2 = p.signal_var;
        let mut m = Lsogp::new(p.check().unwrap());
        let mut r = rng(31);
        let mut checked = 0;
        for step in 0..3000 {
            feed(&mut m, &mut r, 1, 2.0, 0.02);
            if !(m.split_in_progress() && step % 3 == 0) {
                continue;
            }
            let mut f = m.clone();
            f.forget(0.0);
            let mut ws = Workspace::new(&f);
            let (mut mean, mut var) = ([0.0], [0.0]);
            let mut q = rng(step);
            for _ in 0..20 {
                let x = uniform(&mut q, 2, 2.5);
                f.predict(&x, &mut ws, &mut mean, &mut var).unwrap();
                assert!(
                    mean[0].abs() < 1e-12 && (var[0] - s2).abs() < 1e-12,
                    "{init:?} at {step}: {mean:?} {var:?}"
                );
            }
            // It learns on, and the tree stays sound.
            feed(&mut f, &mut q, 50, 2.0, 0.02);
            f.check_invariants(1e-9).unwrap();
            checked += 1;
        }
        assert!(checked > 10, "{init:?}: only {checked} splits checked");
    }
}

//! Hyperparameter fitting (`lsogp::fit`): the analytic gradient of the log marginal
//! likelihood against central finite differences, recovery of known ARD length-scales and
//! noise from data drawn from a GP, a from-scratch check of the likelihood's value, and bad
//! input refused with a typed error.

use crate::common::*;
use lsogp::fit::{fit, FitError, FitSettings, Likelihood, Subset};
use lsogp::{InputError, Params, Precision};
use nalgebra::{DMatrix, DVector};
use rand_distr::{Distribution, StandardNormal};

fn data(n: usize, dx: usize, dy: usize, seed: u64) -> (Vec<Vec<f64>>, Vec<Vec<f64>>) {
    let mut r = rng(seed);
    let x: Vec<Vec<f64>> = (0..n).map(|_| uniform(&mut r, dx, 2.0)).collect();
    let y = x.iter().map(|xi| smooth(xi, dy)).collect();
    (x, y)
}

#[test]
fn the_gradient_matches_central_finite_differences() {
    for (seed, dx, dy, ard, per_output) in [
        (1u64, 3usize, 2usize, true, true),
        (2, 2, 3, false, false),
        (3, 4, 1, true, false),
        (4, 1, 2, false, true),
    ] {
        let (x, y) = data(40, dx, dy, seed);
        let lik = Likelihood::new(x, &y, ard, per_output);
        let mut r = rng(seed + 100);
        for _ in 0..3 {
            let theta: Vec<f64> = (0..lik.dim())
                .map(|_| rand::Rng::random_range(&mut r, -1.5..1.0))
                .collect();
            let (v, g) = lik.value_and_gradient(&theta).unwrap();
            // Two threads give the same up to the order of summation.
            let (v2, g2) = lik
                .clone()
                .with_threads(2)
                .value_and_gradient(&theta)
                .unwrap();
            assert!(close(v, v2, 1e-12, 1e-12), "threads: {v} vs {v2}");
            for (a, b) in g.iter().zip(&g2) {
                assert!(close(*a, *b, 1e-10, 1e-10), "threads: {a} vs {b}");
            }
            for k in 0..theta.len() {
                let h = 1e-5;
                let (mut a, mut b) = (theta.clone(), theta.clone());
                a[k] += h;
                b[k] -= h;
                let fd = (lik.value_and_gradient(&a).unwrap().0
                    - lik.value_and_gradient(&b).unwrap().0)
                    / (2.0 * h);
                assert!(
                    close(g[k], fd, 1e-6, 1e-5),
                    "seed {seed} param {k}: analytic {} fd {fd}",
                    g[k]
                );
            }
        }
    }
}

#[test]
fn the_likelihood_equals_a_from_scratch_computation() {
    let (x, y) = data(30, 2, 2, 5);
    let lik = Likelihood::new(x.clone(), &y, true, true);
    let theta = [0.3f64, -0.4, 0.2, -3.0, -2.0];
    let (p, s2, noise) = (
        [theta[0].exp(), theta[1].exp()],
        theta[2].exp(),
        [theta[3].exp(), theta[4].exp()],
    );
    let n = x.len();
    let mut want = 0.0;
    for j in 0..2 {
        let k = DMatrix::from_fn(n, n, |a, b| {
            let r: f64 = (0..2).map(|d| p[d] * (x[a][d] - x[b][d]).powi(2)).sum();
            s2 * (-0.5 * r).exp() + if a == b { noise[j] } else { 0.0 }
        });
        let yj = DVector::from_fn(n, |a, _| y[a][j]);
        let ch = k.cholesky().unwrap();
        let alpha = ch.solve(&yj);
        let logdet: f64 = (0..n).map(|i| 2.0 * ch.l()[(i, i)].ln()).sum();
        want += -0.5 * yj.dot(&alpha)
            - 0.5 * logdet
            - 0.5 * n as f64 * (2.0 * std::f64::consts::PI).ln();
    }
    let (got, _) = lik.value_and_gradient(&theta).unwrap();
    assert!(close(got, want, 1e-9, 1e-11), "{got} vs {want}");
}

/// `n` inputs uniform in [-3, 3]³ and one output drawn from the GP with ARD length-scales
/// `ls`, signal variance 1 and noise standard deviation `noise`.
fn gp_draw(n: usize, ls: [f64; 3], noise: f64, seed: u64) -> (Vec<Vec<f64>>, Vec<Vec<f64>>) {
    let mut r = rng(seed);
    let x: Vec<Vec<f64>> = (0..n).map(|_| uniform(&mut r, 3, 3.0)).collect();
    let k = DMatrix::from_fn(n, n, |a, b| {
        let q: f64 = (0..3).map(|d| ((x[a][d] - x[b][d]) / ls[d]).powi(2)).sum();
        (-0.5 * q).exp() + if a == b { 1e-8 } else { 0.0 }
    });
    let l = k.cholesky().unwrap().unpack();
    let z = DVector::from_fn(n, |_, _| StandardNormal.sample(&mut r));
    let f = l * z;
    let y = (0..n)
        .map(|i| {
            let e: f64 = StandardNormal.sample(&mut r);
            vec![f[i] + noise * e]
        })
        .collect();
    (x, y)
}

#[test]
fn the_fit_recovers_known_length_scales_and_noise_and_switches_off_an_irrelevant_input() {
    // Input 2 is irrelevant (a length-scale far beyond the data's range).
    let truth = [0.8, 1.6, 1e4];
    let noise = 0.1;
    let (x, y) = gp_draw(400, truth, noise, 11);
    let settings = FitSettings {
        max_points: 400,
        restarts: 2,
        ..FitSettings::default()
    };
    let f = fit(&Params::new(3, 1), &x, &y, &settings).unwrap();
    let Precision::Diagonal(p) = &f.params.precision else {
        panic!(
            "ARD gives a diagonal precision, got {:?}",
            f.params.precision
        )
    };
    let ls: Vec<f64> = p.iter().map(|p| 1.0 / p.sqrt()).collect();
    for d in 0..2 {
        assert!(
            (ls[d] / truth[d] - 1.0).abs() <= 0.2,
            "length-scale {d}: fitted {} against {}",
            ls[d],
            truth[d]
        );
    }
    assert!(
        ls[2] > 10.0,
        "the irrelevant input kept length-scale {}",
        ls[2]
    );
    let sigma = f.params.noise_std[0];
    eprintln!(
        "fitted length-scales {ls:?} (truth {truth:?}), noise {sigma} (truth {noise}), log \
         likelihood {}, {} iterations, {} evaluations",
        f.log_likelihood, f.iterations, f.evaluations
    );
    assert!(
        (sigma / noise - 1.0).abs() <= 0.2,
        "noise {sigma} against {noise}"
    );
    assert!(f.params.check().is_ok());
    assert_eq!(f.points, 400);
    assert!(f.iterations > 0 && f.evaluations > f.iterations);
    assert!(f.log_likelihood.is_finite());
}

#[test]
fn subsets_are_bounded_and_isotropic_fits_give_one_precision() {
    let (x, y) = data(300, 2, 2, 8);
    for subset in [Subset::Random { seed: 3 }, Subset::Farthest] {
        let s = FitSettings {
            max_points: 60,
            subset,
            ard: false,
            noise_per_output: false,
            restarts: 1,
            max_iters: 30,
            ..FitSettings::default()
        };
        let f = fit(&Params::new(2, 2), &x, &y, &s).unwrap();
        assert_eq!(f.points, 60);
        assert!(matches!(f.params.precision, Precision::Isotropic(p) if p > 0.0));
        assert_eq!(f.params.noise_std.len(), 1);
        assert!(f.params.check().is_ok());
    }
    let picked = lsogp::fit::subset_indices(&x, 50, Subset::Farthest);
    let mut sorted = picked.clone();
    sorted.sort_unstable();
    sorted.dedup();
    assert_eq!((picked.len(), sorted.len()), (50, 50));
}

#[test]
fn a_fit_stays_within_its_peak_bytes_bound() {
    // The bound a service checks against the memory available before it starts a fit: the
    // most the fit's own allocations hold at once (counted on this thread: `threads` 1 keeps
    // the fit on it), for subsets of several sizes and with and without per-output noise.
    // A first fit, unmeasured: the linear algebra's one-time set-up on this thread (about
    // 4.6 MB) is not the fit's.
    let (x, y) = data(40, 4, 1, 20);
    let quick = FitSettings {
        restarts: 1,
        max_iters: 2,
        ..FitSettings::default()
    };
    fit(&Params::new(4, 1), &x, &y, &quick).unwrap();
    for (samples, max_points, dy, noise_per_output) in [
        (150, 100, 2, true),
        (600, 400, 3, true),
        (600, 400, 3, false),
        (300, 300, 1, true),
    ] {
        let (x, y) = data(samples, 4, dy, 21);
        let s = FitSettings {
            max_points,
            noise_per_output,
            restarts: 1,
            max_iters: 5,
            coarse_points: 50,
            ..FitSettings::default()
        };
        lsogp_testkit::alloc::reset_peak();
        fit(&Params::new(4, dy), &x, &y, &s).unwrap();
        let peak = lsogp_testkit::alloc::peak_since_reset();
        let bound = s.peak_bytes(samples, 4, dy);
        assert!(
            peak <= bound,
            "{samples} samples, {max_points} points: peak {peak} B above the bound {bound} B"
        );
        // Not a bound so loose it refuses fits that would fit: within 2.5x of the peak.
        assert!(
            bound as f64 <= 2.5 * peak as f64,
            "{samples} samples, {max_points} points: the bound {bound} B is far above the peak {peak} B"
        );
    }
}

#[test]
fn bad_data_gets_a_clear_error() {
    let base = Params::new(2, 1);
    let s = FitSettings::default();
    let one = [vec![0.0, 1.0]];
    assert!(matches!(
        fit(&base, &one, &[vec![1.0]], &s),
        Err(FitError::TooFewPoints { got: 1, need: 2 })
    ));
    let x = vec![vec![0.0, 1.0], vec![1.0, f64::NAN], vec![2.0, 0.0]];
    let y = vec![vec![1.0], vec![2.0], vec![3.0]];
    assert!(matches!(
        fit(&base, &x, &y, &s),
        Err(FitError::Input {
            row: 1,
            source: InputError::NotFinite { index: 1, .. }
        })
    ));
    let x = vec![vec![0.0, 1.0], vec![1.0], vec![2.0, 0.0]];
    assert!(matches!(
        fit(&base, &x, &y, &s),
        Err(FitError::Input {
            row: 1,
            source: InputError::Dimension { got: 1, .. }
        })
    ));
    let x = vec![vec![0.0, 1.0], vec![1.0, 2.0], vec![2.0, 0.0]];
    let flat = vec![vec![4.0], vec![4.0], vec![4.0]];
    assert!(matches!(
        fit(&base, &x, &flat, &s),
        Err(FitError::ConstantOutput { output: 0, .. })
    ));
    let zero = FitSettings {
        restarts: 0,
        ..FitSettings::default()
    };
    assert!(matches!(
        fit(&base, &x, &y, &zero),
        Err(FitError::Setting {
            name: "restarts",
            ..
        })
    ));
    for bad in [1.0, -0.1, f64::NAN] {
        let s = FitSettings {
            noise_floor: bad,
            ..FitSettings::default()
        };
        match fit(&base, &x, &y, &s) {
            Err(FitError::Setting {
                name: "noise_floor",
                got,
                ..
            }) => assert!(got.to_bits() == bad.to_bits()),
            other => panic!("noise_floor {bad}: {other:?}"),
        }
    }
    let s = FitSettings {
        coarse_points: 1,
        ..FitSettings::default()
    };
    assert!(matches!(
        fit(&base, &x, &y, &s),
        Err(FitError::Setting { name: "coarse_points", got, .. }) if got == 1.0
    ));
}

#[test]
fn a_cancelled_fit_stops_and_mismatched_lengths_are_refused() {
    let (x, y) = data(80, 2, 1, 31);
    let cancel = std::sync::atomic::AtomicBool::new(true);
    assert!(matches!(
        lsogp::fit::fit_cancellable(&Params::new(2, 1), &x, &y, &FitSettings::default(), &cancel),
        Err(FitError::Cancelled)
    ));
    assert!(matches!(
        fit(&Params::new(2, 1), &x, &y[..79], &FitSettings::default()),
        Err(FitError::LengthMismatch {
            inputs: 80,
            outputs: 79
        })
    ));
    // Fewer samples than the subset's size: still a draw, not the arrival order (the coarse
    // stage takes its prefix).
    let all = lsogp::fit::subset_indices(&x, 1000, Subset::Random { seed: 4 });
    let mut sorted = all.clone();
    sorted.sort_unstable();
    assert_eq!(sorted, (0..80).collect::<Vec<_>>());
    assert_ne!(all, sorted);
    let far = lsogp::fit::subset_indices(&x, 1000, Subset::Farthest);
    assert_ne!(far, sorted);
    let mut far_sorted = far.clone();
    far_sorted.sort_unstable();
    assert_eq!(far_sorted, sorted, "farthest-point order is a permutation");
    // Repeated inputs are each taken once.
    let twice: Vec<Vec<f64>> = x[..10].iter().chain(&x[..10]).cloned().collect();
    let mut t = lsogp::fit::subset_indices(&twice, 20, Subset::Farthest);
    t.sort_unstable();
    assert_eq!(t, (0..20).collect::<Vec<_>>());
}

#[test]
fn the_noise_floor_holds_on_noise_free_data() {
    // Noise-free outputs: the likelihood alone would drive the noise to its absolute bound.
    let (x, y) = data(120, 2, 2, 21);
    for floor in [0.0, 0.01, 0.05] {
        let s = FitSettings {
            noise_floor: floor,
            restarts: 1,
            ..FitSettings::default()
        };
        let f = fit(&Params::new(2, 2), &x, &y, &s).unwrap();
        for (j, sigma) in f.params.noise_std.iter().enumerate() {
            let col: Vec<f64> = y.iter().map(|r| r[j]).collect();
            let m = col.iter().sum::<f64>() / col.len() as f64;
            let sd = (col.iter().map(|v| (v - m).powi(2)).sum::<f64>() / col.len() as f64).sqrt();
            assert!(
                *sigma >= floor * sd * (1.0 - 1e-9) && *sigma >= 1e-5 * (1.0 - 1e-9),
                "floor {floor}: output {j} noise {sigma} below {} ",
                floor * sd
            );
            if floor > 0.0 {
                assert!(
                    *sigma < 1.5 * floor * sd,
                    "floor {floor}: noise {sigma} not at the floor ({sd})"
                );
            }
        }
    }
}

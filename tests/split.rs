//! The split topology: children equal a from-scratch recompute of what they are said to hold
//! (the parent's posterior projected onto their basis, or the exact GP on their own points),
//! the blended mean is continuous across every cut, gradients hold through the blend, a
//! snapshot taken while a split is built round-trips bit for bit, and the structural
//! invariants hold over a sweep.

use crate::common::*;
use lsogp::{
    ChildInit, LearnOutcome, Lsogp, Params, PredictionMode, SplitDirection, Topology, Workspace,
};
use nalgebra::{DMatrix, DVector};

fn split_params(dx: usize, dy: usize, r_max: usize) -> Params {
    Params {
        topology: Topology::Split,
        prediction: PredictionMode::Blend,
        r_max,
        prune_after: r_max / 2,
        noise_std: vec![0.05],
        ..Params::new(dx, dy)
    }
}

/// Feed `smooth` samples until `learn` reports a split; returns every sample fed.
fn until_split(m: &mut Lsogp, seed: u64, a: f64) -> Vec<(Vec<f64>, Vec<f64>)> {
    let mut r = rng(seed);
    let (dx, dy) = (m.input_dim(), m.output_dim());
    let mut fed = Vec::new();
    for _ in 0..10_000 {
        let x = uniform(&mut r, dx, a);
        let y = smooth(&x, dy);
        let out = m.learn(&x, &y).unwrap();
        fed.push((x, y));
        if out == LearnOutcome::Split {
            return fed;
        }
    }
    panic!("no split in 10 000 samples");
}

/// Mean and latent variance of leaf `i` alone at metric point `z`, from its exported state.
fn leaf_answer(m: &Lsogp, i: usize, z: &[f64], dy: usize) -> (Vec<f64>, f64) {
    let l = m.leaf(i).unwrap();
    let r = l.len();
    let k: Vec<f64> = (0..r)
        .map(|p| kern(z, l.point_metric(p).unwrap(), &vec![1.0; z.len()], 1.0))
        .collect();
    let alpha = l.alpha();
    let omega = l.omega(0).unwrap();
    let mean = (0..dy)
        .map(|j| (0..r).map(|p| k[p] * alpha[p * dy + j]).sum())
        .collect();
    let mut v = 1.0;
    for a in 0..r {
        for b in 0..r {
            v += k[a] * omega[a * r + b] * k[b];
        }
    }
    (mean, v)
}

fn same_point(a: &[f64], b: &[f64]) -> bool {
    a.iter().zip(b).all(|(x, y)| x.to_bits() == y.to_bits())
}

#[test]
fn projected_children_equal_the_parents_posterior_projected_onto_their_basis() {
    for (seed, dx, r_max) in [(1u64, 2usize, 12usize), (2, 3, 20), (3, 5, 30)] {
        let dy = 2;
        let p = Params {
            nu: 0.0,
            child_init: ChildInit::Project,
            ..split_params(dx, dy, r_max)
        };
        let mut m = Lsogp::new(p.check().unwrap());
        until_split(&mut m, seed, 2.0);
        assert!(m.split_in_progress());
        // The parent as it is now is what the children project (it learns nothing more).
        let parent = m.leaf(0).unwrap();
        let (pr, alpha_p, omega_p) = (parent.len(), parent.alpha(), parent.omega(0).unwrap());
        let pts: Vec<Vec<f64>> = (0..pr)
            .map(|i| parent.point_metric(i).unwrap().to_vec())
            .collect();
        assert_eq!(pr, r_max, "the parent was full");
        assert!(m.finish_split());
        assert_eq!(m.leaf_count(), 2);
        let ones = vec![1.0; dx];
        let mut covered = vec![false; pr];
        for child in 0..2 {
            let c = m.leaf(child).unwrap();
            assert!(
                c.len() >= 2 && c.len() < pr,
                "child {child} holds {}",
                c.len()
            );
            // S: the parent's indices of the child's points; T: the rest.
            let s: Vec<usize> = (0..c.len())
                .map(|i| {
                    let z = c.point_metric(i).unwrap();
                    pts.iter()
                        .position(|p| same_point(p, z))
                        .expect("a parent point")
                })
                .collect();
            for &i in &s {
                covered[i] = true;
            }
            let t: Vec<usize> = (0..pr).filter(|i| !s.contains(i)).collect();
            let kk = |a: &[usize], b: &[usize]| {
                DMatrix::from_fn(a.len(), b.len(), |i, j| {
                    kern(&pts[a[i]], &pts[b[j]], &ones, 1.0)
                })
            };
            // M = [I; K_TS K_SS⁻¹] in the parent's order: α' = Mᵀα, Ω' = MᵀΩM.
            let proj = kk(&s, &s).try_inverse().unwrap() * kk(&s, &t); // K_SS⁻¹ K_ST
            let mut mm = DMatrix::zeros(pr, s.len());
            for (col, &i) in s.iter().enumerate() {
                mm[(i, col)] = 1.0;
            }
            for (row, &i) in t.iter().enumerate() {
                for col in 0..s.len() {
                    mm[(i, col)] = proj[(col, row)];
                }
            }
            let om = DMatrix::from_row_slice(pr, pr, &omega_p);
            let omega_c = mm.transpose() * om * &mm;
            let mut r = rng(seed + 100);
            for _ in 0..40 {
                let z = uniform(&mut r, dx, 2.0);
                let ks = DVector::from_iterator(
                    s.len(),
                    s.iter().map(|&i| kern(&z, &pts[i], &ones, 1.0)),
                );
                let (mean, var) = leaf_answer(&m, child, &z, dy);
                for j in 0..dy {
                    let a = DVector::from_iterator(pr, (0..pr).map(|i| alpha_p[i * dy + j]));
                    let want = ks.dot(&(mm.transpose() * a));
                    assert!(
                        close(mean[j], want, 1e-8, 1e-8),
                        "mean {} vs {want}",
                        mean[j]
                    );
                }
                let want_v = 1.0 + (ks.transpose() * &omega_c * &ks)[(0, 0)];
                assert!(close(var, want_v, 1e-8, 1e-8), "var {var} vs {want_v}");
            }
        }
        assert!(
            covered.iter().all(|&c| c),
            "every parent point went to a child"
        );
        m.check_invariants(1e-9).unwrap();
    }
}

#[test]
fn rebuilt_children_equal_the_exact_gp_on_their_own_points() {
    for (seed, dx, r_max) in [(4u64, 2usize, 12usize), (5, 4, 24)] {
        let dy = 2;
        let p = Params {
            nu: 0.0,
            child_init: ChildInit::Rebuild,
            ..split_params(dx, dy, r_max)
        };
        let mut m = Lsogp::new(p.check().unwrap());
        let fed = until_split(&mut m, seed, 2.0);
        assert!(m.finish_split());
        for child in 0..2 {
            let c = m.leaf(child).unwrap();
            let xs: Vec<Vec<f64>> = (0..c.len())
                .map(|i| c.point_metric(i).unwrap().to_vec())
                .collect();
            // The stored targets are the samples' own.
            let ys: Vec<Vec<f64>> = xs
                .iter()
                .map(|x| fed.iter().find(|f| same_point(&f.0, x)).unwrap().1.clone())
                .collect();
            assert_eq!(c.targets(), ys.concat());
            let gp = ExactGp::fit(&xs, &ys, &vec![1.0; dx], 1.0, &[0.0025; 2]);
            let mut r = rng(seed + 200);
            for _ in 0..40 {
                let z = uniform(&mut r, dx, 2.0);
                let (mean, var) = leaf_answer(&m, child, &z, dy);
                for (j, g) in gp.iter().enumerate() {
                    let (wm, wv) = g.predict(&z);
                    assert!(close(mean[j], wm, 1e-8, 1e-8), "mean {} vs {wm}", mean[j]);
                    assert!(close(var, wv, 1e-8, 1e-8), "var {var} vs {wv}");
                }
            }
        }
    }
}

#[test]
fn before_any_split_the_model_is_the_exact_gp() {
    let (dx, dy) = (3, 2);
    let p = Params {
        nu: 0.0,
        ..split_params(dx, dy, 60)
    };
    let mut m = Lsogp::new(p.check().unwrap());
    let mut r = rng(9);
    let (mut xs, mut ys) = (Vec::new(), Vec::new());
    for _ in 0..50 {
        let x = uniform(&mut r, dx, 2.0);
        let y = smooth(&x, dy);
        m.learn(&x, &y).unwrap();
        xs.push(x);
        ys.push(y);
    }
    let gp = ExactGp::fit(&xs, &ys, &vec![1.0; dx], 1.0, &[0.0025; 2]);
    let mut ws = Workspace::new(&m);
    for _ in 0..30 {
        let x = uniform(&mut r, dx, 2.0);
        let (mean, var) = predict(&m, &mut ws, &x);
        for (j, g) in gp.iter().enumerate() {
            let (wm, wv) = g.predict(&x);
            assert!(close(mean[j], wm, 1e-8, 1e-8));
            assert!(close(var[j], wv, 1e-8, 1e-8));
        }
    }
}

/// A grown split model (several levels of cuts).
fn grown(p: Params, seed: u64, n: usize) -> Lsogp {
    let mut m = Lsogp::new(p.check().unwrap());
    feed(&mut m, &mut rng(seed), n, 2.0, 0.02);
    m.finish_split();
    m
}

#[test]
fn blended_mean_is_continuous_across_every_cut() {
    for (seed, dx, dir) in [
        (11u64, 2usize, SplitDirection::Widest),
        (12, 4, SplitDirection::Principal),
        (13, 7, SplitDirection::Widest),
    ] {
        let p = Params {
            split_direction: dir,
            ..split_params(dx, 3, 12)
        };
        let m = grown(p, seed, 1500);
        let cuts = m.cuts();
        assert!(cuts.len() >= 5, "only {} cuts", cuts.len());
        let mut ws = Workspace::new(&m);
        let mut r = rng(seed + 1);
        let mut straddles = 0;
        for cut in &cuts {
            for edge in [-cut.half_width, 0.0, cut.half_width] {
                for _ in 0..20 {
                    // A random point moved onto the plane vᵀz = c + edge, then ±1e-9 along v.
                    let x = uniform(&mut r, dx, 2.0);
                    let s: f64 = cut.direction.iter().zip(&x).map(|(v, z)| v * z).sum();
                    let shift = cut.threshold + edge - s;
                    let on: Vec<f64> = x
                        .iter()
                        .zip(&cut.direction)
                        .map(|(z, v)| z + shift * v)
                        .collect();
                    let (a, b) = either_side(&on, &cut.direction);
                    let (ma, _) = predict(&m, &mut ws, &a);
                    let (mb, _) = predict(&m, &mut ws, &b);
                    for (p, q) in ma.iter().zip(&mb) {
                        assert!(
                            (p - q).abs() <= 1e-6 * (1.0 + p.abs()),
                            "jump {p} → {q} at a cut"
                        );
                    }
                    straddles += 1;
                }
            }
        }
        assert!(straddles >= 300);
    }
}

/// The points 1e-9 before and after `on` along `direction` (on either side of a cut).
fn either_side(on: &[f64], direction: &[f64]) -> (Vec<f64>, Vec<f64>) {
    let at = |t: f64| on.iter().zip(direction).map(|(z, v)| z + t * v).collect();
    (at(-1e-9), at(1e-9))
}

#[test]
fn nearest_jumps_at_a_cut_where_blend_does_not() {
    // The regression this topology's blend exists for: the routed leaf changes at s = 0.
    let m = grown(split_params(2, 1, 12), 21, 800);
    let mut near = m.clone();
    near.set_prediction(PredictionMode::Nearest).unwrap();
    let (mut wb, mut wn) = (Workspace::new(&m), Workspace::new(&near));
    let mut worst_near = 0.0f64;
    for cut in m.cuts() {
        let on: Vec<f64> = cut.direction.iter().map(|v| v * cut.threshold).collect();
        let (a, b) = either_side(&on, &cut.direction);
        let (na, nb) = (
            predict(&near, &mut wn, &a).0[0],
            predict(&near, &mut wn, &b).0[0],
        );
        let (ba, bb) = (predict(&m, &mut wb, &a).0[0], predict(&m, &mut wb, &b).0[0]);
        worst_near = worst_near.max((na - nb).abs());
        assert!((ba - bb).abs() <= 1e-6 * (1.0 + ba.abs()));
    }
    assert!(
        worst_near > 1e-6,
        "nearest was continuous everywhere ({worst_near})"
    );
}

#[test]
fn blend_gradients_match_finite_differences_everywhere() {
    for (seed, dx, no) in [(31u64, 3usize, vec![0.05]), (32, 7, vec![0.02, 0.04, 0.06])] {
        let p = Params {
            noise_std: no,
            ..split_params(dx, 3, 20)
        };
        let m = grown(p, seed, 1200);
        assert!(m.leaf_count() >= 4);
        let mut ws = Workspace::new(&m);
        let mut r = rng(seed + 7);
        let mut multi = 0;
        for _ in 0..80 {
            // No point is skipped: the blend is C¹ across every cut and overlap edge.
            let x = uniform(&mut r, dx, 1.8);
            multi += usize::from(m.experts(&x).unwrap().len() > 1);
            crate::gradients::assert_gradients_at(&m, &mut ws, &x, 1e-5, 1e-5);
        }
        assert!(
            multi >= 5,
            "only {multi} points were blended from several leaves"
        );
    }
}

#[test]
fn nearest_and_mixture_gradients_on_the_split_topology() {
    for mode in [PredictionMode::Nearest, PredictionMode::Mixture { k: 3 }] {
        let p = Params {
            prediction: mode,
            ..split_params(4, 3, 24)
        };
        crate::gradients::check(p, 41, 600);
    }
}

#[test]
fn snapshot_in_the_middle_of_a_split_round_trips_and_learns_identically() {
    for init in [ChildInit::Project, ChildInit::Rebuild] {
        let p = Params {
            child_init: init,
            noise_std: vec![0.01, 0.02, 0.03],
            ..split_params(4, 3, 30)
        };
        let mut m = Lsogp::new(p.check().unwrap());
        let mut r = rng(51);
        // Grow a few levels, then stop right after a split starts.
        feed(&mut m, &mut r, 400, 2.0, 0.02);
        until_split(&mut m, 52, 2.0);
        m.learn(&uniform(&mut r, 4, 2.0), &[0.1, 0.2, 0.3]).unwrap();
        assert!(
            m.split_in_progress(),
            "{init:?}: the split finished at once"
        );
        for restored in [
            Lsogp::from_bytes(&m.to_bytes()).unwrap(),
            Lsogp::from_json(&m.to_json()).unwrap(),
        ] {
            assert!(restored == m, "{init:?}: restored state differs");
            let (mut a, mut b) = (m.clone(), restored);
            let mut rr = rng(53);
            for _ in 0..300 {
                let x = uniform(&mut rr, 4, 2.0);
                let y = smooth(&x, 3);
                assert_eq!(a.learn(&x, &y).unwrap(), b.learn(&x, &y).unwrap());
            }
            assert!(a == b, "{init:?}: learning diverged after the restore");
            let (mut wa, mut wb) = (Workspace::new(&a), Workspace::new(&b));
            for _ in 0..50 {
                let x = uniform(&mut rr, 4, 2.0);
                let (ma, va) = predict(&a, &mut wa, &x);
                let (mb, vb) = predict(&b, &mut wb, &x);
                assert_eq!(
                    ma.iter().map(|v| v.to_bits()).collect::<Vec<_>>(),
                    mb.iter().map(|v| v.to_bits()).collect::<Vec<_>>()
                );
                assert_eq!(
                    va.iter().map(|v| v.to_bits()).collect::<Vec<_>>(),
                    vb.iter().map(|v| v.to_bits()).collect::<Vec<_>>()
                );
            }
        }
    }
}

#[test]
fn invariants_hold_over_a_sweep() {
    let mut seed = 60;
    for dx in [2usize, 4, 7] {
        for r_max in [6usize, 20, 50] {
            for (init, dir) in [
                (ChildInit::Project, SplitDirection::Widest),
                (ChildInit::Rebuild, SplitDirection::Principal),
            ] {
                seed += 1;
                let p = Params {
                    child_init: init,
                    split_direction: dir,
                    ..split_params(dx, 2, r_max)
                };
                let mut m = Lsogp::new(p.check().unwrap());
                let mut r = rng(seed);
                let mut splits = 0;
                for t in 0..1500 {
                    let x = uniform(&mut r, dx, 3.0);
                    let y = smooth(&x, 2);
                    splits += usize::from(m.learn(&x, &y).unwrap() == LearnOutcome::Split);
                    if t % 100 == 99 {
                        m.check_invariants(1e-9).unwrap();
                    }
                }
                m.finish_split();
                m.check_invariants(1e-9).unwrap();
                let st = m.stats();
                assert!(
                    splits > 0 && st.leaves >= 2,
                    "dx={dx} r_max={r_max}: no split"
                );
                assert_eq!(st.leaves, m.cuts().len() + 1);
                assert!(st.max_leaf_points <= r_max);
            }
        }
    }
}

#[test]
fn blend_on_the_papers_tree_answers_as_nearest() {
    let p = Params {
        topology: Topology::Tree,
        ..small_tree(3, 2, 15, 4)
    };
    let mut near = Lsogp::new(p.check().unwrap());
    feed(&mut near, &mut rng(71), 600, 2.0, 0.02);
    assert!(near.leaf_count() > 3);
    let mut blend = near.clone();
    blend.set_prediction(PredictionMode::Blend).unwrap();
    let (mut wn, mut wb) = (Workspace::new(&near), Workspace::new(&blend));
    let mut r = rng(72);
    for _ in 0..100 {
        let x = uniform(&mut r, 3, 2.0);
        let (a, b) = (predict(&near, &mut wn, &x), predict(&blend, &mut wb, &x));
        assert_eq!(a.0, b.0);
        assert_eq!(a.1, b.1);
    }
}

#[test]
fn where_one_leaf_answers_the_blend_is_that_leaf_bit_for_bit() {
    // Outside every overlap (and before any split) the blend is the routed leaf's answer and
    // Jacobian exactly, so a split tree with one leaf runs a closed loop as the paper's does.
    let blend = grown(split_params(3, 2, 20), 73, 800);
    assert!(blend.leaf_count() >= 4);
    let mut near = blend.clone();
    near.set_prediction(PredictionMode::Nearest).unwrap();
    let (mut wn, mut wb) = (Workspace::new(&near), Workspace::new(&blend));
    let mut r = rng(74);
    let (mut alone, mut out) = (
        0,
        [
            [vec![0.0; 2], vec![0.0; 2], vec![0.0; 6], vec![0.0; 6]],
            [vec![0.0; 2], vec![0.0; 2], vec![0.0; 6], vec![0.0; 6]],
        ],
    );
    for _ in 0..300 {
        let x = uniform(&mut r, 3, 2.0);
        if blend.experts(&x).unwrap().len() != 1 {
            continue;
        }
        alone += 1;
        for (m, ws, o) in [(&near, &mut wn, 0usize), (&blend, &mut wb, 1)] {
            let [a, b, c, d] = &mut out[o];
            m.jacobian(&x, ws, a, b, c, d).unwrap();
        }
        assert_eq!(out[0], out[1], "at {x:?}");
    }
    assert!(alone >= 50, "only {alone} points away from every overlap");
}

#[test]
fn a_leaf_being_split_answers_through_its_children_once_they_are_copied() {
    for rule in [PredictionMode::Blend, PredictionMode::Nearest] {
        let p = Params {
            prediction: rule,
            ..split_params(3, 1, 50)
        };
        let mut m = Lsogp::new(p.check().unwrap());
        until_split(&mut m, 61, 2.0);
        // A few calls complete the children's copy; the removals take many more.
        let mut r = rng(62);
        for _ in 0..4 {
            let x = uniform(&mut r, 3, 2.0);
            m.learn(&x, &smooth(&x, 1)).unwrap();
        }
        assert!(m.split_in_progress(), "{rule:?}: the split finished early");
        // The robot enters a new region: the full parent could only project the sample (it
        // barely moves the mean five length-scales from its points); a child adds it.
        let far = [6.0, 6.0, 6.0];
        let mut ws = Workspace::new(&m);
        let (before, _) = predict(&m, &mut ws, &far);
        m.learn(&far, &[1.0]).unwrap();
        assert!(m.split_in_progress());
        let (after, var) = predict(&m, &mut ws, &far);
        assert!(before[0].abs() < 0.05, "{rule:?}: {before:?}");
        assert!(
            (after[0] - 1.0).abs() < 0.05 && var[0] < 0.01,
            "{rule:?}: the sample learned mid-split is not answered: {after:?} ± {var:?}"
        );
        // Mid-build answers keep exact gradients, across the cut being built as well.
        for _ in 0..40 {
            let x = uniform(&mut r, 3, 1.8);
            crate::gradients::assert_gradients_at(&m, &mut ws, &x, 1e-5, 1e-5);
        }
    }
}

#[test]
fn a_leaf_being_rebuilt_answers_itself_until_its_children_are_installed() {
    // Rebuilt children start empty: until installed, the splitting leaf answers.
    let p = Params {
        child_init: ChildInit::Rebuild,
        ..split_params(3, 1, 50)
    };
    let mut m = Lsogp::new(p.check().unwrap());
    let fed = until_split(&mut m, 61, 2.0);
    let mut ws = Workspace::new(&m);
    let answers: Vec<(Vec<f64>, Vec<f64>)> = fed[..20]
        .iter()
        .map(|(x, _)| predict(&m, &mut ws, x))
        .collect();
    for rule in [PredictionMode::Blend, PredictionMode::Nearest] {
        m.set_prediction(rule).unwrap();
        let mut r = rng(63);
        let mut m2 = m.clone();
        for _ in 0..2 {
            let x = uniform(&mut r, 3, 2.0);
            m2.learn(&x, &smooth(&x, 1)).unwrap();
        }
        assert!(m2.split_in_progress());
        for ((x, _), (m0, v0)) in fed[..20].iter().zip(&answers) {
            // The parent only projected two samples since: its answers barely move (empty
            // children would answer the prior, variance 1).
            let (mu, var) = predict(&m2, &mut ws, x);
            assert!(
                (var[0] - v0[0]).abs() < 0.05 && (mu[0] - m0[0]).abs() < 0.1,
                "{rule:?}: {mu:?} ± {var:?}, before the split {m0:?} ± {v0:?}"
            );
            assert!(v0[0] < 0.5);
        }
    }
}

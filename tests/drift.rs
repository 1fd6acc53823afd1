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
    // The paper's tree, as this test was written for (its leaves keep their history).
    let p = Params {
        topology: lsogp::Topology::Tree,
        prediction: lsogp::PredictionMode::Nearest,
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

//! Choosing the subset the likelihood is computed on, and the seeded draws of the search.

use super::Subset;

/// splitmix64, for the subset and the perturbed starts (no random-number crate in the core).
pub(super) fn splitmix(state: &mut u64) -> u64 {
    *state = state.wrapping_add(0x9e37_79b9_7f4a_7c15);
    let mut z = *state;
    z = (z ^ (z >> 30)).wrapping_mul(0xbf58_476d_1ce4_e5b9);
    z = (z ^ (z >> 27)).wrapping_mul(0x94d0_49bb_1331_11eb);
    z ^ (z >> 31)
}

pub(super) fn uniform(state: &mut u64) -> f64 {
    (splitmix(state) >> 11) as f64 / (1u64 << 53) as f64
}

pub(super) fn mean_var(v: impl Iterator<Item = f64> + Clone) -> (f64, f64) {
    let n = v.clone().count().max(1) as f64;
    let m = v.clone().sum::<f64>() / n;
    (m, v.map(|a| (a - m) * (a - m)).sum::<f64>() / n)
}

/// The indices of the subset (all of them when there are at most `max` samples).
pub(super) fn choose(x: &[Vec<f64>], max: usize, how: Subset) -> Vec<usize> {
    // Also with `n <= max` the order is the draw's: the coarse stage takes a prefix, which
    // must not be the first samples in arrival order (one stretch of a trajectory).
    let n = x.len();
    let max = max.min(n);
    if n == 0 {
        return Vec::new();
    }
    match how {
        Subset::Random { seed } => {
            // A partial Fisher–Yates shuffle.
            let mut idx: Vec<usize> = (0..n).collect();
            let mut s = seed;
            for i in 0..max {
                let j = i + (splitmix(&mut s) % (n - i) as u64) as usize;
                idx.swap(i, j);
            }
            idx.truncate(max);
            idx
        }
        Subset::Farthest => {
            let dx = x[0].len();
            let scale: Vec<f64> = (0..dx)
                .map(|d| mean_var(x.iter().map(|r| r[d])).1.sqrt().max(1e-12))
                .collect();
            let dist = |a: &[f64], b: &[f64]| -> f64 {
                (0..dx).map(|d| ((a[d] - b[d]) / scale[d]).powi(2)).sum()
            };
            if max == 0 {
                return Vec::new();
            }
            let mut chosen = vec![0usize];
            let mut near: Vec<f64> = x.iter().map(|r| dist(r, &x[0])).collect();
            // A chosen point is never chosen again (duplicates of it stay at distance 0).
            near[0] = f64::NEG_INFINITY;
            while chosen.len() < max {
                let (far, _) =
                    near.iter()
                        .enumerate()
                        .fold((0, -1.0), |b, (i, &v)| if v > b.1 { (i, v) } else { b });
                chosen.push(far);
                for (i, r) in x.iter().enumerate() {
                    near[i] = near[i].min(dist(r, &x[far]));
                }
                near[far] = f64::NEG_INFINITY;
            }
            chosen
        }
    }
}

//! Criterion micro-benchmarks of the learner's kernels at r_max = 50, 100, 200, 400
//! (d_x = 7, d_y = 3, one shared Ω):
//! - `learn/add_remove`: one SOGP held at R = r_max fed independent uniform joint vectors, so
//!   every sample is added and a point removed (the expensive path);
//! - `learn/project`: the same model fed samples near its basis points, so they are projected;
//! - `predict`, `jacobian`: one full leaf, `Nearest`;
//! - `rebuild`: a from-scratch `Q = K⁻¹` of a full leaf (O(R³), what the amortised repair
//!   spreads over many updates);
//! - `linalg/*`: the hand-written symmetric matrix-vector product and rank-1 update against
//!   nalgebra's symmetric `sygemv`/`syger` and faer (its dense product, having no symmetric
//!   one, and its lower-triangular rank-1 update) at the same sizes: the hand-written loops
//!   stay only where they measure faster.

use criterion::{criterion_group, criterion_main, BenchmarkId, Criterion};
use lsogp::{Lsogp, Params, Topology, Workspace};
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use std::hint::black_box;

const SIZES: [usize; 4] = [50, 100, 200, 400];

fn arm_like(q: &[f64]) -> [f64; 3] {
    let s: f64 = q.iter().sum();
    [
        q[0].cos() + 0.5 * (q[0] + q[1]).cos() + 0.2 * s.cos(),
        q[0].sin() + 0.5 * (q[0] + q[1]).sin() + 0.2 * s.sin(),
        0.3 * (q[2] - q[3]).sin() + 0.1 * (q[4] * q[5] - q[6]).cos(),
    ]
}

fn full_model(r_max: usize, rng: &mut ChaCha8Rng) -> Lsogp {
    let p = Params {
        topology: Topology::Single,
        r_max,
        ..Params::arm()
    };
    #[allow(clippy::unwrap_used)]
    let mut m = Lsogp::new(p.check().unwrap());
    while m.basis_points() < r_max {
        let q: Vec<f64> = (0..7).map(|_| rng.random_range(-3.0..3.0)).collect();
        #[allow(clippy::unwrap_used)]
        m.learn(&q, &arm_like(&q)).unwrap();
    }
    m
}

fn learn(c: &mut Criterion) {
    let mut g = c.benchmark_group("learn");
    for &r in &SIZES {
        let mut rng = ChaCha8Rng::seed_from_u64(r as u64);
        let mut m = full_model(r, &mut rng);
        let fresh: Vec<Vec<f64>> = (0..4096)
            .map(|_| (0..7).map(|_| rng.random_range(-3.0..3.0)).collect())
            .collect();
        let mut i = 0;
        g.bench_with_input(BenchmarkId::new("add_remove", r), &r, |b, _| {
            b.iter(|| {
                let q = &fresh[i % fresh.len()];
                i += 1;
                black_box(m.learn(q, &arm_like(q)).ok());
            })
        });
        let near: Vec<Vec<f64>> = (0..4096)
            .map(|k| {
                // With P = I (the arm preset) metric coordinates are the raw inputs.
                let leaf = m
                    .leaf(0)
                    .and_then(|l| l.point_metric(k % l.len()).map(<[f64]>::to_vec));
                let base = leaf.unwrap_or_else(|| vec![0.0; 7]);
                base.iter()
                    .map(|v| v + rng.random_range(-1e-3..1e-3))
                    .collect()
            })
            .collect();
        let mut j = 0;
        g.bench_with_input(BenchmarkId::new("project", r), &r, |b, _| {
            b.iter(|| {
                let q = &near[j % near.len()];
                j += 1;
                black_box(m.learn(q, &arm_like(q)).ok());
            })
        });
    }
    g.finish();
}

fn query(c: &mut Criterion) {
    let mut g = c.benchmark_group("query");
    for &r in &SIZES {
        let mut rng = ChaCha8Rng::seed_from_u64(100 + r as u64);
        let m = full_model(r, &mut rng);
        let mut ws = Workspace::new(&m);
        let x: Vec<f64> = (0..7).map(|_| rng.random_range(-1.0..1.0)).collect();
        let (mut mean, mut var, mut jac, mut vg) = ([0.0; 3], [0.0; 3], [0.0; 21], [0.0; 21]);
        g.bench_with_input(BenchmarkId::new("predict", r), &r, |b, _| {
            b.iter(|| black_box(m.predict(&x, &mut ws, &mut mean, &mut var).ok()))
        });
        g.bench_with_input(BenchmarkId::new("jacobian", r), &r, |b, _| {
            b.iter(|| {
                black_box(
                    m.jacobian(&x, &mut ws, &mut mean, &mut var, &mut jac, &mut vg)
                        .ok(),
                )
            })
        });
        let mut mm = m.clone();
        g.bench_with_input(BenchmarkId::new("rebuild", r), &r, |b, _| {
            b.iter(|| black_box(mm.rebuild()))
        });
    }
    g.finish();
}

fn linalg(c: &mut Criterion) {
    use lsogp::__bench::{dot, symv, syr};
    let mut g = c.benchmark_group("linalg");
    for &n in &SIZES {
        let stride = n + 1;
        let m: Vec<f64> = (0..stride * stride)
            .map(|k| (k as f64 * 0.37).sin())
            .collect();
        let v: Vec<f64> = (0..n).map(|k| (k as f64 * 0.11).cos()).collect();
        let mut out = vec![0.0; n];
        let w: Vec<f64> = (0..n).map(|k| (k as f64 * 0.21).sin()).collect();
        g.bench_with_input(BenchmarkId::new("dot", n), &n, |b, _| {
            b.iter(|| dot(black_box(&w), black_box(&v)))
        });
        g.bench_with_input(BenchmarkId::new("symv_lower", n), &n, |b, _| {
            b.iter(|| symv(black_box(&m), stride, n, black_box(&v), &mut out))
        });
        let mut mm = m.clone();
        g.bench_with_input(BenchmarkId::new("syr_lower", n), &n, |b, _| {
            b.iter(|| syr(black_box(&mut mm), stride, n, 1e-9, black_box(&v)))
        });
        // The same lower triangle as a square matrix (the upper half is never read by the
        // symmetric calls).
        let dm = nalgebra::DMatrix::from_fn(n, n, |i, j| m[i * stride + j.min(i)]);
        let dv = nalgebra::DVector::from_column_slice(&v);
        let mut dout = nalgebra::DVector::zeros(n);
        g.bench_with_input(BenchmarkId::new("nalgebra_sygemv", n), &n, |b, _| {
            b.iter(|| dout.sygemv(1.0, black_box(&dm), black_box(&dv), 0.0))
        });
        let mut dm2 = dm.clone();
        g.bench_with_input(BenchmarkId::new("nalgebra_syger", n), &n, |b, _| {
            b.iter(|| dm2.syger(1e-9, black_box(&dv), black_box(&dv), 1.0))
        });
        // faer has no symmetric matrix-vector product: its dense one, and its rank-1 update
        // of the lower triangle.
        let fm = faer::Mat::<f64>::from_fn(n, n, |i, j| m[i * stride + j.min(i)]);
        let fv = faer::Mat::<f64>::from_fn(n, 1, |i, _| v[i]);
        let mut fout = faer::Mat::<f64>::zeros(n, 1);
        g.bench_with_input(BenchmarkId::new("faer_gemv", n), &n, |b, _| {
            b.iter(|| {
                faer::linalg::matmul::matmul(
                    fout.as_mut(),
                    faer::Accum::Replace,
                    black_box(&fm).as_ref(),
                    black_box(&fv).as_ref(),
                    1.0,
                    faer::Par::Seq,
                )
            })
        });
        let mut fm2 = fm.clone();
        g.bench_with_input(BenchmarkId::new("faer_syr", n), &n, |b, _| {
            b.iter(|| {
                use faer::linalg::matmul::triangular::{matmul, BlockStructure};
                matmul(
                    fm2.as_mut(),
                    BlockStructure::TriangularLower,
                    faer::Accum::Add,
                    black_box(&fv).as_ref(),
                    BlockStructure::Rectangular,
                    black_box(&fv).transpose(),
                    BlockStructure::Rectangular,
                    1e-9,
                    faer::Par::Seq,
                )
            })
        });
    }
    g.finish();
}

criterion_group!(benches, learn, query, linalg);
criterion_main!(benches);

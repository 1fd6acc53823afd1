//! Small dense kernels over contiguous row-major storage.
//!
//! Why hand-written loops and not a linear-algebra crate: every per-sample operation is a
//! matrix-vector product or a symmetric rank-1/rank-2 update on an `R × R` block with `R ≤ 400`,
//! stored with a row stride equal to the leaf's capacity so that a leaf can grow without
//! re-laying out. These loops are written so the compiler vectorises them (reductions use eight
//! independent accumulators, since a plain float sum is a serial dependency chain), and the
//! summation order is fixed, so the same inputs give the same bits in every process: the IPC
//! service's answers equal the in-process model's bit for bit. The criterion benchmark
//! `bench/benches/kernels.rs` compares them with nalgebra at R = 50…400.
//!
//! The symmetric matrices (`Q`, `Ω`) are stored as their lower triangle only (BLAS `symv`,
//! `syr`, `syr2` on a square buffer): they are symmetric by construction, and every update
//! writes half the entries, which halves the memory traffic of the per-sample passes.

/// Define a kernel compiled twice, for AVX2 and for the baseline (SSE2), chosen at run time.
/// Every kernel here is elementwise or reduces in a fixed order of independent accumulators,
/// and Rust never contracts `a*b+c` into an FMA, so both versions return the same bits: the
/// choice changes speed, never results. (An AVX-512 version measured no faster: these loops
/// run at L2 bandwidth.)
macro_rules! dispatch {
    ($(#[$doc:meta])* $name:ident ( $($arg:ident : $ty:ty),* ) -> $ret:ty = $imp:ident) => {
        $(#[$doc])*
        #[inline]
        pub fn $name($($arg: $ty),*) -> $ret {
            #[cfg(target_arch = "x86_64")]
            {
                #[target_feature(enable = "avx2")]
                fn mid($($arg: $ty),*) -> $ret {
                    $imp($($arg),*)
                }
                if std::arch::is_x86_feature_detected!("avx2") {
                    // SAFETY: the CPU supports AVX2 (checked just above).
                    return unsafe { mid($($arg),*) };
                }
            }
            $imp($($arg),*)
        }
    };
}

/// Dot product over `min(a.len(), b.len())` entries (see `dot_impl` for the order).
#[inline]
pub fn dot(a: &[f64], b: &[f64]) -> f64 {
    #[cfg(target_arch = "x86_64")]
    if std::arch::is_x86_feature_detected!("avx2") {
        // SAFETY: the CPU supports AVX2 (checked just above).
        return unsafe { dot_avx2(a, b) };
    }
    dot_impl(a, b)
}
/// `out = M v`, `M` symmetric stored as its lower triangle (see `symv_impl`).
#[inline]
pub fn symv(m: &[f64], stride: usize, n: usize, v: &[f64], out: &mut [f64]) {
    #[cfg(target_arch = "x86_64")]
    if std::arch::is_x86_feature_detected!("avx2") {
        // SAFETY: the CPU supports AVX2 (checked just above).
        return unsafe { symv_avx2(m, stride, n, v, out) };
    }
    symv_impl(m, stride, n, v, out)
}

/// `symv_impl` with AVX2 intrinsics, following its order exactly (so the same bits).
#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx2")]
fn symv_avx2(m: &[f64], stride: usize, n: usize, v: &[f64], out: &mut [f64]) {
    use std::arch::x86_64::*;
    let (v, out) = (&v[..n], &mut out[..n]);
    out.fill(0.0);
    let nb = n - n % 4;
    let mut i = 0;
    while i < nb {
        let rows: [&[f64]; 4] =
            [0, 1, 2, 3].map(|b| &m[(i + b) * stride..(i + b) * stride + i + b + 1]);
        let vb = [v[i], v[i + 1], v[i + 2], v[i + 3]];
        let bc = vb.map(|x| _mm256_set1_pd(x));
        let pr = rows.map(|r| r.as_ptr());
        let (pv, po) = (v.as_ptr(), out.as_mut_ptr());
        let mut acc = [[_mm256_setzero_pd(); 2]; 4];
        let i8 = i - i % 8;
        let mut j = 0;
        // SAFETY (loads/stores in both loops): j + 4 ≤ i (or j + 8 ≤ i8 ≤ i), every row has
        // ≥ i + 1 entries, v and out have n > i; out does not alias the rows or v.
        while j < i8 {
            for h in 0..2 {
                let o = j + 4 * h;
                unsafe {
                    let vv = _mm256_loadu_pd(pv.add(o));
                    let x = [0, 1, 2, 3].map(|b| _mm256_loadu_pd(pr[b].add(o)));
                    for b in 0..4 {
                        acc[b][h] = _mm256_add_pd(acc[b][h], _mm256_mul_pd(x[b], vv));
                    }
                    let p01 = _mm256_add_pd(_mm256_mul_pd(x[0], bc[0]), _mm256_mul_pd(x[1], bc[1]));
                    let p23 = _mm256_add_pd(_mm256_mul_pd(x[2], bc[2]), _mm256_mul_pd(x[3], bc[3]));
                    let z = _mm256_loadu_pd(po.add(o));
                    _mm256_storeu_pd(po.add(o), _mm256_add_pd(z, _mm256_add_pd(p01, p23)));
                }
            }
            j += 8;
        }
        if j < i {
            // i is a multiple of 4, so exactly 4 remain: axpy as a vector, dot tail scalar.
            unsafe {
                let x = [0, 1, 2, 3].map(|b| _mm256_loadu_pd(pr[b].add(j)));
                let p01 = _mm256_add_pd(_mm256_mul_pd(x[0], bc[0]), _mm256_mul_pd(x[1], bc[1]));
                let p23 = _mm256_add_pd(_mm256_mul_pd(x[2], bc[2]), _mm256_mul_pd(x[3], bc[3]));
                let z = _mm256_loadu_pd(po.add(j));
                _mm256_storeu_pd(po.add(j), _mm256_add_pd(z, _mm256_add_pd(p01, p23)));
            }
        }
        let mut d = [0.0f64; 4];
        for b in 0..4 {
            let t = _mm256_add_pd(acc[b][0], acc[b][1]);
            let mut q = [0.0f64; 4];
            // SAFETY: `q` has room for 4 f64.
            unsafe { _mm256_storeu_pd(q.as_mut_ptr(), t) };
            let mut tail = 0.0;
            for jj in i8..i {
                tail += rows[b][jj] * v[jj];
            }
            d[b] = ((q[0] + q[1]) + (q[2] + q[3])) + tail;
        }
        symv_block_finish(i, &rows, &vb, &mut d, v, out);
        i += 4;
    }
    symv_rest_rows(m, stride, nb, n, v, out);
}

dispatch!(
    /// `M += a·u uᵀ` on the lower triangle (see `syr_impl`).
    syr(m: &mut [f64], stride: usize, n: usize, a: f64, u: &[f64]) -> () = syr_impl
);
dispatch!(
    /// `M += u tᵀ + t uᵀ` on the lower triangle (see `syr2_impl`).
    syr2(m: &mut [f64], stride: usize, n: usize, u: &[f64], t: &[f64]) -> () = syr2_impl
);

/// `dot_impl` with AVX2 intrinsics: the same 32 lanes (eight 4-wide registers, lane `l` in
/// register `l / 4`), the same 8-lane stage and tail, the same reduction tree, so the same
/// bits. (LLVM does not vectorise the portable version's lane array well.)
#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx2")]
fn dot_avx2(a: &[f64], b: &[f64]) -> f64 {
    use std::arch::x86_64::*;
    let n = a.len().min(b.len());
    let (a, b) = (&a[..n], &b[..n]);
    let n32 = n - n % 32;
    let rest = n - n32;
    let n8 = n32 + (rest - rest % 8);
    let mut r = [_mm256_setzero_pd(); 8];
    let (pa, pb) = (a.as_ptr(), b.as_ptr());
    let mut i = 0;
    while i < n32 {
        for (k, acc) in r.iter_mut().enumerate() {
            // SAFETY: i + 4k + 4 ≤ n32 ≤ n, so both 4-element loads are in bounds.
            let (x, y) = unsafe {
                (
                    _mm256_loadu_pd(pa.add(i + 4 * k)),
                    _mm256_loadu_pd(pb.add(i + 4 * k)),
                )
            };
            *acc = _mm256_add_pd(*acc, _mm256_mul_pd(x, y));
        }
        i += 32;
    }
    while i < n8 {
        for (k, acc) in r.iter_mut().take(2).enumerate() {
            // SAFETY: i + 4k + 4 ≤ n8 ≤ n.
            let (x, y) = unsafe {
                (
                    _mm256_loadu_pd(pa.add(i + 4 * k)),
                    _mm256_loadu_pd(pb.add(i + 4 * k)),
                )
            };
            *acc = _mm256_add_pd(*acc, _mm256_mul_pd(x, y));
        }
        i += 8;
    }
    let mut tail = 0.0;
    for (x, y) in a[n8..].iter().zip(&b[n8..]) {
        tail += x * y;
    }
    // s8[k] = (acc[k] + acc[k+8]) + (acc[k+16] + acc[k+24]): lanes 0–3 and 4–7.
    let lo = _mm256_add_pd(_mm256_add_pd(r[0], r[2]), _mm256_add_pd(r[4], r[6]));
    let hi = _mm256_add_pd(_mm256_add_pd(r[1], r[3]), _mm256_add_pd(r[5], r[7]));
    let t = _mm256_add_pd(lo, hi); // [s0+s4, s1+s5, s2+s6, s3+s7]
    let mut v = [0.0f64; 4];
    // SAFETY: `v` has room for 4 f64.
    unsafe { _mm256_storeu_pd(v.as_mut_ptr(), t) };
    ((v[0] + v[1]) + (v[2] + v[3])) + tail
}

/// Dot product over `min(a.len(), b.len())` entries with 32 independent accumulators (then
/// 8, then a scalar tail), in a fixed order. A float sum is a serial dependency chain that the
/// compiler may not reorder; 32 lanes keep enough additions in flight to hide their latency.
#[inline(always)]
fn dot_impl(a: &[f64], b: &[f64]) -> f64 {
    let n = a.len().min(b.len());
    let (a, b) = (&a[..n], &b[..n]);
    let mut acc = [[0.0f64; 8]; 4];
    let (a32, a_rest) = a.split_at(n - n % 32);
    let (b32, b_rest) = b.split_at(n - n % 32);
    for (x, y) in a32.chunks_exact(32).zip(b32.chunks_exact(32)) {
        for (l, lane) in acc.iter_mut().enumerate() {
            let xs: &[f64; 8] = x[l * 8..l * 8 + 8].try_into().unwrap_or(&[0.0; 8]);
            let ys: &[f64; 8] = y[l * 8..l * 8 + 8].try_into().unwrap_or(&[0.0; 8]);
            *lane = add8(*lane, mul8(*xs, *ys));
        }
    }
    let m8 = a_rest.len() - a_rest.len() % 8;
    for (x, y) in a_rest[..m8]
        .chunks_exact(8)
        .zip(b_rest[..m8].chunks_exact(8))
    {
        let xs: &[f64; 8] = x.try_into().unwrap_or(&[0.0; 8]);
        let ys: &[f64; 8] = y.try_into().unwrap_or(&[0.0; 8]);
        acc[0] = add8(acc[0], mul8(*xs, *ys));
    }
    let mut tail = 0.0;
    for (x, y) in a_rest[m8..].iter().zip(&b_rest[m8..]) {
        tail += x * y;
    }
    let s = add8(add8(acc[0], acc[1]), add8(acc[2], acc[3]));
    ((s[0] + s[4]) + (s[1] + s[5])) + ((s[2] + s[6]) + (s[3] + s[7])) + tail
}

#[inline(always)]
fn add8(a: [f64; 8], b: [f64; 8]) -> [f64; 8] {
    let mut r = [0.0; 8];
    for k in 0..8 {
        r[k] = a[k] + b[k];
    }
    r
}

#[inline(always)]
fn mul8(a: [f64; 8], b: [f64; 8]) -> [f64; 8] {
    let mut r = [0.0; 8];
    for k in 0..8 {
        r[k] = a[k] * b[k];
    }
    r
}

/// The larger of `m` and `x`, propagating NaN (unlike `f64::max`, which drops it), so a
/// non-finite residual or drift is never reported as zero.
#[inline]
pub fn nan_max(m: f64, x: f64) -> f64 {
    if x > m || x.is_nan() || m.is_nan() {
        if m.is_nan() {
            m
        } else {
            x
        }
    } else {
        m
    }
}

/// Squared Euclidean distance.
#[inline]
pub fn sqdist(a: &[f64], b: &[f64]) -> f64 {
    let mut s = 0.0;
    for (x, y) in a.iter().zip(b) {
        let d = x - y;
        s += d * d;
    }
    s
}

/// Dot product in the order [`symv`] uses: 8 lanes (`j mod 8`) over whole chunks of 8, a
/// sequential scalar tail, then `((l0+l4)+(l1+l5)) + ((l2+l6)+(l3+l7)) + tail`.
#[inline(always)]
fn dot8_impl(a: &[f64], b: &[f64]) -> f64 {
    let n = a.len().min(b.len());
    let n8 = n - n % 8;
    let mut acc = [0.0f64; 8];
    for (x, y) in a[..n8].chunks_exact(8).zip(b[..n8].chunks_exact(8)) {
        for k in 0..8 {
            acc[k] += x[k] * y[k];
        }
    }
    let mut tail = 0.0;
    for (x, y) in a[n8..n].iter().zip(&b[n8..n]) {
        tail += x * y;
    }
    ((acc[0] + acc[4]) + (acc[1] + acc[5])) + ((acc[2] + acc[6]) + (acc[3] + acc[7])) + tail
}

/// Step 2 of [`symv`]'s block order for rows `i..i+4`: the in-block triangle, then each row's
/// own entry `out[r] += d_b + M[r][r] v[r]`.
#[inline(always)]
fn symv_block_finish(
    i: usize,
    rows: &[&[f64]; 4],
    vb: &[f64; 4],
    d: &mut [f64; 4],
    v: &[f64],
    out: &mut [f64],
) {
    for b in 0..4 {
        let r = i + b;
        for j in i..r {
            d[b] += rows[b][j] * v[j];
            out[j] += rows[b][j] * vb[b];
        }
        out[r] += d[b] + rows[b][r] * vb[b];
    }
}

/// The rows of [`symv`] after the last whole block of four, one at a time.
#[inline(always)]
fn symv_rest_rows(m: &[f64], stride: usize, nb: usize, n: usize, v: &[f64], out: &mut [f64]) {
    for r in nb..n {
        let row = &m[r * stride..r * stride + r + 1];
        let vr = v[r];
        for j in 0..r {
            out[j] += row[j] * vr;
        }
        out[r] += dot8_impl(&row[..r], &v[..r]) + row[r] * vr;
    }
}

/// `out = M v` for the symmetric leading `n × n` block of `m` stored as its lower triangle
/// (row `i` holds `M[i][0..=i]`, row stride `stride`).
///
/// Rows are taken four at a time so that each `out[j]` below the block is loaded and stored
/// once per four rows: for a block of rows `i..i+4`,
/// 1. `out[j] += (M[i][j]v[i] + M[i+1][j]v[i+1]) + (M[i+2][j]v[i+2] + M[i+3][j]v[i+3])` for
///    `j < i`, and `d_b = dot8(M[i+b][..i], v[..i])`;
/// 2. for each row `r = i+b` in order: for `j` in `i..r`, `d_b += M[r][j]v[j]` and
///    `out[j] += M[r][j]v[r]`; then `out[r] += d_b + M[r][r]v[r]`.
///
/// Rows left after the last whole block go one at a time: `out[j] += M[r][j]v[r]` for `j < r`,
/// then `out[r] += dot8(M[r][..r], v[..r]) + M[r][r]v[r]`. This order is the definition; the
/// AVX2 version follows it exactly.
#[inline(always)]
fn symv_impl(m: &[f64], stride: usize, n: usize, v: &[f64], out: &mut [f64]) {
    let (v, out) = (&v[..n], &mut out[..n]);
    out.fill(0.0);
    let nb = n - n % 4;
    let mut i = 0;
    while i < nb {
        let rows: [&[f64]; 4] =
            [0, 1, 2, 3].map(|b| &m[(i + b) * stride..(i + b) * stride + i + b + 1]);
        let vb = [v[i], v[i + 1], v[i + 2], v[i + 3]];
        for j in 0..i {
            out[j] += (rows[0][j] * vb[0] + rows[1][j] * vb[1])
                + (rows[2][j] * vb[2] + rows[3][j] * vb[3]);
        }
        let mut d = [0.0f64; 4];
        for b in 0..4 {
            d[b] = dot8_impl(&rows[b][..i], &v[..i]);
        }
        symv_block_finish(i, &rows, &vb, &mut d, v, out);
        i += 4;
    }
    symv_rest_rows(m, stride, nb, n, v, out);
}

/// `M += a·u uᵀ` on the lower triangle of the leading `n × n` block.
#[inline(always)]
fn syr_impl(m: &mut [f64], stride: usize, n: usize, a: f64, u: &[f64]) {
    let u = &u[..n];
    for (i, &ui) in u.iter().enumerate() {
        let aui = a * ui;
        let row = &mut m[i * stride..i * stride + i + 1];
        for (mij, &uj) in row.iter_mut().zip(u) {
            *mij += aui * uj;
        }
    }
}

/// `M += u tᵀ + t uᵀ` on the lower triangle of the leading `n × n` block.
#[inline(always)]
fn syr2_impl(m: &mut [f64], stride: usize, n: usize, u: &[f64], t: &[f64]) {
    let (u, t) = (&u[..n], &t[..n]);
    for i in 0..n {
        let (ui, ti) = (u[i], t[i]);
        let row = &mut m[i * stride..i * stride + i + 1];
        for ((mij, &uj), &tj) in row.iter_mut().zip(u).zip(t) {
            *mij += ui * tj + ti * uj;
        }
    }
}

/// Symmetric permutation swapping indices `i` and `j` of the symmetric leading `n × n`
/// block stored as its lower triangle, `O(n)`.
#[inline]
pub fn sym_swap(m: &mut [f64], stride: usize, n: usize, i: usize, j: usize) {
    let (i, l) = (i.min(j), i.max(j));
    if i == l {
        return;
    }
    let at = |a: usize, b: usize| a * stride + b;
    for b in 0..i {
        m.swap(at(i, b), at(l, b));
    }
    m.swap(at(i, i), at(l, l));
    for b in (i + 1)..l {
        m.swap(at(b, i), at(l, b));
    }
    for b in (l + 1)..n {
        m.swap(at(b, i), at(b, l));
    }
}

/// Copy the symmetric leading `n × n` block stored as a lower triangle out as a full compact
/// `n × n` row-major matrix.
pub fn sym_full(m: &[f64], stride: usize, n: usize) -> Vec<f64> {
    let mut out = vec![0.0; n * n];
    for i in 0..n {
        for j in 0..=i {
            let v = m[i * stride + j];
            out[i * n + j] = v;
            out[j * n + i] = v;
        }
    }
    out
}

/// One step of the Cholesky factorisation `A = L Lᵀ` (Cholesky–Crout): column `j` of `L`
/// (compact `n × n`, row-major, columns `0..j` done), from `a(i) = A[i][j]` for `i ≥ j`.
/// Returns `false` if the pivot is not positive (`A` is not numerically positive definite).
/// [`spd_inverse`] runs the three steps over every row at once; the amortised repair
/// (`src/repair.rs`) runs them a few rows per update, so the two give the same bits.
pub fn cholesky_column(l: &mut [f64], n: usize, j: usize, a: impl Fn(usize) -> f64) -> bool {
    let d = a(j) - dot(&l[j * n..j * n + j], &l[j * n..j * n + j]);
    if d.is_nan() || d <= 0.0 {
        return false;
    }
    let ljj = d.sqrt();
    l[j * n + j] = ljj;
    for i in (j + 1)..n {
        let (head, tail) = l.split_at_mut(i * n);
        let v = a(i) - dot(&tail[..j], &head[j * n..j * n + j]);
        tail[j] = v / ljj;
    }
    true
}

/// Row `i` of `X = L⁻¹` for lower-triangular `L` (compact `n × n`), from the rows before it:
/// `X[i][..=i] = (e_i − Σ_{k<i} L[i][k] X[k][..=k]) / L[i][i]`.
pub fn invert_lower_row(l: &[f64], x: &mut [f64], n: usize, i: usize) {
    let (done, rest) = x.split_at_mut(i * n);
    let row = &mut rest[..n];
    row[..=i].fill(0.0);
    row[i] = 1.0;
    for k in 0..i {
        let lik = l[i * n + k];
        let xk = &done[k * n..k * n + k + 1];
        for (a, &b) in row[..=k].iter_mut().zip(xk) {
            *a -= lik * b;
        }
    }
    let inv = 1.0 / l[i * n + i];
    for a in &mut row[..=i] {
        *a *= inv;
    }
}

/// The lower row `i` of `XᵀX` for lower-triangular `X` (compact `n × n`) into `q[..=i]`:
/// `q[j] = Σ_{k ≥ i} X[k][i] X[k][j]`, `j ≤ i`.
pub fn gram_lower_row(x: &[f64], n: usize, i: usize, q: &mut [f64]) {
    let qi = &mut q[..=i];
    qi.fill(0.0);
    for k in i..n {
        let xki = x[k * n + i];
        for (a, &b) in qi.iter_mut().zip(&x[k * n..k * n + i + 1]) {
            *a += xki * b;
        }
    }
}

/// Invert the symmetric positive-definite leading `n × n` block of `a` into `out` (same
/// stride, both triangles) by Cholesky: [`cholesky_column`], [`invert_lower_row`] and
/// [`gram_lower_row`] over every row, with `l` and `x` (at least `n²` each) as scratch.
/// `O(n³)`. Returns the index of the first non-positive pivot if `a` is not numerically
/// positive definite.
pub fn spd_inverse(
    a: &[f64],
    stride: usize,
    n: usize,
    out: &mut [f64],
    l: &mut [f64],
    x: &mut [f64],
) -> Result<(), usize> {
    for j in 0..n {
        if !cholesky_column(l, n, j, |i| a[i * stride + j]) {
            return Err(j);
        }
    }
    for i in 0..n {
        invert_lower_row(l, x, n, i);
    }
    for i in 0..n {
        gram_lower_row(x, n, i, &mut out[i * stride..]);
        for j in 0..i {
            out[j * stride + i] = out[i * stride + j];
        }
    }
    Ok(())
}

#[cfg(test)]
mod unit {
    use super::*;

    #[test]
    fn dot_versions_agree_bit_for_bit() {
        for n in 0..300 {
            let a: Vec<f64> = (0..n).map(|i| (i as f64 * 0.37).sin() * 1e3).collect();
            let b: Vec<f64> = (0..n).map(|i| (i as f64 * 0.11).cos() / 7.0).collect();
            let portable = dot_impl(&a, &b);
            assert_eq!(dot(&a, &b).to_bits(), portable.to_bits(), "n = {n}");
            #[cfg(target_arch = "x86_64")]
            if std::arch::is_x86_feature_detected!("avx2") {
                // SAFETY: AVX2 is available (checked just above).
                assert_eq!(
                    unsafe { dot_avx2(&a, &b) }.to_bits(),
                    portable.to_bits(),
                    "n = {n}"
                );
            }
        }
    }

    #[test]
    fn symv_versions_agree_bit_for_bit() {
        for n in (0..70).chain([100, 127, 128, 129, 201, 400]) {
            let stride = n + 3;
            let m: Vec<f64> = (0..stride * stride)
                .map(|k| (k as f64 * 0.37).sin())
                .collect();
            let v: Vec<f64> = (0..n).map(|k| (k as f64 * 0.11).cos()).collect();
            let (mut a, mut b) = (vec![0.0; n], vec![0.0; n]);
            symv_impl(&m, stride, n, &v, &mut a);
            symv(&m, stride, n, &v, &mut b);
            let bits = |x: &[f64]| x.iter().map(|v| v.to_bits()).collect::<Vec<_>>();
            assert_eq!(bits(&a), bits(&b), "n = {n}");
        }
    }

    #[test]
    fn dot_matches_naive() {
        for n in 0..40 {
            let a: Vec<f64> = (0..n).map(|i| (i as f64 * 0.37).sin()).collect();
            let b: Vec<f64> = (0..n).map(|i| (i as f64 * 0.11).cos()).collect();
            let naive: f64 = a.iter().zip(&b).map(|(x, y)| x * y).sum();
            assert!((dot(&a, &b) - naive).abs() < 1e-12);
        }
    }

    #[test]
    fn lower_storage_kernels_match_dense_math() {
        let (n, stride) = (13, 17);
        let full =
            |i: usize, j: usize| ((i * 7 + j * 7) as f64 * 0.13).sin() + (i == j) as u8 as f64;
        let mut m = vec![f64::NAN; stride * stride]; // upper triangle never read
        for i in 0..n {
            for j in 0..=i {
                m[i * stride + j] = full(i, j);
            }
        }
        let v: Vec<f64> = (0..n).map(|i| (i as f64 * 0.7).cos()).collect();
        let t: Vec<f64> = (0..n).map(|i| (i as f64 * 0.3).sin()).collect();
        let mut out = vec![0.0; n];
        symv(&m, stride, n, &v, &mut out);
        for i in 0..n {
            let want: f64 = (0..n).map(|j| full(i, j) * v[j]).sum();
            assert!((out[i] - want).abs() < 1e-12);
        }
        let mut m2 = m.clone();
        syr(&mut m2, stride, n, -0.5, &v);
        syr2(&mut m2, stride, n, &v, &t);
        let f2 = sym_full(&m2, stride, n);
        for i in 0..n {
            for j in 0..n {
                let want = full(i, j) - 0.5 * v[i] * v[j] + v[i] * t[j] + t[i] * v[j];
                assert!((f2[i * n + j] - want).abs() < 1e-12);
            }
        }
        for (a, b) in [(2usize, 9usize), (0, 12), (5, 6), (12, 3)] {
            let mut p = m.clone();
            sym_swap(&mut p, stride, n, a, b);
            let fp = sym_full(&p, stride, n);
            let pi = |k: usize| {
                if k == a {
                    b
                } else if k == b {
                    a
                } else {
                    k
                }
            };
            for i in 0..n {
                for j in 0..n {
                    assert_eq!(fp[i * n + j], full(pi(i).max(pi(j)), pi(i).min(pi(j))));
                }
            }
        }
    }

    #[test]
    fn spd_inverse_inverts() {
        let n = 5;
        let stride = 7;
        let mut a = vec![0.0; stride * stride];
        for i in 0..n {
            for j in 0..n {
                a[i * stride + j] = (-0.5 * ((i as f64) - (j as f64)).powi(2)).exp();
            }
            a[i * stride + i] += 0.1;
        }
        let mut inv = vec![0.0; stride * stride];
        let (mut l, mut xs) = (vec![0.0; n * n], vec![0.0; n * n]);
        spd_inverse(&a, stride, n, &mut inv, &mut l, &mut xs).unwrap();
        for i in 0..n {
            for j in 0..n {
                let s: f64 = (0..n)
                    .map(|k| a[i * stride + k] * inv[k * stride + j])
                    .sum();
                let want = if i == j { 1.0 } else { 0.0 };
                assert!((s - want).abs() < 1e-12, "{i} {j} {s}");
            }
        }
    }
}

//! The update's elementwise loops (the layers' tanh and L2 normalisation, the optimiser's
//! per-parameter loops) compiled for AVX-512F when the CPU has it, and the gradient norm
//! without its 4-cycle-per-element dependency chain.
//!
//! The rest of the crate is built for baseline x86-64 (SSE2), so its loops run four lanes
//! wide. Each loop here is written once, as plain Rust, and compiled twice: as is, and
//! inside a `#[target_feature(enable = "avx512f")]` function chosen at run time. Both
//! versions perform the same IEEE operations on every element (LLVM neither fuses nor
//! reorders floating-point arithmetic without fast-math, whatever the vector width), so
//! they give the same bits.

with_avx512! {
    /// `g = (0 + a) + b` element by element (the chunks' gradients summed in chunk order,
    /// as a zeroed accumulator would; `b` may be empty: one chunk).
    fn sum_parts(a: &[f32], b: &[f32], g: &mut [f32]) {
        sum_parts_body(a, b, g)
    }
}

/// [`sum_parts`]' definition.
#[inline(always)]
fn sum_parts_body(a: &[f32], b: &[f32], g: &mut [f32]) {
    if b.is_empty() {
        for (o, &x) in g.iter_mut().zip(a) {
            *o = 0.0 + x;
        }
    } else {
        for ((o, &x), &y) in g.iter_mut().zip(a).zip(b) {
            *o = (0.0 + x) + y;
        }
    }
}

with_avx512! {
    /// [`sum_parts`], then `g[i] −= ent` for `i` in `ent_range` (the entropy bonus on the
    /// log-stds), in one pass that also returns the eight-lane estimate of `Σ g²` of the
    /// result (as [`sum_squares_8`] would, lanes grouped differently).
    fn sum_parts_squares(a: &[f32], b: &[f32], g: &mut [f32], ent_range: (usize, usize), ent: f32) -> f64 {
        let (lo, hi) = ent_range;
        let n = g.len();
        assert!(a.len() == n && (b.is_empty() || b.len() == n) && lo <= hi && hi <= n);
        sum_parts_body(a, b, g);
        for v in &mut g[lo..hi] {
            *v -= ent;
        }
        // The estimate over the final values, in the same pass's cache-warm data.
        sum_squares_8_body(g)
    }
}

with_avx512! {
    /// Eight interleaved f64 sums of `g²` (lane `i % 8` takes element `i`), summed in lane
    /// order: an estimate of `Σ g²` for [`clip_factor_with`].
    fn sum_squares_8(g: &[f32]) -> f64 {
        sum_squares_8_body(g)
    }
}

/// [`sum_squares_8`]'s definition.
#[inline(always)]
fn sum_squares_8_body(g: &[f32]) -> f64 {
    let mut acc = [0.0f64; 8];
    let mut it = g.chunks_exact(8);
    for c in &mut it {
        for (a, &x) in acc.iter_mut().zip(c) {
            *a += (x as f64) * (x as f64);
        }
    }
    for (a, &x) in acc.iter_mut().zip(it.remainder()) {
        *a += (x as f64) * (x as f64);
    }
    acc.iter().fold(0.0, |s, &a| s + a)
}

with_avx512! {
    /// One Adam step (bias-corrected step size `step`), the gradient first scaled by
    /// `scale` when the norm clip applies, exactly as written in the PPO loop.
    fn adam(
        p: &mut [f32],
        m: &mut [f32],
        v: &mut [f32],
        g: &[f32],
        scale: Option<f32>,
        b1: f32,
        b2: f32,
        step: f32,
        eps: f32,
    ) {
        let one_minus_b1 = 1.0 - b1;
        let one_minus_b2 = 1.0 - b2;
        let update = |p: &mut f32, m: &mut f32, v: &mut f32, g: f32| {
            *m = b1 * *m + one_minus_b1 * g;
            *v = b2 * *v + one_minus_b2 * g * g;
            *p -= step * *m / (v.sqrt() + eps);
        };
        match scale {
            Some(s) => {
                for (((p, m), v), &g) in p.iter_mut().zip(m.iter_mut()).zip(v.iter_mut()).zip(g) {
                    update(p, m, v, g * s);
                }
            }
            None => {
                for (((p, m), v), &g) in p.iter_mut().zip(m.iter_mut()).zip(v.iter_mut()).zip(g) {
                    update(p, m, v, g);
                }
            }
        }
    }
}

with_avx512! {
    /// [`super::loops::tanh_inplace_body`] for f32.
    fn tanh(x: &mut [f32]) {
        super::loops::tanh_inplace_body(x)
    }
}

with_avx512! {
    /// [`super::loops::tanh_backward_body`] for f32.
    fn tanh_backward(y: &[f32], dy: &mut [f32]) {
        super::loops::tanh_backward_body(y, dy)
    }
}

with_avx512! {
    /// [`super::loops::l2norm_forward_body`] for f32.
    fn l2norm_forward(x: &[f32], width: usize, y: &mut [f32], norms: &mut [f32]) {
        super::loops::l2norm_forward_body(x, width, y, norms)
    }
}

with_avx512! {
    /// [`super::loops::l2norm_backward_body`] for f32.
    fn l2norm_backward(y: &[f32], norms: &[f32], width: usize, dy: &[f32], dx: &mut [f32]) {
        super::loops::l2norm_backward_body(y, norms, width, dy, dx)
    }
}

with_avx512! {
    /// [`super::real::Real::row_op`] for f32.
    fn row_op(op: super::graph::RowOp<'_, f32>) {
        super::rows::row_op_body(op)
    }
}

/// [`super::loops::row_dots_body`] for f32: with AVX-512F, sixteen rows at a time — a
/// 16 × 16 block of each operand is transposed in registers, so that lane `r` of the
/// `k`-th vector holds row `r`'s `k`-th element, and every lane then adds its products in
/// k order, as the scalar fold does. Rows past the last full sixteen, and widths that are
/// not a multiple of 16, take the scalar form.
pub fn row_dots(a: &[f32], b: &[f32], width: usize, out: &mut [f32]) {
    let rows = out.len();
    assert!(
        a.len() >= rows * width && b.len() >= rows * width,
        "row_dots: short input"
    );
    #[cfg(target_arch = "x86_64")]
    if width.is_multiple_of(16) && rows >= 16 && super::avx512f() {
        let full = rows - rows % 16;
        for r0 in (0..full).step_by(16) {
            let (ab, bb) = (
                &a[r0 * width..(r0 + 16) * width],
                &b[r0 * width..(r0 + 16) * width],
            );
            // SAFETY: AVX-512F detected; both blocks hold 16 rows of `width` (a multiple of
            // 16) elements.
            let sums = unsafe { transposed::dots16(ab, bb, width) };
            out[r0..r0 + 16].copy_from_slice(&sums);
        }
        super::loops::row_dots_body(
            &a[full * width..],
            &b[full * width..],
            width,
            &mut out[full..],
        );
        return;
    }
    super::loops::row_dots_body(a, b, width, out)
}

#[cfg(target_arch = "x86_64")]
pub(crate) use transposed::transpose16_regs;

#[cfg(target_arch = "x86_64")]
mod transposed {
    use std::arch::x86_64::*;

    /// Sixteen rows' dot products (see [`super::row_dots`]).
    ///
    /// # Safety
    /// AVX-512F; `a` and `b` hold 16 rows of `width` elements, `width` a multiple of 16.
    #[target_feature(enable = "avx512f")]
    pub(super) unsafe fn dots16(a: &[f32], b: &[f32], width: usize) -> [f32; 16] {
        debug_assert!(width.is_multiple_of(16) && a.len() >= 16 * width && b.len() >= 16 * width);
        let mut acc = _mm512_setzero_ps();
        for k0 in (0..width).step_by(16) {
            // SAFETY: rows 0..16, columns k0..k0 + 16 are inside both blocks.
            let ta = unsafe { transpose16(a.as_ptr().add(k0), width) };
            // A sum of squares (the forward norm) transposes its one operand once.
            let tb = if std::ptr::eq(a, b) {
                ta
            } else {
                // SAFETY: as for `a`.
                unsafe { transpose16(b.as_ptr().add(k0), width) }
            };
            for k in 0..16 {
                acc = _mm512_add_ps(acc, _mm512_mul_ps(ta[k], tb[k]));
            }
        }
        let mut out = [0.0f32; 16];
        // SAFETY: `out` holds 16 floats.
        unsafe { _mm512_storeu_ps(out.as_mut_ptr(), acc) };
        out
    }

    /// The 16 × 16 block at `p` (rows `stride` apart) transposed: vector `k` holds column
    /// `k`. Four butterfly stages: at stage `s` registers `i` and `i + s` swap their
    /// off-diagonal `s`-lane halves (two-source permutes).
    ///
    /// # Safety
    /// AVX-512F; 16 rows of 16 floats from `p`, `stride` apart, must be readable. (No
    /// `target_feature` of its own, so that it inlines into its AVX-512F caller.)
    #[inline(always)]
    unsafe fn transpose16(p: *const f32, stride: usize) -> [__m512; 16] {
        // SAFETY: AVX-512F (the caller's contract).
        let mut m = [unsafe { _mm512_setzero_ps() }; 16];
        for (i, v) in m.iter_mut().enumerate() {
            // SAFETY: row i of the block (the caller's contract).
            *v = unsafe { _mm512_loadu_ps(p.add(i * stride)) };
        }
        // SAFETY: AVX-512F (the caller's contract).
        unsafe { transpose16_regs(m) }
    }

    /// [`transpose16`] of a block already in registers.
    ///
    /// # Safety
    /// AVX-512F (inlined into its AVX-512F caller).
    #[inline(always)]
    pub(crate) unsafe fn transpose16_regs(mut m: [__m512; 16]) -> [__m512; 16] {
        // The stages as separate instantiations, their index vectors constants: a loop over
        // `s` left the tables computed at run time and the block spilled to the stack
        // (3× slower).
        // SAFETY: AVX-512F (the caller's contract).
        unsafe {
            stage::<8>(&mut m);
            stage::<4>(&mut m);
            stage::<2>(&mut m);
            stage::<1>(&mut m);
        }
        m
    }

    /// One butterfly stage: `lo` takes lane j from the first register if j & S == 0, else
    /// lane j − S of the second; `hi` takes lane j + S of the first if j & S == 0, else lane
    /// j of the second (second-source indices are 16 + lane).
    ///
    /// # Safety
    /// AVX-512F (inlined into its AVX-512F caller).
    #[inline(always)]
    unsafe fn stage<const S: usize>(m: &mut [__m512; 16]) {
        const fn table(s: usize, high: bool) -> [i32; 16] {
            let mut t = [0i32; 16];
            let mut j = 0;
            while j < 16 {
                t[j] = match (j & s == 0, high) {
                    (true, false) => j as i32,
                    (false, false) => 16 + (j - s) as i32,
                    (true, true) => (j + s) as i32,
                    (false, true) => 16 + j as i32,
                };
                j += 1;
            }
            t
        }
        let lo = table(S, false);
        let hi = table(S, true);
        // SAFETY: two 16-lane index arrays (AVX-512F: the caller's contract).
        let (lo, hi) = unsafe {
            (
                _mm512_loadu_si512(lo.as_ptr().cast()),
                _mm512_loadu_si512(hi.as_ptr().cast()),
            )
        };
        for i in 0..16 {
            if i & S == 0 {
                let (x, y) = (m[i], m[i + S]);
                // SAFETY: AVX-512F (the caller's contract).
                unsafe {
                    m[i] = _mm512_permutex2var_ps(x, lo, y);
                    m[i + S] = _mm512_permutex2var_ps(x, hi, y);
                }
            }
        }
    }
}

/// [`clip_factor_with`] with [`sum_squares_8`]'s estimate.
#[cfg(test)]
pub fn clip_factor(g: &[f32], max: f64) -> Option<f32> {
    clip_factor_with(g, sum_squares_8(g), max)
}

/// The global-norm clip's factor for gradient `g` and bound `max`, given an estimate of
/// `Σ g²` (any grouping of f64 sums of the exact squares: [`sum_parts_squares`]'s,
/// [`sum_squares_8`]'s): `None` when
/// `‖g‖ ≤ max`, else `Some((max / ‖g‖) as f32)` — with `‖g‖` exactly as the sequential f64
/// sum `g.iter().map(|&x| (x as f64).powi(2)).sum::<f64>().sqrt()` computes it.
///
/// That sum is a chain of dependent additions (4 cycles each: 0.2 ms on the paper-size
/// net's 55k parameters, per minibatch). Instead the sum is estimated eight lanes wide, and
/// the estimate is used only when it *certifies* the answer: every square is exact in f64,
/// so both the sequential sum and the estimate lie within `γ_n · Σ g²` of the exact sum
/// (recursive summation of non-negative terms, Higham, *Accuracy and Stability of
/// Numerical Algorithms*, §4.2; γ_n = nu/(1 − nu), u = 2⁻⁵³). If the clip decision and
/// the f32 factor are the same at both ends of that interval (`sqrt`, the division and
/// the f32 conversion are monotone), they are what the sequential chain gives. Otherwise the
/// chain itself runs: for a non-finite gradient, a norm within the interval's width
/// (~4nu relative, 2.5e-11 at 55k parameters) of `max`, or a factor that close to an f32
/// rounding boundary (f32 steps are 6e-8 relative, so by that ratio, rarely).
pub fn clip_factor_with(g: &[f32], estimate: f64, max: f64) -> Option<f32> {
    certified_clip_factor(estimate, g.len(), max)
        .unwrap_or_else(|| exact_clip_factor(g.iter(), max))
}

/// The sequential chain's clip factor, the gradient's elements in order.
pub fn exact_clip_factor<'g>(g: impl Iterator<Item = &'g f32>, max: f64) -> Option<f32> {
    let norm = g.map(|&x| (x as f64).powi(2)).sum::<f64>().sqrt();
    (norm > max).then(|| (max / norm) as f32)
}

/// [`clip_factor_with`]'s certificate alone: `Some(answer)` when the estimate of `Σ g²`
/// over `len` elements proves it, `None` when the chain must run.
pub fn certified_clip_factor(estimate: f64, len: usize, max: f64) -> Option<Option<f32>> {
    let n = len as f64 + 16.0;
    // Twice γ_n (the two sums' bounds), with room for the roundings of this very check.
    let delta = 4.0 * n * f64::EPSILON / 2.0 + 8.0 * f64::EPSILON;
    if !estimate.is_finite() || n * f64::EPSILON >= 0.01 {
        return None;
    }
    let (lo, hi) = (estimate * (1.0 - delta), estimate * (1.0 + delta));
    let (norm_lo, norm_hi) = (lo.sqrt(), hi.sqrt());
    match (norm_lo > max, norm_hi > max) {
        (false, false) => Some(None),
        (true, true) => {
            let (s_hi, s_lo) = ((max / norm_lo) as f32, (max / norm_hi) as f32);
            (s_hi.to_bits() == s_lo.to_bits()).then_some(Some(s_hi))
        }
        _ => None,
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use rand::{Rng, SeedableRng};

    fn sequential(g: &[f32], max: f64) -> Option<f32> {
        let norm = g.iter().map(|&x| (x as f64).powi(2)).sum::<f64>().sqrt();
        (norm > max).then(|| (max / norm) as f32)
    }

    #[test]
    fn clip_factor_is_the_sequential_chains() {
        let mut rng = rand::rngs::SmallRng::seed_from_u64(11);
        for case in 0..3000 {
            let n = [1, 7, 8, 9, 100, 10_119, 55_573][case % 7];
            let scale = 2f32.powi(rng.random_range(-30..10));
            let g: Vec<f32> = (0..n)
                .map(|_| {
                    rng.random_range(-1.0f32..1.0) * scale * 2f32.powi(rng.random_range(-6..1))
                })
                .collect();
            // Bounds around the norm itself, so that both branches and near-ties are taken.
            let exact_norm = g.iter().map(|&x| (x as f64).powi(2)).sum::<f64>().sqrt();
            for max in [
                0.5,
                exact_norm,
                exact_norm * (1.0 + 1e-15),
                exact_norm * 0.7,
            ] {
                assert_eq!(
                    clip_factor(&g, max).map(f32::to_bits),
                    sequential(&g, max).map(f32::to_bits),
                    "case {case}: n {n}, max {max}"
                );
            }
        }
    }

    #[test]
    fn fused_sum_is_the_separate_passes() {
        let mut rng = rand::rngs::SmallRng::seed_from_u64(13);
        for &(n, lo, hi) in &[(1001usize, 320usize, 323usize), (64, 0, 3), (19, 16, 19)] {
            let a: Vec<f32> = (0..n).map(|_| rng.random_range(-1.0f32..1.0)).collect();
            let b: Vec<f32> = (0..n).map(|_| rng.random_range(-1.0f32..1.0)).collect();
            for two in [true, false] {
                let second = if two { &b[..] } else { &[][..] };
                let (mut g1, mut g2) = (vec![0.0; n], vec![0.0; n]);
                let est = sum_parts_squares(&a, second, &mut g1, (lo, hi), 0.01);
                sum_parts(&a, second, &mut g2);
                for v in &mut g2[lo..hi] {
                    *v -= 0.01;
                }
                assert!(g1.iter().zip(&g2).all(|(x, y)| x.to_bits() == y.to_bits()));
                let exact: f64 = g2.iter().map(|&x| (x as f64).powi(2)).sum();
                assert!((est - exact).abs() <= 4.0 * n as f64 * f64::EPSILON * exact);
                for max in [0.1, 1.0, exact.sqrt()] {
                    assert_eq!(
                        clip_factor_with(&g1, est, max).map(f32::to_bits),
                        sequential(&g2, max).map(f32::to_bits)
                    );
                }
            }
        }
    }

    #[test]
    fn non_finite_gradients_take_the_chain() {
        let g = [1.0, f32::NAN, 2.0];
        assert_eq!(
            clip_factor(&g, 0.5).map(f32::to_bits),
            sequential(&g, 0.5).map(f32::to_bits)
        );
        let g = [1.0, f32::INFINITY];
        assert_eq!(
            clip_factor(&g, 0.5).map(f32::to_bits),
            sequential(&g, 0.5).map(f32::to_bits)
        );
    }

    #[test]
    fn row_dots_match_the_scalar_fold() {
        let mut rng = rand::rngs::SmallRng::seed_from_u64(9);
        for &(rows, width) in &[(128, 64), (37, 32), (16, 16), (40, 48), (20, 40), (5, 64)] {
            let scale = |r: &mut rand::rngs::SmallRng| 2f32.powi(r.random_range(-10..10));
            let a: Vec<f32> = (0..rows * width)
                .map(|_| rng.random_range(-1.0f32..1.0) * scale(&mut rng))
                .collect();
            let b: Vec<f32> = (0..rows * width)
                .map(|_| rng.random_range(-1.0f32..1.0) * scale(&mut rng))
                .collect();
            let mut got = vec![0.0; rows];
            row_dots(&a, &b, width, &mut got);
            for r in 0..rows {
                let want = a[r * width..(r + 1) * width]
                    .iter()
                    .zip(&b[r * width..(r + 1) * width])
                    .fold(0.0f32, |s, (&u, &v)| s + u * v);
                assert_eq!(got[r].to_bits(), want.to_bits(), "{rows}×{width}, row {r}");
            }
            // One operand twice (the forward's sum of squares).
            row_dots(&a, &a, width, &mut got);
            for r in 0..rows {
                let row = &a[r * width..(r + 1) * width];
                let want = row.iter().fold(0.0f32, |s, &u| s + u * u);
                assert_eq!(
                    got[r].to_bits(),
                    want.to_bits(),
                    "{rows}×{width}, row {r}, a·a"
                );
            }
        }
    }

    #[test]
    fn wide_loops_match_their_scalar_forms() {
        let mut rng = rand::rngs::SmallRng::seed_from_u64(5);
        let n = 1001;
        let a: Vec<f32> = (0..n).map(|_| rng.random_range(-1.0f32..1.0)).collect();
        let b: Vec<f32> = (0..n).map(|_| rng.random_range(-1.0f32..1.0)).collect();
        let mut g = vec![0.0; n];
        sum_parts(&a, &b, &mut g);
        for i in 0..n {
            assert_eq!(g[i].to_bits(), ((0.0 + a[i]) + b[i]).to_bits());
        }
        let (mut p, mut m, mut v) = (a.clone(), b.clone(), vec![0.25f32; n]);
        let (mut p2, mut m2, mut v2) = (p.clone(), m.clone(), v.clone());
        adam(
            &mut p,
            &mut m,
            &mut v,
            &g,
            Some(0.3),
            0.9,
            0.999,
            1e-3,
            1e-5,
        );
        for i in 0..n {
            let gi = g[i] * 0.3;
            m2[i] = 0.9 * m2[i] + (1.0 - 0.9f32) * gi;
            v2[i] = 0.999 * v2[i] + (1.0 - 0.999f32) * gi * gi;
            p2[i] -= 1e-3 * m2[i] / (v2[i].sqrt() + 1e-5);
        }
        assert!(p.iter().zip(&p2).all(|(x, y)| x.to_bits() == y.to_bits()));
        assert!(m.iter().zip(&m2).all(|(x, y)| x.to_bits() == y.to_bits()));
        assert!(v.iter().zip(&v2).all(|(x, y)| x.to_bits() == y.to_bits()));
    }
}

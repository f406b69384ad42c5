//! The update's f32 matrix products, for its small shapes (a minibatch chunk of 32 samples:
//! 32–128 rows, 1–160 columns, k ≤ 160), without `matrixmultiply`'s packing.
//!
//! Why it exists: at these shapes `matrixmultiply` spends half as long packing its operands
//! into panels (allocated per call) as multiplying them (`perf` of the update on
//! `matrixmultiply` alone: 14 % of the samples packing, 29 % in its kernel). Here the output tile is held
//! in AVX-512 registers and both operands are read where they lie: `B`'s rows must be
//! contiguous (a weight `W [o × i]` used as `Wᵀ` is transposed per call into a per-thread
//! scratch buffer, unless the caller passes it pre-transposed), `A`'s elements are
//! broadcast from any strides. Products of at most four columns are formed as their
//! transpose (`swapped`), so that the rows fill the vectors.
//!
//! **Bit-identical to `matrixmultiply::sgemm`** for α = 1 and β ∈ {0, 1} (the only values
//! the trainer uses), so a trained result does not depend on which path ran. That crate computes each
//! element of C, for every block of [`KC`] along k, as a fused multiply-add chain started
//! from zero in k order; the first block is stored (β = 0) or added to C (β = 1: its
//! epilogue `fma(α, ab, β·c)` is one rounding of `ab + c`), later blocks are added. This
//! module performs the same operations on every element, in the same order; the tests
//! compare the two bit for bit over ragged shapes, strides and k past one block.
//!
//! Every other case (no AVX-512F, other α or β, C with a column stride) returns `false` and
//! the caller falls back to `matrixmultiply`.

/// Panics unless every element a `gemm` of this shape and these strides touches lies inside
/// its slice (so that the kernels' unsafe accesses stay in bounds).
#[allow(clippy::too_many_arguments)]
pub fn check_bounds<T>(
    (m, k, n): (usize, usize, usize),
    a: &[T],
    (rsa, csa): (usize, usize),
    b: &[T],
    (rsb, csb): (usize, usize),
    c: &[T],
    (rsc, csc): (usize, usize),
) {
    assert!(extent(m, k, rsa, csa) <= a.len(), "gemm: A out of bounds");
    assert!(extent(k, n, rsb, csb) <= b.len(), "gemm: B out of bounds");
    assert!(extent(m, n, rsc, csc) <= c.len(), "gemm: C out of bounds");
}

/// The largest index a strided `rows × cols` matrix touches, plus one.
fn extent(rows: usize, cols: usize, rs: usize, cs: usize) -> usize {
    if rows == 0 || cols == 0 {
        0
    } else {
        (rows - 1) * rs + (cols - 1) * cs + 1
    }
}

/// matrixmultiply's k-block for sgemm (`archparam_defaults::S_KC`): each block's chain is
/// rounded into C before the next starts.
pub const KC: usize = 256;

/// `C ← A·B` (β = 0) or `C ← C + A·B` (β = 1), row-major C with row stride `rsc`; A's
/// element (i, k) at `a[i·rsa + k·csa]`, B's at `b[k·rsb + j·csb]`. Returns `false`, having
/// done nothing, when this case is not handled here. Panics unless every element the shape
/// and strides address lies inside its slice ([`check_bounds`]).
#[allow(clippy::too_many_arguments)]
pub fn sgemm(
    m: usize,
    k: usize,
    n: usize,
    alpha: f32,
    a: &[f32],
    (rsa, csa): (usize, usize),
    b: &[f32],
    (rsb, csb): (usize, usize),
    beta: f32,
    c: &mut [f32],
    (rsc, csc): (usize, usize),
) -> bool {
    check_bounds((m, k, n), a, (rsa, csa), b, (rsb, csb), c, (rsc, csc));
    #[cfg(target_arch = "x86_64")]
    {
        if alpha != 1.0 || !(beta == 0.0 || beta == 1.0) || csc != 1 || (csb != 1 && rsb != 1) {
            return false;
        }
        if !super::avx512f() {
            return false;
        }
        if m == 0 || n == 0 {
            return true;
        }
        if k == 0 {
            if beta == 0.0 {
                for row in 0..m {
                    c[row * rsc..row * rsc + n].fill(0.0);
                }
            }
            return true;
        }
        if n <= 4 && m > n && k <= KC && (rsa == 1 || csa == 1) {
            swapped(m, k, n, a, (rsa, csa), b, (rsb, csb), beta == 1.0, c, rsc);
            return true;
        }
        let run = |b: &[f32], ldb: usize, c: &mut [f32]| {
            // SAFETY: AVX-512F was detected above; `check_bounds` showed that A's (m × k), B's
            // (k × n, rows `ldb` apart, unit column stride) and C's (m × n, rows `rsc`
            // apart) elements lie inside their slices.
            unsafe {
                avx512::gemm(
                    m,
                    k,
                    n,
                    a.as_ptr(),
                    rsa,
                    csa,
                    b.as_ptr(),
                    ldb,
                    beta == 1.0,
                    c.as_mut_ptr(),
                    rsc,
                )
            }
        };
        if csb == 1 {
            run(b, rsb, c);
        } else {
            // B is a transposed row-major matrix (rsb = 1): lay its rows out contiguously.
            SCRATCH.with(|s| {
                let s = &mut s.borrow_mut().0;
                s.resize(k * n, 0.0);
                // SAFETY: AVX-512F was detected; B's n rows of k elements, `csb` apart, lie
                // inside `b` (checked by the caller), `s` holds k × n.
                unsafe { avx::transpose(b, csb, n, k, s) };
                run(s, n, c);
            });
        }
        true
    }
    #[cfg(not(target_arch = "x86_64"))]
    {
        let _ = (m, k, n, alpha, a, rsa, csa, b, rsb, csb, beta, c, rsc, csc);
        false
    }
}

#[cfg(target_arch = "x86_64")]
thread_local! {
    /// Per-thread buffers: a transposed operand (B, or A for [`swapped`]) and [`swapped`]'s
    /// product.
    static SCRATCH: std::cell::RefCell<(Vec<f32>, Vec<f32>)> =
        const { std::cell::RefCell::new((Vec::new(), Vec::new())) };
}

/// A product with few columns (`n ≤ 4`: the policy's and the value's output layers; one
/// vector per row of a tile, mostly masked) and more rows, as its transpose `Cᵀ = Bᵀ·Aᵀ`: `m` becomes the vector dimension. Every element
/// is the same chain — `fma(a, b, acc)` is `fma(b, a, acc)` — over one k-block (`k ≤ KC`),
/// formed from zero into a scratch `n × m`, then stored into C or added to it (one
/// rounding, as the kernel's epilogue): the same bits as the direct product.
///
/// Needs A's rows or columns contiguous (`rsa == 1`: Aᵀ's rows are A's columns, read in
/// place; `csa == 1`: A is transposed into scratch first) and AVX-512F (checked by the
/// caller). Measured against the direct product in the same process: 32 × 64 × 3 and
/// 31 × 64 × 1 (the MLP's heads) 670 vs 850 ns, 96 × 32 × 1 (the compact GNN's value
/// head) 1.33 vs 1.49 µs; at n = 11 it was no faster (64 × 32 × 11) or slower
/// (32 × 64 × 11: 890 vs 710 ns), hence the bound.
#[cfg(target_arch = "x86_64")]
#[allow(clippy::too_many_arguments)]
fn swapped(
    m: usize,
    k: usize,
    n: usize,
    a: &[f32],
    (rsa, csa): (usize, usize),
    b: &[f32],
    (rsb, csb): (usize, usize),
    add: bool,
    c: &mut [f32],
    rsc: usize,
) {
    SCRATCH.with(|s| {
        let (at, ct) = &mut *s.borrow_mut();
        ct.resize(n * m, 0.0);
        let (bp, ldb) = if rsa == 1 {
            (a.as_ptr(), csa)
        } else {
            at.resize(k * m, 0.0);
            // SAFETY: AVX-512F (the caller's check); A's m rows of k elements, `rsa` apart,
            // lie inside `a` (checked by sgemm); `at` holds k × m.
            unsafe { avx::transpose(a, rsa, m, k, at) };
            (at.as_ptr(), m)
        };
        // SAFETY: AVX-512F; Bᵀ's element (j, kk) is B's (kk, j), inside `b`; Aᵀ's k rows of
        // m elements are `ldb` apart inside `a` or `at`; `ct` holds n × m.
        unsafe {
            avx512::gemm(
                n,
                k,
                m,
                b.as_ptr(),
                csb,
                rsb,
                bp,
                ldb,
                false,
                ct.as_mut_ptr(),
                m,
            )
        };
        // SAFETY: AVX-512F; `ct` holds n rows of m, C's m rows of n are inside `c` (checked
        // by sgemm).
        unsafe { avx::transpose_into(ct, m, m, n, add, c, rsc) };
    });
}

#[cfg(target_arch = "x86_64")]
mod avx {
    use std::arch::x86_64::*;

    /// `out[c·rows + r] = src[r·stride + c]` for an `rows × cols` source, in 16 × 16 blocks
    /// through AVX-512 registers (four permute stages); a ragged block's missing rows and
    /// columns are masked off on load and store (element-wise edges cost as much as the
    /// rest: a 31-row source spent most of its time on its last 7 rows).
    ///
    /// # Safety
    /// AVX-512F must be available.
    #[target_feature(enable = "avx512f")]
    pub(super) unsafe fn transpose(
        src: &[f32],
        stride: usize,
        rows: usize,
        cols: usize,
        out: &mut [f32],
    ) {
        assert!(rows == 0 || cols == 0 || (rows - 1) * stride + cols <= src.len());
        assert!(out.len() >= rows * cols);
        for r0 in (0..rows).step_by(16) {
            let rr = (rows - r0).min(16);
            for c0 in (0..cols).step_by(16) {
                let cc = (cols - c0).min(16);
                // SAFETY: rows r0..r0 + rr, columns c0..c0 + cc are inside the source, and
                // their transposes inside `out` (asserted above); the rest is masked.
                unsafe {
                    let mut m = [_mm512_setzero_ps(); 16];
                    for (i, v) in m.iter_mut().enumerate().take(rr) {
                        *v = _mm512_maskz_loadu_ps(
                            mask(cc),
                            src.as_ptr().add((r0 + i) * stride + c0),
                        );
                    }
                    let t = crate::kernels::simd::transpose16_regs(m);
                    for (k, v) in t.iter().enumerate().take(cc) {
                        _mm512_mask_storeu_ps(
                            out.as_mut_ptr().add((c0 + k) * rows + r0),
                            mask(rr),
                            *v,
                        );
                    }
                }
            }
        }
    }

    /// The lane mask of the first `n` (≤ 16) lanes.
    #[inline(always)]
    pub(super) fn mask(n: usize) -> u16 {
        if n >= 16 {
            u16::MAX
        } else {
            (1u16 << n) - 1
        }
    }

    /// `C[i·rsc + j] (+)= t[j·ld + i]` for `i < m`, `j < n ≤ 16`: the transposed product
    /// of [`super::swapped`] stored into C, or added (one rounding per element).
    ///
    /// # Safety
    /// AVX-512F; `t` holds `n` rows of `m` elements `ld` apart, C's `m` rows of `n` are
    /// inside `c`.
    #[target_feature(enable = "avx512f")]
    pub(super) unsafe fn transpose_into(
        t: &[f32],
        ld: usize,
        m: usize,
        n: usize,
        add: bool,
        c: &mut [f32],
        rsc: usize,
    ) {
        assert!(n <= 16 && (n == 0 || m == 0 || (n - 1) * ld + m <= t.len()));
        assert!(m == 0 || n == 0 || (m - 1) * rsc + n <= c.len());
        for i0 in (0..m).step_by(16) {
            let ii = (m - i0).min(16);
            // SAFETY: rows 0..n, columns i0..i0 + ii of `t`, and rows i0..i0 + ii, columns
            // 0..n of C, are inside their slices (asserted above); the rest is masked.
            unsafe {
                let mut r = [_mm512_setzero_ps(); 16];
                for (j, v) in r.iter_mut().enumerate().take(n) {
                    *v = _mm512_maskz_loadu_ps(mask(ii), t.as_ptr().add(j * ld + i0));
                }
                let cols = crate::kernels::simd::transpose16_regs(r);
                for (k, v) in cols.iter().enumerate().take(ii) {
                    let cp = c.as_mut_ptr().add((i0 + k) * rsc);
                    let out = if add {
                        _mm512_add_ps(_mm512_maskz_loadu_ps(mask(n), cp), *v)
                    } else {
                        *v
                    };
                    _mm512_mask_storeu_ps(cp, mask(n), out);
                }
            }
        }
    }
}

#[cfg(target_arch = "x86_64")]
mod avx512 {
    use std::arch::x86_64::*;

    /// Rows per tile for four and for fewer column vectors: 6 × 4 and 12 × 2 (or × 1)
    /// accumulators, under the 32 registers with B's vectors and a broadcast.
    const MR4: usize = 6;
    const MR2: usize = 12;

    /// The whole product, tile by tile: columns in blocks of 64 (a last, narrower block of
    /// 1–2 vectors when it fits), rows in blocks of the tile's height, k in blocks of `KC`.
    ///
    /// # Safety
    /// AVX-512F must be available; A's, B's (rows `ldb` apart, contiguous) and C's (rows
    /// `ldc` apart, contiguous) elements must be valid for the shape.
    #[allow(clippy::too_many_arguments)]
    #[target_feature(enable = "avx512f")]
    pub(super) unsafe fn gemm(
        m: usize,
        k: usize,
        n: usize,
        a: *const f32,
        rsa: usize,
        csa: usize,
        b: *const f32,
        ldb: usize,
        beta_one: bool,
        c: *mut f32,
        ldc: usize,
    ) {
        let mut k0 = 0;
        while k0 < k {
            let kc = (k - k0).min(super::KC);
            let add = beta_one || k0 > 0;
            let mut j0 = 0;
            while j0 < n {
                let cols = (n - j0).min(64);
                let vecs = cols.div_ceil(16);
                let mut masks = [0u16; 4];
                for (v, mk) in masks.iter_mut().enumerate().take(vecs) {
                    let lanes = (cols - 16 * v).min(16);
                    *mk = if lanes == 16 {
                        u16::MAX
                    } else {
                        (1u16 << lanes) - 1
                    };
                }
                let mut i0 = 0;
                while i0 < m {
                    // SAFETY: the tile's rows i0.., columns j0.. and k-range k0.. lie
                    // inside the product's shape (the caller's contract); lanes past n are
                    // masked.
                    let ap = unsafe { a.add(i0 * rsa + k0 * csa) };
                    // SAFETY: as above.
                    let bp = unsafe { b.add(k0 * ldb + j0) };
                    // SAFETY: as above.
                    let cp = unsafe { c.add(i0 * ldc + j0) };
                    let t = Tile {
                        kc,
                        a: ap,
                        rsa,
                        csa,
                        b: bp,
                        ldb,
                        c: cp,
                        ldc,
                        add,
                    };
                    let rows;
                    if vecs > 2 {
                        rows = (m - i0).min(MR4);
                        // SAFETY: AVX-512F (this function's contract); `t` addresses
                        // a tile of `rows` rows inside the operands (above).
                        unsafe { dispatch4(rows, &t, masks) };
                    } else if vecs == 2 {
                        rows = (m - i0).min(MR2);
                        // SAFETY: AVX-512F (this function's contract); `t` addresses
                        // a tile of `rows` rows inside the operands (above).
                        unsafe { dispatch2(rows, &t, [masks[0], masks[1]]) };
                    } else {
                        rows = (m - i0).min(MR2);
                        // SAFETY: AVX-512F (this function's contract); `t` addresses
                        // a tile of `rows` rows inside the operands (above).
                        unsafe { dispatch1(rows, &t, [masks[0]]) };
                    }
                    i0 += rows;
                }
                j0 += cols;
            }
            k0 += kc;
        }
    }

    /// One tile's operands.
    struct Tile {
        kc: usize,
        a: *const f32,
        rsa: usize,
        csa: usize,
        b: *const f32,
        ldb: usize,
        c: *mut f32,
        ldc: usize,
        add: bool,
    }

    macro_rules! dispatch {
        ($name:ident, $nv:literal, $($r:literal)+) => {
            /// Calls the tile kernel instantiated for `rows`.
            ///
            /// # Safety
            /// As [`tile`].
            #[target_feature(enable = "avx512f")]
            unsafe fn $name(rows: usize, t: &Tile, masks: [u16; $nv]) {
                match rows {
                    // SAFETY: as `tile` requires (this function's contract).
                    $($r => unsafe { tile::<$r, $nv>(t, masks) },)+
                    _ => unreachable!("tile height {rows}"),
                }
            }
        };
    }
    dispatch!(dispatch4, 4, 1 2 3 4 5 6);
    dispatch!(dispatch2, 2, 1 2 3 4 5 6 7 8 9 10 11 12);
    dispatch!(dispatch1, 1, 1 2 3 4 5 6 7 8 9 10 11 12);

    /// `MR` rows × `NV` vectors of C: a chain of fused multiply-adds from zero over the
    /// tile's k-range, then stored or added to C (one rounding), as matrixmultiply's kernel.
    ///
    /// # Safety
    /// AVX-512F; the tile's `MR` rows of A over `kc`, `kc` rows of B and `MR` rows of C
    /// (lanes enabled by `masks`) must be valid.
    #[inline]
    #[target_feature(enable = "avx512f")]
    unsafe fn tile<const MR: usize, const NV: usize>(t: &Tile, masks: [u16; NV]) {
        let mut acc = [[_mm512_setzero_ps(); NV]; MR];
        for kk in 0..t.kc {
            let mut bv = [_mm512_setzero_ps(); NV];
            for v in 0..NV {
                // SAFETY: row kk of B; lanes past the matrix are masked (and not read).
                bv[v] = unsafe { _mm512_maskz_loadu_ps(masks[v], t.b.add(kk * t.ldb + 16 * v)) };
            }
            for (r, row) in acc.iter_mut().enumerate() {
                // SAFETY: A's element (r, kk) of the tile.
                let av = _mm512_set1_ps(unsafe { *t.a.add(r * t.rsa + kk * t.csa) });
                for v in 0..NV {
                    row[v] = _mm512_fmadd_ps(av, bv[v], row[v]);
                }
            }
        }
        for (r, row) in acc.iter().enumerate() {
            for v in 0..NV {
                // SAFETY: C's row r of the tile; lanes past the matrix are masked.
                unsafe {
                    let cp = t.c.add(r * t.ldc + 16 * v);
                    let out = if t.add {
                        _mm512_add_ps(_mm512_maskz_loadu_ps(masks[v], cp), row[v])
                    } else {
                        row[v]
                    };
                    _mm512_mask_storeu_ps(cp, masks[v], out);
                }
            }
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::kernels::Real;
    use rand::{Rng, SeedableRng};

    #[test]
    fn bit_identical_to_matrixmultiply() {
        if !crate::kernels::avx512f() {
            eprintln!("skipped: {}", crate::kernels::NO_AVX512_SKIP);
            return;
        }
        let mut rng = rand::rngs::SmallRng::seed_from_u64(7);
        let shapes = [
            (32, 64, 64),
            (128, 128, 64),
            (96, 160, 1),
            (3, 32, 64),
            (64, 128, 12),
            (7, 300, 33),
            (13, 5, 161),
            (1, 1, 1),
            (25, 600, 97),
            (40, 0, 9),
            // Few columns (the transposed product), also past one k-block.
            (64, 32, 3),
            (32, 64, 3),
            (31, 64, 1),
            (40, 300, 3),
        ];
        for (case, &(m, k, n)) in shapes.iter().enumerate() {
            for layout in 0..4 {
                // A row- or column-major; B row-major or a transposed row-major matrix.
                let (rsa, csa) = if layout & 1 == 0 {
                    (k + 3, 1)
                } else {
                    (1, m + 2)
                };
                let (rsb, csb) = if layout & 2 == 0 {
                    (n + 1, 1)
                } else {
                    (1, k + 5)
                };
                let la = (m.max(1) - 1) * rsa + (k.max(1) - 1) * csa + 1;
                let lb = (k.max(1) - 1) * rsb + (n.max(1) - 1) * csb + 1;
                // Wide-range values, so that rounding order shows.
                let mut val =
                    || rng.random_range(-1.0f32..1.0) * 2f32.powi(rng.random_range(-8..8));
                let a: Vec<f32> = (0..la).map(|_| val()).collect();
                let b: Vec<f32> = (0..lb).map(|_| val()).collect();
                let rsc = n + 2;
                let c0: Vec<f32> = (0..m * rsc).map(|_| val()).collect();
                for beta in [0.0f32, 1.0] {
                    let mut want = c0.clone();
                    let mut got = c0.clone();
                    f32::matrixmultiply_gemm(
                        m, k, n, 1.0, &a, rsa, csa, &b, rsb, csb, beta, &mut want, rsc, 1,
                    );
                    let done = sgemm(
                        m,
                        k,
                        n,
                        1.0,
                        &a,
                        (rsa, csa),
                        &b,
                        (rsb, csb),
                        beta,
                        &mut got,
                        (rsc, 1),
                    );
                    assert!(done, "case {case}: fast path not taken");
                    let same = want
                        .iter()
                        .zip(&got)
                        .all(|(x, y)| x.to_bits() == y.to_bits());
                    assert!(
                        same,
                        "case {case} {m}×{k}×{n} layout {layout} β {beta}: bits differ"
                    );
                }
            }
        }
    }

    #[test]
    fn declines_what_it_does_not_do() {
        let a = [1.0f32; 4];
        let b = [1.0f32; 4];
        let mut c = [0.0f32; 4];
        // α ≠ 1; β ∉ {0, 1}; C with a column stride.
        for (alpha, beta, csc) in [(0.5, 0.0, (2, 1)), (1.0, 2.0, (2, 1)), (1.0, 0.0, (1, 2))] {
            assert!(!sgemm(
                2,
                2,
                2,
                alpha,
                &a,
                (2, 1),
                &b,
                (2, 1),
                beta,
                &mut c,
                csc
            ));
        }
        assert_eq!(c, [0.0; 4]);
    }
}

//! The layers' element loops, each written once as plain generic Rust. [`super::float`]
//! runs them as they are for f64, and [`super::simd`] compiles them for AVX-512F for f32;
//! both give the same bits (LLVM neither fuses nor reorders floating-point arithmetic
//! without fast-math, whatever the vector width).

use super::real::Real;

/// `y = tanh(x)` in place.
#[inline(always)]
pub fn tanh_inplace_body<R: Real>(x: &mut [R]) {
    x.iter_mut().for_each(|v| *v = v.tanh());
}

/// Backward of tanh given its output `y`: `dx = dy · (1 − y²)`, in place on `dy`.
#[inline(always)]
pub fn tanh_backward_body<R: Real>(y: &[R], dy: &mut [R]) {
    for (d, &v) in dy.iter_mut().zip(y) {
        *d *= R::ONE - v * v;
    }
}

/// Smallest norm L2 normalisation divides by (as the runtime's).
pub const L2_EPS: f64 = 1e-12;

/// Row-wise `y = x / max(‖x‖, ε)`; writes the norms into `norms`.
#[inline(always)]
pub fn l2norm_forward_body<R: Real>(x: &[R], width: usize, y: &mut [R], norms: &mut [R]) {
    R::row_dots(x, x, width, norms);
    // All the divisors first, then the divisions: no row waits on its own square root.
    for n in norms.iter_mut() {
        let s = n.sqrt();
        *n = if s.f64() > L2_EPS { s } else { R::of(L2_EPS) };
    }
    for ((xr, yr), &d) in x
        .chunks_exact(width)
        .zip(y.chunks_exact_mut(width))
        .zip(&*norms)
    {
        by_sixteen(yr, xr, xr, |_, v| v / d);
    }
}

/// A 16-element chunk as an array: its length known, the loop over it is one vector
/// operation (indexing the slice kept a bounds check per element, and the loop scalar).
#[inline(always)]
fn sixteen<R>(x: &[R]) -> &[R; 16] {
    x.try_into().expect("a chunk of 16")
}

/// [`sixteen`], mutable.
#[inline(always)]
fn sixteen_mut<R>(x: &mut [R]) -> &mut [R; 16] {
    x.try_into().expect("a chunk of 16")
}

/// `out[i] = f(a[i], b[i])`, sixteen at a time (a row of 32 is two 16-lane operations
/// rather than a 64-wide loop's eight-lane remainder).
#[inline(always)]
fn by_sixteen<R: Real>(out: &mut [R], a: &[R], b: &[R], f: impl Fn(R, R) -> R) {
    let mut o16 = out.chunks_exact_mut(16);
    let (mut a16, mut b16) = (a.chunks_exact(16), b.chunks_exact(16));
    for ((o, a), b) in (&mut o16).zip(&mut a16).zip(&mut b16) {
        let (o, a, b) = (sixteen_mut(o), sixteen(a), sixteen(b));
        for i in 0..16 {
            o[i] = f(a[i], b[i]);
        }
    }
    let rest = o16.into_remainder().iter_mut();
    for ((o, &a), &b) in rest.zip(a16.remainder()).zip(b16.remainder()) {
        *o = f(a, b);
    }
}

/// Backward of L2 normalisation: `dx = (dy − y (y·dy)) / ‖x‖` (or `dy / ε` when clamped).
#[inline(always)]
pub fn l2norm_backward_body<R: Real>(y: &[R], norms: &[R], width: usize, dy: &[R], dx: &mut [R]) {
    let mut dots = vec![R::ZERO; norms.len()];
    R::row_dots(y, dy, width, &mut dots);
    for ((((yr, dyr), dxr), &n), &dot) in y
        .chunks_exact(width)
        .zip(dy.chunks_exact(width))
        .zip(dx.chunks_exact_mut(width))
        .zip(norms)
        .zip(&dots)
    {
        if n.f64() > L2_EPS {
            by_sixteen(dxr, yr, dyr, |u, v| (v - u * dot) / n);
        } else {
            by_sixteen(dxr, yr, dyr, |_, v| v / n);
        }
    }
}

/// `out[r] = Σ_k a[r][k]·b[r][k]` for rows of `width`, each row's sum taken from zero in k
/// order (as a fold over the row), eight rows at a time so that their chains of dependent
/// additions overlap instead of waiting on each other.
#[inline(always)]
pub fn row_dots_body<R: Real>(a: &[R], b: &[R], width: usize, out: &mut [R]) {
    const G: usize = 8;
    let rows = out.len();
    fn row<R>(m: &[R], r: usize, width: usize) -> &[R] {
        &m[r * width..(r + 1) * width]
    }
    let mut r0 = 0;
    while r0 + G <= rows {
        let ra: [&[R]; G] = std::array::from_fn(|g| row(a, r0 + g, width));
        let rb: [&[R]; G] = std::array::from_fn(|g| row(b, r0 + g, width));
        let mut acc = [R::ZERO; G];
        for k in 0..width {
            for g in 0..G {
                acc[g] += ra[g][k] * rb[g][k];
            }
        }
        out[r0..r0 + G].copy_from_slice(&acc);
        r0 += G;
    }
    for (r, o) in out.iter_mut().enumerate().skip(r0) {
        *o = row(a, r, width)
            .iter()
            .zip(row(b, r, width))
            .fold(R::ZERO, |s, (&u, &v)| s + u * v);
    }
}

/// `acc[i] += x[i]`, sixteen at a time (see `by_sixteen`).
#[inline(always)]
pub fn add_into<R: Real>(acc: &mut [R], x: &[R]) {
    let mut a16 = acc.chunks_exact_mut(16);
    let mut x16 = x.chunks_exact(16);
    for (a, x) in (&mut a16).zip(&mut x16) {
        let (a, x) = (sixteen_mut(a), sixteen(x));
        for i in 0..16 {
            a[i] += x[i];
        }
    }
    for (a, &x) in a16.into_remainder().iter_mut().zip(x16.remainder()) {
        *a += x;
    }
}

/// `out.copy_from_slice(x)` for short rows, inline and sixteen at a time (a call to
/// `memcpy` per 32-float row cost more than the copy).
#[inline(always)]
pub fn copy16<R: Real>(out: &mut [R], x: &[R]) {
    assert_eq!(out.len(), x.len());
    let mut o16 = out.chunks_exact_mut(16);
    let mut x16 = x.chunks_exact(16);
    for (o, x) in (&mut o16).zip(&mut x16) {
        o[..16].copy_from_slice(&x[..16]);
    }
    for (o, &x) in o16.into_remainder().iter_mut().zip(x16.remainder()) {
        *o = x;
    }
}

/// `dst[c] = ((dst[c] + t₁[c]) + t₂[c]) + …` for the terms `terms()` yields in order, each a
/// row and an optional factor (`x[c]·k` rounded, then added), sixteen columns at a time with
/// the sums in registers; the same additions in the same order as adding each term into
/// `dst` in turn.
#[inline(always)]
pub fn accumulate<'a, R: Real, I: Iterator<Item = (&'a [R], Option<R>)>>(
    dst: &mut [R],
    terms: impl Fn() -> I,
) {
    let n = dst.len();
    let mut c0 = 0;
    while c0 + 16 <= n {
        let mut acc = *sixteen(&dst[c0..c0 + 16]);
        for (x, k) in terms() {
            let x = sixteen(&x[c0..c0 + 16]);
            match k {
                None => (0..16).for_each(|i| acc[i] += x[i]),
                Some(k) => (0..16).for_each(|i| acc[i] += x[i] * k),
            }
        }
        dst[c0..c0 + 16].copy_from_slice(&acc);
        c0 += 16;
    }
    for (c, out) in dst.iter_mut().enumerate().skip(c0) {
        let mut a = *out;
        for (x, k) in terms() {
            a += match k {
                None => x[c],
                Some(k) => x[c] * k,
            };
        }
        *out = a;
    }
}

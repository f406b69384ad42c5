//! The closed set of layers the trainer differentiates, batched, with hand-written backward
//! passes: dense (over `matrixmultiply`'s gemm), tanh, mean aggregation over a graph, L2
//! normalisation, row gather (embeddings) and the diagonal Gaussian's log-density and
//! entropy. Generic over [`Real`] so that the very same code runs in f32 for training and in
//! f64 for the finite-difference gradient checks.
//!
//! Layout: activations are row-major `[rows × features]`; a dense layer's weight is
//! row-major `[out × in]` (the runtime blob's logical layout), its bias `[out]`.

/// The scalar types the layers run on.
pub trait Real:
    Copy
    + Default
    + PartialOrd
    + Send
    + Sync
    + std::fmt::Debug
    + std::ops::Add<Output = Self>
    + std::ops::Sub<Output = Self>
    + std::ops::Mul<Output = Self>
    + std::ops::Div<Output = Self>
    + std::ops::Neg<Output = Self>
    + std::ops::AddAssign
    + std::ops::SubAssign
    + std::ops::MulAssign
    + 'static
{
    /// Zero.
    const ZERO: Self;
    /// One.
    const ONE: Self;
    /// From f64 (rounding).
    fn of(x: f64) -> Self;
    /// To f64.
    fn f64(self) -> f64;
    /// tanh.
    fn tanh(self) -> Self;
    /// Square root.
    fn sqrt(self) -> Self;
    /// e^x.
    fn exp(self) -> Self;
    /// `C = α·A·B + β·C` for general strides (row stride, column stride) of each matrix.
    #[allow(clippy::too_many_arguments)]
    fn gemm(
        m: usize,
        k: usize,
        n: usize,
        alpha: Self,
        a: &[Self],
        rsa: usize,
        csa: usize,
        b: &[Self],
        rsb: usize,
        csb: usize,
        beta: Self,
        c: &mut [Self],
        rsc: usize,
        csc: usize,
    );

    /// [`Real::gemm`] by `matrixmultiply` alone (no fast path): the comparator the trainer's
    /// own products are tested and benchmarked against.
    #[allow(clippy::too_many_arguments)]
    fn matrixmultiply_gemm(
        m: usize,
        k: usize,
        n: usize,
        alpha: Self,
        a: &[Self],
        rsa: usize,
        csa: usize,
        b: &[Self],
        rsb: usize,
        csb: usize,
        beta: Self,
        c: &mut [Self],
        rsc: usize,
        csc: usize,
    );

    /// [`tanh_inplace`] (f32: compiled for AVX-512F where present, [`crate::wide`]).
    fn tanh_slice(x: &mut [Self]) {
        tanh_inplace_body(x)
    }

    /// [`tanh_backward`] (f32: compiled for AVX-512F where present).
    fn tanh_backward_slice(y: &[Self], dy: &mut [Self]) {
        tanh_backward_body(y, dy)
    }

    /// `out[r] = Σ_k a[r][k]·b[r][k]`, each row's sum from zero in k order ([`row_dots_body`];
    /// f32: sixteen rows at a time through AVX-512F registers where present).
    fn row_dots(a: &[Self], b: &[Self], width: usize, out: &mut [Self]) {
        row_dots_body(a, b, width, out)
    }

    /// [`l2norm_forward`] (f32: compiled for AVX-512F where present).
    fn l2norm_forward_rows(x: &[Self], width: usize, y: &mut [Self], norms: &mut [Self]) {
        l2norm_forward_body(x, width, y, norms)
    }

    /// One of the layers' row gathers, scatters and sums ([`RowOp`]; f32: compiled for
    /// AVX-512F where present).
    fn row_op(op: RowOp<'_, Self>) {
        row_op_body(op)
    }

    /// [`l2norm_backward`] (f32: compiled for AVX-512F where present).
    fn l2norm_backward_rows(
        y: &[Self],
        norms: &[Self],
        width: usize,
        dy: &[Self],
        dx: &mut [Self],
    ) {
        l2norm_backward_body(y, norms, width, dy, dx)
    }
}

/// Panics unless every element a `gemm` of this shape and these strides touches lies inside
/// its slice (so that the kernels' unsafe accesses stay in bounds).
#[allow(clippy::too_many_arguments)]
fn check_gemm_bounds<T>(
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

/// The f32 tanh: the runtime's (`strider_runtime::math::tanh`, a rational form with max
/// error ~1e-7), so the trainer's f32 forward and the deployed policy use one function.
pub use strider_runtime::math::tanh as fast_tanh;

fn exact_tanh(x: f64) -> f64 {
    x.tanh()
}

macro_rules! real_impl {
    ($t:ty, $gemm:path, $fast:path, $tanh:path, { $($wide:item)* }) => {
        impl Real for $t {
            const ZERO: Self = 0.0;
            const ONE: Self = 1.0;
            fn of(x: f64) -> Self {
                x as $t
            }
            fn f64(self) -> f64 {
                self as f64
            }
            fn tanh(self) -> Self {
                $tanh(self)
            }
            fn sqrt(self) -> Self {
                <$t>::sqrt(self)
            }
            fn exp(self) -> Self {
                <$t>::exp(self)
            }
            fn gemm(
                m: usize,
                k: usize,
                n: usize,
                alpha: Self,
                a: &[Self],
                rsa: usize,
                csa: usize,
                b: &[Self],
                rsb: usize,
                csb: usize,
                beta: Self,
                c: &mut [Self],
                rsc: usize,
                csc: usize,
            ) {
                // The bounds the fast path will touch are checked first.
                let shape = (m, k, n);
                check_gemm_bounds(shape, a, (rsa, csa), b, (rsb, csb), c, (rsc, csc));
                if m == 0 || n == 0 {
                    return;
                }
                if $fast(
                    m,
                    k,
                    n,
                    alpha,
                    a,
                    (rsa, csa),
                    b,
                    (rsb, csb),
                    beta,
                    c,
                    (rsc, csc),
                ) {
                    return;
                }
                Self::matrixmultiply_gemm(m, k, n, alpha, a, rsa, csa, b, rsb, csb, beta, c, rsc, csc)
            }
            fn matrixmultiply_gemm(
                m: usize,
                k: usize,
                n: usize,
                alpha: Self,
                a: &[Self],
                rsa: usize,
                csa: usize,
                b: &[Self],
                rsb: usize,
                csb: usize,
                beta: Self,
                c: &mut [Self],
                rsc: usize,
                csc: usize,
            ) {
                let shape = (m, k, n);
                check_gemm_bounds(shape, a, (rsa, csa), b, (rsb, csb), c, (rsc, csc));
                if m == 0 || n == 0 {
                    return;
                }
                // SAFETY: every index the kernel uses, i·rs + j·cs for i < rows and j < cols,
                // lies inside its slice (asserted above); C does not alias A or B (a
                // `&mut` and two `&` borrows cannot overlap).
                unsafe {
                    $gemm(
                        m,
                        k,
                        n,
                        alpha,
                        a.as_ptr(),
                        rsa as isize,
                        csa as isize,
                        b.as_ptr(),
                        rsb as isize,
                        csb as isize,
                        beta,
                        c.as_mut_ptr(),
                        rsc as isize,
                        csc as isize,
                    )
                }
            }
            $($wide)*
        }
    };
}

/// f64 has no fast path: it runs only in the gradient checks.
#[allow(clippy::too_many_arguments)]
fn no_fast_path(
    _: usize,
    _: usize,
    _: usize,
    _: f64,
    _: &[f64],
    _: (usize, usize),
    _: &[f64],
    _: (usize, usize),
    _: f64,
    _: &mut [f64],
    _: (usize, usize),
) -> bool {
    false
}

// f32 products take `gemm::sgemm` (bit-identical, no packing) where it applies.
real_impl!(f32, matrixmultiply::sgemm, crate::gemm::sgemm, fast_tanh, {
    fn tanh_slice(x: &mut [f32]) {
        crate::wide::tanh(x)
    }
    fn tanh_backward_slice(y: &[f32], dy: &mut [f32]) {
        crate::wide::tanh_backward(y, dy)
    }
    fn l2norm_forward_rows(x: &[f32], width: usize, y: &mut [f32], norms: &mut [f32]) {
        crate::wide::l2norm_forward(x, width, y, norms)
    }
    fn row_dots(a: &[f32], b: &[f32], width: usize, out: &mut [f32]) {
        crate::wide::row_dots(a, b, width, out)
    }
    fn l2norm_backward_rows(y: &[f32], norms: &[f32], width: usize, dy: &[f32], dx: &mut [f32]) {
        crate::wide::l2norm_backward(y, norms, width, dy, dx)
    }
    fn row_op(op: RowOp<'_, f32>) {
        crate::wide::row_op(op)
    }
});
real_impl!(f64, matrixmultiply::dgemm, no_fast_path, exact_tanh, {});

/// A dense layer's shape and where its parameters sit in a flat parameter vector.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub struct Dense {
    /// Inputs.
    pub inputs: usize,
    /// Outputs.
    pub outputs: usize,
    /// Offset of the weight `[out × in]`.
    pub w: usize,
    /// Offset of the bias `[out]`.
    pub b: usize,
}

impl Dense {
    /// Allocates the layer at the end of a parameter layout of length `*len`.
    pub fn alloc(inputs: usize, outputs: usize, len: &mut usize) -> Dense {
        let d = Dense {
            inputs,
            outputs,
            w: *len,
            b: *len + inputs * outputs,
        };
        *len += inputs * outputs + outputs;
        d
    }

    /// The weight slice.
    pub fn weight<'p, R>(&self, p: &'p [R]) -> &'p [R] {
        &p[self.w..self.w + self.inputs * self.outputs]
    }

    /// The bias slice.
    pub fn bias<'p, R>(&self, p: &'p [R]) -> &'p [R] {
        &p[self.b..self.b + self.outputs]
    }

    /// `y = x Wᵀ + b` for `rows` rows.
    #[cfg(test)]
    pub fn forward<R: Real>(&self, p: &[R], x: &[R], rows: usize, y: &mut [R]) {
        self.forward_with(p, None, x, rows, y)
    }

    /// [`Dense::forward`], given (optionally) `wt`: the parameters with every weight
    /// transposed ([`crate::model::Model::transposed`]), so that the product reads `Wᵀ`'s
    /// rows directly instead of transposing `W` on each call — the same numbers, bit for
    /// bit. A rollout evaluates fixed parameters thousands of times.
    pub fn forward_with<R: Real>(
        &self,
        p: &[R],
        wt: Option<&[R]>,
        x: &[R],
        rows: usize,
        y: &mut [R],
    ) {
        let (i, o) = (self.inputs, self.outputs);
        let b = self.bias(p);
        for r in y[..rows * o].chunks_exact_mut(o) {
            r.copy_from_slice(b);
        }
        let (w, rsb, csb) = match wt {
            Some(wt) => (&wt[self.w..self.w + i * o], o, 1),
            None => (self.weight(p), 1, i),
        };
        R::gemm(rows, i, o, R::ONE, x, i, 1, w, rsb, csb, R::ONE, y, o, 1);
    }

    /// Writes this layer's `Wᵀ` (`[in × out]`, row-major) into `wt` at the weight's offset.
    pub fn transpose_into<R: Real>(&self, p: &[R], wt: &mut [R]) {
        let (i, o) = (self.inputs, self.outputs);
        let w = self.weight(p);
        let out = &mut wt[self.w..self.w + i * o];
        for (j, row) in w.chunks_exact(i).enumerate() {
            for (k, &v) in row.iter().enumerate() {
                out[k * o + j] = v;
            }
        }
    }

    /// Writes `dx = dy · W[:, cols]`: the input gradient's columns `cols` only (`dx` is
    /// `rows × cols.len()`). Each element is the one [`Dense::backward`] forms.
    pub fn input_gradient_cols<R: Real>(
        &self,
        p: &[R],
        dy: &[R],
        rows: usize,
        cols: std::ops::Range<usize>,
        dx: &mut [R],
    ) {
        let (i, o) = (self.inputs, self.outputs);
        let w = &self.weight(p)[cols.start..];
        R::gemm(
            rows,
            o,
            cols.len(),
            R::ONE,
            dy,
            o,
            1,
            w,
            i,
            1,
            R::ZERO,
            dx,
            cols.len(),
            1,
        );
    }

    /// Given `dy`, accumulates `dW += dyᵀ x`, `db += Σ dy` into `g`, and writes `dx = dy W`
    /// (if asked).
    pub fn backward<R: Real>(
        &self,
        p: &[R],
        x: &[R],
        dy: &[R],
        rows: usize,
        g: &mut [R],
        dx: Option<&mut [R]>,
    ) {
        let (i, o) = (self.inputs, self.outputs);
        {
            let gw = &mut g[self.w..self.w + i * o];
            R::gemm(o, rows, i, R::ONE, dy, 1, o, x, i, 1, R::ONE, gw, i, 1);
        }
        add_row_sums(&dy[..rows * o], o, &mut g[self.b..self.b + o]);
        if let Some(dx) = dx {
            R::gemm(
                rows,
                o,
                i,
                R::ONE,
                dy,
                o,
                1,
                self.weight(p),
                i,
                1,
                R::ZERO,
                dx,
                i,
                1,
            );
        }
    }
}

/// `y = tanh(x)` in place.
pub fn tanh_inplace<R: Real>(x: &mut [R]) {
    R::tanh_slice(x)
}

/// [`tanh_inplace`]'s one definition, compiled per vector width.
#[inline(always)]
pub(crate) fn tanh_inplace_body<R: Real>(x: &mut [R]) {
    x.iter_mut().for_each(|v| *v = v.tanh());
}

/// Backward of tanh given its output `y`: `dx = dy · (1 − y²)`, in place on `dy`.
pub fn tanh_backward<R: Real>(y: &[R], dy: &mut [R]) {
    R::tanh_backward_slice(y, dy)
}

/// [`tanh_backward`]'s one definition, compiled per vector width.
#[inline(always)]
pub(crate) fn tanh_backward_body<R: Real>(y: &[R], dy: &mut [R]) {
    for (d, &v) in dy.iter_mut().zip(y) {
        *d *= R::ONE - v * v;
    }
}

/// Smallest norm L2 normalisation divides by (as the runtime's).
pub const L2_EPS: f64 = 1e-12;

/// Row-wise `y = x / max(‖x‖, ε)`; writes the norms into `norms`.
pub fn l2norm_forward<R: Real>(x: &[R], width: usize, y: &mut [R], norms: &mut [R]) {
    R::l2norm_forward_rows(x, width, y, norms)
}

/// [`l2norm_forward`]'s one definition, compiled per vector width.
#[inline(always)]
pub(crate) fn l2norm_forward_body<R: Real>(x: &[R], width: usize, y: &mut [R], norms: &mut [R]) {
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
pub fn l2norm_backward<R: Real>(y: &[R], norms: &[R], width: usize, dy: &[R], dx: &mut [R]) {
    R::l2norm_backward_rows(y, norms, width, dy, dx)
}

/// [`l2norm_backward`]'s one definition, compiled per vector width.
#[inline(always)]
pub(crate) fn l2norm_backward_body<R: Real>(
    y: &[R],
    norms: &[R],
    width: usize,
    dy: &[R],
    dx: &mut [R],
) {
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
pub(crate) fn row_dots_body<R: Real>(a: &[R], b: &[R], width: usize, out: &mut [R]) {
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

/// A graph's neighbour lists (undirected edges, in edge-list order as the runtime sums).
#[derive(Clone, Debug)]
pub struct Neighbours {
    /// Per node, its neighbours.
    pub of: Vec<Vec<usize>>,
}

impl Neighbours {
    /// From undirected edges on `nodes` nodes.
    pub fn new(nodes: usize, edges: &[(usize, usize)]) -> Self {
        let mut of = vec![Vec::new(); nodes];
        for (i, list) in of.iter_mut().enumerate() {
            for &(a, b) in edges {
                if a == i {
                    list.push(b);
                } else if b == i {
                    list.push(a);
                }
            }
        }
        Neighbours { of }
    }
}

/// Per node row: `[h_i ; mean of h_j over i's neighbours]` (`out` is `[rows × 2d]`).
pub fn concat_mean_forward<R: Real>(
    h: &[R],
    samples: usize,
    nodes: usize,
    d: usize,
    nb: &Neighbours,
    out: &mut [R],
) {
    R::row_op(RowOp::ConcatMeanForward {
        h,
        samples,
        nodes,
        d,
        nb,
        out,
    })
}

/// [`concat_mean_forward`]'s one definition, compiled per vector width.
#[inline(always)]
fn concat_mean_forward_body<R: Real>(
    h: &[R],
    samples: usize,
    nodes: usize,
    d: usize,
    nb: &Neighbours,
    out: &mut [R],
) {
    for s in 0..samples {
        for i in 0..nodes {
            let row = (s * nodes + i) * 2 * d;
            let (own, agg) = out[row..row + 2 * d].split_at_mut(d);
            copy16(own, &h[(s * nodes + i) * d..(s * nodes + i + 1) * d]);
            let list = &nb.of[i];
            let c = list.len();
            // The mean sixteen columns at a time, its sum held in registers: from zero, the
            // neighbours in list order, then scaled.
            let mean = |acc: &mut [R]| {
                if c.is_power_of_two() {
                    // x / 2ⁿ is exactly x · 2⁻ⁿ (the same real number, rounded once), and
                    // a multiplication is a fraction of a division's cost.
                    let inv = R::ONE / R::of(c as f64);
                    acc.iter_mut().for_each(|v| *v *= inv);
                } else if c > 0 {
                    let c = R::of(c as f64);
                    acc.iter_mut().for_each(|v| *v = *v / c);
                }
            };
            let mut c0 = 0;
            while c0 + 16 <= d {
                let mut acc = [R::ZERO; 16];
                for &j in list {
                    let x = &h[(s * nodes + j) * d + c0..(s * nodes + j) * d + c0 + 16];
                    for k in 0..16 {
                        acc[k] += x[k];
                    }
                }
                mean(&mut acc);
                agg[c0..c0 + 16].copy_from_slice(&acc);
                c0 += 16;
            }
            // The last columns one by one, each sum in a register (a masked vector sum
            // through memory stalled on every store-to-load forward).
            for (k, a) in agg.iter_mut().enumerate().skip(c0) {
                let mut sum = R::ZERO;
                for &j in list {
                    sum += h[(s * nodes + j) * d + k];
                }
                *a = sum;
            }
            mean(&mut agg[c0..]);
        }
    }
}

/// `acc[i] += x[i]`, sixteen at a time (see [`by_sixteen`]).
#[inline(always)]
fn add_into<R: Real>(acc: &mut [R], x: &[R]) {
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

/// Backward of [`concat_mean_forward`]: `dh` (zeroed by the caller or accumulated into).
pub fn concat_mean_backward<R: Real>(
    dout: &[R],
    samples: usize,
    nodes: usize,
    d: usize,
    nb: &Neighbours,
    dh: &mut [R],
) {
    R::row_op(RowOp::ConcatMeanBackward {
        dout,
        samples,
        nodes,
        d,
        nb,
        dh,
    })
}

/// [`concat_mean_backward`]'s one definition, compiled per vector width.
#[inline(always)]
fn concat_mean_backward_body<R: Real>(
    dout: &[R],
    samples: usize,
    nodes: usize,
    d: usize,
    nb: &Neighbours,
    dh: &mut [R],
) {
    // Node i passes its own part to dh[i] and its mean part, scaled by 1/|N(i)|, to each
    // neighbour's: destination j takes its terms in the order of i, as a loop over i adding
    // into memory would — but summed in registers (each row's repeated read-modify-write
    // through memory waited on store forwarding: 8 µs for a paper-size chunk's round).
    let inv: Vec<R> = nb
        .of
        .iter()
        .map(|l| R::ONE / R::of(l.len() as f64))
        .collect();
    // Per destination node, its terms in order: (source node, its mean part?).
    let plan: Vec<Vec<(usize, bool)>> = (0..nodes)
        .map(|j| {
            (0..nodes)
                .flat_map(|i| {
                    let own = (i == j).then_some((i, false));
                    let mean = nb.of[i].iter().filter(|&&n| n == j).map(move |_| (i, true));
                    own.into_iter().chain(mean)
                })
                .collect()
        })
        .collect();
    for s in 0..samples {
        for (j, plan) in plan.iter().enumerate() {
            let terms = || {
                plan.iter().map(|&(i, mean)| {
                    let row = (s * nodes + i) * 2 * d;
                    if mean {
                        (&dout[row + d..row + 2 * d], Some(inv[i]))
                    } else {
                        (&dout[row..row + d], None)
                    }
                })
            };
            accumulate(&mut dh[(s * nodes + j) * d..(s * nodes + j + 1) * d], terms);
        }
    }
}

/// `dst[c] = ((dst[c] + t₁[c]) + t₂[c]) + …` for the terms `terms()` yields in order, each a
/// row and an optional factor (`x[c]·k` rounded, then added), sixteen columns at a time with
/// the sums in registers; the same additions in the same order as adding each term into
/// `dst` in turn.
#[inline(always)]
fn accumulate<'a, R: Real, I: Iterator<Item = (&'a [R], Option<R>)>>(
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

/// The GNN head's input rows: per sample `b` and joint `k`, `[h_{k+1} ; h_0 ; e_robot ;
/// e_env]` (node 0 is the torso), the embeddings read from the parameters.
#[derive(Clone, Copy, Debug)]
pub struct JointRows<'a> {
    /// Joints per sample (nodes − 1).
    pub joints: usize,
    /// Each sample's robot.
    pub robot: &'a [usize],
    /// Each sample's ground.
    pub ground: &'a [usize],
    /// Offset of the robot embedding table in the parameters, and its width.
    pub robot_emb: (usize, usize),
    /// Offset of the ground embedding table in the parameters, and its width.
    pub env_emb: (usize, usize),
}

impl JointRows<'_> {
    /// The head input's width for node features of width `d`.
    pub fn width(&self, d: usize) -> usize {
        2 * d + self.robot_emb.1 + self.env_emb.1
    }
}

/// Writes the head's input rows ([`JointRows`]) from node features `h` (`[rows × d]`, `nodes`
/// rows per sample) and the embeddings in `p`.
pub fn joint_rows_forward<R: Real>(
    h: &[R],
    nodes: usize,
    d: usize,
    e: &JointRows<'_>,
    p: &[R],
    out: &mut [R],
) {
    R::row_op(RowOp::JointRowsForward {
        h,
        nodes,
        d,
        e,
        p,
        out,
    })
}

/// [`joint_rows_forward`]'s one definition, compiled per vector width.
#[inline(always)]
fn joint_rows_forward_body<R: Real>(
    h: &[R],
    nodes: usize,
    d: usize,
    e: &JointRows<'_>,
    p: &[R],
    out: &mut [R],
) {
    let (j, width) = (e.joints, e.width(d));
    let ((ra, re), (ea, ee)) = (e.robot_emb, e.env_emb);
    for (b, (&robot, &ground)) in e.robot.iter().zip(e.ground).enumerate() {
        for k in 0..j {
            let r = &mut out[(b * j + k) * width..(b * j + k + 1) * width];
            copy16(
                &mut r[..d],
                &h[(b * nodes + k + 1) * d..(b * nodes + k + 2) * d],
            );
            copy16(&mut r[d..2 * d], &h[(b * nodes) * d..(b * nodes + 1) * d]);
            copy16(
                &mut r[2 * d..2 * d + re],
                &p[ra + robot * re..ra + (robot + 1) * re],
            );
            copy16(
                &mut r[2 * d + re..],
                &p[ea + ground * ee..ea + (ground + 1) * ee],
            );
        }
    }
}

/// Backward of [`joint_rows_forward`]: adds each row's node parts into `dh` (zeroed by the
/// caller) and its embedding parts into the gradient `g`, rows in order.
pub fn joint_rows_backward<R: Real>(
    dout: &[R],
    nodes: usize,
    d: usize,
    e: &JointRows<'_>,
    dh: &mut [R],
    g: &mut [R],
) {
    R::row_op(RowOp::JointRowsBackward {
        dout,
        nodes,
        d,
        e,
        dh,
        g,
    })
}

/// [`joint_rows_backward`]'s one definition, compiled per vector width.
#[inline(always)]
fn joint_rows_backward_body<R: Real>(
    dout: &[R],
    nodes: usize,
    d: usize,
    e: &JointRows<'_>,
    dh: &mut [R],
    g: &mut [R],
) {
    // Every destination row takes its terms in row order (sample, then joint), summed in
    // registers ([`accumulate`]): a joint's node row one term, the torso's one per joint,
    // an embedding row one per joint of every sample of its robot (or ground).
    let (j, width) = (e.joints, e.width(d));
    let ((ra, re), (ea, ee)) = (e.robot_emb, e.env_emb);
    let part = |b: usize, k: usize, at: usize, len: usize| {
        let row = (b * j + k) * width;
        &dout[row + at..row + at + len]
    };
    let samples = e.robot.len();
    for b in 0..samples {
        for k in 0..j {
            let dst = &mut dh[(b * nodes + k + 1) * d..(b * nodes + k + 2) * d];
            accumulate(dst, || std::iter::once((part(b, k, 0, d), None)));
        }
        let torso = &mut dh[(b * nodes) * d..(b * nodes + 1) * d];
        accumulate(torso, || (0..j).map(move |k| (part(b, k, d, d), None)));
    }
    // Each table row once, at its first sample.
    for (table, at, width, first) in [(e.robot, ra, re, 2 * d), (e.ground, ea, ee, 2 * d + re)] {
        for b in 0..samples {
            let row = table[b];
            if table[..b].contains(&row) {
                continue;
            }
            let terms = || {
                (b..samples)
                    .filter(move |&b2| table[b2] == row)
                    .flat_map(move |b2| (0..j).map(move |k| (part(b2, k, first, width), None)))
            };
            accumulate(&mut g[at + row * width..at + (row + 1) * width], terms);
        }
    }
}

/// `out.copy_from_slice(x)` for short rows, inline and sixteen at a time (a call to
/// `memcpy` per 32-float row cost more than the copy).
#[inline(always)]
fn copy16<R: Real>(out: &mut [R], x: &[R]) {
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

/// `gb[j] += Σ_r dy[r][j]` over the rows of `dy` (`width` apart), in row order: a dense
/// layer's bias gradient.
pub fn add_row_sums<R: Real>(dy: &[R], width: usize, gb: &mut [R]) {
    R::row_op(RowOp::AddRowSums { dy, width, gb })
}

/// The layers' row gathers, scatters and sums, as one operation per call of
/// [`Real::row_op`] (so that one hook, compiled for AVX-512F once, serves them all); each
/// variant holds its function's arguments.
pub enum RowOp<'a, R> {
    /// [`concat_mean_forward`].
    ConcatMeanForward {
        h: &'a [R],
        samples: usize,
        nodes: usize,
        d: usize,
        nb: &'a Neighbours,
        out: &'a mut [R],
    },
    /// [`concat_mean_backward`].
    ConcatMeanBackward {
        dout: &'a [R],
        samples: usize,
        nodes: usize,
        d: usize,
        nb: &'a Neighbours,
        dh: &'a mut [R],
    },
    /// [`joint_rows_forward`].
    JointRowsForward {
        h: &'a [R],
        nodes: usize,
        d: usize,
        e: &'a JointRows<'a>,
        p: &'a [R],
        out: &'a mut [R],
    },
    /// [`joint_rows_backward`].
    JointRowsBackward {
        dout: &'a [R],
        nodes: usize,
        d: usize,
        e: &'a JointRows<'a>,
        dh: &'a mut [R],
        g: &'a mut [R],
    },
    /// [`add_row_sums`].
    AddRowSums {
        dy: &'a [R],
        width: usize,
        gb: &'a mut [R],
    },
}

/// [`Real::row_op`]'s one definition, compiled per vector width.
#[inline(always)]
pub(crate) fn row_op_body<R: Real>(op: RowOp<'_, R>) {
    match op {
        RowOp::ConcatMeanForward {
            h,
            samples,
            nodes,
            d,
            nb,
            out,
        } => concat_mean_forward_body(h, samples, nodes, d, nb, out),
        RowOp::ConcatMeanBackward {
            dout,
            samples,
            nodes,
            d,
            nb,
            dh,
        } => concat_mean_backward_body(dout, samples, nodes, d, nb, dh),
        RowOp::JointRowsForward {
            h,
            nodes,
            d,
            e,
            p,
            out,
        } => joint_rows_forward_body(h, nodes, d, e, p, out),
        RowOp::JointRowsBackward {
            dout,
            nodes,
            d,
            e,
            dh,
            g,
        } => joint_rows_backward_body(dout, nodes, d, e, dh, g),
        RowOp::AddRowSums { dy, width, gb } => add_row_sums_body(dy, width, gb),
    }
}

/// [`add_row_sums`]' definition.
#[inline(always)]
fn add_row_sums_body<R: Real>(dy: &[R], width: usize, gb: &mut [R]) {
    // Sixteen columns at a time, their sums held in registers across the rows (summed
    // through memory, each row's add waited on the previous row's store).
    let mut c0 = 0;
    while c0 + 16 <= width {
        let mut acc = [R::ZERO; 16];
        acc.copy_from_slice(&gb[c0..c0 + 16]);
        for r in dy.chunks_exact(width) {
            let x = &r[c0..c0 + 16];
            for k in 0..16 {
                acc[k] += x[k];
            }
        }
        gb[c0..c0 + 16].copy_from_slice(&acc);
        c0 += 16;
    }
    if c0 < width {
        for r in dy.chunks_exact(width) {
            add_into(&mut gb[c0..], &r[c0..]);
        }
    }
}

/// `log N(a | μ, σ²)` summed over `k` dimensions, for rows of `mean` and `action`, with
/// per-dimension `log σ`.
pub fn gaussian_log_prob<R: Real>(
    mean: &[R],
    log_std: &[R],
    action: &[R],
    k: usize,
    out: &mut [R],
) {
    let half_log_2pi = R::of(0.5 * (2.0 * std::f64::consts::PI).ln());
    for ((m, a), o) in mean
        .chunks_exact(k)
        .zip(action.chunks_exact(k))
        .zip(out.iter_mut())
    {
        let mut s = R::ZERO;
        for j in 0..k {
            let z = (a[j] - m[j]) / log_std[j].exp();
            s -= R::of(0.5) * z * z + log_std[j] + half_log_2pi;
        }
        *o = s;
    }
}

/// Gradients of `Σ_rows w_row · log p(row)` with respect to the mean (per row) and `log σ`
/// (accumulated).
pub fn gaussian_log_prob_backward<R: Real>(
    mean: &[R],
    log_std: &[R],
    action: &[R],
    k: usize,
    w: &[R],
    dmean: &mut [R],
    dlog_std: &mut [R],
) {
    for (((m, a), dm), &wr) in mean
        .chunks_exact(k)
        .zip(action.chunks_exact(k))
        .zip(dmean.chunks_exact_mut(k))
        .zip(w)
    {
        for j in 0..k {
            let s = log_std[j].exp();
            let z = (a[j] - m[j]) / s;
            dm[j] = wr * z / s;
            dlog_std[j] += wr * (z * z - R::ONE);
        }
    }
}

/// Entropy of the diagonal Gaussian, `Σ_j (½ + ½ ln 2π + log σ_j)`; its gradient with
/// respect to each `log σ_j` is 1.
pub fn gaussian_entropy<R: Real>(log_std: &[R]) -> R {
    let c = R::of(0.5 + 0.5 * (2.0 * std::f64::consts::PI).ln());
    log_std.iter().fold(R::ZERO, |a, &l| a + c + l)
}

/// The worst relative error between `analytic` and central differences of `f` at `x`
/// (step 1e-6; relative to max(|numeric|, |analytic|, `floor`)). For the gradient checks.
#[cfg(test)]
pub(crate) fn worst_fd_error(
    x: &[f64],
    analytic: &[f64],
    floor: f64,
    f: &dyn Fn(&[f64]) -> f64,
) -> f64 {
    let h = 1e-6;
    let mut worst = 0.0f64;
    let mut p = x.to_vec();
    for i in 0..x.len() {
        p[i] = x[i] + h;
        let fp = f(&p);
        p[i] = x[i] - h;
        let fm = f(&p);
        p[i] = x[i];
        let num = (fp - fm) / (2.0 * h);
        worst = worst.max((num - analytic[i]).abs() / num.abs().max(analytic[i].abs()).max(floor));
    }
    worst
}

#[cfg(test)]
mod tests {
    //! Finite-difference gradient checks of every layer, in f64 (relative error ≤ 1e-6,
    //! well inside the 1e-3).
    use super::*;
    use rand::{Rng, SeedableRng};

    fn rand_vec(n: usize, seed: u64) -> Vec<f64> {
        let mut r = rand::rngs::SmallRng::seed_from_u64(seed);
        (0..n).map(|_| r.random_range(-1.0..1.0)).collect()
    }

    /// Checks `analytic` against central differences of `f` at `x`.
    fn check(x: &[f64], f: &dyn Fn(&[f64]) -> f64, analytic: &[f64], what: &str) {
        let worst = worst_fd_error(x, analytic, 1e-3, f);
        assert!(worst < 1e-6, "{what}: worst relative error {worst}");
    }

    #[test]
    fn dense_gradients() {
        let (rows, i, o) = (5, 7, 4);
        let mut len = 0;
        let d = Dense::alloc(i, o, &mut len);
        let p = rand_vec(len, 1);
        let x = rand_vec(rows * i, 2);
        let up = rand_vec(rows * o, 3); // loss = Σ up ⊙ y
        let loss = |p: &[f64], x: &[f64]| {
            let mut y = vec![0.0; rows * o];
            d.forward(p, x, rows, &mut y);
            y.iter().zip(&up).map(|(a, b)| a * b).sum::<f64>()
        };
        let mut g = vec![0.0; len];
        let mut dx = vec![0.0; rows * i];
        d.backward(&p, &x, &up, rows, &mut g, Some(&mut dx));
        check(&p, &|p| loss(p, &x), &g, "dense dW, db");
        check(&x, &|x| loss(&p, x), &dx, "dense dx");
    }

    #[test]
    fn tanh_and_l2norm_gradients() {
        let (rows, w) = (3, 6);
        let x = rand_vec(rows * w, 4);
        let up = rand_vec(rows * w, 5);
        let loss = |x: &[f64]| {
            let mut y = x.to_vec();
            tanh_inplace(&mut y);
            let mut z = vec![0.0; rows * w];
            let mut n = vec![0.0; rows];
            l2norm_forward(&y, w, &mut z, &mut n);
            z.iter().zip(&up).map(|(a, b)| a * b).sum::<f64>()
        };
        let mut y = x.clone();
        tanh_inplace(&mut y);
        let mut z = vec![0.0; rows * w];
        let mut n = vec![0.0; rows];
        l2norm_forward(&y, w, &mut z, &mut n);
        let mut dy = vec![0.0; rows * w];
        l2norm_backward(&z, &n, w, &up, &mut dy);
        tanh_backward(&y, &mut dy);
        check(&x, &loss, &dy, "tanh ∘ l2norm");
    }

    #[test]
    fn mean_aggregation_gradients() {
        let (samples, nodes, d) = (2, 5, 3);
        let nb = Neighbours::new(nodes, &[(0, 1), (1, 2), (1, 3), (3, 4)]);
        let h = rand_vec(samples * nodes * d, 6);
        let up = rand_vec(samples * nodes * 2 * d, 7);
        let loss = |h: &[f64]| {
            let mut o = vec![0.0; samples * nodes * 2 * d];
            concat_mean_forward(h, samples, nodes, d, &nb, &mut o);
            o.iter().zip(&up).map(|(a, b)| a * b).sum::<f64>()
        };
        let mut dh = vec![0.0; h.len()];
        concat_mean_backward(&up, samples, nodes, d, &nb, &mut dh);
        check(&h, &loss, &dh, "concat + mean aggregation");
    }

    #[test]
    fn gaussian_gradients() {
        let (rows, k) = (4, 3);
        let mean = rand_vec(rows * k, 8);
        let ls: Vec<f64> = rand_vec(k, 9).iter().map(|v| 0.5 * v).collect();
        let act = rand_vec(rows * k, 10);
        let w = rand_vec(rows, 11);
        let lp = |mean: &[f64], ls: &[f64]| {
            let mut o = vec![0.0; rows];
            gaussian_log_prob(mean, ls, &act, k, &mut o);
            o.iter().zip(&w).map(|(a, b)| a * b).sum::<f64>()
        };
        let mut dm = vec![0.0; rows * k];
        let mut dls = vec![0.0; k];
        gaussian_log_prob_backward(&mean, &ls, &act, k, &w, &mut dm, &mut dls);
        check(&mean, &|m| lp(m, &ls), &dm, "log-prob d mean");
        check(&ls, &|l| lp(&mean, l), &dls, "log-prob d log σ");
        let ones = vec![1.0; k];
        check(&ls, &|l| gaussian_entropy(l), &ones, "entropy d log σ");
        // And the density itself against the closed form for one dimension.
        let mut o = [0.0];
        gaussian_log_prob(&[0.3], &[0.2f64.ln()], &[0.5], 1, &mut o);
        let want = -0.5 * ((0.5 - 0.3) / 0.2f64).powi(2)
            - 0.2f64.ln()
            - 0.5 * (2.0 * std::f64::consts::PI).ln();
        assert!((o[0] - want).abs() < 1e-12);
    }

    #[test]
    fn f32_and_f64_agree() {
        let (rows, i, o) = (64, 33, 17);
        let mut len = 0;
        let d = Dense::alloc(i, o, &mut len);
        let p64 = rand_vec(len, 12);
        let x64 = rand_vec(rows * i, 13);
        let p32: Vec<f32> = p64.iter().map(|&v| v as f32).collect();
        let x32: Vec<f32> = x64.iter().map(|&v| v as f32).collect();
        let mut y64 = vec![0.0; rows * o];
        let mut y32 = vec![0.0f32; rows * o];
        d.forward(&p64, &x64, rows, &mut y64);
        d.forward(&p32, &x32, rows, &mut y32);
        for (a, b) in y64.iter().zip(&y32) {
            assert!((a - *b as f64).abs() < 1e-5);
        }
    }
}

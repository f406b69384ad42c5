//! The scalar types the layers run on: f32 for training, f64 for the finite-difference
//! gradient checks. The trait declares the scalar arithmetic, the matrix product and the
//! element loops that have a vector form; [`super::float`] implements it for both types.

use super::graph::RowOp;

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

    /// `x = tanh(x)` element by element ([`super::loops::tanh_inplace_body`]; f32: compiled for AVX-512F where present, [`super::simd`]).
    fn tanh_slice(x: &mut [Self]);

    /// `dy *= 1 − y²` element by element ([`super::loops::tanh_backward_body`]; f32: compiled for AVX-512F where present).
    fn tanh_backward_slice(y: &[Self], dy: &mut [Self]);

    /// `out[r] = Σ_k a[r][k]·b[r][k]`, each row's sum from zero in k order ([`super::loops::row_dots_body`];
    /// f32: sixteen rows at a time through AVX-512F registers where present).
    fn row_dots(a: &[Self], b: &[Self], width: usize, out: &mut [Self]);

    /// Row-wise L2 normalisation ([`super::loops::l2norm_forward_body`]; f32: compiled for AVX-512F where present).
    fn l2norm_forward_rows(x: &[Self], width: usize, y: &mut [Self], norms: &mut [Self]);

    /// One of the layers' row gathers, scatters and sums ([`super::graph::RowOp`]; f32: compiled for
    /// AVX-512F where present).
    fn row_op(op: RowOp<'_, Self>);

    /// Backward of row-wise L2 normalisation ([`super::loops::l2norm_backward_body`]; f32: compiled for AVX-512F where present).
    fn l2norm_backward_rows(y: &[Self], norms: &[Self], width: usize, dy: &[Self], dx: &mut [Self]);
}

//! [`Real`] for f32 (the trainer's: products through [`super::gemm::sgemm`] where it
//! applies, element loops through [`super::simd`]) and f64 (the gradient checks':
//! `matrixmultiply` and the plain loops).

use super::gemm::check_bounds;
use super::graph::RowOp;
use super::loops::{
    l2norm_backward_body, l2norm_forward_body, row_dots_body, tanh_backward_body, tanh_inplace_body,
};
use super::real::Real;
use super::rows::row_op_body;
use super::simd;

/// The f32 tanh: the runtime's (`strider_runtime::math::tanh`, a rational form with max
/// error ~1e-7), so the trainer's f32 forward and the deployed policy use one function.
use strider_runtime::math::tanh as fast_tanh;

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
                // Both paths check the bounds they touch (the fast one before it decides).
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
                check_bounds(shape, a, (rsa, csa), b, (rsb, csb), c, (rsc, csc));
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

// f32 products take `sgemm` (bit-identical, no packing) where it applies.
real_impl!(f32, matrixmultiply::sgemm, super::gemm::sgemm, fast_tanh, {
    fn tanh_slice(x: &mut [f32]) {
        simd::tanh(x)
    }
    fn tanh_backward_slice(y: &[f32], dy: &mut [f32]) {
        simd::tanh_backward(y, dy)
    }
    fn l2norm_forward_rows(x: &[f32], width: usize, y: &mut [f32], norms: &mut [f32]) {
        simd::l2norm_forward(x, width, y, norms)
    }
    fn row_dots(a: &[f32], b: &[f32], width: usize, out: &mut [f32]) {
        simd::row_dots(a, b, width, out)
    }
    fn l2norm_backward_rows(y: &[f32], norms: &[f32], width: usize, dy: &[f32], dx: &mut [f32]) {
        simd::l2norm_backward(y, norms, width, dy, dx)
    }
    fn row_op(op: RowOp<'_, f32>) {
        simd::row_op(op)
    }
});

real_impl!(f64, matrixmultiply::dgemm, no_fast_path, exact_tanh, {
    fn tanh_slice(x: &mut [f64]) {
        tanh_inplace_body(x)
    }
    fn tanh_backward_slice(y: &[f64], dy: &mut [f64]) {
        tanh_backward_body(y, dy)
    }
    fn l2norm_forward_rows(x: &[f64], width: usize, y: &mut [f64], norms: &mut [f64]) {
        l2norm_forward_body(x, width, y, norms)
    }
    fn row_dots(a: &[f64], b: &[f64], width: usize, out: &mut [f64]) {
        row_dots_body(a, b, width, out)
    }
    fn l2norm_backward_rows(y: &[f64], norms: &[f64], width: usize, dy: &[f64], dx: &mut [f64]) {
        l2norm_backward_body(y, norms, width, dy, dx)
    }
    fn row_op(op: RowOp<'_, f64>) {
        row_op_body(op)
    }
});

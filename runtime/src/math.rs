//! The scalar functions of the forward pass, defined once for the runtime and the trainer.
//!
//! Everything here is plain IEEE-754 f32 arithmetic (multiply, add, divide, compare) in a
//! fixed order, so it gives the same bits on every platform — no libm variant, no fused
//! multiply-add.

/// tanh as a branch-free rational function: Eigen's `ptanh_float` coefficients, an odd
/// degree-13/6 Padé form on `[−7.9988, 7.9988]`, clamped outside (max error ~1e-7 against
/// the exact tanh; Eigen's shortcut `tanh(x) = x` for `|x| < 4e-4` is left out, the form is
/// as accurate there). About a third the cost of libm's `tanhf` on a Cortex-M4F, and the
/// trainer's f32 forward uses the same function, so trained and deployed policies agree.
#[inline]
pub fn tanh(x: f32) -> f32 {
    let x = x.clamp(-TANH_CLAMP, TANH_CLAMP);
    let x2 = x * x;
    let mut p = TANH_P[0];
    for &c in &TANH_P[1..] {
        p = p * x2 + c;
    }
    let mut q = TANH_Q[0];
    for &c in &TANH_Q[1..] {
        q = q * x2 + c;
    }
    x * p / q
}

/// Where [`tanh`] clamps its argument.
#[allow(clippy::excessive_precision)] // the published coefficients, as given
pub(crate) const TANH_CLAMP: f32 = 7.998_811_7;

/// [`tanh`]'s numerator in `x²`, highest power first (times `x`).
#[allow(clippy::excessive_precision)]
pub(crate) const TANH_P: [f32; 7] = [
    -2.760_768_5e-16,
    2.000_187_9e-13,
    -8.604_671_5e-11,
    5.122_297e-8,
    1.485_722_4e-5,
    6.372_619_3e-4,
    4.893_524_6e-3,
];

/// [`tanh`]'s denominator in `x²`, highest power first.
#[allow(clippy::excessive_precision)]
pub(crate) const TANH_Q: [f32; 4] = [
    1.198_258_4e-6,
    1.185_347_1e-4,
    2.268_434_6e-3,
    4.893_525_2e-3,
];

/// `v[i] = tanh(v[i])` (one loop, so the coefficients stay in registers).
#[inline]
pub fn tanh_in_place(v: &mut [f32]) {
    v.iter_mut().for_each(|x| *x = tanh(*x));
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn tanh_is_accurate_and_saturates() {
        let mut worst = 0.0f64;
        for i in -200_000..=200_000 {
            let x = i as f32 * 1e-4;
            worst = worst.max((tanh(x) as f64 - libm::tanh(x as f64)).abs());
        }
        assert!(worst < 5e-7, "max |tanh − exact| = {worst}");
        assert_eq!(tanh(50.0), tanh(8.0));
        assert!((tanh(50.0) - 1.0).abs() < 1e-6);
        assert_eq!(tanh(-3.0), -tanh(3.0));
        assert_eq!(tanh(0.0), 0.0);
        assert!((tanh(1e-5) - 1e-5).abs() < 1e-11);
        assert!(tanh(f32::NAN).is_nan());
    }
}

//! The forward pass's inner loops, where it spends its time, each in a portable version that
//! defines it and, on hard-float 32-bit ARM (a Cortex-M4F), an assembly version that gives the
//! same bits with fewer instructions (LLVM neither uses `VLDM` here nor keeps the
//! accumulators in registers across the input segments).
//!
//! - [`dense4`]: `out[o] = bias[o] + Σ_j w[o][j] · x[j]`, summed in input order from the
//!   bias, with the weights stored four outputs per input, block after block (see FORMAT.md),
//!   and the input `x` given as the concatenation of up to [`MAX_SEGMENTS`] slices — so the
//!   forward pass never copies `[h_i ; h_N(i)]` or `[h_i ; h_torso ; e_robot ; e_env]`
//!   together. On ARM, two blocks of four outputs at once: per eight inputs one `VLDM` of the
//!   inputs, four of 16 weights and 64 `VMLA.F32` — 1.11 instructions per multiply-accumulate
//!   — with [`crate::math::tanh`] fused in (four lanes at a time). `VMLA.F32` is the chained
//!   multiply-accumulate (the product is rounded before the addition), so the bits are those
//!   of the portable version on any machine.
//! - [`l2_normalise`] and [`mean_of`]: eq. 4 and the one- or two-neighbour mean of eq. 2.
//! - [`sqrt`]: IEEE-754 square root (correctly rounded everywhere: libm's `sqrtf`, or the
//!   M4F's `VSQRT.F32`, one instruction against libm's fifty).
//!
//! Two firmware tests under QEMU check the assembly against the host: HIL episodes frame for
//! frame, and the boot-time probe vectors (half of them past tanh's clamp) bit for bit.
#![cfg_attr(all(target_arch = "arm", target_abi = "eabihf"), allow(unsafe_code))]

/// Most input segments a dense layer takes (a GNN-embedding head has four).
pub(crate) const MAX_SEGMENTS: usize = 4;

/// `out = W x + bias` for `x` the concatenation of `segs` (see the module doc). Returns
/// `false` and leaves `out` alone unless `bias.len() == out.len()`, there are at most
/// [`MAX_SEGMENTS`] segments and `w` holds `⌈rows/4⌉ · 4 · cols` weights.
#[inline]
pub(crate) fn dense4(
    w: &[f32],
    segs: &[&[f32]],
    bias: &[f32],
    out: &mut [f32],
    tanh: bool,
) -> bool {
    let rows = out.len();
    let cols: usize = segs.iter().map(|s| s.len()).sum();
    if bias.len() != rows || segs.len() > MAX_SEGMENTS || w.len() != rows.div_ceil(4) * 4 * cols {
        return false;
    }
    if cols == 0 {
        out.copy_from_slice(bias);
        if tanh {
            crate::math::tanh_in_place(out);
        }
        return true;
    }
    #[cfg(all(target_arch = "arm", target_abi = "eabihf"))]
    arm::dense4(w, segs, cols, bias, out, tanh);
    #[cfg(not(all(target_arch = "arm", target_abi = "eabihf")))]
    {
        portable_dense4(w, segs, cols, bias, out);
        if tanh {
            crate::math::tanh_in_place(out);
        }
    }
    true
}

/// The definition of [`dense4`] (shapes checked by the caller, `cols ≥ 1`).
#[cfg_attr(all(target_arch = "arm", target_abi = "eabihf"), allow(dead_code))]
fn portable_dense4(w: &[f32], segs: &[&[f32]], cols: usize, bias: &[f32], out: &mut [f32]) {
    for (b, wb) in w.chunks_exact(4 * cols).enumerate() {
        let mut a = [0.0f32; 4];
        for (r, a) in a.iter_mut().enumerate() {
            *a = bias.get(4 * b + r).copied().unwrap_or(0.0);
        }
        let [a0, a1, a2, a3] = &mut a;
        let x = segs.iter().flat_map(|s| s.iter());
        for (wj, &xj) in wb.chunks_exact(4).zip(x) {
            let &[w0, w1, w2, w3] = wj else { continue };
            *a0 += w0 * xj;
            *a1 += w1 * xj;
            *a2 += w2 * xj;
            *a3 += w3 * xj;
        }
        for (o, &v) in out.iter_mut().skip(4 * b).zip(&a) {
            *o = v;
        }
    }
}

/// `v ← v / max(‖v‖₂, 1e-12)`, the squares summed in order from zero.
#[inline]
pub(crate) fn l2_normalise(v: &mut [f32]) {
    #[cfg(all(target_arch = "arm", target_abi = "eabihf"))]
    {
        arm::l2_normalise(v)
    }
    #[cfg(not(all(target_arch = "arm", target_abi = "eabihf")))]
    {
        let norm2: f32 = v.iter().fold(0.0, |s, x| s + x * x);
        let norm = sqrt(norm2);
        // `f32::max` without its libcall (and, as it, 1e-12 for a NaN norm).
        let norm = if norm >= 1e-12 { norm } else { 1e-12 };
        v.iter_mut().for_each(|x| *x /= norm);
    }
}

/// A node's neighbour mean for one or two neighbours, summed from zero as the general mean
/// is: `out = 0 + a`, or `out = ((0 + a) + b) / 2` (halving is exact, so it is `· 0.5`).
/// Does nothing unless `a` (and `b`) are as long as `out`.
#[inline]
pub(crate) fn mean_of(out: &mut [f32], a: &[f32], b: Option<&[f32]>) {
    if a.len() != out.len() || b.is_some_and(|b| b.len() != out.len()) {
        return;
    }
    #[cfg(all(target_arch = "arm", target_abi = "eabihf"))]
    {
        arm::mean_of(out, a, b)
    }
    #[cfg(not(all(target_arch = "arm", target_abi = "eabihf")))]
    match b {
        None => out.iter_mut().zip(a).for_each(|(o, &a)| *o = 0.0 + a),
        Some(b) => {
            for ((o, &a), &b) in out.iter_mut().zip(a).zip(b) {
                *o = ((0.0 + a) + b) * 0.5;
            }
        }
    }
}

/// The IEEE-754 square root of `x` (correctly rounded, so the same bits everywhere).
#[inline]
pub(crate) fn sqrt(x: f32) -> f32 {
    #[cfg(all(target_arch = "arm", target_abi = "eabihf"))]
    {
        arm::sqrt(x)
    }
    #[cfg(not(all(target_arch = "arm", target_abi = "eabihf")))]
    {
        libm::sqrtf(x)
    }
}

#[cfg(all(target_arch = "arm", target_abi = "eabihf"))]
mod arm {
    use super::MAX_SEGMENTS;
    use crate::math::{TANH_CLAMP, TANH_P, TANH_Q};

    /// One input segment as the assembly reads it.
    #[repr(C)]
    #[derive(Clone, Copy)]
    struct Segment {
        ptr: *const f32,
        len: usize,
    }

    /// The arguments of `strider_dense4`, read through one pointer.
    #[repr(C)]
    struct Call {
        /// Weights of the first block (advancing through `blocks` blocks).
        w: *const f32,
        /// The input segments and their number (≥ 1).
        segs: *const Segment,
        nsegs: usize,
        /// `4 · blocks` biases and outputs.
        bias: *const f32,
        out: *mut f32,
        /// Whole blocks of four outputs (≥ 1).
        blocks: usize,
        /// [`TANH_TABLE`] to apply tanh to the outputs, or null for none.
        tanh: *const f32,
    }

    /// [`crate::math::tanh`]'s constants as the assembly reads them: the clamp, its negation,
    /// the leading coefficients of numerator and denominator, then every further
    /// coefficient four times (one per lane of a block), numerator first; last, the
    /// clamp's bits for the check that skips clamping when no lane needs it.
    #[allow(clippy::indexing_slicing)] // evaluated at compile time: out of bounds fails the build
    static TANH_TABLE: [f32; 41] = {
        let mut t = [0.0f32; 41];
        // Not a number to compute with: the clamp's bits shifted left by one, for an
        // unsigned comparison of magnitudes (the same order as the floats', NaN above all).
        t[40] = f32::from_bits(TANH_CLAMP.to_bits() << 1);
        t[0] = TANH_CLAMP;
        t[1] = -TANH_CLAMP;
        t[2] = TANH_P[0];
        t[3] = TANH_Q[0];
        let mut k = 0;
        while k < 6 {
            let mut l = 0;
            while l < 4 {
                t[4 + 4 * k + l] = TANH_P[k + 1];
                l += 1;
            }
            k += 1;
        }
        let mut k = 0;
        while k < 3 {
            let mut l = 0;
            while l < 4 {
                t[28 + 4 * k + l] = TANH_Q[k + 1];
                l += 1;
            }
            k += 1;
        }
        t
    };

    extern "C" {
        fn strider_dense4(call: *const Call);
        /// `out[..n] = 0 + a`, or `((0 + a) + b) · 0.5` when `b` is not null.
        fn strider_mean(out: *mut f32, a: *const f32, b: *const f32, n: usize);
        /// `v[..n] /= max(‖v‖₂, 1e-12)`.
        fn strider_l2_normalise(v: *mut f32, n: usize);
        /// `VSQRT.F32`.
        fn strider_sqrtf(x: f32) -> f32;
    }

    pub(super) fn sqrt(x: f32) -> f32 {
        // SAFETY: a leaf function of registers only (AAPCS-VFP: argument and result in s0).
        unsafe { strider_sqrtf(x) }
    }

    pub(super) fn mean_of(out: &mut [f32], a: &[f32], b: Option<&[f32]>) {
        let b = b.map_or(core::ptr::null(), |b| b.as_ptr());
        // SAFETY: `a` (and `b`, if not null) hold `out.len()` floats (checked by the caller);
        // uses only caller-saved registers.
        unsafe { strider_mean(out.as_mut_ptr(), a.as_ptr(), b, out.len()) }
    }

    pub(super) fn l2_normalise(v: &mut [f32]) {
        // SAFETY: reads and writes the `v.len()` floats of a live, 4-byte aligned slice;
        // uses only caller-saved registers.
        unsafe { strider_l2_normalise(v.as_mut_ptr(), v.len()) }
    }

    /// [`super::dense4`] with its shapes checked and `cols ≥ 1`: whole blocks straight into
    /// `out`, a last partial block through four-wide scratch.
    #[allow(clippy::indexing_slicing)] // the shapes were checked by `super::dense4`
    pub(super) fn dense4(
        w: &[f32],
        segs: &[&[f32]],
        cols: usize,
        bias: &[f32],
        out: &mut [f32],
        tanh: bool,
    ) {
        let mut table = [Segment {
            ptr: core::ptr::null(),
            len: 0,
        }; MAX_SEGMENTS];
        for (t, s) in table.iter_mut().zip(segs) {
            *t = Segment {
                ptr: s.as_ptr(),
                len: s.len(),
            };
        }
        let tanh = if tanh {
            TANH_TABLE.as_ptr()
        } else {
            core::ptr::null()
        };
        let rows = out.len();
        let whole = rows / 4;
        if whole > 0 {
            let call = Call {
                w: w.as_ptr(),
                segs: table.as_ptr(),
                nsegs: segs.len(),
                bias: bias.as_ptr(),
                out: out.as_mut_ptr(),
                blocks: whole,
                tanh,
            };
            // SAFETY: the weights hold `⌈rows/4⌉ · 4 · cols ≥ whole · 4 · cols` floats, bias
            // and out `rows ≥ 4 · whole`; each segment pointer and length come from a live
            // slice; f32 slices and the table are 4-byte aligned as VLDM/VSTM need. The
            // function follows the AAPCS-VFP (r4–r11 and s16–s31 saved and restored).
            unsafe { strider_dense4(&call) };
        }
        let rest = rows - 4 * whole;
        if rest > 0 {
            let (mut b4, mut o4) = ([0.0f32; 4], [0.0f32; 4]);
            b4[..rest].copy_from_slice(&bias[4 * whole..]);
            let call = Call {
                w: w[whole * 4 * cols..].as_ptr(),
                segs: table.as_ptr(),
                nsegs: segs.len(),
                bias: b4.as_ptr(),
                out: o4.as_mut_ptr(),
                blocks: 1,
                tanh,
            };
            // SAFETY: as above, for the one padded block: `4 · cols` weights are left, and
            // the bias and output are the four-wide scratch.
            unsafe { strider_dense4(&call) };
            out[4 * whole..].copy_from_slice(&o4[..rest]);
        }
    }

    // Whole functions (rather than inline assembly) because stable Rust has no register
    // class for single-precision-only VFP (the M4F's).
    //
    // strider_dense4: r0 = w (advances through every block), r1 = segment table, r2 =
    // segments, r3 = bias (advances), r4 = out (advances), r5 = blocks left, r9 = tanh table
    // or 0, r11 = bytes of weights per block. Blocks go in pairs, s0–s7 accumulating two
    // blocks at once (r10 walks the second one's weights), so each `VLDM` of eight inputs
    // serves 64 multiply-accumulates; an odd last block goes alone (s0–s3). Per block, r6
    // walks the segment table, r12 counts segments, r7/r8 are a segment's pointer and
    // length, lr counts groups of inputs.
    //
    // Its tanh (the local subroutine at 90), on s0–s3: the clamp (`mi` for "<": false when
    // unordered, so a NaN stays NaN, as in `f32::clamp`) — skipped when the four lanes'
    // magnitudes, compared as integers, are all within it —, x² in s12–s15, then Horner's steps
    // `p ← p·x² + c` as `VMLA` into registers just loaded with four copies of `c` (one `VLDM`
    // serves two steps of four lanes), numerator into s20–s23, denominator into s16–s19,
    // and `x · p / q` — the operations and roundings of `crate::math::tanh`.
    core::arch::global_asm!(
        ".syntax unified",
        // The M4F's FPU: single precision, 16 D registers (VFPv4-D16-SP).
        ".fpu fpv4-sp-d16",
        ".section .text.strider_dense4,\"ax\",%progbits",
        ".global strider_dense4",
        ".type strider_dense4,%function",
        ".thumb",
        ".thumb_func",
        ".p2align 2",
        "strider_dense4:",
        "push {{r4-r11, lr}}",
        "sub sp, sp, #4", // 8-byte stack alignment for the local call
        "vpush {{s16-s31}}",
        "ldr r9, [r0, #24]", // tanh table or 0
        "ldm r0, {{r0-r5}}",
        "mov r6, r1",
        "mov r12, r2",
        "movs r11, #0",
        "10:",
        "ldr r7, [r6, #4]",
        "add r11, r11, r7",
        "adds r6, #8",
        "subs r12, r12, #1",
        "bne 10b",
        "lsls r11, r11, #4", // bytes of weights per block
        "20:",
        "cmp r5, #2",
        "blt 40f",
        "vldmia r3!, {{s0-s7}}", // biases of two blocks
        "add r10, r0, r11",      // the second block's weights
        "mov r6, r1",
        "mov r12, r2",
        "21:",
        "ldmia r6!, {{r7, r8}}",
        "lsrs lr, r8, #3",
        "beq 23f",
        "22:",
        "vldmia r7!, {{s8-s15}}",
        "vldmia r0!, {{s16-s31}}",
        "vmla.f32 s0, s16, s8",
        "vmla.f32 s1, s17, s8",
        "vmla.f32 s2, s18, s8",
        "vmla.f32 s3, s19, s8",
        "vmla.f32 s0, s20, s9",
        "vmla.f32 s1, s21, s9",
        "vmla.f32 s2, s22, s9",
        "vmla.f32 s3, s23, s9",
        "vmla.f32 s0, s24, s10",
        "vmla.f32 s1, s25, s10",
        "vmla.f32 s2, s26, s10",
        "vmla.f32 s3, s27, s10",
        "vmla.f32 s0, s28, s11",
        "vmla.f32 s1, s29, s11",
        "vmla.f32 s2, s30, s11",
        "vmla.f32 s3, s31, s11",
        "vldmia r10!, {{s16-s31}}",
        "vmla.f32 s4, s16, s8",
        "vmla.f32 s5, s17, s8",
        "vmla.f32 s6, s18, s8",
        "vmla.f32 s7, s19, s8",
        "vmla.f32 s4, s20, s9",
        "vmla.f32 s5, s21, s9",
        "vmla.f32 s6, s22, s9",
        "vmla.f32 s7, s23, s9",
        "vmla.f32 s4, s24, s10",
        "vmla.f32 s5, s25, s10",
        "vmla.f32 s6, s26, s10",
        "vmla.f32 s7, s27, s10",
        "vmla.f32 s4, s28, s11",
        "vmla.f32 s5, s29, s11",
        "vmla.f32 s6, s30, s11",
        "vmla.f32 s7, s31, s11",
        "vldmia r0!, {{s16-s31}}",
        "vmla.f32 s0, s16, s12",
        "vmla.f32 s1, s17, s12",
        "vmla.f32 s2, s18, s12",
        "vmla.f32 s3, s19, s12",
        "vmla.f32 s0, s20, s13",
        "vmla.f32 s1, s21, s13",
        "vmla.f32 s2, s22, s13",
        "vmla.f32 s3, s23, s13",
        "vmla.f32 s0, s24, s14",
        "vmla.f32 s1, s25, s14",
        "vmla.f32 s2, s26, s14",
        "vmla.f32 s3, s27, s14",
        "vmla.f32 s0, s28, s15",
        "vmla.f32 s1, s29, s15",
        "vmla.f32 s2, s30, s15",
        "vmla.f32 s3, s31, s15",
        "vldmia r10!, {{s16-s31}}",
        "vmla.f32 s4, s16, s12",
        "vmla.f32 s5, s17, s12",
        "vmla.f32 s6, s18, s12",
        "vmla.f32 s7, s19, s12",
        "vmla.f32 s4, s20, s13",
        "vmla.f32 s5, s21, s13",
        "vmla.f32 s6, s22, s13",
        "vmla.f32 s7, s23, s13",
        "vmla.f32 s4, s24, s14",
        "vmla.f32 s5, s25, s14",
        "vmla.f32 s6, s26, s14",
        "vmla.f32 s7, s27, s14",
        "vmla.f32 s4, s28, s15",
        "vmla.f32 s5, s29, s15",
        "vmla.f32 s6, s30, s15",
        "vmla.f32 s7, s31, s15",
        "subs lr, lr, #1",
        "bne 22b",
        "23:",
        "tst r8, #4",
        "beq 24f",
        "vldmia r7!, {{s8-s11}}",
        "vldmia r0!, {{s16-s31}}",
        "vmla.f32 s0, s16, s8",
        "vmla.f32 s1, s17, s8",
        "vmla.f32 s2, s18, s8",
        "vmla.f32 s3, s19, s8",
        "vmla.f32 s0, s20, s9",
        "vmla.f32 s1, s21, s9",
        "vmla.f32 s2, s22, s9",
        "vmla.f32 s3, s23, s9",
        "vmla.f32 s0, s24, s10",
        "vmla.f32 s1, s25, s10",
        "vmla.f32 s2, s26, s10",
        "vmla.f32 s3, s27, s10",
        "vmla.f32 s0, s28, s11",
        "vmla.f32 s1, s29, s11",
        "vmla.f32 s2, s30, s11",
        "vmla.f32 s3, s31, s11",
        "vldmia r10!, {{s16-s31}}",
        "vmla.f32 s4, s16, s8",
        "vmla.f32 s5, s17, s8",
        "vmla.f32 s6, s18, s8",
        "vmla.f32 s7, s19, s8",
        "vmla.f32 s4, s20, s9",
        "vmla.f32 s5, s21, s9",
        "vmla.f32 s6, s22, s9",
        "vmla.f32 s7, s23, s9",
        "vmla.f32 s4, s24, s10",
        "vmla.f32 s5, s25, s10",
        "vmla.f32 s6, s26, s10",
        "vmla.f32 s7, s27, s10",
        "vmla.f32 s4, s28, s11",
        "vmla.f32 s5, s29, s11",
        "vmla.f32 s6, s30, s11",
        "vmla.f32 s7, s31, s11",
        "24:",
        "ands lr, r8, #3",
        "beq 26f",
        "25:",
        "vldmia r7!, {{s8}}",
        "vldmia r0!, {{s16-s19}}",
        "vmla.f32 s0, s16, s8",
        "vmla.f32 s1, s17, s8",
        "vmla.f32 s2, s18, s8",
        "vmla.f32 s3, s19, s8",
        "vldmia r10!, {{s16-s19}}",
        "vmla.f32 s4, s16, s8",
        "vmla.f32 s5, s17, s8",
        "vmla.f32 s6, s18, s8",
        "vmla.f32 s7, s19, s8",
        "subs lr, lr, #1",
        "bne 25b",
        "26:",
        "subs r12, r12, #1",
        "bne 21b",
        "mov r0, r10", // past the second block
        "cmp r9, #0",
        "beq 27f",
        "bl 90f",
        "vstmia r4!, {{s0-s3}}",
        "vmov.f32 s0, s4",
        "vmov.f32 s1, s5",
        "vmov.f32 s2, s6",
        "vmov.f32 s3, s7",
        "bl 90f",
        "vstmia r4!, {{s0-s3}}",
        "subs r5, r5, #2",
        "b 20b",
        "27:",
        "vstmia r4!, {{s0-s7}}",
        "subs r5, r5, #2",
        "b 20b",
        "40:",
        "cmp r5, #0",
        "beq 50f",
        "vldmia r3!, {{s0-s3}}",
        "mov r6, r1",
        "mov r12, r2",
        "41:",
        "ldmia r6!, {{r7, r8}}",
        "lsrs lr, r8, #3",
        "beq 43f",
        "42:",
        "vldmia r7!, {{s20-s27}}",
        "vldmia r0!, {{s4-s19}}",
        "vmla.f32 s0, s4, s20",
        "vmla.f32 s1, s5, s20",
        "vmla.f32 s2, s6, s20",
        "vmla.f32 s3, s7, s20",
        "vmla.f32 s0, s8, s21",
        "vmla.f32 s1, s9, s21",
        "vmla.f32 s2, s10, s21",
        "vmla.f32 s3, s11, s21",
        "vmla.f32 s0, s12, s22",
        "vmla.f32 s1, s13, s22",
        "vmla.f32 s2, s14, s22",
        "vmla.f32 s3, s15, s22",
        "vmla.f32 s0, s16, s23",
        "vmla.f32 s1, s17, s23",
        "vmla.f32 s2, s18, s23",
        "vmla.f32 s3, s19, s23",
        "vldmia r0!, {{s4-s19}}",
        "vmla.f32 s0, s4, s24",
        "vmla.f32 s1, s5, s24",
        "vmla.f32 s2, s6, s24",
        "vmla.f32 s3, s7, s24",
        "vmla.f32 s0, s8, s25",
        "vmla.f32 s1, s9, s25",
        "vmla.f32 s2, s10, s25",
        "vmla.f32 s3, s11, s25",
        "vmla.f32 s0, s12, s26",
        "vmla.f32 s1, s13, s26",
        "vmla.f32 s2, s14, s26",
        "vmla.f32 s3, s15, s26",
        "vmla.f32 s0, s16, s27",
        "vmla.f32 s1, s17, s27",
        "vmla.f32 s2, s18, s27",
        "vmla.f32 s3, s19, s27",
        "subs lr, lr, #1",
        "bne 42b",
        "43:",
        "tst r8, #4",
        "beq 44f",
        "vldmia r7!, {{s20-s23}}",
        "vldmia r0!, {{s4-s19}}",
        "vmla.f32 s0, s4, s20",
        "vmla.f32 s1, s5, s20",
        "vmla.f32 s2, s6, s20",
        "vmla.f32 s3, s7, s20",
        "vmla.f32 s0, s8, s21",
        "vmla.f32 s1, s9, s21",
        "vmla.f32 s2, s10, s21",
        "vmla.f32 s3, s11, s21",
        "vmla.f32 s0, s12, s22",
        "vmla.f32 s1, s13, s22",
        "vmla.f32 s2, s14, s22",
        "vmla.f32 s3, s15, s22",
        "vmla.f32 s0, s16, s23",
        "vmla.f32 s1, s17, s23",
        "vmla.f32 s2, s18, s23",
        "vmla.f32 s3, s19, s23",
        "44:",
        "ands lr, r8, #3",
        "beq 46f",
        "45:",
        "vldmia r7!, {{s20}}",
        "vldmia r0!, {{s4-s7}}",
        "vmla.f32 s0, s4, s20",
        "vmla.f32 s1, s5, s20",
        "vmla.f32 s2, s6, s20",
        "vmla.f32 s3, s7, s20",
        "subs lr, lr, #1",
        "bne 45b",
        "46:",
        "subs r12, r12, #1",
        "bne 41b",
        "cmp r9, #0",
        "it ne",
        "blne 90f",
        "vstmia r4!, {{s0-s3}}",
        "50:",
        "vpop {{s16-s31}}",
        "add sp, sp, #4",
        "pop {{r4-r11, pc}}",
        "90:", // tanh of s0–s3; keeps s4–s7; r7 walks the table
        "vmov r6, r8, s0, s1",
        "vmov r10, r12, s2, s3",
        "ldr r7, [r9, #160]", // the clamp's bits, shifted left: |x| ≤ clamp ⟺ bits(x) << 1 ≤ this
        "cmp r7, r6, lsl #1",
        "it hs",
        "cmphs r7, r8, lsl #1",
        "it hs",
        "cmphs r7, r10, lsl #1",
        "it hs",
        "cmphs r7, r12, lsl #1",
        "mov r7, r9",
        "vldmia r7!, {{s8-s11}}", // clamp, −clamp, p₀, q₀
        "bhs 91f",                // every lane within the clamp (a NaN is not): nothing to clamp
        "vcmp.f32 s0, s8",
        "vmrs APSR_nzcv, fpscr",
        "it gt",
        "vmovgt.f32 s0, s8",
        "vcmp.f32 s0, s9",
        "vmrs APSR_nzcv, fpscr",
        "it mi",
        "vmovmi.f32 s0, s9",
        "vcmp.f32 s1, s8",
        "vmrs APSR_nzcv, fpscr",
        "it gt",
        "vmovgt.f32 s1, s8",
        "vcmp.f32 s1, s9",
        "vmrs APSR_nzcv, fpscr",
        "it mi",
        "vmovmi.f32 s1, s9",
        "vcmp.f32 s2, s8",
        "vmrs APSR_nzcv, fpscr",
        "it gt",
        "vmovgt.f32 s2, s8",
        "vcmp.f32 s2, s9",
        "vmrs APSR_nzcv, fpscr",
        "it mi",
        "vmovmi.f32 s2, s9",
        "vcmp.f32 s3, s8",
        "vmrs APSR_nzcv, fpscr",
        "it gt",
        "vmovgt.f32 s3, s8",
        "vcmp.f32 s3, s9",
        "vmrs APSR_nzcv, fpscr",
        "it mi",
        "vmovmi.f32 s3, s9",
        "91:",
        "vmul.f32 s12, s0, s0",
        "vmul.f32 s13, s1, s1",
        "vmul.f32 s14, s2, s2",
        "vmul.f32 s15, s3, s3",
        "vldmia r7!, {{s16-s23}}", // p₁, p₂, four of each
        "vmla.f32 s16, s10, s12",
        "vmla.f32 s17, s10, s13",
        "vmla.f32 s18, s10, s14",
        "vmla.f32 s19, s10, s15",
        "vmla.f32 s20, s16, s12",
        "vmla.f32 s21, s17, s13",
        "vmla.f32 s22, s18, s14",
        "vmla.f32 s23, s19, s15",
        "vldmia r7!, {{s24-s31}}", // p₃, p₄
        "vmla.f32 s24, s20, s12",
        "vmla.f32 s25, s21, s13",
        "vmla.f32 s26, s22, s14",
        "vmla.f32 s27, s23, s15",
        "vmla.f32 s28, s24, s12",
        "vmla.f32 s29, s25, s13",
        "vmla.f32 s30, s26, s14",
        "vmla.f32 s31, s27, s15",
        "vldmia r7!, {{s16-s23}}", // p₅, p₆
        "vmla.f32 s16, s28, s12",
        "vmla.f32 s17, s29, s13",
        "vmla.f32 s18, s30, s14",
        "vmla.f32 s19, s31, s15",
        "vmla.f32 s20, s16, s12",
        "vmla.f32 s21, s17, s13",
        "vmla.f32 s22, s18, s14",
        "vmla.f32 s23, s19, s15",
        "vldmia r7!, {{s24-s31}}", // q₁, q₂
        "vmla.f32 s24, s11, s12",
        "vmla.f32 s25, s11, s13",
        "vmla.f32 s26, s11, s14",
        "vmla.f32 s27, s11, s15",
        "vmla.f32 s28, s24, s12",
        "vmla.f32 s29, s25, s13",
        "vmla.f32 s30, s26, s14",
        "vmla.f32 s31, s27, s15",
        "vldmia r7!, {{s16-s19}}", // q₃
        "vmla.f32 s16, s28, s12",
        "vmla.f32 s17, s29, s13",
        "vmla.f32 s18, s30, s14",
        "vmla.f32 s19, s31, s15",
        "vmul.f32 s0, s0, s20",
        "vmul.f32 s1, s1, s21",
        "vmul.f32 s2, s2, s22",
        "vmul.f32 s3, s3, s23",
        "vdiv.f32 s0, s0, s16",
        "vdiv.f32 s1, s1, s17",
        "vdiv.f32 s2, s2, s18",
        "vdiv.f32 s3, s3, s19",
        "bx lr",
        ".size strider_dense4, . - strider_dense4",
        "",
        // strider_mean: r0 = out, r1 = a, r2 = b or 0, r3 = n; s0 = +0.0, s1 = 0.5.
        ".section .text.strider_mean,\"ax\",%progbits",
        ".global strider_mean",
        ".type strider_mean,%function",
        ".thumb",
        ".thumb_func",
        ".p2align 2",
        "strider_mean:",
        "movs r12, #0",
        "vmov s0, r12", // +0.0
        "mov r12, #0x3f000000",
        "vmov s1, r12", // 0.5
        "cmp r2, #0",
        "beq 5f",
        "lsrs r12, r3, #2",
        "beq 2f",
        "1:",
        "vldmia r1!, {{s4-s7}}",
        "vldmia r2!, {{s8-s11}}",
        "vadd.f32 s4, s0, s4",
        "vadd.f32 s5, s0, s5",
        "vadd.f32 s6, s0, s6",
        "vadd.f32 s7, s0, s7",
        "vadd.f32 s4, s4, s8",
        "vadd.f32 s5, s5, s9",
        "vadd.f32 s6, s6, s10",
        "vadd.f32 s7, s7, s11",
        "vmul.f32 s4, s4, s1",
        "vmul.f32 s5, s5, s1",
        "vmul.f32 s6, s6, s1",
        "vmul.f32 s7, s7, s1",
        "vstmia r0!, {{s4-s7}}",
        "subs r12, r12, #1",
        "bne 1b",
        "2:",
        "ands r12, r3, #3",
        "beq 9f",
        "3:",
        "vldmia r1!, {{s4}}",
        "vldmia r2!, {{s8}}",
        "vadd.f32 s4, s0, s4",
        "vadd.f32 s4, s4, s8",
        "vmul.f32 s4, s4, s1",
        "vstmia r0!, {{s4}}",
        "subs r12, r12, #1",
        "bne 3b",
        "b 9f",
        "5:",
        "lsrs r12, r3, #2",
        "beq 7f",
        "6:",
        "vldmia r1!, {{s4-s7}}",
        "vadd.f32 s4, s0, s4",
        "vadd.f32 s5, s0, s5",
        "vadd.f32 s6, s0, s6",
        "vadd.f32 s7, s0, s7",
        "vstmia r0!, {{s4-s7}}",
        "subs r12, r12, #1",
        "bne 6b",
        "7:",
        "ands r12, r3, #3",
        "beq 9f",
        "8:",
        "vldmia r1!, {{s4}}",
        "vadd.f32 s4, s0, s4",
        "vstmia r0!, {{s4}}",
        "subs r12, r12, #1",
        "bne 8b",
        "9:",
        "bx lr",
        ".size strider_mean, . - strider_mean",
        "",
        // strider_l2_normalise: r0 = v, r1 = n; s0 = Σ v², in order, then the norm.
        ".section .text.strider_l2_normalise,\"ax\",%progbits",
        ".global strider_l2_normalise",
        ".type strider_l2_normalise,%function",
        ".thumb",
        ".thumb_func",
        ".p2align 2",
        "strider_l2_normalise:",
        "movs r2, #0",
        "vmov s0, r2",
        "mov r2, r0",
        "lsrs r3, r1, #3",
        "beq 2f",
        "1:",
        "vldmia r2!, {{s4-s11}}",
        "vmla.f32 s0, s4, s4",
        "vmla.f32 s0, s5, s5",
        "vmla.f32 s0, s6, s6",
        "vmla.f32 s0, s7, s7",
        "vmla.f32 s0, s8, s8",
        "vmla.f32 s0, s9, s9",
        "vmla.f32 s0, s10, s10",
        "vmla.f32 s0, s11, s11",
        "subs r3, r3, #1",
        "bne 1b",
        "2:",
        "ands r3, r1, #7",
        "beq 4f",
        "3:",
        "vldmia r2!, {{s4}}",
        "vmla.f32 s0, s4, s4",
        "subs r3, r3, #1",
        "bne 3b",
        "4:",
        "vsqrt.f32 s0, s0",
        // max(norm, 1e-12): `lt` is "less or unordered", so a NaN norm becomes 1e-12 too.
        "movw r2, #0xbccc",
        "movt r2, #0x2b8c", // 1e-12f32
        "vmov s1, r2",
        "vcmp.f32 s0, s1",
        "vmrs APSR_nzcv, fpscr",
        "it lt",
        "vmovlt.f32 s0, s1",
        "lsrs r3, r1, #3",
        "beq 6f",
        "5:",
        "vldmia r0, {{s4-s11}}",
        "vdiv.f32 s4, s4, s0",
        "vdiv.f32 s5, s5, s0",
        "vdiv.f32 s6, s6, s0",
        "vdiv.f32 s7, s7, s0",
        "vdiv.f32 s8, s8, s0",
        "vdiv.f32 s9, s9, s0",
        "vdiv.f32 s10, s10, s0",
        "vdiv.f32 s11, s11, s0",
        "vstmia r0!, {{s4-s11}}",
        "subs r3, r3, #1",
        "bne 5b",
        "6:",
        "ands r3, r1, #7",
        "beq 8f",
        "7:",
        "vldr s4, [r0]",
        "vdiv.f32 s4, s4, s0",
        "vstmia r0!, {{s4}}",
        "subs r3, r3, #1",
        "bne 7b",
        "8:",
        "bx lr",
        ".size strider_l2_normalise, . - strider_l2_normalise",
        "",
        ".section .text.strider_sqrtf,\"ax\",%progbits",
        ".global strider_sqrtf",
        ".type strider_sqrtf,%function",
        ".thumb",
        ".thumb_func",
        ".p2align 2",
        "strider_sqrtf:",
        "vsqrt.f32 s0, s0",
        "bx lr",
        ".size strider_sqrtf, . - strider_sqrtf",
    );
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn dense4_sums_in_input_order_from_the_bias_over_segments() {
        let x: [f32; 7] = [0.5, -1.25, 3.0, 0.1, -0.7, 2.5, 1e-3];
        let w: [f32; 56] = core::array::from_fn(|i| (i as f32 * 0.37).sin());
        let bias = [0.1f32, 0.2, 0.3, 0.4, -0.1, -0.2, -0.3];
        let want: [f32; 7] = core::array::from_fn(|o| {
            let (b, r) = (o / 4, o % 4);
            let mut s = bias[o];
            for (j, &xj) in x.iter().enumerate() {
                s += w[b * 28 + 4 * j + r] * xj;
            }
            s
        });
        // Any split of the input into segments gives the same bits.
        for split in [&[7][..], &[3, 4], &[0, 2, 5], &[1, 1, 1, 4]] {
            let mut segs: [&[f32]; 4] = [&[]; 4];
            let mut at = 0;
            for (s, &n) in segs.iter_mut().zip(split) {
                *s = &x[at..at + n];
                at += n;
            }
            let mut out = [0.0f32; 7];
            assert!(dense4(&w, &segs[..split.len()], &bias, &mut out, false));
            for o in 0..7 {
                assert_eq!(
                    out[o].to_bits(),
                    want[o].to_bits(),
                    "output {o} of {split:?}"
                );
            }
        }
        // A mismatched shape leaves the output alone.
        let mut out = [9.0f32; 7];
        assert!(!dense4(&w[..50], &[&x], &bias, &mut out, false));
        assert!(!dense4(&w, &[&x], &bias[..6], &mut out, false));
        assert_eq!(out, [9.0; 7]);
        // No inputs: the bias.
        let mut out = [0.0f32; 3];
        assert!(dense4(&[], &[], &bias[..3], &mut out, false));
        assert_eq!(out, [0.1, 0.2, 0.3]);
    }

    #[test]
    fn sqrt_is_correctly_rounded() {
        for &x in &[0.0f32, 1.0, 2.0, 1e-12, 3.5e7, f32::MAX, f32::MIN_POSITIVE] {
            // Rounding the f64 root to f32 is exact rounding of the real root (53 ≥ 2·24 + 2).
            assert_eq!(
                sqrt(x).to_bits(),
                ((x as f64).sqrt() as f32).to_bits(),
                "{x}"
            );
        }
    }
}

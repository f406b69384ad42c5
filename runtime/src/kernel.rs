//! The dense layers' inner loops, where the forward pass spends its time: for each block of
//! four outputs, `acc[4b + r] += w[b][j][r] · x[j]` for every input `j` in order, with the
//! weights stored four outputs per input, block after block (see FORMAT.md), and `acc`
//! holding the bias on entry.
//!
//! The portable version is plain Rust. On hard-float 32-bit ARM (a Cortex-M4F) the same
//! sums run as one assembly function per layer, because LLVM does not use `VLDM` here: per
//! four inputs, one `VLDM` of the 16 weights, one of the 4 inputs and 16 `VMLA.F32` — 1.25
//! instructions per multiply-accumulate against 2.5. `VMLA.F32` is the chained
//! multiply-accumulate (the product is rounded before the addition), so the bits are those
//! of the portable version on any machine; the firmware test under QEMU checks it end to
//! end.
#![cfg_attr(all(target_arch = "arm", target_abi = "eabihf"), allow(unsafe_code))]

/// Accumulates `blocks = acc.len() / 4` blocks over `cols = x.len()` inputs; does nothing
/// unless `w` holds `blocks · cols · 4` weights and `acc.len()` is a multiple of 4.
#[inline]
pub(crate) fn dense4(w: &[f32], x: &[f32], acc: &mut [f32]) {
    let cols = x.len();
    if acc.len() % 4 != 0 || w.len() != acc.len() * cols {
        return;
    }
    #[cfg(all(target_arch = "arm", target_abi = "eabihf"))]
    if cols > 0 && !acc.is_empty() {
        // SAFETY: `strider_dense4` reads `blocks · cols · 4` floats from `w` (its length,
        // checked above), `cols` from `x` per block, and reads and writes the `4 · blocks` of
        // `acc`; f32 slices are 4-byte aligned as VLDM needs; it follows the AAPCS-VFP
        // (r4–r7 and s16–s23 saved and restored).
        unsafe {
            strider_dense4(
                w.as_ptr(),
                x.as_ptr(),
                cols,
                acc.as_mut_ptr(),
                acc.len() / 4,
            );
        }
        return;
    }
    for (wb, a) in w.chunks_exact(4 * cols.max(1)).zip(acc.chunks_exact_mut(4)) {
        let [a0, a1, a2, a3] = a else { continue };
        for (wj, &xj) in wb.chunks_exact(4).zip(x) {
            let &[w0, w1, w2, w3] = wj else { continue };
            *a0 += w0 * xj;
            *a1 += w1 * xj;
            *a2 += w2 * xj;
            *a3 += w3 * xj;
        }
    }
}

#[cfg(all(target_arch = "arm", target_abi = "eabihf"))]
extern "C" {
    /// [`dense4`] for `cols ≥ 1` and `blocks ≥ 1`.
    fn strider_dense4(w: *const f32, x: *const f32, cols: usize, acc: *mut f32, blocks: usize);
}

// A whole function (rather than inline assembly) because stable Rust has no register class
// for single-precision-only VFP (the M4F's). r0 = w (advances through every block), r1 = x,
// r2 = cols, r3 = acc (advances), [sp] = blocks; r6 = inputs left, r7 = x of this block.
#[cfg(all(target_arch = "arm", target_abi = "eabihf"))]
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
    "push {{r4-r7, lr}}",
    "vpush {{s16-s23}}",
    "ldr r5, [sp, #52]", // blocks: the fifth argument, above 5 + 8 saved words
    "1:",
    "vldmia r3, {{s0-s3}}",
    "mov r7, r1",
    "lsrs r6, r2, #2",
    "beq 3f",
    "2:",
    "vldmia r0!, {{s4-s19}}",
    "vldmia r7!, {{s20-s23}}",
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
    "subs r6, r6, #1",
    "bne 2b",
    "3:",
    "ands r6, r2, #3",
    "beq 5f",
    "4:",
    "vldmia r0!, {{s4-s7}}",
    "vldmia r7!, {{s20}}",
    "vmla.f32 s0, s4, s20",
    "vmla.f32 s1, s5, s20",
    "vmla.f32 s2, s6, s20",
    "vmla.f32 s3, s7, s20",
    "subs r6, r6, #1",
    "bne 4b",
    "5:",
    "vstmia r3!, {{s0-s3}}",
    "subs r5, r5, #1",
    "bne 1b",
    "vpop {{s16-s23}}",
    "pop {{r4-r7, pc}}",
    ".size strider_dense4, . - strider_dense4",
);

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn dense4_sums_in_input_order_from_the_bias() {
        let x: [f32; 7] = [0.5, -1.25, 3.0, 0.1, -0.7, 2.5, 1e-3];
        let w: [f32; 56] = core::array::from_fn(|i| (i as f32 * 0.37).sin());
        let bias = [0.1f32, 0.2, 0.3, 0.4, -0.1, -0.2, -0.3, -0.4];
        let mut acc = bias;
        dense4(&w, &x, &mut acc);
        for (o, &a) in acc.iter().enumerate() {
            let (b, r) = (o / 4, o % 4);
            let mut want = bias[o];
            for (j, &xj) in x.iter().enumerate() {
                want += w[b * 28 + 4 * j + r] * xj;
            }
            assert_eq!(a.to_bits(), want.to_bits(), "output {o}");
        }
        // A mismatched shape leaves the accumulators alone.
        let mut acc2 = bias;
        dense4(&w[..50], &x, &mut acc2);
        assert_eq!(acc2, bias);
    }
}

//! Little-endian reads from byte slices that never panic: a read past the end yields 0.
//! Shared by the blob decoder and the frame decoders (both check lengths first).

/// The `u16` at `at`, or 0 past the end.
pub(crate) fn u16_at(b: &[u8], at: usize) -> u16 {
    b.get(at..at + 2)
        .and_then(|s| <[u8; 2]>::try_from(s).ok())
        .map_or(0, u16::from_le_bytes)
}

/// The `u32` at `at`, or 0 past the end.
pub(crate) fn u32_at(b: &[u8], at: usize) -> u32 {
    b.get(at..at + 4)
        .and_then(|s| <[u8; 4]>::try_from(s).ok())
        .map_or(0, u32::from_le_bytes)
}

/// The `f32` at `at`, or 0.0 past the end.
pub(crate) fn f32_at(b: &[u8], at: usize) -> f32 {
    f32::from_bits(u32_at(b, at))
}

//! Reusable buffers for forward and backward passes.

use crate::kernels::Real;

/// Spare buffers for forward and backward passes. The update runs thousands of passes of
/// one shape per iteration; allocating (and zeroing) their ~2 MB afresh each time cost
/// more than a tenth of it.
#[derive(Debug, Default)]
pub struct BufferPool<R> {
    spare: Vec<Vec<R>>,
}

impl<R: Real> BufferPool<R> {
    /// A buffer of `len` elements with unspecified contents (stale values or zeros): only
    /// for outputs written in full.
    pub fn take(&mut self, len: usize) -> Vec<R> {
        // The smallest spare that holds `len` (shapes repeat, so one usually fits).
        let best = (0..self.spare.len())
            .filter(|&i| self.spare[i].capacity() >= len)
            .min_by_key(|&i| self.spare[i].capacity());
        let mut v = match best {
            Some(i) => self.spare.swap_remove(i),
            None => self.spare.pop().unwrap_or_default(),
        };
        v.resize(len, R::ZERO);
        v.truncate(len);
        v
    }

    /// A buffer of `len` zeros.
    pub fn zeroed(&mut self, len: usize) -> Vec<R> {
        let mut v = self.take(len);
        v.fill(R::ZERO);
        v
    }

    /// `src` copied into a pooled buffer.
    pub fn copy_of(&mut self, src: &[R]) -> Vec<R> {
        let mut v = self.take(src.len());
        v.copy_from_slice(src);
        v
    }

    /// Returns a buffer for reuse.
    pub fn give(&mut self, v: Vec<R>) {
        if v.capacity() > 0 {
            self.spare.push(v);
        }
    }
}

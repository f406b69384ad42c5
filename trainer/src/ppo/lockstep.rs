//! The handshake of the update's two threads: a counter one side raises and the other
//! spin-waits on (a minibatch is 30–600 µs of work; waking a parked thread costs tens of µs),
//! and a guard that releases the partner if a side stops early.

/// A counter one thread raises and the other spin-waits on.
#[derive(Default)]
pub struct Flag(std::sync::atomic::AtomicUsize);

impl Flag {
    /// Raises the counter to `v` (publishing everything written before).
    pub fn set(&self, v: usize) {
        self.0.store(v, std::sync::atomic::Ordering::Release);
    }

    /// Waits until the counter passes `i`; `false` if it was raised by a [`StopGuard`]
    /// (the other side stopped early).
    pub fn wait_past(&self, i: usize) -> bool {
        let mut spins = 0u32;
        loop {
            let v = self.0.load(std::sync::atomic::Ordering::Acquire);
            if v > i {
                return v != usize::MAX;
            }
            // Spin for ~a millisecond, then give the core away (an oversubscribed machine).
            if spins < 1 << 14 {
                spins += 1;
                std::hint::spin_loop();
            } else {
                std::thread::yield_now();
            }
        }
    }

    /// A guard that raises the counter to "stopped" if dropped before
    /// [`StopGuard::finished`]: an early return or a panic never leaves the partner waiting.
    pub fn stop_guard(&self) -> StopGuard<'_> {
        StopGuard(Some(self))
    }
}

/// See [`Flag::stop_guard`].
pub struct StopGuard<'f>(Option<&'f Flag>);

impl StopGuard<'_> {
    /// The side completed: leave the counter as it is.
    pub fn finished(mut self) {
        self.0 = None;
    }
}

impl Drop for StopGuard<'_> {
    fn drop(&mut self) {
        if let Some(flag) = self.0 {
            flag.set(usize::MAX);
        }
    }
}

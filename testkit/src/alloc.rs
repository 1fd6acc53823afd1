//! A global allocator that counts the allocations of each thread, for the no-allocation
//! tests: install it in a test binary with
//! `#[global_allocator] static GLOBAL: lsogp_testkit::alloc::Counting = lsogp_testkit::alloc::Counting;`
//! and compare [`allocs`] before and after the code under test. Counting per thread keeps
//! the tests that run in parallel in the same binary from disturbing each other.

use std::alloc::{GlobalAlloc, Layout, System};
use std::cell::Cell;

/// The system allocator, counting each thread's allocations and reallocations, and the
/// bytes they hold (for [`peak_since_reset`]).
#[derive(Debug, Clone, Copy, Default)]
pub struct Counting;

thread_local! {
    static ALLOCS: Cell<u64> = const { Cell::new(0) };
    /// Bytes this thread allocated minus those it freed, and the highest that reached.
    static LIVE: Cell<(i64, i64)> = const { Cell::new((0, 0)) };
    /// The level of `LIVE` at the last [`reset_peak`].
    static BASE: Cell<i64> = const { Cell::new(0) };
}

/// Count `delta` bytes allocated (negative: freed) on this thread.
fn live(delta: i64) {
    let _ = LIVE.try_with(|c| {
        let (now, peak) = c.get();
        let now = now + delta;
        c.set((now, peak.max(now)));
    });
}

// SAFETY: every call is forwarded to the system allocator unchanged; counting touches only a
// thread-local cell (`try_with`, so it is skipped while the thread's locals are torn down).
unsafe impl GlobalAlloc for Counting {
    unsafe fn alloc(&self, l: Layout) -> *mut u8 {
        let _ = ALLOCS.try_with(|c| c.set(c.get() + 1));
        // SAFETY: the caller's layout, forwarded.
        let p = unsafe { System.alloc(l) };
        if !p.is_null() {
            live(l.size() as i64);
        }
        p
    }
    unsafe fn dealloc(&self, p: *mut u8, l: Layout) {
        live(-(l.size() as i64));
        // SAFETY: `p` was allocated by `System` with layout `l`.
        unsafe { System.dealloc(p, l) }
    }
    unsafe fn realloc(&self, p: *mut u8, l: Layout, n: usize) -> *mut u8 {
        let _ = ALLOCS.try_with(|c| c.set(c.get() + 1));
        // SAFETY: as above.
        let q = unsafe { System.realloc(p, l, n) };
        if !q.is_null() {
            live(n as i64 - l.size() as i64);
        }
        q
    }
}

/// Allocations (and reallocations) this thread has made so far, under [`Counting`].
pub fn allocs() -> u64 {
    ALLOCS.with(|c| c.get())
}

/// Start measuring this thread's peak: from now, [`peak_since_reset`] is the most memory
/// the thread's own allocations held at once above what they hold now.
pub fn reset_peak() {
    LIVE.with(|c| {
        let (now, _) = c.get();
        c.set((now, now));
        BASE.with(|b| b.set(now));
    });
}

/// The most bytes this thread's allocations (less its frees) held at once since
/// [`reset_peak`], above the level at that call. Only this thread's own calls count: memory
/// it allocates and another thread frees stays counted here, and memory it frees that
/// another thread allocated lowers its level (and so can hide part of a later peak), so
/// measure code that allocates and frees on one thread.
pub fn peak_since_reset() -> u64 {
    let base = BASE.with(Cell::get);
    LIVE.with(|c| (c.get().1 - base).max(0) as u64)
}

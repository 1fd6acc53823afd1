//! A global allocator that counts the allocations of each thread, for the no-allocation
//! tests: install it in a test binary with
//! `#[global_allocator] static GLOBAL: lsogp_testkit::alloc::Counting = lsogp_testkit::alloc::Counting;`
//! and compare [`allocs`] before and after the code under test. Counting per thread keeps
//! the tests that run in parallel in the same binary from disturbing each other.

use std::alloc::{GlobalAlloc, Layout, System};
use std::cell::Cell;

/// The system allocator, counting each thread's allocations and reallocations.
#[derive(Debug, Clone, Copy, Default)]
pub struct Counting;

thread_local! {
    static ALLOCS: Cell<u64> = const { Cell::new(0) };
}

// SAFETY: every call is forwarded to the system allocator unchanged; counting touches only a
// thread-local cell (`try_with`, so it is skipped while the thread's locals are torn down).
unsafe impl GlobalAlloc for Counting {
    unsafe fn alloc(&self, l: Layout) -> *mut u8 {
        let _ = ALLOCS.try_with(|c| c.set(c.get() + 1));
        // SAFETY: the caller's layout, forwarded.
        unsafe { System.alloc(l) }
    }
    unsafe fn dealloc(&self, p: *mut u8, l: Layout) {
        // SAFETY: `p` was allocated by `System` with layout `l`.
        unsafe { System.dealloc(p, l) }
    }
    unsafe fn realloc(&self, p: *mut u8, l: Layout, n: usize) -> *mut u8 {
        let _ = ALLOCS.try_with(|c| c.set(c.get() + 1));
        // SAFETY: as above.
        unsafe { System.realloc(p, l, n) }
    }
}

/// Allocations (and reallocations) this thread has made so far, under [`Counting`].
pub fn allocs() -> u64 {
    ALLOCS.with(|c| c.get())
}

//! The tick path allocates nothing: a counting global allocator (for this test binary) counts
//! the allocations made on the current thread while a flag is set.
#![allow(unsafe_code)] // a GlobalAlloc impl is unsafe by definition; it only forwards to System.

use std::alloc::{GlobalAlloc, Layout, System};
use std::cell::Cell;
use std::sync::Arc;

use damage_monitor::ingest::Continuity;
use damage_monitor::model::shipped_model;
use damage_monitor::scorer::ScorerCore;
use damage_monitor::sim::{self, DamageCase, DesignPoint, FlightSpec};

pub struct Counting;

thread_local! {
    static COUNTING: Cell<bool> = const { Cell::new(false) };
    static COUNT: Cell<u64> = const { Cell::new(0) };
}

// SAFETY: every call is forwarded to the system allocator unchanged; the counters are plain
// thread-local cells that never allocate.
unsafe impl GlobalAlloc for Counting {
    unsafe fn alloc(&self, layout: Layout) -> *mut u8 {
        if COUNTING.with(|c| c.get()) {
            COUNT.with(|n| n.set(n.get() + 1));
        }
        // SAFETY: forwarded with the caller's layout.
        unsafe { System.alloc(layout) }
    }
    unsafe fn dealloc(&self, ptr: *mut u8, layout: Layout) {
        // SAFETY: forwarded with the caller's pointer and layout.
        unsafe { System.dealloc(ptr, layout) }
    }
    unsafe fn realloc(&self, ptr: *mut u8, layout: Layout, new: usize) -> *mut u8 {
        if COUNTING.with(|c| c.get()) {
            COUNT.with(|n| n.set(n.get() + 1));
        }
        // SAFETY: forwarded with the caller's arguments.
        unsafe { System.realloc(ptr, layout, new) }
    }
}

fn counted<T>(f: impl FnOnce() -> T) -> (T, u64) {
    COUNT.with(|n| n.set(0));
    COUNTING.with(|c| c.set(true));
    let r = f();
    COUNTING.with(|c| c.set(false));
    (r, COUNT.with(|n| n.get()))
}

#[test]
fn the_tick_and_push_allocate_nothing() {
    let model = Arc::new(shipped_model().unwrap());
    let mut core = ScorerCore::new(model, 0.5);
    let f = sim::simulate(&FlightSpec::paper(
        DesignPoint::from_seed(2),
        DamageCase::Stabilizer,
    ))
    .unwrap()
    .flight;
    let mut total = 0;
    let mut ticks = 0;
    let mut scored = 0;
    for (i, s) in f.samples.iter().enumerate() {
        let t = f.time_s(i);
        let ((), n) = counted(|| core.push(t, s, Continuity::Continuous));
        total += n;
        if i % 10 == 0 {
            let (o, n) = counted(|| core.tick(t));
            total += n;
            ticks += 1;
            scored += o.scored.iter().flatten().count() as u32;
        }
    }
    assert!(scored > 50, "{scored} of {ticks} ticks scored");
    assert_eq!(total, 0, "allocations on the push/tick path");
    // The counter does count: a Vec allocates.
    let (_, n) = counted(|| vec![1u8; 10]);
    assert_eq!(n, 1);
}

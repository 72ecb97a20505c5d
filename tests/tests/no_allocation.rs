//! Stepping an environment, auto-resets included, allocates nothing once its buffers exist.
#![allow(unsafe_code, clippy::unwrap_used)]

use std::alloc::{GlobalAlloc, Layout, System};
use std::cell::Cell;

use legnav_sim::{Env, SimConfig, SimModel};

struct Counting;

thread_local! {
    // Only the stepping thread counts: the test harness allocates on its own threads.
    static COUNTING: Cell<bool> = const { Cell::new(false) };
    static ALLOCATIONS: Cell<usize> = const { Cell::new(0) };
}

fn count() {
    // `try_with`: the allocator also runs while thread-locals are being torn down.
    let _ = COUNTING.try_with(|on| {
        if on.get() {
            let _ = ALLOCATIONS.try_with(|n| n.set(n.get() + 1));
        }
    });
}

// SAFETY: forwards to the system allocator unchanged and only counts calls.
unsafe impl GlobalAlloc for Counting {
    unsafe fn alloc(&self, layout: Layout) -> *mut u8 {
        count();
        unsafe { System.alloc(layout) }
    }
    unsafe fn dealloc(&self, ptr: *mut u8, layout: Layout) {
        unsafe { System.dealloc(ptr, layout) }
    }
    unsafe fn realloc(&self, ptr: *mut u8, layout: Layout, new_size: usize) -> *mut u8 {
        count();
        unsafe { System.realloc(ptr, layout, new_size) }
    }
}

#[global_allocator]
static GLOBAL: Counting = Counting;

#[test]
fn stepping_and_resetting_allocate_nothing() {
    let cfg = SimConfig { max_episode_steps: 40, ..SimConfig::default() };
    let model = SimModel::new(cfg).unwrap();
    let settings = model.settings_for(&["random"], 9.0).unwrap();
    let mut env = Env::new(model.clone(), 1, 0);
    let mut obs = vec![0.0; model.cfg.observation_len()];
    // The first episodes size the reusable buffers.
    for _ in 0..3 {
        env.reset(&settings, &mut obs).unwrap();
    }
    COUNTING.with(|on| on.set(true));
    // The counter itself works: one deliberate allocation is seen, then the count restarts.
    drop(std::hint::black_box(Box::new(7u64)));
    assert_eq!(ALLOCATIONS.with(Cell::get), 1, "the counting allocator sees this thread's allocations");
    ALLOCATIONS.with(|n| n.set(0));
    let mut ended = 0;
    for k in 0..2000 {
        let a = [0.6 * ((k % 7) as f32 / 7.0), 0.3];
        if env.step(a, &mut obs).outcome.is_some() {
            env.reset(&settings, &mut obs).unwrap();
            ended += 1;
        }
    }
    COUNTING.with(|on| on.set(false));
    let allocations = ALLOCATIONS.with(Cell::get);
    assert!(ended > 10, "episodes ended and were reset ({ended})");
    assert_eq!(allocations, 0, "allocations while stepping");
}

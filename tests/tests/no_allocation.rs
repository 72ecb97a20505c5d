//! Stepping an environment, auto-resets included, allocates nothing once its buffers exist.
#![allow(unsafe_code, clippy::unwrap_used)]

use std::alloc::{GlobalAlloc, Layout, System};
use std::sync::atomic::{AtomicUsize, Ordering};

use legnav_sim::{Env, SimConfig, SimModel};

struct Counting;
static ALLOCATIONS: AtomicUsize = AtomicUsize::new(0);

// SAFETY: forwards to the system allocator unchanged and only counts calls.
unsafe impl GlobalAlloc for Counting {
    unsafe fn alloc(&self, layout: Layout) -> *mut u8 {
        ALLOCATIONS.fetch_add(1, Ordering::Relaxed);
        unsafe { System.alloc(layout) }
    }
    unsafe fn dealloc(&self, ptr: *mut u8, layout: Layout) {
        unsafe { System.dealloc(ptr, layout) }
    }
    unsafe fn realloc(&self, ptr: *mut u8, layout: Layout, new_size: usize) -> *mut u8 {
        ALLOCATIONS.fetch_add(1, Ordering::Relaxed);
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
    let before = ALLOCATIONS.load(Ordering::Relaxed);
    let mut ended = 0;
    for k in 0..2000 {
        let a = [0.6 * ((k % 7) as f32 / 7.0), 0.3];
        if env.step(a, &mut obs).outcome.is_some() {
            env.reset(&settings, &mut obs).unwrap();
            ended += 1;
        }
    }
    let after = ALLOCATIONS.load(Ordering::Relaxed);
    assert!(ended > 10, "episodes ended and were reset ({ended})");
    assert_eq!(after - before, 0, "allocations while stepping");
}

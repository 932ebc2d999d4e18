//! `VecEnv::step` makes no allocation after warm-up (counting global allocator). Alone in its
//! own test binary, so no other test allocates while it counts.

// A counting global allocator needs `unsafe impl GlobalAlloc`; nothing else here is unsafe.
#![allow(unsafe_code)]

use std::alloc::{GlobalAlloc, Layout, System};
use std::sync::atomic::{AtomicBool, AtomicU64, Ordering};
use tpsp_sim::rng::Rng;
use tpsp_sim::testkit::sample_inits;
use tpsp_sim::vec_env::{EpisodeStart, VecEnv};
use tpsp_sim::{ObsLayout, SimConfig};

struct Counting;
static COUNTING: AtomicBool = AtomicBool::new(false);
static ALLOCS: AtomicU64 = AtomicU64::new(0);

// SAFETY: forwards to the system allocator; only counts.
unsafe impl GlobalAlloc for Counting {
    unsafe fn alloc(&self, layout: Layout) -> *mut u8 {
        if COUNTING.load(Ordering::Relaxed) {
            ALLOCS.fetch_add(1, Ordering::Relaxed);
        }
        // SAFETY: same contract as the caller's.
        unsafe { System.alloc(layout) }
    }
    unsafe fn dealloc(&self, ptr: *mut u8, layout: Layout) {
        // SAFETY: same contract as the caller's.
        unsafe { System.dealloc(ptr, layout) }
    }
    unsafe fn realloc(&self, ptr: *mut u8, layout: Layout, new_size: usize) -> *mut u8 {
        if COUNTING.load(Ordering::Relaxed) {
            ALLOCS.fetch_add(1, Ordering::Relaxed);
        }
        // SAFETY: same contract as the caller's.
        unsafe { System.realloc(ptr, layout, new_size) }
    }
}

#[global_allocator]
static GLOBAL: Counting = Counting;

#[test]
fn step_allocates_nothing_after_warm_up() {
    // The gpudrive preset too: its road caches outgrow the stack buffers.
    for (threads, obs) in [(1, ObsLayout::DEFAULT), (2, ObsLayout::DEFAULT), (2, ObsLayout::GPUDRIVE)] {
        let inits = sample_inits();
        let mut next = 0usize;
        let mut hook = |e: usize| {
            next += 1;
            EpisodeStart::new(inits[(e * 7 + next) % inits.len()].clone(), next as u64)
        };
        let mut venv = VecEnv::new(SimConfig { obs, ..SimConfig::default() }, 16, 1, threads, &mut hook).unwrap();
        let max_objects = inits.iter().map(|i| i.scene.objects.num_objects).max().unwrap_or(0);
        let max_segments = inits.iter().map(|i| i.scene.map.segments.len()).max().unwrap_or(0);
        venv.reserve(max_objects, max_segments);
        let mut rng = Rng::new(1);
        let mut actions = vec![0u16; 16];
        let allocs = venv.in_pool(|venv| {
            let mut step = |venv: &mut VecEnv, rng: &mut Rng| {
                for a in actions.iter_mut() {
                    *a = rng.below(91) as u16;
                }
                venv.step(&actions, &mut hook);
            };
            for _ in 0..400 {
                step(venv, &mut rng);
            }
            ALLOCS.store(0, Ordering::SeqCst);
            COUNTING.store(true, Ordering::SeqCst);
            for _ in 0..400 {
                step(venv, &mut rng);
            }
            COUNTING.store(false, Ordering::SeqCst);
            ALLOCS.load(Ordering::SeqCst)
        });
        assert_eq!(
            allocs,
            0,
            "VecEnv::step allocated {allocs} times in 400 steps on {threads} thread(s), obs dim {}",
            obs.dim()
        );
    }
}

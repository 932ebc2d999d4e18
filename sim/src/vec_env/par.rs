//! The parallel step of [`super::VecEnv`]: two phases over runs of envs with a serial step
//! between them, on the current rayon pool, allocating nothing.
//!
//! The calling thread takes runs from the front and the pool's other threads from the back, so
//! that with two threads each env stays on the same core from step to step (its data stays in
//! that core's cache) while the meeting point follows the load. The calling thread never waits
//! for a helper to start: with none awake it takes every run itself. It waits only for the runs
//! a helper took, spinning first. Between the phases the helpers spin too, so that they are
//! awake for the second. (rayon's own fork-join puts a waiting thread to sleep, and on a VM the
//! wake-up measured 15–60 µs, a large part of a step of 256 envs.) `rayon::join` keeps its job
//! on the stack, and the runs live in an array here.

use std::sync::atomic::{AtomicBool, AtomicUsize, Ordering};
use std::sync::{Mutex, PoisonError};
use std::time::{Duration, Instant};

/// Most runs one call takes (the caller sizes its runs to fit).
pub const MAX_RUNS: usize = 64;

/// A waiting thread spins until [`SPIN`] has passed, then yields its core until [`YIELD`] has
/// passed, then sleeps between checks, for [`NAP`] at first and for [`LONG_NAP`] once
/// [`DROWSY`] has passed. A run takes tens of µs; a wait longer than that means the other
/// thread has more likely lost its core (as when the roles of a 2-core host share it) or the
/// serial step waits on the caller's hook (the actor's waits for new scenes).
const SPIN: Duration = Duration::from_micros(200);
const YIELD: Duration = Duration::from_millis(2);
const DROWSY: Duration = Duration::from_millis(20);
const NAP: Duration = Duration::from_micros(100);
const LONG_NAP: Duration = Duration::from_millis(1);

/// Wait until `done()`: spin, then yield, then nap (see [`SPIN`]).
fn wait_for(done: impl Fn() -> bool) {
    let t0 = Instant::now();
    while !done() {
        let waited = t0.elapsed();
        if waited < SPIN {
            std::hint::spin_loop();
        } else if waited < YIELD {
            std::thread::yield_now();
        } else {
            std::thread::sleep(if waited < DROWSY { NAP } else { LONG_NAP });
        }
    }
}

/// The runs between and during the phases.
struct Board<T> {
    runs: [Option<T>; MAX_RUNS],
    /// Phase 2: runs lo..hi are still to be claimed.
    lo: usize,
    hi: usize,
    /// Phase 2: runs claimed so far.
    taken: usize,
}

/// The phase-1 source: runs not yet taken (numbered lo..hi).
struct Source<I> {
    runs: I,
    lo: usize,
    hi: usize,
    taken: usize,
    drained: bool,
}

/// The next number of lo..hi from the front or the back (the range must not be empty).
fn claim(lo: &mut usize, hi: &mut usize, back: bool) -> usize {
    if back {
        *hi -= 1;
        *hi
    } else {
        *lo += 1;
        *lo - 1
    }
}

/// Counts a run as done when dropped, so that a panicking run cannot leave another thread
/// waiting (the panic then resumes when the join returns).
struct DoneOnDrop<'a>(&'a AtomicUsize);

impl Drop for DoneOnDrop<'_> {
    fn drop(&mut self) {
        self.0.fetch_add(1, Ordering::Release);
    }
}

/// Sets the flag when dropped, so that helpers waiting for phase 2 are released even when the
/// calling thread panics before it.
struct SetOnDrop<'a>(&'a AtomicBool);

impl Drop for SetOnDrop<'_> {
    fn drop(&mut self) {
        self.0.store(true, Ordering::Release);
    }
}

fn lock<T>(m: &Mutex<T>) -> std::sync::MutexGuard<'_, T> {
    m.lock().unwrap_or_else(PoisonError::into_inner)
}

/// Apply `phase1` to every run of `runs` (at most [`MAX_RUNS`]), then `between` to all of them
/// in order on the calling thread, then `phase2` to those that `wants_phase2`: in parallel
/// each where `parallel`, else all on this thread.
///
/// The closures must not use the rayon pool, nor wait on work queued to it: while `between`
/// runs, the pool's other threads are all busy waiting for it, and a thread that waits inside
/// rayon may take up one of those waits itself and never return.
pub fn two_phase<T, I>(
    parallel: bool,
    runs: I,
    phase1: impl Fn(&mut T) + Sync,
    between: impl FnOnce(&mut [Option<T>]) + Send,
    wants_phase2: impl Fn(&T) -> bool + Sync,
    phase2: impl Fn(&mut T) + Sync,
) where
    T: Send,
    I: DoubleEndedIterator<Item = T> + ExactSizeIterator + Send,
{
    let n = runs.len();
    assert!(n <= MAX_RUNS, "{n} runs: at most {MAX_RUNS}");
    let board = Mutex::new(Board { runs: std::array::from_fn(|_| None), lo: 0, hi: 0, taken: 0 });
    let source = Mutex::new(Source { runs, lo: 0, hi: n, taken: 0, drained: false });
    let (done1, done2) = (AtomicUsize::new(0), AtomicUsize::new(0));
    let posted = AtomicBool::new(false);
    let helpers = if parallel { rayon::current_num_threads().saturating_sub(1) } else { 0 };

    // Phase 1: numbered runs from the source, back onto the board once processed.
    let take1 = |back: bool| {
        let mut s = lock(&source);
        if s.drained {
            return None;
        }
        let run = if back { s.runs.next_back() } else { s.runs.next() };
        let Some(run) = run else {
            s.drained = true;
            return None;
        };
        s.taken += 1;
        let s = &mut *s;
        Some((claim(&mut s.lo, &mut s.hi, back), run))
    };
    let work1 = |back: bool| {
        while let Some((k, mut run)) = take1(back) {
            let _done = DoneOnDrop(&done1);
            phase1(&mut run);
            lock(&board).runs[k] = Some(run);
        }
    };
    // Phase 2: runs claimed off the board and put back.
    let take2 = |back: bool| {
        let mut b = lock(&board);
        loop {
            if b.lo >= b.hi {
                return None;
            }
            let b = &mut *b;
            let k = claim(&mut b.lo, &mut b.hi, back);
            if b.runs[k].as_ref().is_some_and(&wants_phase2) {
                b.taken += 1;
                return b.runs[k].take().map(|run| (k, run));
            }
        }
    };
    let work2 = |back: bool| {
        while let Some((k, mut run)) = take2(back) {
            let _done = DoneOnDrop(&done2);
            phase2(&mut run);
            lock(&board).runs[k] = Some(run);
        }
    };
    let caller = || {
        let release = SetOnDrop(&posted);
        work1(false);
        // Every run is taken now: wait for the helpers' last ones.
        let taken = lock(&source).taken;
        debug_assert_eq!(taken, n, "the runs' iterator yields as many as its length");
        wait_for(|| done1.load(Ordering::Acquire) >= taken);
        {
            let mut b = lock(&board);
            between(&mut b.runs[..n]);
            (b.lo, b.hi) = (0, n);
        }
        drop(release);
        work2(false);
        let taken = lock(&board).taken;
        wait_for(|| done2.load(Ordering::Acquire) >= taken);
    };
    let helper = || {
        work1(true);
        wait_for(|| posted.load(Ordering::Acquire));
        work2(true);
    };
    if helpers == 0 {
        caller();
    } else {
        rayon::join(caller, || help(helpers, &helper));
    }
}

/// Run `helper` on `k` threads: this one, and k − 1 more forked off.
fn help(k: usize, helper: &(impl Fn() + Sync)) {
    if k <= 1 {
        helper();
    } else {
        rayon::join(helper, || help(k - 1, helper));
    }
}

#[cfg(test)]
mod tests {
    use super::{MAX_RUNS, two_phase};
    use std::sync::atomic::{AtomicU32, Ordering};

    fn pool(threads: usize) -> rayon::ThreadPool {
        rayon::ThreadPoolBuilder::new().num_threads(threads).build().unwrap()
    }

    /// Every run goes through phase 1 once, the serial step sees them all in order after it,
    /// and phase 2 visits exactly the ones that want it, after the serial step.
    #[test]
    fn each_run_goes_through_both_phases_once() {
        for threads in 1..=4 {
            let pool = pool(threads);
            for n in [0usize, 1, 2, 3, 17, MAX_RUNS] {
                // (index, phase-1 count, saw serial step, phase-2 count)
                let mut runs: Vec<(usize, u32, bool, u32)> = (0..n).map(|i| (i, 0, false, 0)).collect();
                let serial_calls = AtomicU32::new(0);
                pool.install(|| {
                    two_phase(
                        true,
                        runs.iter_mut(),
                        |r| {
                            // Uneven work, so that the threads meet at different points.
                            std::hint::black_box((0..(r.0 % 7) * 1000).sum::<usize>());
                            r.1 += 1;
                        },
                        |all| {
                            serial_calls.fetch_add(1, Ordering::Relaxed);
                            for (i, r) in all.iter_mut().enumerate() {
                                let r = r.as_mut().expect("every run is back for the serial step");
                                assert_eq!((r.0, r.1), (i, 1), "in order, after phase 1");
                                r.2 = true;
                            }
                        },
                        |r| r.0 % 3 == 0,
                        |r| {
                            assert!(r.2, "phase 2 after the serial step");
                            r.3 += 1;
                        },
                    )
                });
                assert_eq!(serial_calls.load(Ordering::Relaxed), 1);
                for r in &runs {
                    assert_eq!((r.1, r.2, r.3), (1, true, (r.0 % 3 == 0) as u32), "{threads} threads, {n} runs: {r:?}");
                }
            }
        }
    }

    /// A panicking run neither hangs the call nor is swallowed, in either phase or between.
    #[test]
    fn a_panic_reaches_the_caller() {
        for threads in [1, 2, 3] {
            for (phase, bad) in [(1, 0usize), (1, 31), (1, 63), (2, 0), (2, 62), (0, 0)] {
                let pool = pool(threads);
                let mut runs: Vec<usize> = (0..64).collect();
                let r = std::panic::catch_unwind(std::panic::AssertUnwindSafe(|| {
                    pool.install(|| {
                        two_phase(
                            true,
                            runs.iter_mut(),
                            |r| assert!(!(phase == 1 && **r == bad), "phase 1 fails"),
                            |_| assert!(phase != 0, "the serial step fails"),
                            |_| true,
                            |r| assert!(!(phase == 2 && **r == bad), "phase 2 fails"),
                        )
                    })
                }));
                assert!(r.is_err(), "{threads} threads: the panic in phase {phase} must reach the caller");
            }
        }
    }
}

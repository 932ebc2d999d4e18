//! The parallel step of [`super::VecEnv`]: two phases over runs of envs with a serial step
//! between them, on the current rayon pool, allocating nothing.
//!
//! The calling thread takes runs from the front of a queue and the pool's other threads from
//! the back, so that with two threads each env stays on the same core from step to step (its
//! data stays in that core's cache) while the meeting point follows the load. The queue's
//! order is turned around after each step ([`Serpentine`]), so that each thread starts with the
//! envs whose data it touched last. The calling thread never waits for a helper to start: with
//! none awake it takes every run itself. It waits only for the runs a helper took, spinning
//! first. Between the phases the helpers spin too, so that they are awake for the second.
//! (rayon's own fork-join puts a waiting thread to sleep, and on a VM the wake-up measured
//! 15–60 µs, a large part of a step of 256 envs.) `rayon::join` keeps its job on the stack, and
//! the runs live in an array here.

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
    /// Each phase's queue (phase 2's is empty until the serial step, so that a helper back for
    /// more of phase 1 finds nothing).
    queues: [Queue; 2],
}

/// Queue positions lo..hi are still to be claimed; `taken` runs have been taken off it.
#[derive(Clone, Copy, Debug)]
struct Queue {
    lo: usize,
    hi: usize,
    taken: usize,
}

impl Queue {
    /// The next position from the front or the back, if any.
    fn claim(&mut self, back: bool) -> Option<usize> {
        if self.lo >= self.hi {
            None
        } else if back {
            self.hi -= 1;
            Some(self.hi)
        } else {
            self.lo += 1;
            Some(self.lo - 1)
        }
    }
}

/// The order in which phase 1 visits the runs, turned around after each step: position p of
/// the queue (the calling thread takes from the front, the helpers from the back) is run
/// `offset ± p` (mod n).
///
/// A step reads the data of every env, more than the cores' caches hold, so in a fixed cyclic
/// order each env's data has been evicted by the time it comes round again. Turned around, each
/// thread starts with the envs it stepped last, whose data is still in its cache, and ends
/// with the ones it stepped first; the split between the threads stays where it was, so each
/// env stays on the same core.
#[derive(Clone, Copy, Debug, Default)]
pub struct Serpentine {
    num_runs: usize,
    offset: usize,
    reversed: bool,
}

impl Serpentine {
    /// The run at queue position `p` (< the number of runs).
    fn run_at(&self, p: usize) -> usize {
        let n = self.num_runs;
        if self.reversed { (self.offset + n - p) % n } else { (self.offset + p) % n }
    }

    /// Start over in plain order when the number of runs changes.
    fn fit(&mut self, num_runs: usize) {
        if self.num_runs != num_runs {
            *self = Serpentine { num_runs, offset: 0, reversed: false };
        }
    }

    /// The order for the next step, after one whose first `m` positions were taken from the
    /// front: the front then starts with the front's last run and walks back through its runs,
    /// and the back likewise (new position p is old position m − 1 − p, mod n).
    fn turn(&mut self, m: usize) {
        let n = self.num_runs;
        if n == 0 {
            return;
        }
        self.offset = self.run_at((m + n - 1) % n);
        self.reversed = !self.reversed;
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

/// Apply `phase1` to every run of `runs` (at most [`MAX_RUNS`]), in the order `order` gives
/// (turned for the next call) and with the number of runs the same thread took before it in
/// this call, then `between` to all of them in order on the calling thread, then `phase2` (in
/// the same order) to those that `wants_phase2`: in parallel each where `parallel`, else all
/// on this thread.
///
/// The closures must not use the rayon pool, nor wait on work queued to it: while `between`
/// runs, the pool's other threads are all busy waiting for it, and a thread that waits inside
/// rayon may take up one of those waits itself and never return.
pub fn two_phase<T, I>(
    parallel: bool,
    order: &mut Serpentine,
    runs: I,
    phase1: impl Fn(&mut T, usize) + Sync,
    between: impl FnOnce(&mut [Option<T>]) + Send,
    wants_phase2: impl Fn(&T) -> bool + Sync,
    phase2: impl Fn(&mut T) + Sync,
) where
    T: Send,
    I: ExactSizeIterator<Item = T>,
{
    let n = runs.len();
    assert!(n <= MAX_RUNS, "{n} runs: at most {MAX_RUNS}");
    let mut all: [Option<T>; MAX_RUNS] = std::array::from_fn(|_| None);
    let mut count = 0;
    for (slot, run) in all.iter_mut().zip(runs) {
        *slot = Some(run);
        count += 1;
    }
    assert_eq!(count, n, "the runs' iterator yields as many as its length");
    order.fit(n);
    let ord = *order;
    let board =
        Mutex::new(Board { runs: all, queues: [Queue { lo: 0, hi: n, taken: 0 }, Queue { lo: 0, hi: 0, taken: 0 }] });
    let (done1, done2) = (AtomicUsize::new(0), AtomicUsize::new(0));
    let posted = AtomicBool::new(false);
    let helpers = if parallel { rayon::current_num_threads().saturating_sub(1) } else { 0 };

    // Phase 1: runs claimed off the board in `ord`'s order and put back.
    let take1 = |back: bool| {
        let mut b = lock(&board);
        let k = ord.run_at(b.queues[0].claim(back)?);
        b.queues[0].taken += 1;
        b.runs[k].take().map(|run| (k, run))
    };
    let work1 = |back: bool| {
        let mut depth = 0;
        while let Some((k, mut run)) = take1(back) {
            let _done = DoneOnDrop(&done1);
            phase1(&mut run, depth);
            depth += 1;
            lock(&board).runs[k] = Some(run);
        }
    };
    // Phase 2: runs claimed off the board in the same order and put back, so that each thread
    // starts the new episodes of about the envs it stepped (whose data its cache holds).
    let take2 = |back: bool| {
        let mut b = lock(&board);
        loop {
            let k = ord.run_at(b.queues[1].claim(back)?);
            if b.runs[k].as_ref().is_some_and(&wants_phase2) {
                b.queues[1].taken += 1;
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
        let Queue { taken, lo: front, .. } = lock(&board).queues[0];
        debug_assert_eq!(taken, n, "every run was taken");
        wait_for(|| done1.load(Ordering::Acquire) >= taken);
        {
            let mut b = lock(&board);
            between(&mut b.runs[..n]);
            b.queues[1] = Queue { lo: 0, hi: n, taken: 0 };
        }
        drop(release);
        work2(false);
        let taken = lock(&board).queues[1].taken;
        wait_for(|| done2.load(Ordering::Acquire) >= taken);
        front
    };
    let helper = || {
        work1(true);
        wait_for(|| posted.load(Ordering::Acquire));
        work2(true);
    };
    let front = if helpers == 0 { caller() } else { rayon::join(caller, || help(helpers, &helper)).0 };
    order.turn(front);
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
    use super::{MAX_RUNS, Serpentine, two_phase};
    use std::sync::atomic::{AtomicU32, Ordering};

    fn pool(threads: usize) -> rayon::ThreadPool {
        rayon::ThreadPoolBuilder::new().num_threads(threads).build().unwrap()
    }

    /// Every run goes through phase 1 once per call, the serial step sees them all in order
    /// after it, and phase 2 visits exactly the ones that want it, after the serial step; with
    /// the order carried from call to call (and the number of runs changing).
    #[test]
    fn each_run_goes_through_both_phases_once() {
        const CALLS: u32 = 3;
        for threads in 1..=4 {
            let pool = pool(threads);
            let mut order = Serpentine::default();
            for n in [0usize, 1, 2, 3, 17, MAX_RUNS] {
                // (index, phase-1 count, serial steps seen, phase-2 count, depth)
                let mut runs: Vec<(usize, u32, u32, u32, usize)> = (0..n).map(|i| (i, 0, 0, 0, 0)).collect();
                let serial_calls = AtomicU32::new(0);
                for call in 1..=CALLS {
                    pool.install(|| {
                        two_phase(
                            true,
                            &mut order,
                            runs.iter_mut(),
                            |r, depth| {
                                // Uneven work, so that the threads meet at different points.
                                std::hint::black_box((0..(r.0 % 7) * 1000).sum::<usize>());
                                r.1 += 1;
                                r.4 = depth;
                            },
                            |all| {
                                serial_calls.fetch_add(1, Ordering::Relaxed);
                                // Each thread numbers its runs 0, 1, 2, …: at most one run per
                                // thread at each depth, and no more at a depth than at the one
                                // before.
                                let mut at_depth = [0usize; MAX_RUNS + 1];
                                for r in all.iter().flatten() {
                                    at_depth[r.4] += 1;
                                }
                                assert!(at_depth.iter().all(|&c| c <= threads), "{at_depth:?}");
                                assert!(at_depth.windows(2).all(|w| w[0] >= w[1]), "{at_depth:?}");
                                assert_eq!(at_depth.iter().sum::<usize>(), n);
                                for (i, r) in all.iter_mut().enumerate() {
                                    let r = r.as_mut().expect("every run is back for the serial step");
                                    assert_eq!((r.0, r.1), (i, call), "in order, after phase 1");
                                    r.2 += 1;
                                }
                            },
                            |r| r.0 % 3 == 0,
                            |r| {
                                assert_eq!(r.2, call, "phase 2 after the serial step");
                                r.3 += 1;
                            },
                        )
                    });
                }
                assert_eq!(serial_calls.load(Ordering::Relaxed), CALLS);
                for r in &runs {
                    let want = (CALLS, CALLS, CALLS * (r.0 % 3 == 0) as u32);
                    assert_eq!((r.1, r.2, r.3), want, "{threads} threads, {n} runs: {r:?}");
                }
            }
        }
    }

    /// The order is a permutation, and after a turn each end of the queue starts with the run
    /// that end took last: the front with old position m − 1, the back with old position m.
    #[test]
    fn a_turn_starts_each_end_where_it_stopped() {
        for n in [1usize, 2, 3, 8, 17, MAX_RUNS] {
            let mut order = Serpentine::default();
            order.fit(n);
            let mut seen = 0u64;
            for m in [n, 0, 1, n / 2, n.saturating_sub(1), n / 3, n] {
                let before: Vec<usize> = (0..n).map(|p| order.run_at(p)).collect();
                let mut sorted = before.clone();
                sorted.sort_unstable();
                assert_eq!(sorted, (0..n).collect::<Vec<_>>(), "a permutation of the runs");
                order.turn(m);
                let after: Vec<usize> = (0..n).map(|p| order.run_at(p)).collect();
                for (p, &k) in after.iter().enumerate() {
                    assert_eq!(k, before[(m + 2 * n - 1 - p) % n], "{n} runs, {m} from the front, position {p}");
                }
                if m > 0 {
                    assert_eq!(after[0], before[m - 1], "the front resumes where it stopped");
                }
                if m < n {
                    assert_eq!(after[n - 1], before[m], "the back resumes where it stopped");
                }
                seen |= 1 << (order.reversed as u64);
            }
            assert_eq!(seen, 0b11, "the order alternates");
            order.fit(n + 1);
            assert_eq!((0..=n).map(|p| order.run_at(p)).collect::<Vec<_>>(), (0..=n).collect::<Vec<_>>());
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
                            &mut Serpentine::default(),
                            runs.iter_mut(),
                            |r, _| assert!(!(phase == 1 && **r == bad), "phase 1 fails"),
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

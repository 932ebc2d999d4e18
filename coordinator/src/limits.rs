//! Limits on what one caller may ask of the coordinator (issue #13): Joins per peer address in a
//! sliding window, and the number of live members. Both are refused with RESOURCE_EXHAUSTED.
//!
//! A run's own workers stay far below them: on one host every worker shares 127.0.0.1, and a
//! start joins 6 of them, a restarted worker (backed off by the supervisor) one more; a
//! 16-GPU cluster joins ~40 from as many pod addresses.

use std::collections::{HashMap, VecDeque};
use std::net::IpAddr;
use std::time::{Duration, Instant};

/// Most Joins one peer address may make in [`JOIN_WINDOW`].
pub const JOIN_BURST: usize = 60;
/// The sliding window of [`JOIN_BURST`].
pub const JOIN_WINDOW: Duration = Duration::from_secs(10);
/// Most live members of one run.
pub const MAX_MEMBERS: usize = 1024;
/// Most peer addresses the limiter remembers; past it, the least recently seen are forgotten.
const MAX_PEERS: usize = 4096;

/// Joins per peer address in a sliding window.
#[derive(Debug)]
pub struct JoinLimiter {
    burst: usize,
    window: Duration,
    hits: HashMap<IpAddr, VecDeque<Instant>>,
}

impl Default for JoinLimiter {
    fn default() -> Self {
        Self::new(JOIN_BURST, JOIN_WINDOW)
    }
}

impl JoinLimiter {
    /// At most `burst` Joins per peer in any `window`.
    pub fn new(burst: usize, window: Duration) -> Self {
        JoinLimiter { burst: burst.max(1), window, hits: HashMap::new() }
    }

    /// Count a Join from `peer` at `now`; `Err` with the message to send when it is over the
    /// limit (a refused Join is not counted, so a caller that waits gets in).
    pub fn allow(&mut self, peer: IpAddr, now: Instant) -> Result<(), String> {
        if self.hits.len() >= MAX_PEERS && !self.hits.contains_key(&peer) {
            let window = self.window;
            self.hits.retain(|_, q| q.back().is_some_and(|&t| now.saturating_duration_since(t) < window));
            if self.hits.len() >= MAX_PEERS {
                let oldest = self.hits.iter().min_by_key(|(_, q)| q.back().copied()).map(|(k, _)| *k);
                if let Some(k) = oldest {
                    self.hits.remove(&k);
                }
            }
        }
        let q = self.hits.entry(peer).or_default();
        while q.front().is_some_and(|&t| now.saturating_duration_since(t) >= self.window) {
            q.pop_front();
        }
        if q.len() >= self.burst {
            let retry = self.window.saturating_sub(now.saturating_duration_since(q[0]));
            return Err(format!(
                "{} Joins from {peer} in the last {:?} (the limit is {}); retry in {:.1} s",
                q.len(),
                self.window,
                self.burst,
                retry.as_secs_f64()
            ));
        }
        q.push_back(now);
        Ok(())
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_peer_gets_its_burst_then_waits_for_the_window() {
        let mut l = JoinLimiter::new(3, Duration::from_secs(10));
        let (a, b): (IpAddr, IpAddr) = ("10.0.0.1".parse().unwrap(), "10.0.0.2".parse().unwrap());
        let t0 = Instant::now();
        for i in 0..3 {
            l.allow(a, t0 + Duration::from_secs(i)).unwrap();
        }
        // The 4th within 10 s of the first is refused, with how long to wait: 10 − 2.5 = 7.5 s.
        let e = l.allow(a, t0 + Duration::from_millis(2500)).unwrap_err();
        assert!(e.contains("3 Joins from 10.0.0.1") && e.contains("retry in 7.5 s"), "{e}");
        // Another peer is not affected.
        l.allow(b, t0 + Duration::from_millis(2500)).unwrap();
        // The refused Join did not count: at 10 s the first has left the window, one slot is free.
        l.allow(a, t0 + Duration::from_secs(10)).unwrap();
        assert!(l.allow(a, t0 + Duration::from_millis(10_500)).is_err());
        // At 12 s the first three are out; two free (the one at 10 s is still in).
        l.allow(a, t0 + Duration::from_secs(12)).unwrap();
        l.allow(a, t0 + Duration::from_secs(12)).unwrap();
        assert!(l.allow(a, t0 + Duration::from_secs(12)).is_err());
    }

    #[test]
    fn many_peers_are_forgotten_not_accumulated() {
        let mut l = JoinLimiter::new(1, Duration::from_secs(10));
        let t0 = Instant::now();
        for i in 0..(MAX_PEERS as u32 + 10) {
            l.allow(IpAddr::from(i.to_be_bytes()), t0).unwrap();
        }
        assert!(l.hits.len() <= MAX_PEERS);
    }
}

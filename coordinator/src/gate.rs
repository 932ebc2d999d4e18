//! The schedule gate (`buffer.gate_goal_rate`, ours): the clock of the λ and p_B schedules.
//!
//! Without it, λ and p_B rise linearly with env steps whatever the policy does. Under TPSP the
//! scenes G_φ finds are one-sided (objects slowed, the ego started further along and faster;
//! results/issue16/grid2/b_analysis.md), and with three quarters of the late episodes
//! perturbed the policy learned the pace of slowed traffic: its training goal rate peaked at
//! 0.72–0.77 a third of the way in and fell to 0.41–0.60 while λ and p_B kept rising (grid 2,
//! seeds 1–2). The gate lets the schedules advance only while the policy still drives the
//! scenes as drawn: its clock moves forward by the env steps of each report while the goal rate
//! over the last `window` unperturbed episodes is at least `threshold`, and back by as many
//! while it is below, within [0, budget]. Until the window holds [`MIN_EPISODES`] episodes it
//! stands still.

use std::collections::VecDeque;

/// Unperturbed episodes the window needs before the gate moves its clock.
pub const MIN_EPISODES: usize = 50;

#[derive(Clone, Debug)]
pub struct ScheduleGate {
    /// Compared in f32, the config's type: 0.85 as an f64 is 0.8500000238…, and a window at
    /// exactly 85% must pass.
    threshold: f32,
    window: usize,
    /// Goal flags of the latest unperturbed episodes, oldest first.
    goals: VecDeque<bool>,
    reached: usize,
    /// The schedules' clock, in env steps within [0, budget].
    clock: u64,
    budget: u64,
}

/// Which way a report moved the clock.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Move {
    Forward,
    Back,
    Hold,
}

impl ScheduleGate {
    pub fn new(threshold: f32, window: u32, budget: u64) -> ScheduleGate {
        let window = window.max(1) as usize;
        ScheduleGate {
            threshold,
            window,
            goals: VecDeque::with_capacity(window),
            reached: 0,
            clock: 0,
            budget: budget.max(1),
        }
    }

    /// Take one report: the goal flags of its unperturbed episodes, then its env steps.
    pub fn observe(&mut self, original_goals: impl IntoIterator<Item = bool>, env_steps: u64) -> Move {
        for g in original_goals {
            if self.goals.len() == self.window
                && let Some(old) = self.goals.pop_front()
            {
                self.reached -= old as usize;
            }
            self.goals.push_back(g);
            self.reached += g as usize;
        }
        let m = match self.goal_rate() {
            Some(r) if self.goals.len() >= MIN_EPISODES.min(self.window) => {
                if r as f32 >= self.threshold {
                    Move::Forward
                } else {
                    Move::Back
                }
            }
            _ => Move::Hold,
        };
        self.clock = match m {
            Move::Forward => self.clock.saturating_add(env_steps).min(self.budget),
            Move::Back => self.clock.saturating_sub(env_steps),
            Move::Hold => self.clock,
        };
        m
    }

    /// The goal rate over the window (`None` while it is empty).
    pub fn goal_rate(&self) -> Option<f64> {
        (!self.goals.is_empty()).then(|| self.reached as f64 / self.goals.len() as f64)
    }

    /// The schedules' progress in [0, 1].
    pub fn progress(&self) -> f32 {
        (self.clock as f64 / self.budget as f64).clamp(0.0, 1.0) as f32
    }

    /// Set the clock from a resumed run's last progress.
    pub fn resume(&mut self, progress: f64) {
        self.clock = ((progress.clamp(0.0, 1.0)) * self.budget as f64).round() as u64;
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// Hand-computed: threshold 0.8 over a window of 100 on a budget of 10,000 steps. The
    /// window's contents are given oldest first after each report.
    #[test]
    fn the_clock_follows_the_goal_rate_of_the_window() {
        let mut g = ScheduleGate::new(0.8, 100, 10_000);
        let n = |b: bool, k: usize| std::iter::repeat_n(b, k);
        // 49 episodes: too few to judge, the clock stands.
        assert_eq!(g.observe(n(true, 49), 1_000), Move::Hold);
        assert_eq!(g.progress(), 0.0);
        // [50 T]: 1.0 ≥ 0.8, forward by the report's 1,000 steps.
        assert_eq!(g.observe(n(true, 1), 1_000), Move::Forward);
        assert_eq!(g.progress(), 0.1);
        // [50 T, 50 F]: 0.5, back by 500.
        assert_eq!(g.observe(n(false, 50), 500), Move::Back);
        assert_eq!((g.goal_rate(), g.progress()), (Some(0.5), 0.05));
        // [20 T, 50 F, 30 T]: the oldest 30 left; still 0.5, and a report of 0 steps moves nothing.
        assert_eq!(g.observe(n(true, 30), 0), Move::Back);
        assert_eq!((g.goal_rate(), g.progress()), (Some(0.5), 0.05));
        // [20 F, 30 T, 50 T]: exactly 0.8 passes; forward by 9,000.
        assert_eq!(g.observe(n(true, 50), 9_000), Move::Forward);
        assert_eq!((g.goal_rate(), g.progress()), (Some(0.8), 0.95));
        // [20 T, 50 T, 30 F]: 0.7, back by 20,000, which stops at 0.
        assert_eq!(g.observe(n(false, 30), 20_000), Move::Back);
        assert_eq!((g.goal_rate(), g.progress()), (Some(0.7), 0.0));
        // [100 T]: forward by 20,000, which stops at the budget.
        assert_eq!(g.observe(n(true, 100), 20_000), Move::Forward);
        assert_eq!((g.goal_rate(), g.progress()), (Some(1.0), 1.0));
    }

    #[test]
    fn a_report_without_unperturbed_episodes_still_moves_by_the_window() {
        let mut g = ScheduleGate::new(0.5, 10, 100);
        g.observe(std::iter::repeat_n(true, 10), 10);
        assert_eq!(g.progress(), 0.1);
        assert_eq!(g.observe([], 10), Move::Forward, "the window still says 1.0");
        assert_eq!(g.progress(), 0.2);
    }

    #[test]
    fn resume_sets_the_clock() {
        let mut g = ScheduleGate::new(0.5, 10, 1_000);
        g.resume(0.25);
        assert_eq!(g.progress(), 0.25);
        g.resume(7.0);
        assert_eq!(g.progress(), 1.0);
    }
}

//! Generalised advantage estimation (one reversed loop, as in CleanRL's `ppo.py`), with
//! truncation told apart from termination.
//!
//! Storage is shaped `[T][E]` (`[T+1][E]` for values: row T is the bootstrap value of the
//! observation after the last step). At a step that *terminated* the episode the next value is
//! 0; at a step that was *truncated* by the time limit it is V(s_final), the value of the
//! episode's real last observation (`trunc_values`), since the next row already belongs to the
//! next episode. Either way the recursion does not carry across the boundary.

/// GAE inputs for T steps of E envs.
#[derive(Clone, Copy, Debug)]
pub struct GaeInput<'a> {
    pub num_steps: usize,
    pub num_envs: usize,
    /// `[T][E]`
    pub rewards: &'a [f32],
    /// `[T+1][E]`: V(s_t), and the bootstrap V(s_T) in the last row.
    pub values: &'a [f32],
    /// `[T][E]`: 1 where step t ended the episode by collision or goal.
    pub terminated: &'a [u8],
    /// `[T][E]`: 1 where step t ended the episode by the time limit.
    pub truncated: &'a [u8],
    /// `[T][E]`: V(s_final) where `truncated`, anything elsewhere.
    pub trunc_values: &'a [f32],
    /// Bootstrap truncated steps from `trunc_values`; false treats the time limit as the
    /// end of the task (next value 0; `learner.bootstrap_time_limit`).
    pub bootstrap_truncated: bool,
}

/// Write advantages and returns (`[T][E]` each). Panics only on mismatched lengths, which is
/// a programming error (the learner validates chunks before this).
pub fn gae(inp: &GaeInput<'_>, gamma: f32, lambda: f32, advantages: &mut [f32], returns: &mut [f32]) {
    let (t_n, e_n) = (inp.num_steps, inp.num_envs);
    let n = t_n * e_n;
    assert!(
        inp.rewards.len() == n && inp.terminated.len() == n && inp.truncated.len() == n && inp.trunc_values.len() == n
    );
    assert!(inp.values.len() == n + e_n && advantages.len() == n && returns.len() == n);
    for e in 0..e_n {
        let mut lastgaelam = 0.0f32;
        for t in (0..t_n).rev() {
            let i = t * e_n + e;
            let (next_value, next_nonterminal) = if inp.terminated[i] != 0 {
                (0.0, 0.0)
            } else if inp.truncated[i] != 0 {
                (if inp.bootstrap_truncated { inp.trunc_values[i] } else { 0.0 }, 0.0)
            } else {
                (inp.values[i + e_n], 1.0)
            };
            let delta = inp.rewards[i] + gamma * next_value - inp.values[i];
            lastgaelam = delta + gamma * lambda * next_nonterminal * lastgaelam;
            advantages[i] = lastgaelam;
            returns[i] = lastgaelam + inp.values[i];
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn run(r: &[f32], v: &[f32], term: &[u8], trunc: &[u8], tv: &[f32], g: f32, l: f32) -> (Vec<f32>, Vec<f32>) {
        run_with(r, v, term, trunc, tv, g, l, true)
    }

    #[allow(clippy::too_many_arguments)]
    fn run_with(
        r: &[f32],
        v: &[f32],
        term: &[u8],
        trunc: &[u8],
        tv: &[f32],
        g: f32,
        l: f32,
        bootstrap_truncated: bool,
    ) -> (Vec<f32>, Vec<f32>) {
        let t = r.len();
        let mut a = vec![0.0; t];
        let mut ret = vec![0.0; t];
        gae(
            &GaeInput {
                num_steps: t,
                num_envs: 1,
                rewards: r,
                values: v,
                terminated: term,
                truncated: trunc,
                trunc_values: tv,
                bootstrap_truncated,
            },
            g,
            l,
            &mut a,
            &mut ret,
        );
        (a, ret)
    }

    #[test]
    fn golden_three_steps_no_end() {
        // γ = 0.9, λ = 0.8, r = [1, 0, 2], V = [0.5, 0.4, 0.3 | 0.2].
        // δ2 = 2 + 0.9·0.2 − 0.3 = 1.88;          A2 = 1.88
        // δ1 = 0 + 0.9·0.3 − 0.4 = −0.13;         A1 = −0.13 + 0.72·1.88 = 1.2236
        // δ0 = 1 + 0.9·0.4 − 0.5 = 0.86;          A0 = 0.86 + 0.72·1.2236 = 1.740992
        let (a, ret) = run(&[1.0, 0.0, 2.0], &[0.5, 0.4, 0.3, 0.2], &[0, 0, 0], &[0, 0, 0], &[0.0; 3], 0.9, 0.8);
        for (x, y) in a.iter().zip([1.740992f32, 1.2236, 1.88]) {
            assert!((x - y).abs() < 1e-5, "{a:?}");
        }
        assert!((ret[0] - (1.740992 + 0.5)).abs() < 1e-5);
    }

    #[test]
    fn termination_cuts_the_bootstrap() {
        // Step 1 terminates: δ1 = 0 + 0 − 0.4 = −0.4, A1 = −0.4 (nothing from step 2).
        // δ2 = 2 + 0.9·0.2 − 0.3 = 1.88 (a new episode).
        // A0 = 0.86 + 0.72·(−0.4) = 0.572
        let (a, _) = run(&[1.0, 0.0, 2.0], &[0.5, 0.4, 0.3, 0.2], &[0, 1, 0], &[0, 0, 0], &[0.0; 3], 0.9, 0.8);
        for (x, y) in a.iter().zip([0.572f32, -0.4, 1.88]) {
            assert!((x - y).abs() < 1e-5, "{a:?}");
        }
    }

    #[test]
    fn truncation_bootstraps_from_the_final_observation() {
        // Step 1 is truncated with V(s_final) = 1.0: δ1 = 0 + 0.9·1.0 − 0.4 = 0.5, A1 = 0.5.
        // A0 = 0.86 + 0.72·0.5 = 1.22
        let (a, _) = run(&[1.0, 0.0, 2.0], &[0.5, 0.4, 0.3, 0.2], &[0, 0, 0], &[0, 1, 0], &[0.0, 1.0, 0.0], 0.9, 0.8);
        for (x, y) in a.iter().zip([1.22f32, 0.5, 1.88]) {
            assert!((x - y).abs() < 1e-5, "{a:?}");
        }
    }

    #[test]
    fn a_time_limit_that_ends_the_task_does_not_bootstrap() {
        // The same as above with bootstrap_truncated = false: step 1's next value is 0 however
        // large V(s_final) is, as at a termination: A1 = −0.4, A0 = 0.572, A2 = 1.88.
        let (a, _) = run_with(
            &[1.0, 0.0, 2.0],
            &[0.5, 0.4, 0.3, 0.2],
            &[0, 0, 0],
            &[0, 1, 0],
            &[0.0, 1.0, 0.0],
            0.9,
            0.8,
            false,
        );
        for (x, y) in a.iter().zip([0.572f32, -0.4, 1.88]) {
            assert!((x - y).abs() < 1e-5, "{a:?}");
        }
    }

    #[test]
    fn envs_are_independent() {
        // Two envs interleaved [T][E]: env 1 terminates at t = 0, env 0 does not.
        let r = [1.0, 1.0, 0.0, 0.0];
        let v = [0.0, 0.0, 0.0, 0.0, 0.0, 0.0];
        let mut a = [0.0; 4];
        let mut ret = [0.0; 4];
        gae(
            &GaeInput {
                num_steps: 2,
                num_envs: 2,
                rewards: &r,
                values: &v,
                terminated: &[0, 1, 0, 0],
                truncated: &[0; 4],
                trunc_values: &[0.0; 4],
                bootstrap_truncated: true,
            },
            0.5,
            1.0,
            &mut a,
            &mut ret,
        );
        assert_eq!(a, [1.0, 1.0, 0.0, 0.0]);
    }
}

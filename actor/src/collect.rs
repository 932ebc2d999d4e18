//! Rollout collection: fill one trajectory chunk (T steps of E envs) from a [`VecEnv`] with
//! batched inference by the frozen policy π_θ̄. Observation, action, log-prob and value go into
//! the chunk row of step t before the env steps; reward, done and truncated after; a time-limit
//! end also records V(s_final) for the learner's bootstrap.

use tpsp_policy::Policy;
use tpsp_proto::chunk::ChunkWriter;
use tpsp_sim::rng::Rng;
use tpsp_sim::vec_env::{EpisodeStart, FinishedEpisode, VecEnv};

/// Reused per-step buffers.
#[derive(Debug, Default)]
pub struct Collector {
    actions: Vec<u16>,
    logp: Vec<f32>,
    values: Vec<f32>,
    trunc_obs: Vec<f32>,
    trunc_idx: Vec<usize>,
    trunc_values: Vec<f32>,
    scratch_actions: Vec<u16>,
    scratch_logp: Vec<f32>,
}

/// Time spent per phase while filling chunks (seconds).
#[derive(Clone, Copy, Debug, Default)]
pub struct CollectTimes {
    pub inference_s: f64,
    pub sim_s: f64,
}

impl Collector {
    /// Fill `w` with `num_steps` steps; finished episodes go to `finished`.
    #[allow(clippy::too_many_arguments)]
    pub fn fill(
        &mut self,
        venv: &mut VecEnv,
        policy: &Policy,
        rng: &mut Rng,
        w: &mut ChunkWriter<'_>,
        num_steps: usize,
        mut hook: impl FnMut(usize) -> EpisodeStart,
        finished: &mut Vec<FinishedEpisode>,
        times: &mut CollectTimes,
    ) -> anyhow::Result<()> {
        let e_n = venv.num_envs();
        let d = venv.obs_dim();
        self.actions.resize(e_n, 0);
        self.logp.resize(e_n, 0.0);
        self.values.resize(e_n, 0.0);
        for t in 0..num_steps {
            let t0 = std::time::Instant::now();
            policy.act(&venv.obs, e_n, rng, &mut self.actions, &mut self.logp, &mut self.values)?;
            let t1 = std::time::Instant::now();
            w.obs_row_mut(t).copy_from_slice(&venv.obs);
            w.actions_row_mut(t).copy_from_slice(&self.actions);
            w.logp_row_mut(t).copy_from_slice(&self.logp);
            w.value_row_mut(t).copy_from_slice(&self.values);
            venv.step(&self.actions, &mut hook);
            let t2 = std::time::Instant::now();
            w.reward_row_mut(t).copy_from_slice(&venv.rewards);
            w.done_row_mut(t).copy_from_slice(&venv.terminated);
            w.truncated_row_mut(t).copy_from_slice(&venv.truncated);
            // V(s_final) of time-limit ends, batched.
            self.trunc_idx.clear();
            self.trunc_obs.clear();
            for (e, &tr) in venv.truncated.iter().enumerate() {
                if tr != 0 {
                    self.trunc_idx.push(e);
                    self.trunc_obs.extend_from_slice(&venv.final_obs[e * d..(e + 1) * d]);
                }
            }
            let tv = w.trunc_value_row_mut(t);
            tv.fill(0.0);
            if !self.trunc_idx.is_empty() {
                let k = self.trunc_idx.len();
                self.trunc_values.resize(k, 0.0);
                self.scratch_actions.resize(k, 0);
                self.scratch_logp.resize(k, 0.0);
                policy.act(
                    &self.trunc_obs,
                    k,
                    &mut Rng::new(0),
                    &mut self.scratch_actions,
                    &mut self.scratch_logp,
                    &mut self.trunc_values,
                )?;
                for (j, &e) in self.trunc_idx.iter().enumerate() {
                    tv[e] = self.trunc_values[j];
                }
            }
            finished.extend_from_slice(&venv.finished);
            times.inference_s += (t1 - t0).as_secs_f64();
            times.sim_s += (t2 - t1).as_secs_f64();
        }
        // Bootstrap row T.
        let t0 = std::time::Instant::now();
        policy.act(&venv.obs, e_n, &mut Rng::new(0), &mut self.actions, &mut self.logp, &mut self.values)?;
        times.inference_s += t0.elapsed().as_secs_f64();
        w.obs_row_mut(num_steps).copy_from_slice(&venv.obs);
        w.value_row_mut(num_steps).copy_from_slice(&self.values);
        Ok(())
    }
}

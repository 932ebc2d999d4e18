//! Turns validated trajectory chunks into a flattened PPO batch: GAE per chunk (each chunk
//! carries its own bootstrap row), then its T×E samples appended to `b_*`.

use crate::gae::{GaeInput, gae};
use crate::ppo::Batch;
use tpsp_proto::chunk::ChunkView;

/// GAE settings.
#[derive(Clone, Copy, Debug)]
pub struct Returns {
    pub gamma: f32,
    pub lambda: f32,
    /// Bootstrap time-limit ends from V(s_final) (`learner.bootstrap_time_limit`); false: 0.
    pub bootstrap_time_limit: bool,
}

/// Reused GAE output buffers.
#[derive(Debug, Default)]
pub struct Batcher {
    adv: Vec<f32>,
    ret: Vec<f32>,
}

impl Batcher {
    /// Append chunk `c` to `b`.
    pub fn push(&mut self, c: &ChunkView<'_>, r: Returns, b: &mut Batch) {
        let (t, e, d) = (c.num_steps(), c.num_envs(), c.obs_dim());
        let n = t * e;
        self.adv.resize(n, 0.0);
        self.ret.resize(n, 0.0);
        gae(
            &GaeInput {
                num_steps: t,
                num_envs: e,
                rewards: c.rewards(),
                values: c.values(),
                terminated: c.dones(),
                truncated: c.truncated(),
                trunc_values: c.trunc_values(),
                bootstrap_truncated: r.bootstrap_time_limit,
            },
            r.gamma,
            r.lambda,
            &mut self.adv,
            &mut self.ret,
        );
        b.obs_dim = d;
        b.obs.extend_from_slice(&c.obs()[..n * d]);
        b.actions.extend(c.actions().iter().map(|&a| a as u32));
        b.logp.extend_from_slice(c.logp());
        b.values.extend_from_slice(&c.values()[..n]);
        b.advantages.extend_from_slice(&self.adv);
        b.returns.extend_from_slice(&self.ret);
    }
}

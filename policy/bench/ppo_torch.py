#!/usr/bin/env python3
"""PyTorch-CPU twin of `cargo run --release -p tpsp-policy --example policy_bench`.

Same network as tpsp-policy's π_θ (ARCHITECTURE §7): ego Linear 6→64 + tanh; a shared partner
Linear 10→64 + tanh and a shared road Linear 13→64 + tanh, each max-pooled over the *valid*
slots (a slot is valid if any feature is nonzero; padded slots are masked to −inf before the
max; a group with no valid slot gives 0); concat 192 → Linear 64 + tanh = z_π → actor 91 and
critic 1. Orthogonal init (gain √2, 0.01, 1.0), zero biases.

Prints, as medians over repeats on 2 threads:
  - inference µs per call at batch 128 and 512 (no_grad forward + categorical sample);
  - one PPO-style training step at minibatch 4096 and 6400 (forward, log-softmax log-prob and
    entropy, clipped surrogate + 0.5·value loss − 0.01·entropy, backward, clip_grad_norm_ 0.5,
    AdamW lr 3e-4), samples/s.

Needs only torch (no numpy). Observations: `--obs FILE` reads raw little-endian f32 rows of
D = 998 (write them with `policy_bench -- --dump-obs FILE`, which takes them from the
simulator); without it, synthetic
rows with the same occupancy as the simulator's (≈2.7 of 16 partner slots, ≈57 of 64 road
slots valid, one-hot road types).

Run: OMP_WAIT_POLICY=PASSIVE python3 bench/ppo_torch.py [--obs FILE] [--repeats N] [--compile]
(OMP_WAIT_POLICY=PASSIVE is set here before torch is imported; with active OpenMP waiting,
2-thread runs were sometimes ~20× slower on this machine, see STACK-NOTES.)
"""
import argparse
import math
import os
import statistics
import time

os.environ.setdefault("OMP_WAIT_POLICY", "PASSIVE")

import torch  # noqa: E402
import torch.nn as nn  # noqa: E402

EGO, PARTNER, ROAD = 6, 10, 13
P, R = 16, 64
D = EGO + P * PARTNER + R * ROAD  # 998
HIDDEN, LATENT, ACTIONS = 64, 64, 91


def layer(i, o, gain):
    lin = nn.Linear(i, o)
    nn.init.orthogonal_(lin.weight, gain)
    nn.init.zeros_(lin.bias)
    return lin


def masked_max(h, x):
    """Max of h [B, S, H] over the slots of x [B, S, F] that have a nonzero feature; 0 if none."""
    valid = (x != 0).any(-1)  # [B, S]
    pooled = h.masked_fill(~valid.unsqueeze(-1), float("-inf")).max(1).values
    return torch.where(valid.any(1, keepdim=True), pooled, torch.zeros_like(pooled))


class Policy(nn.Module):
    def __init__(self):
        super().__init__()
        g = math.sqrt(2)
        self.ego = layer(EGO, HIDDEN, g)
        self.partner = layer(PARTNER, HIDDEN, g)
        self.road = layer(ROAD, HIDDEN, g)
        self.fuse = layer(3 * HIDDEN, LATENT, g)
        self.actor = layer(LATENT, ACTIONS, 0.01)
        self.critic = layer(LATENT, 1, 1.0)

    def forward(self, obs):
        b = obs.shape[0]
        ego = torch.tanh(self.ego(obs[:, :EGO]))
        xp = obs[:, EGO:EGO + P * PARTNER].reshape(b, P, PARTNER)
        xr = obs[:, EGO + P * PARTNER:].reshape(b, R, ROAD)
        partner = masked_max(torch.tanh(self.partner(xp)), xp)
        road = masked_max(torch.tanh(self.road(xr)), xr)
        z = torch.tanh(self.fuse(torch.cat([ego, partner, road], 1)))
        return self.actor(z), self.critic(z).squeeze(1), z


def synthetic_obs(rows, gen):
    """Rows with the simulator's occupancy: the first n_p partner / n_r road slots filled."""
    ego = torch.randn(rows, EGO, generator=gen)
    n_p = torch.poisson(torch.full((rows, 1), 2.7), generator=gen).clamp(max=P)
    partner = torch.randn(rows, P, PARTNER, generator=gen) * (torch.arange(P) < n_p).unsqueeze(-1)
    n_r = (torch.randn(rows, 1, generator=gen) * 6 + 57).round().clamp(0, R)
    road = torch.zeros(rows, R, ROAD)
    road[:, :, :6] = torch.randn(rows, R, 6, generator=gen)
    kind = torch.randint(7, (rows, R), generator=gen)
    road[:, :, 6:] = torch.nn.functional.one_hot(kind, 7).float()
    road = road * (torch.arange(R) < n_r).unsqueeze(-1)
    return torch.cat([ego, partner.reshape(rows, -1), road.reshape(rows, -1)], 1).contiguous()


def timed(repeats, iters, f):
    for _ in range(max(2, iters)):
        f()
    per_call = []
    for _ in range(repeats):
        t = time.perf_counter()
        for _ in range(iters):
            f()
        per_call.append((time.perf_counter() - t) / iters)
    return statistics.median(per_call)


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--obs", help="raw f32 rows of D = 998 (policy_bench --dump-obs)")
    ap.add_argument("--repeats", type=int, default=9)
    ap.add_argument("--compile", action="store_true", help="run the network through torch.compile (inductor)")
    args = ap.parse_args()
    repeats = max(7, args.repeats)
    torch.set_num_threads(2)
    torch.manual_seed(0)
    gen = torch.Generator().manual_seed(0)
    if args.obs:
        n = os.path.getsize(args.obs) // 4
        obs = torch.from_file(args.obs, dtype=torch.float32, size=n).reshape(-1, D).clone()
    else:
        obs = synthetic_obs(6400, gen)
    if obs.shape[0] < 6400:
        raise SystemExit(f"need 6400 observation rows, got {obs.shape[0]}")
    net = Policy()
    if args.compile:
        net = torch.compile(net)
    valid_p = (obs[:, EGO:EGO + P * PARTNER].reshape(-1, P, PARTNER) != 0).any(-1).float().sum(1).mean()
    valid_r = (obs[:, EGO + P * PARTNER:].reshape(-1, R, ROAD) != 0).any(-1).float().sum(1).mean()
    print(f"ppo_torch: torch {torch.__version__}, {torch.get_num_threads()} threads, "
          f"OMP_WAIT_POLICY={os.environ.get('OMP_WAIT_POLICY')}, {repeats} repeats (medians), "
          f"{sum(p.numel() for p in net.parameters())} params")
    print(f"  observations: {valid_p:.1f} / {P} partner slots and {valid_r:.1f} / {R} road slots valid on average")

    for batch in (128, 512):
        x = obs[:batch].contiguous()

        def act():
            with torch.no_grad():
                logits, value, _ = net(x)
                a = torch.distributions.Categorical(logits=logits).sample()
                return a, value

        def fwd():
            with torch.no_grad():
                return net(x)

        t_act = timed(repeats, 50, act)
        t_fwd = timed(repeats, 50, fwd)
        print(f"  inference batch {batch:>4}: act {t_act * 1e6:>7.1f} µs ({t_act * 1e6 / batch:>6.2f} µs/row), "
              f"forward {t_fwd * 1e6:>7.1f} µs")

    opt = torch.optim.AdamW(net.parameters(), lr=3e-4)  # weight decay 0.01, as candle-nn's default
    for rows in (4096, 6400):
        x = obs[:rows].contiguous()
        actions = torch.randint(ACTIONS, (rows,), generator=gen)
        old_logp = torch.randn(rows, generator=gen) * 0.05 - 4.51
        adv0 = torch.randn(rows, generator=gen)
        returns = torch.randn(rows, generator=gen)
        norm = [0.0]

        def step():
            logits, value, _ = net(x)
            log_p = torch.log_softmax(logits, -1)
            logp = log_p.gather(1, actions.unsqueeze(1)).squeeze(1)
            entropy = -(log_p.exp() * log_p).sum(-1)
            adv = (adv0 - adv0.mean()) / (adv0.std() + 1e-8)
            ratio = (logp - old_logp).exp()
            pg = -torch.min(ratio * adv, ratio.clamp(0.8, 1.2) * adv).mean()
            v_loss = 0.5 * ((value - returns) ** 2).mean()
            loss = pg + 0.5 * v_loss - 0.01 * entropy.mean()
            opt.zero_grad(set_to_none=True)
            loss.backward()
            norm[0] = float(nn.utils.clip_grad_norm_(net.parameters(), 0.5))
            opt.step()

        t = timed(repeats, 2, step)
        print(f"  train step minibatch {rows:>4}: {t * 1e3:>7.2f} ms, {rows / t:>8.0f} samples/s (grad norm {norm[0]:.3f})")


if __name__ == "__main__":
    main()

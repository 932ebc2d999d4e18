# The run config every role reads: the coordinator loads it (--config) and hands it to every
# worker in its Join reply, so only the coordinator mounts it. Keys: proto/src/config.rs.
# A config file is layered over the built-in defaults only, so the TPSP settings of
# configs/tpsp.toml are repeated here (tests/tests/k8s.rs checks that they match).
apiVersion: v1
kind: ConfigMap
metadata:
  name: tpsp-config
  namespace: tpsp
  labels:
    app.kubernetes.io/part-of: tpsp
data:
  cluster.toml: |
    # Paper batch: 16 actors × 200 envs × 64-step chunks = 204,800 steps (preset cluster_16gpu).
    preset = "cluster_16gpu"

    [run]
    name = "tpsp_cluster"
    scenes = "gen:*@0..10000"
    env_steps = 100000000
    eval_scenes = "gen:*@100000..100500"
    eval_episodes = 500

    [coordinator]
    addr = "0.0.0.0:50061"

    [learner]
    # The trajectory relay for the actors of node 1 (Service tpsp-learner-relay, 40-node0.yaml).
    relay_addr = "0.0.0.0:50063"
    # configs/tpsp.toml's [learner] (checked as the sections below are).
    bootstrap_time_limit = false

    [perturber]
    enabled = true
    mode = "tpsp"
    addr = "0.0.0.0:50062"
    # From here on, the method's settings are configs/tpsp.toml's (the main job's; each is
    # argued there), so the cluster trains the method that was measured on one host.
    # tests/tests/k8s.rs checks that these sections match that file's.
    update_interval = 4
    update_batch = 128
    lr = 3e-4
    max_generation_lag = 2
    ent_coef = 0.01
    max_grad_norm = 0.5
    lambda_start = 0.2
    lambda_end = 0.5

    [perturber.threat]
    accountable_only = true

    [buffer]
    capacity = 10000
    p_start = 0.0
    p_end = 0.5
    top_fraction = 0.25
    original_share = 0.5
    gate_goal_rate = 0.85
    gate_window = 500
    gate_ramp = 0.0

    [sim]
    reachable_goal = true
    offroad_ends_episode = true
    traffic = "reactive"

    [sim.reward]
    goal_progress = 4.0
    per_step = -0.02
    ttc_violation = 0.1
    ttc_first = 1.0
    timeout = -1.0
    accel = 0.02
    offroad_pays_rest = true

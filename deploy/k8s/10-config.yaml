# The run config every role reads: the coordinator loads it (--config) and hands it to every
# worker in its Join reply, so only the coordinator mounts it. Keys: proto/src/config.rs.
# topology.toml is deploy/topologies/cluster_16gpu.toml (tests/tests/k8s.rs checks that they
# match): the coordinator's `up --serve-only --topology` waits for the workers it names.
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
    factored_actions = true
    accel_head = "gaussian"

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
    ttc_first = 2.0
    timeout = -1.0
    accel = 0.02
    offroad_pays_rest = true
  topology.toml: |
    # Topology: 2 nodes × 8 GPUs (ARCHITECTURE §11). How many of each role to expect and where.
    #
    # Read by `coordinator up --serve-only --topology deploy/topologies/cluster_16gpu.toml`
    # (coordinator/src/topology.rs; the Kubernetes coordinator mounts it from the ConfigMap in
    # deploy/k8s/10-config.yaml): it checks the run config against it (16 actors =
    # actor.num_actors of the cluster_16gpu preset; a perturber when the run has one; node 1's
    # relay needs learner.relay_addr), holds the run until the quorum below has joined (or the
    # timeout passes), and `coordinator stats` shows each worker's host and transport against it.
    # The orchestrator (deploy/k8s/, or Slurm with srun) places and restarts the processes.
    #
    # Not built, so this placement does not use its GPUs:
    #   * candle's `cuda` feature: actors and the learner run on CPU; `device = "cuda"` below is
    #     the plan, and a GPU request only reserves the device.
    #   * data-parallel learners (NCCL all-reduce): one learner.

    name = "cluster_16gpu"
    preset = "cluster_16gpu"
    nodes = 2
    gpus_per_node = 8

    [coordinator]
    count = 1
    node = 0                       # beside the workers; any node (k8s: its own Job)
    addr = "0.0.0.0:50061"         # k8s Service tpsp-coordinator:50061

    [perturber]
    count = 1
    node = 0                       # k8s: its own Job
    addr = "0.0.0.0:50062"
    advertise = "http://tpsp-perturber:50062"   # k8s Service name, resolvable from every pod

    [learner]
    count = 1
    node = 0
    gpus = 0                       # the plan gives the learner no GPU of its own on node 0 (8 actors use them)

    [actor]
    count = 16                     # = actor.num_actors in cluster_16gpu; ids 0..15
    per_node = [8, 8]              # one per GPU
    ids = [[0, 1, 2, 3, 4, 5, 6, 7], [8, 9, 10, 11, 12, 13, 14, 15]]
    gpus_each = 1
    device = "cuda"                # plan; CPU until the cuda feature is built

    [transport]
    node_0 = "iceoryx2"            # actors 0–7 → learner, shared memory inside the node-0 pod
    node_1 = "trajectory_relay"    # actors 8–15 → the learner's tpsp.v1.TrajectoryRelay over gRPC

    # When the run starts: the learner, the perturber and `actors` of the 16 actors joined, or,
    # after `timeout_s`, the learner, the perturber and at least one actor (the rest join late;
    # the coordinator names who is missing). `--quorum-timeout-s` overrides the timeout.
    [quorum]
    actors = 16
    timeout_s = 600

    # Per node, one pod (or one compose project) shares /dev/shm between its processes.
    [shm]
    group = ["learner", "actor"]   # the containers of one node's pod
    dev_shm_bytes = 8589934592     # emptyDir {medium: Memory}, sizeLimit 8Gi: 8 actors × ~7 chunks
                                   # of 65·200·998·4 B ≈ 52 MB (cluster_16gpu) ≈ 2.9 GB, plus headroom
    iceoryx2_root = "/tmp/iceoryx2"  # a second emptyDir {medium: Memory} in the same pod

    [run_dir]
    shared_by = ["coordinator", "learner", "perturber"]   # a ReadWriteMany volume on a cluster

# TPSP on one host, one container per role (ARCHITECTURE §1): the coordinator serves only
# (`up --serve-only`) and the orchestrator, here compose, starts and restarts the workers.
#
#   deploy/build-images.sh                                   # tpsp:local, FROM scratch
#   docker-compose -f deploy/docker-compose.yml up           # or: docker compose -f … up
#   docker-compose -f deploy/docker-compose.yml down -v
#
# Variables: TPSP_RUN (run directory name under runs/, default compose_smoke; a run directory
# that already holds metrics.csv is refused, so pick a new name or remove it), TPSP_CONFIG
# (a file in deploy/configs/, default compose_smoke.toml), TPSP_PORT (host port published for
# `coordinator stats --addr http://127.0.0.1:50071`, default 50071
# so that it does not clash with a local `coordinator up` on 50061; bound to 127.0.0.1),
# TPSP_IMAGE (default tpsp:local), TPSP_RUNS (the host folder mounted at /runs, default the
# repository's runs/), TPSP_CONFIGS (the host folder mounted at /configs, default
# deploy/configs/).
#
# Shared memory: the learner and the actors exchange trajectory chunks over iceoryx2, which
# needs two things shared between their containers:
#   * /dev/shm (the iox2_* segments): the learner's IPC namespace is `shareable` and the
#     actors join it with `ipc: service:learner`, which also gives them its /dev/shm;
#     shm_size must hold every actor's preallocated samples (about 7 chunks each: ~15 MB at
#     this smoke config, ~120 MB at the single_host preset).
#   * /tmp/iceoryx2 (node liveness file locks, service and node descriptions): the tmpfs
#     volume `iox2`, mounted in the learner and every actor.
# The coordinator and the perturber talk gRPC only and need neither, and so does `actor-remote`:
# it shares neither the IPC namespace nor /dev/shm nor /tmp/iceoryx2, as an actor on another
# host would not, and streams its chunks to the learner's trajectory relay
# (tpsp.v1.TrajectoryRelay, `learner.relay_addr`, port 50063) over gRPC
# (`actor run --transport grpc`). The learner takes chunks from both at once.
#
# The end of a run (coordinator/src/main.rs, --serve-only): when run.env_steps is reached the
# coordinator answers every heartbeat with `stop` and waits (up to 30 s) for the workers to
# leave; each worker then writes what it owns (the learner its last checkpoint) and exits 0,
# so `restart: on-failure` leaves it stopped. The coordinator then runs the held-out evaluation,
# writes its plots and exits 0: the whole project ends by itself, every container exited 0.
# tests/tests/compose.rs checks this, and that a remote actor killed mid-run is restarted and
# rejoins. `down -v` removes the containers, the network and the iox2 volume.

x-worker: &worker
  image: "${TPSP_IMAGE:-tpsp:local}"
  init: true
  restart: on-failure
  # SIGINT (the image's STOPSIGNAL) lets the learner write its last checkpoint.
  stop_grace_period: 30s
  networks: [tpsp]
  depends_on:
    coordinator: {condition: service_healthy}
  environment:
    RUST_LOG: "${RUST_LOG:-info}"
    # The run's bearer token, from the shell or deploy/.env (TPSP_TOKEN=…); empty: none.
    TPSP_TOKEN: "${TPSP_TOKEN:-}"

services:
  coordinator:
    image: "${TPSP_IMAGE:-tpsp:local}"
    init: true
    # A restarted coordinator would find metrics.csv in its run directory and refuse to start
    # (it holds the run's state in memory; `--resume` is the way to continue), so compose does
    # not restart it. It stops on SIGINT (Ctrl-C), which it handles gracefully.
    restart: "no"
    environment:
      TPSP_TOKEN: "${TPSP_TOKEN:-}"
    stop_signal: SIGINT
    stop_grace_period: 60s
    command:
      - coordinator
      - up
      - --serve-only
      - --addr
      - 0.0.0.0:50061
      - --config
      - /configs/${TPSP_CONFIG:-compose_smoke.toml}
      - --run-dir
      - /runs/${TPSP_RUN:-compose_smoke}
    volumes:
      - ${TPSP_CONFIGS:-./configs}:/configs:ro
      - ${TPSP_RUNS:-../runs}:/runs
    ports:
      - "127.0.0.1:${TPSP_PORT:-50071}:50061"
    networks: [tpsp]
    # gRPC health (grpc.health.v1) through the image's own binary: the image has no shell.
    healthcheck:
      test: ["CMD", "coordinator", "health", "--addr", "http://127.0.0.1:50061"]
      interval: 5s
      timeout: 5s
      retries: 24
      start_period: 5s

  learner:
    <<: *worker
    # Owns the IPC namespace (and so /dev/shm) that the actors join.
    ipc: shareable
    shm_size: "1gb"
    command:
      - learner
      - --coordinator
      - http://coordinator:50061
      - --name
      - learner-0
      - --run-dir
      - /runs/${TPSP_RUN:-compose_smoke}
      # The relay listens on learner.relay_addr (0.0.0.0:50063 in the compose config); this is
      # the name remote actors reach it by, handed to them in their heartbeats.
      - --relay-advertise
      - http://learner:50063
    volumes:
      - ${TPSP_RUNS:-../runs}:/runs
      - iox2:/tmp/iceoryx2
    # gRPC health (grpc.health.v1) through the image's own binary: the image has no shell.
    healthcheck:
      test: ["CMD", "coordinator", "health", "--addr", "http://127.0.0.1:50063", "--service", "tpsp.v1.TrajectoryRelay"]
      interval: 5s
      timeout: 5s
      retries: 24
      start_period: 5s

  perturber:
    <<: *worker
    command:
      - perturber
      - --coordinator
      - http://coordinator:50061
      - --name
      - perturber-0
      - --addr
      - 0.0.0.0:50062
      # What the coordinator hands the actors in their heartbeats: a name they can resolve.
      - --advertise
      - http://perturber:50062
      - --run-dir
      - /runs/${TPSP_RUN:-compose_smoke}
    volumes:
      - ${TPSP_RUNS:-../runs}:/runs
    # gRPC health (grpc.health.v1) through the image's own binary: the image has no shell.
    healthcheck:
      test: ["CMD", "coordinator", "health", "--addr", "http://127.0.0.1:50062"]
      interval: 5s
      timeout: 5s
      retries: 24
      start_period: 5s

  actor-0:
    <<: *worker
    ipc: "service:learner"
    depends_on:
      coordinator: {condition: service_healthy}
      learner: {condition: service_started}
    command: [actor, run, --coordinator, "http://coordinator:50061", --name, actor-0, --id, "0"]
    volumes:
      - iox2:/tmp/iceoryx2

  actor-1:
    <<: *worker
    ipc: "service:learner"
    depends_on:
      coordinator: {condition: service_healthy}
      learner: {condition: service_started}
    command: [actor, run, --coordinator, "http://coordinator:50061", --name, actor-1, --id, "1"]
    volumes:
      - iox2:/tmp/iceoryx2

  # A remote actor: no shared memory with the learner; its chunks go through the relay.
  actor-remote:
    <<: *worker
    depends_on:
      coordinator: {condition: service_healthy}
      learner: {condition: service_healthy}
    command: [actor, run, --coordinator, "http://coordinator:50061", --name, actor-remote, --id, "2", --transport, grpc]

networks:
  tpsp: {}

volumes:
  # iceoryx2's root path, shared by the learner and the actors; tmpfs like /dev/shm.
  iox2:
    driver: local
    driver_opts:
      type: tmpfs
      device: tmpfs
      o: "size=64m,mode=1777"

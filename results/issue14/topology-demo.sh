#!/usr/bin/env bash
# The topology wait by hand: coordinator up --serve-only --topology, then a learner and two actors.
set -u
B=${B:-/work/main/target/debug}
cd /work/main
D=$(mktemp -d /tmp/demo/run.XXXX)
cat > $D/two_actors.toml <<T
name = "two_actors"
nodes = 1
[learner]
count = 1
[actor]
count = 2
[transport]
node_0 = "iceoryx2"
[quorum]
timeout_s = 120
T
PORT=$(python3 -c 'import socket;s=socket.socket();s.bind(("127.0.0.1",0));print(s.getsockname()[1])')
URL=http://127.0.0.1:$PORT
TPSP_PROGRESS_S=5 $B/coordinator up --serve-only --topology $D/two_actors.toml --addr 127.0.0.1:$PORT \
  --config configs/vanilla_ppo.toml --env-steps 400000 --no-eval --run-dir $D/run \
  --set run.scenes='gen:*@0..20' --set actor.num_envs=16 --set actor.chunk_steps=32 --set actor.scene_prefetch=16 \
  --set learner.batch_size=1024 --set learner.minibatch_size=512 --set coordinator.http_addr= --set coordinator.lease_ms=3000 \
  > $D/coordinator.log 2>&1 &
UP=$!
sleep 2
$B/learner --coordinator $URL --name learner-0 --run-dir $D/run > $D/learner.log 2>&1 &
$B/actor run --coordinator $URL --name actor-0 --id 0 > $D/actor-0.log 2>&1 &
sleep 14
echo "== coordinator stats while held (learner-0 and actor-0 joined)"
$B/coordinator stats --addr $URL
$B/actor run --coordinator $URL --name actor-1 --id 1 --transport auto > $D/actor-1.log 2>&1 &
sleep 10
echo "== coordinator stats after the quorum"
$B/coordinator stats --addr $URL
wait $UP
echo "== coordinator log"
cat $D/coordinator.log

#!/usr/bin/env bash
# Env-steps/s and gradient steps/s of a training whose actors sit on other "hosts": the
# learner (orchestrator embedded) in one network namespace, each of N actors in its own,
# joined by veth pairs, gRPC between them. Needs root. Prints one JSON line.
#   bench/netns-train.sh [ACTORS=1] [SECONDS=30] [PRESET=smoke] [LEGNAV=target/release/legnav]
set -euo pipefail
actors=${1:-1}; seconds=${2:-30}; preset=${3:-smoke}
legnav=$(realpath "${4:-target/release/legnav}")
tag=$$; hub="lbhub$tag"; run=$(mktemp -d)
export LEGNAV_TOKEN="bench-$tag"
cleanup() {
  pkill -TERM -f "$run" 2>/dev/null || true
  sleep 1
  for k in $(seq 1 "$actors"); do ip netns del "lba$k$tag" 2>/dev/null || true; done
  ip netns del "$hub" 2>/dev/null || true
  rm -rf "$run"
}
trap cleanup EXIT
# The learner serves beyond loopback, so the run needs a token; every process here inherits it.
LEGNAV_TOKEN=$(head -c 32 /dev/urandom | od -An -tx1 | tr -d ' \n')
export LEGNAV_TOKEN
ip netns add "$hub"; ip -n "$hub" link set lo up
for k in $(seq 1 "$actors"); do
  ns="lba$k$tag"; ip netns add "$ns"; ip -n "$ns" link set lo up
  ip link add "h$k$tag" netns "$hub" type veth peer name "a$k$tag" netns "$ns"
  ip -n "$hub" addr add "10.78.$k.1/24" dev "h$k$tag"; ip -n "$ns" addr add "10.78.$k.2/24" dev "a$k$tag"
  ip -n "$hub" link set "h$k$tag" up; ip -n "$ns" link set "a$k$tag" up
done
ip netns exec "$hub" "$legnav" learner --preset "$preset" --run-dir "$run/run" --listen 0.0.0.0:50051 \
  --transport grpc --metrics-addr off >"$run/learner.log" 2>&1 &
envs=$(grep -E '^envs_per_actor' "$(dirname "$0")/../service/presets/$preset.toml" | tr -dc '0-9')
sleep 1
for k in $(seq 1 "$actors"); do
  ip netns exec "lba$k$tag" "$legnav" actor --learner "http://10.78.$k.1:50051" --envs "$envs" \
    --transport grpc --metrics-addr off --name "$run-actor-$k" >"$run/actor-$k.log" 2>&1 &
done
status() { ip netns exec "$hub" "$legnav" status --addr http://127.0.0.1:50051 --json; }
field() { python3 -c "import json,sys; print(json.loads(sys.stdin.read())['$1'])"; }
# Past the warm-up (learning_starts) with every actor in.
for _ in $(seq 1 600); do
  s=$(status 2>/dev/null || true)
  if [ -n "$s" ] && [ "$(echo "$s" | field learner_updates)" -gt 0 ]; then break; fi
  sleep 0.5
done
t0=$(date +%s.%N); s0=$(status)
sleep "$seconds"
t1=$(date +%s.%N); s1=$(status)
python3 - "$actors" "$envs" "$t0" "$t1" "$s0" "$s1" <<'PY'
import json, sys
actors, envs, t0, t1 = int(sys.argv[1]), int(sys.argv[2]), float(sys.argv[3]), float(sys.argv[4])
a, b = json.loads(sys.argv[5]), json.loads(sys.argv[6])
dt = t1 - t0
print(json.dumps({"bench": "netns-train", "actors": actors, "envs_per_actor": envs, "seconds": round(dt, 1),
  "env_steps_per_s": round((b["env_steps"] - a["env_steps"]) / dt, 1),
  "grad_steps_per_s": round((b["learner_updates"] - a["learner_updates"]) / dt, 2)}))
PY

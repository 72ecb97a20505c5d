#!/usr/bin/env bash
# The CALF-SAC update in LegNav and in PyTorch, alternated ROUNDS times (one timed window each,
# so slow swings in a shared machine's load hit both sides alike), with medians and their ratio.
#
#   bench/vs-pytorch.sh [ROUNDS] [DEVICE] [BATCH] [SECONDS]      e.g. bench/vs-pytorch.sh 7 libtorch 256 5
#
# Needs a release `legnav` (LEGNAV, default target/release/legnav; a `--features tch` build for
# DEVICE=libtorch) and a python with torch (PYTHON, default python3). A `tch` build of legnav
# sets glibc's heap policy for LibTorch's tensors itself (cli/src/torch_malloc.rs);
# PYTORCH_MALLOC=legnav gives PyTorch the same settings through GLIBC_TUNABLES, so the ratio
# compares the two updates alone. Unset, PyTorch runs as installed.
set -euo pipefail
cd "$(dirname "$0")/.."
rounds="${1:-5}" device="${2:-flex}" batch="${3:-256}" seconds="${4:-5}"
legnav="${LEGNAV:-target/release/legnav}" python="${PYTHON:-python3}"
torch_env=()
case "${PYTORCH_MALLOC:-}" in
  "") ;;
  legnav) torch_env=(GLIBC_TUNABLES=glibc.malloc.mmap_threshold=33554432:glibc.malloc.trim_threshold=1073741824:glibc.malloc.top_pad=67108864) ;;
  *) echo "PYTORCH_MALLOC must be unset or 'legnav', not '$PYTORCH_MALLOC'" >&2; exit 2 ;;
esac
# Both benchmarks print JSON whose first result is the update's rate.
first_rate() { "$python" -c 'import json, sys; print(json.load(sys.stdin)["results"][0]["grad_steps_per_s"])'; }
ours=() theirs=()
for _ in $(seq "$rounds"); do
  # Two threads on both sides (legnav's learner commands otherwise take one more than the cores).
  ours+=("$("$legnav" --threads 2 bench learner --device "$device" --algo sac --batch "$batch" --no-acting \
    --seconds "$seconds" --json | first_rate)")
  theirs+=("$(env "${torch_env[@]}" "$python" bench/calf_sac_torch.py --batch "$batch" --seconds "$seconds" --threads 2 | first_rate)")
done
"$python" - "$device" "$batch" "${ours[*]}" "${theirs[*]}" "${PYTORCH_MALLOC:-default}" <<'PY'
import json, statistics, sys
device, batch, ours, theirs = sys.argv[1], int(sys.argv[2]), [float(x) for x in sys.argv[3].split()], [float(x) for x in sys.argv[4].split()]
m, t = statistics.median(ours), statistics.median(theirs)
print(json.dumps({"bench": "vs-pytorch", "device": device, "batch": batch, "pytorch_malloc": sys.argv[5], "legnav": ours, "pytorch": theirs,
                  "legnav_median": m, "pytorch_median": t, "ratio": m / t}))
PY

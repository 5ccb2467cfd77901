#!/usr/bin/env bash
# The README's ICT recipe (16 scans x (64 + 64) points per step) as one process and
# across MPI ranks on this machine (docs/CLUSTER.md): steps/s of the whole training
# graph (data assembly, steps, exchange), alternating the configurations REPS times
# so that a busy machine hits each alike. Prints one JSON object per run, then the
# medians; the weights of every MPI configuration must be the same file.
#
#   bench/mpi_train.sh [BUILD_DIR] [WORK_DIR] [REPS] [STEPS]
set -euo pipefail
build="${1:-build}"
work="${2:-$(mktemp -d)}"
reps="${3:-3}"
steps="${4:-400}"
st="$build/shape-transformer"
mkdir -p "$work"
[ -d "$work/ict" ] || "$st" synth ict --out "$work/ict" --count 64 --seed 1 2>/dev/null
[ -d "$work/store" ] || "$st" prepare --manifest "$work/ict/manifest.json" --out "$work/store" 2>/dev/null
recipe=(train --data "$work/store" --steps "$steps" --batch 16 --encoder-samples 64 --decoder-points 64
  --lr-half-life 50000 --augment-blend 1 --val-every 1000000 --val-scans 1 --seed 1)
mpi=(mpirun --allow-run-as-root --mca plm isolated --mca btl self,vader --mca btl_vader_single_copy_mechanism none)
run() {  # run NAME COMMAND...: steps/s from the run's --log-json summary
  local name="$1"
  shift
  "$@" --log-json "$work/$name.jsonl" --out "$work/$name.safetensors" 2>/dev/null
  /usr/bin/python3 - "$name" "$work/$name.jsonl" <<'PY'
import json, sys
name, log = sys.argv[1:]
final = [json.loads(l) for l in open(log) if '"final"' in l][-1]
print(json.dumps({"run": name, "steps": final["step"], "seconds": round(final["elapsed_s"], 2),
                  "steps_per_s": round(final["step"] / final["elapsed_s"], 2)}))
PY
}
for _ in $(seq "$reps"); do
  run one-process-batched "$st" "${recipe[@]}" --threads 2
  run one-process-8-groups "$st" "${recipe[@]}" --threads 2 --gradient-groups 8
  run mpi-1-rank-x-2-threads "${mpi[@]}" -np 1 --bind-to none "$st" "${recipe[@]}" --threads 2
  run mpi-2-ranks-x-1-thread "${mpi[@]}" -np 2 --bind-to core "$st" "${recipe[@]}" --threads 1
done | tee "$work/runs.jsonl"
cmp -s "$work/one-process-8-groups.safetensors" "$work/mpi-1-rank-x-2-threads.safetensors" &&
  cmp -s "$work/one-process-8-groups.safetensors" "$work/mpi-2-ranks-x-1-thread.safetensors" ||
  { echo "the MPI runs' weights differ" >&2; exit 1; }
/usr/bin/python3 - "$work/runs.jsonl" <<'PY'
import json, statistics, sys
runs = [json.loads(l) for l in open(sys.argv[1])]
names = list(dict.fromkeys(r["run"] for r in runs))
med = {n: statistics.median(r["steps_per_s"] for r in runs if r["run"] == n) for n in names}
print(json.dumps({"median_steps_per_s": med,
                  "two_ranks_over_one_rank": round(med["mpi-2-ranks-x-1-thread"] / med["mpi-1-rank-x-2-threads"], 3)}))
PY

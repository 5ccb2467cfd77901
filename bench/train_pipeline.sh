#!/usr/bin/env bash
# The training graph on the dense per-actor stand-in: does the trainer wait on
# data, and does resident memory stay under --memory-limit for a store four
# times larger than the limit? Prints one JSON object per run.
#
#   bench/train_pipeline.sh [BUILD_DIR] [WORK_DIR]
#
# 1. synth dense-actor (24 x 714,062 vertices) -> prepare (206 MB store);
#    train 12 steps with the default 20,000 + 20,000 points per scan.
# 2. a 128-scan dense actor (1.1 GB store) and train --memory-limit 256
#    (more than 4x smaller than the store).
# 3. batches of 4 scans (4 gradient groups), without a limit and with
#    --memory-limit 384, under which the groups run one after another: the
#    two models must be the same, bit for bit ("same_model").
set -euo pipefail
build="${1:-build}"
work="${2:-$(mktemp -d)}"
st="$build/shape-transformer"
mkdir -p "$work"
[ -d "$work/dense" ] || "$st" synth dense-actor --out "$work/dense" --seed 1 >&2
[ -d "$work/store" ] || "$st" prepare --manifest "$work/dense/manifest.json" --out "$work/store" >&2
if [ ! -d "$work/store128" ]; then
  [ -d "$work/dense128" ] || "$st" synth dense-actor --out "$work/dense128" --seed 2 --count 128 >&2
  "$st" prepare --manifest "$work/dense128/manifest.json" --out "$work/store128" >&2
  rm -rf "$work/dense128/scans"  # 3.5 GB of PLYs; the store is all training needs
fi
report() {
  local name="$1" store="$2" limit="$3" log="$4"
  /usr/bin/python3 - "$name" "$store" "$limit" "$log" <<'PY'
import json, os, sys
name, store, limit, log = sys.argv[1:]
final = [json.loads(l) for l in open(log) if '"final"' in l][-1]
size = os.path.getsize(os.path.join(store, "offsets.f32"))
print(json.dumps({"run": name, "store_mib": round(size / 2**20, 1), "memory_limit_mib": float(limit) if limit else None,
                  "peak_rss_mib": round(final["peak_rss_mib"], 1), "data_wait_fraction": round(final["data_wait_fraction"], 4),
                  "steps": final["step"], "seconds": round(final["elapsed_s"], 1), "max_in_flight": final["max_in_flight"]}))
PY
}
common=(--steps 12 --batch 2 --val-every 1000 --val-scans 1 --seed 1)
"$st" train --data "$work/store" --out "$work/m1.safetensors" "${common[@]}" --log-json "$work/l1.jsonl" >&2
report dense-actor "$work/store" "" "$work/l1.jsonl"
"$st" train --data "$work/store128" --out "$work/m2.safetensors" "${common[@]}" --memory-limit 256 \
  --log-json "$work/l2.jsonl" >&2
report dense-actor-128-scans-limit-256 "$work/store128" 256 "$work/l2.jsonl"
four=(--steps 6 --batch 4 --val-every 1000 --val-scans 1 --seed 1)
"$st" train --data "$work/store" --out "$work/m3.safetensors" "${four[@]}" --log-json "$work/l3.jsonl" >&2
report dense-actor-batch-4 "$work/store" "" "$work/l3.jsonl"
"$st" train --data "$work/store" --out "$work/m4.safetensors" "${four[@]}" --memory-limit 384 \
  --log-json "$work/l4.jsonl" >&2
report dense-actor-batch-4-limit-384 "$work/store" 384 "$work/l4.jsonl"
/usr/bin/python3 - "$work/m3.safetensors" "$work/m4.safetensors" <<'PY'
import json, struct, sys
def tensors(path):  # the weights, without the metadata (which names the run's options)
    b = open(path, "rb").read()
    n = struct.unpack("<Q", b[:8])[0]
    header = json.loads(b[8:8 + n])
    header.pop("__metadata__", None)
    return {k: b[8 + n + v["data_offsets"][0]:8 + n + v["data_offsets"][1]] for k, v in header.items()}
print(json.dumps({"run": "dense-actor-batch-4, limit 384 against none", "same_model": tensors(sys.argv[1]) == tensors(sys.argv[2])}))
PY

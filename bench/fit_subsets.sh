#!/bin/bash
# fit --points against a fit on every vertex (docs/PERFORMANCE.md, "Fitting"):
# synthesises ICT-bench in OUT, trains a 10-minute model, then fits 8 validation
# faces with 200 global iterations on all vertices, 4,096 and 2,048 of them.
#   bench/fit_subsets.sh BUILD OUT      (about 15 minutes on 2 cores)
set -euo pipefail
st=$(realpath "${1:?build folder}")/shape-transformer
out=${2:?output folder}
mkdir -p "$out" && cd "$out"
[ -d ict-bench ] || "$st" synth ict --out ict-bench --count 2000 --per-subject 1 --seed 7
[ -d ict-store ] || "$st" prepare --manifest ict-bench/manifest.json --out ict-store
[ -f ict.safetensors ] || "$st" train --data ict-store --out ict.safetensors --time-limit 600 --steps 1000000 \
  --batch 16 --encoder-samples 64 --decoder-points 64 --lr-half-life 50000
for k in 0 1 2 3 4 5 6 7; do
  s=$(printf "s%04d_e00" $((2010 + 20 * k)))
  for p in 0 4096 2048; do
    "$st" fit --model ict.safetensors --target "ict-bench/scans/$s.ply" --out "fit_${s}_$p.json" --iterations 200 \
      --tolerance 0 --points "$p" 2>/dev/null | sed "s/^/$s points $p: /"
  done
done

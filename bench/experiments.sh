#!/usr/bin/env bash
# The paper's experiments that evaluate runs, for docs/RESULTS.md: the PCA
# baseline against the transformer on the same inputs (PCA fitted at the
# transformer's encoder samples, and on the vertices), the spatial context
# extent (Fig. 10), topology transfer and canonical perturbations (Fig. 16).
# Prints markdown.
# Usage:
#   bench/experiments.sh MODEL STORE MANIFEST [BUILD] [SCANS]
# MODEL: a trained transformer; STORE: its dataset store (for the PCA
# baseline); MANIFEST: synth ict's manifest (its val split is used); SCANS:
# val scans per row (default 40, spread evenly; the first table uses all).
# The implicit-MLP baseline has its own script (bench/baselines.sh).
set -euo pipefail
model="$1"
store="$2"
manifest="$3"
root="$(cd "$(dirname "$0")/.." && pwd)"
st="${4:-$root/build}/shape-transformer"
scans="${5:-40}"
tmp="$(mktemp -d)"
trap 'rm -rf "$tmp"' EXIT
canonical="$(dirname "$manifest")/neutral.ply"
ev() { local m="$1"; shift; "$st" evaluate --model "$m" --manifest "$manifest" --split val --json "$tmp/e.json" "$@" >/dev/null 2>&1; }
field() { /usr/bin/python3 -c "import json; d = json.load(open('$tmp/e.json')); print('%.3f' % d['$1'])"; }

echo "model: $model ($(date -u +%Y-%m-%d), $(nproc) cores, $(grep -m1 'model name' /proc/cpuinfo | cut -d: -f2 | xargs))"
echo
"$st" baseline pca --data "$store" --out "$tmp/pca.safetensors" --components 64 2>"$tmp/pca.err"
echo "### The transformer and PCA-64 on the same inputs (all val scans)"
echo
cat "$tmp/pca.err"
echo
"$st" mask --mesh "$canonical" --keep "x>0" --out "$tmp/right.txt" 2>/dev/null
echo "PCA-64 is fitted on the transformer's input (its encoder samples: \`evaluate --encoder-set MODEL\`;"
echo "the landmarks are the input of both) and, beside it, on the vertices."
echo
echo "| input | transformer mean | PCA-64 mean, same input | PCA-64 mean, vertices | transformer median | PCA-64 median, same input |"
echo "|---|---|---|---|---|---|"
for input in "everything the encoder sees:" "68 landmarks:--landmarks $root/data/ict-face/landmarks68.txt" \
  "right half:--mask $tmp/right.txt"; do
  label="${input%%:*}"
  opts="${input#*:}"
  # shellcheck disable=SC2086
  ev "$model" $opts
  tm="$(field mean_mm)"; tmed="$(field median_mm)"; tokens="$(/usr/bin/python3 -c "import json; print('%.0f' % json.load(open('$tmp/e.json'))['encoder_points'])")"
  # shellcheck disable=SC2086
  ev "$tmp/pca.safetensors" $opts
  pv="$(field mean_mm)"
  if [ "$label" != "68 landmarks" ]; then
    # shellcheck disable=SC2086
    ev "$tmp/pca.safetensors" $opts --encoder-set "$model"
  fi
  echo "| $label ($tokens points) | $tm mm | $(field mean_mm) mm | $pv mm | $tmed mm | $(field median_mm) mm |"
done
echo
echo "### Spatial context: each of 200 probe vertices decoded with only the points within R ($scans val scans)"
echo
echo "| R | context points (mean) | error at the probes |"
echo "|---|---|---|"
for r in 5 10 20 40 80 1000000; do
  ev "$model" --limit "$scans" --context-radius "$r" --probes 200
  label="$r mm"; [ "$r" = 1000000 ] && label="all (full context)"
  echo "| $label | $(/usr/bin/python3 -c "import json; print('%.0f' % json.load(open('$tmp/e.json'))['context_points'])") | $(field mean_mm) mm |"
done
echo
echo "### Topology transfer: val scans resampled, then encoded and decoded at their new points ($scans val scans)"
echo
echo "| topology | points | mean | median | p95 |"
echo "|---|---|---|---|---|"
for t in training subdivide poisson=11248 poisson=3000; do
  if [ "$t" = training ]; then ev "$model" --limit "$scans"; label="the training topology (vertices)"; else
    ev "$model" --limit "$scans" --resample "$t"; label="$t"; fi
  pts="$(/usr/bin/python3 -c "import json; d = json.load(open('$tmp/e.json')); print(d['vertices'] // d['scans'])")"
  echo "| $label | $pts | $(field mean_mm) mm | $(field median_mm) mm | $(field p95_mm) mm |"
done
echo
echo "### Canonical perturbations: the encoder and decoder get perturbed canonical positions ($scans val scans)"
echo
echo "| perturbation | mean | median | p95 |"
echo "|---|---|---|---|"
for p in none scale=0.98 scale=1.02 scale=1.05 rotate=2 rotate=5 noise=0.5 noise=1 noise=2; do
  if [ "$p" = none ]; then ev "$model" --limit "$scans"; else ev "$model" --limit "$scans" --perturb "$p"; fi
  echo "| $p | $(field mean_mm) mm | $(field median_mm) mm | $(field p95_mm) mm |"
done

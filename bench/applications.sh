#!/usr/bin/env bash
# The applications' numbers for docs/RESULTS.md, from a trained ICT-bench model:
# error vs number of encoded points (paper Fig. 12), large crops (Fig. 11),
# 68 landmarks and 160 markers (Fig. 13), fit time per shape, decoding context.
# Prints markdown tables. Usage:
#   bench/applications.sh MODEL MANIFEST [BUILD] [FIT_SCANS]
# MANIFEST: synth ict's manifest (its val split is used); BUILD: default build.
set -euo pipefail
model="$1"
manifest="$2"
root="$(cd "$(dirname "$0")/.." && pwd)"
st="${3:-$root/build}/shape-transformer"
fit_scans="${4:-5}"
tmp="$(mktemp -d)"
trap 'rm -rf "$tmp"' EXIT
canonical="$(dirname "$manifest")/neutral.ply"

ev() { "$st" evaluate --model "$model" --manifest "$manifest" --split val --json "$tmp/e.json" "$@" >/dev/null 2>&1; }
field() { /usr/bin/python3 -c "import json,sys; d=json.load(open('$tmp/e.json')); print('${2:-%.3f}' % d['$1'])"; }

echo "model: $model ($(date -u +%Y-%m-%d), $(nproc) cores, $(grep -m1 'model name' /proc/cpuinfo | cut -d: -f2 | xargs))"
echo
echo "### Error against the number of encoded points (random subsets of the encoder samples)"
echo
echo "| encoded points | mean | median | p95 |"
echo "|---|---|---|---|"
for n in 10 25 50 100 250 500 0; do
  if [ "$n" = 0 ]; then ev; label="all ($(/usr/bin/python3 -c "import json; print(int(json.load(open('$tmp/e.json'))['encoder_points']))"))"; else ev --points "$n"; label="$n"; fi
  echo "| $label | $(field mean_mm) mm | $(field median_mm) mm | $(field p95_mm) mm |"
done
echo
echo "### Completion from large crops (the encoder sees only the kept part)"
echo
echo "| kept part | encoded points | error on the kept part | error on the completed part | all vertices |"
echo "|---|---|---|---|---|"
ev
full="$(field mean_mm)"
for crop in "x>0:right half" "y>6.4:upper half" "z>75.9:front half" "z>75.9,y>-60:front of the face"; do
  keep="${crop%%:*}"
  "$st" mask --mesh "$canonical" --keep "$keep" --out "$tmp/mask.txt" 2>/dev/null
  ev --mask "$tmp/mask.txt"
  echo "| ${crop#*:} (\`$keep\`) | $(field encoder_points %.0f) | $(field visible_mean_mm) mm | $(field hidden_mean_mm) mm | $(field mean_mm) mm |"
done
echo "| complete input | | | | $full mm |"
echo
echo "### Sparse input"
echo
echo "| input | mean | median | p95 |"
echo "|---|---|---|---|"
ev --landmarks "$root/data/ict-face/landmarks68.txt"
echo "| 68 ICT-FaceKit landmarks | $(field mean_mm) mm | $(field median_mm) mm | $(field p95_mm) mm |"
ev --markers 160
echo "| 160 markers dart-thrown over the whole surface | $(field mean_mm) mm | $(field median_mm) mm | $(field p95_mm) mm |"
"$st" mask --mesh "$canonical" --keep "z>75.9,y>-60" --out "$tmp/face.txt" 2>/dev/null
ev --markers 160 --mask "$tmp/face.txt"
echo "| 160 markers on the front of the face | $(field mean_mm) mm | $(field median_mm) mm | $(field p95_mm) mm |"
echo "| complete input | $full mm | | |"
echo
echo "### Decoding context (the paper's fixed-size groups vs the exact full-context decode)"
echo
echo "| context | mean |"
echo "|---|---|"
for c in 500 2000 5000 0; do
  if [ "$c" = 0 ]; then ev; label="all 11,248 points (exact)"; else ev --context-size "$c"; label="groups of $c"; fi
  echo "| $label | $(field mean_mm) mm |"
done
echo
echo "### Fitting (global code, from the encoder's, on $fit_scans val scans)"
echo
echo "| iterations | mean | time per shape |"
echo "|---|---|---|"
ev --limit "$fit_scans"
echo "| 0 (the encoder's code) | $(field mean_mm) mm | |"
for it in 50 200; do
  ev --limit "$fit_scans" --fit "$it"
  echo "| $it | $(field mean_mm) mm | $(field fit_seconds_per_scan) s |"
done

#!/usr/bin/env bash
# The transformer against both baselines on the same val scans and inputs,
# for docs/RESULTS.md: the implicit per-point MLP (`baseline implicit`, its
# codes fitted per scan) and PCA-64 (trained here from the store, ~7 s), each
# fitted on the vertices and on the transformer's encoder samples.
# Prints markdown.
# Usage:
#   bench/baselines.sh MODEL IMPLICIT STORE MANIFEST [BUILD] [SCANS]
# MODEL: a trained transformer; IMPLICIT: a trained implicit model; STORE:
# their dataset store; MANIFEST: synth ict's manifest (its val split);
# SCANS: val scans, spread evenly (default 40; 0: all). The implicit fit
# takes about 2.5 s a scan on two cores.
set -euo pipefail
model="$1"
implicit="$2"
store="$3"
manifest="$4"
root="$(cd "$(dirname "$0")/.." && pwd)"
st="${5:-$root/build}/shape-transformer"
scans="${6:-40}"
tmp="$(mktemp -d)"
trap 'rm -rf "$tmp"' EXIT
canonical="$(dirname "$manifest")/neutral.ply"
ev() { local m="$1"; shift; "$st" evaluate --model "$m" --manifest "$manifest" --split val --limit "$scans" \
  --json "$tmp/e.json" "$@" >/dev/null 2>&1; }
field() { /usr/bin/python3 -c "import json; d = json.load(open('$tmp/e.json')); print('%.3f' % d['$1'])"; }

echo "models: $model, $implicit ($(date -u +%Y-%m-%d), $(nproc) cores, $(grep -m1 'model name' /proc/cpuinfo | cut -d: -f2 | xargs))"
echo
"$st" baseline pca --data "$store" --out "$tmp/pca.safetensors" --components 64 2>/dev/null
"$st" mask --mesh "$canonical" --keep "x>0" --out "$tmp/right.txt" 2>/dev/null
label="$scans val scans"; [ "$scans" = 0 ] && label="all val scans"
echo "### The transformer, the implicit per-point MLP and PCA-64 on the same inputs ($label)"
echo
echo "The baselines are fitted on the vertices, and on the transformer's own input: its encoder samples"
echo "(\`evaluate --encoder-set MODEL\`; the landmarks are every model's input as they are)."
echo
echo "| input | transformer | implicit MLP: vertices | implicit MLP: encoder samples | PCA-64: vertices | PCA-64: encoder samples | implicit / transformer, same input |"
echo "|---|---|---|---|---|---|---|"
for input in "everything the encoder sees:" "68 landmarks:--landmarks $root/data/ict-face/landmarks68.txt" \
  "right half:--mask $tmp/right.txt"; do
  name="${input%%:*}"
  opts="${input#*:}"
  # shellcheck disable=SC2086
  ev "$model" $opts
  tm="$(field mean_mm)"
  tokens="$(/usr/bin/python3 -c "import json; print('%.0f' % json.load(open('$tmp/e.json'))['encoder_points'])")"
  # shellcheck disable=SC2086
  ev "$implicit" $opts
  im="$(field mean_mm)"
  fit="$(field fit_seconds_per_scan)"
  # shellcheck disable=SC2086
  ev "$tmp/pca.safetensors" $opts
  pm="$(field mean_mm)"
  if [ "$name" = "68 landmarks" ]; then
    ims="(the landmarks)"; pms="(the landmarks)"; same="$im"
  else
    # shellcheck disable=SC2086
    ev "$implicit" $opts --encoder-set "$model"
    same="$(field mean_mm)"
    ims="$same mm (fit $(field fit_seconds_per_scan) s/scan)"
    # shellcheck disable=SC2086
    ev "$tmp/pca.safetensors" $opts --encoder-set "$model"
    pms="$(field mean_mm) mm"
  fi
  echo "| $name ($tokens points) | $tm mm | $im mm (fit $fit s/scan) | $ims | $pm mm | $pms | $(/usr/bin/python3 -c "print('%.2fx' % ($same / $tm))") |"
done

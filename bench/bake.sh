#!/usr/bin/env bash
# Baking speed and the displacement round trip for docs/RESULTS.md and
# docs/PERFORMANCE.md: a dense-actor scan (synth dense-actor: 714,062 vertices,
# 1.43M triangles) baked onto the bundled UV layout (two UDIM tiles), the base
# subdivided and displaced by the baked map, and compared with the scan by rays
# both ways. Prints markdown tables. Usage:
#   bench/bake.sh [BUILD] [RESOLUTION] [SUBDIVIDE]
# BUILD: default build; RESOLUTION: default 2048; SUBDIVIDE: levels, default 3.
set -euo pipefail
root="$(cd "$(dirname "$0")/.." && pwd)"
st="${1:-$root/build}/shape-transformer"
res="${2:-2048}"
levels="${3:-3}"
tmp="$(mktemp -d)"
trap 'rm -rf "$tmp"' EXIT
base="$root/data/ict-face/neutral_uv.obj"
"$st" synth dense-actor --out "$tmp/dense" --seed 1 --count 1 >/dev/null 2>&1
scan="$tmp/dense/scans/dense_00.ply"
faces="$tmp/dense/neutral.ply"
echo "bake: $res^2 per tile, base subdivided $levels times ($(date -u +%Y-%m-%d), $(nproc) cores," \
  "$(grep -m1 'model name' /proc/cpuinfo | cut -d: -f2 | xargs))"
echo
echo "| run | wall | peak RSS | stages (s) |"
echo "|---|---|---|---|"
for run in 1 2 3; do
  /usr/bin/time -f "%e %M" -o "$tmp/time" "$st" bake --base "$base" --dense "$scan" --dense-faces "$faces" \
    --out "$tmp/map" --resolution "$res" >/dev/null 2>"$tmp/bake.err"
  read -r wall rss <"$tmp/time"
  echo "| $run | $wall s | $((rss / 1024)) MiB | $(grep -o 'seconds: .*' "$tmp/bake.err" | cut -d' ' -f2-) |"
done
echo
grep -o "[0-9]* texels in .*" "$tmp/bake.err"
"$st" displace --mesh "$base" --maps "$tmp/map" --out "$tmp/displaced.ply" --subdivide "$levels" 2>"$tmp/d.err"
grep -o "[0-9]* vertices, [0-9]* triangles" "$tmp/d.err"
"$st" evaluate-surface --mesh "$tmp/displaced.ply" --reference "$scan" --reference-faces "$faces" \
  --json "$tmp/rt.json" >/dev/null 2>&1
range="$(grep -o 'displacement [-0-9.e]* \.\. [-0-9.e]*' "$tmp/bake.err" | cut -d' ' -f2,4)"
/usr/bin/python3 - "$tmp/rt.json" $range <<'PY'
import json, sys
d = json.load(open(sys.argv[1]))
lo, hi = float(sys.argv[2]), float(sys.argv[3])
print()
print("| direction | mean | median | p95 | missed |")
print("|---|---|---|---|---|")
for key, name in (("mesh_to_reference", "displaced base -> scan"), ("reference_to_mesh", "scan -> displaced base")):
    r = d[key]
    print(f"| {name} | {r['mean']:.4f} mm | {r['median']:.4f} mm | {r['p95']:.4f} mm | {100 * r['miss_fraction']:.2f} % |")
sym = d["symmetric_mean"]
print()
print(f"symmetric mean {sym:.4f} mm; baked displacement {lo:.2f} .. {hi:.2f} mm; "
      f"{100 * sym / (hi - lo):.2f} % of the range (the check: <= 1 %)")
PY

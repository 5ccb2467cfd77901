#!/usr/bin/env bash
# The command-line contract: --help/--version, the init -> encode -> decode
# path on the bundled face, chunk-independence of decode, and bad input:
# exit code 2, one line naming the file or option, no output left behind.
set -u
st="$1"
root="$2"
data="$root/data/ict-face"
tmp="$(mktemp -d)"
trap 'rm -rf "$tmp"' EXIT
pass=0
fail=0
ok() { pass=$((pass + 1)); }
bad() { fail=$((fail + 1)); echo "FAIL: $*"; }

# expect_error NEEDLE OUTPUT_THAT_MUST_NOT_EXIST -- command...
expect_error() {
  local needle="$1" out="$2"
  shift 3
  local err rc
  err="$("$@" 2>&1 >/dev/null)"
  rc=$?
  if [ $rc -ne 2 ]; then bad "exit $rc (expected 2): $*"; return; fi
  if [ "$(printf '%s\n' "$err" | wc -l)" -ne 1 ]; then bad "not one line: $err"; return; fi
  case "$err" in *"$needle"*) ;; *) bad "message '$err' lacks '$needle'"; return ;; esac
  if [ -n "$out" ] && ls "$out"* >/dev/null 2>&1; then bad "output left behind: $(ls "$out"*)"; return; fi
  ok
}

"$st" --version | grep -q "shape-transformer [0-9]" && ok || bad "--version"
for c in init encode decode; do
  "$st" $c --help | grep -q "usage: shape-transformer $c" && ok || bad "$c --help"
done

m="$tmp/m.safetensors"
"$st" init --canonical "$data/neutral.ply" --out "$m" --seed 3 2>/dev/null && ok || bad "init"
"$st" encode --model "$m" --mesh "$data/identity/identity001.ply" --out "$tmp/c.json" 2>/dev/null && ok || bad "encode"
# chunked encoding gives the one-shot code (float summation order only)
"$st" encode --model "$m" --mesh "$data/identity/identity001.ply" --out "$tmp/c7.json" --chunk 7 2>/dev/null &&
  /usr/bin/python3 -c "import json, math
a = json.load(open('$tmp/c.json'))['code']; b = json.load(open('$tmp/c7.json'))['code']
assert len(a) == len(b) and a != [0] * len(a)
d = math.sqrt(sum((x - y) ** 2 for x, y in zip(a, b))); n = math.sqrt(sum(x * x for x in a))
assert d <= 1e-5 * n, (d, n)" && ok || bad "encode --chunk 7 equals the one-shot code"
"$st" decode --model "$m" --code "$tmp/c.json" --topology "$data/neutral.ply" --out "$tmp/d.ply" 2>/dev/null &&
  ok || bad "decode"
# chunked decoding gives the one-shot result (here: chunk 13 vs the default, compared as meshes)
"$st" decode --model "$m" --code "$tmp/c.json" --topology "$data/neutral.ply" --out "$tmp/d13.ply" --chunk 13 \
  --memory-budget 0 --threads 1 2>/dev/null && ok || bad "decode --chunk 13"
err=$("$st" decode --model "$m" --code "$tmp/c.json" --topology "$data/neutral.ply" --out "$tmp/dd.ply" \
  --reference "$tmp/d13.ply" 2>/dev/null | sed -n 's/.*max \([0-9.e+-]*\) mm.*/\1/p')
awk -v e="$err" 'BEGIN { exit !(e != "" && e + 0 < 1e-3) }' && ok || bad "chunk 13 vs default differ by '$err' mm"
# the decoded mesh keeps the topology's faces
[ "$(head -c 400 "$tmp/d.ply" | grep -a -c 'element face 22288')" = 1 ] && ok || bad "faces not kept"

# bad input
expect_error "missing.ply" "$tmp/x" -- "$st" init --canonical "$tmp/missing.ply" --out "$tmp/x.safetensors"
head -c 1000 "$m" >"$tmp/trunc.safetensors"
expect_error "trunc.safetensors" "$tmp/o1" -- "$st" decode --model "$tmp/trunc.safetensors" --code "$tmp/c.json" \
  --topology "$data/neutral.ply" --out "$tmp/o1.ply"
printf 'junk' >"$tmp/junk.ply"
expect_error "junk.ply: not a PLY file" "$tmp/o2" -- "$st" decode --model "$m" --code "$tmp/c.json" \
  --topology "$tmp/junk.ply" --out "$tmp/o2.ply"
echo '{"code": [1, 2, 3]}' >"$tmp/short.json"
expect_error "has 3 values, the model expects 64" "$tmp/o3" -- "$st" decode --model "$m" --code "$tmp/short.json" \
  --topology "$data/neutral.ply" --out "$tmp/o3.ply"
echo '{"code": [NaN]}' >"$tmp/nan.json"
expect_error "nan.json" "$tmp/o4" -- "$st" decode --model "$m" --code "$tmp/nan.json" \
  --topology "$data/neutral.ply" --out "$tmp/o4.ply"
expect_error "vertices, the model's canonical has 11248" "$tmp/o5" -- "$st" encode --model "$m" \
  --mesh "$root/tests/assets/triangle.ply" --out "$tmp/o5.json"
expect_error "--chunk must be at least 1" "$tmp/o6" -- "$st" decode --model "$m" --code "$tmp/c.json" \
  --topology "$data/neutral.ply" --out "$tmp/o6.ply" --chunk 0
expect_error "unknown option '--bogus'" "" -- "$st" decode --bogus 1
expect_error "missing required option --out" "" -- "$st" encode --model "$m" --mesh "$data/neutral.ply"
printf '1\n2\n2\n' >"$tmp/dup.txt"
expect_error "dup.txt:3: duplicate vertex index 2" "$tmp/o7" -- "$st" encode --model "$m" \
  --mesh "$data/neutral.ply" --mask "$tmp/dup.txt" --out "$tmp/o7.json"
printf '5\n99999\n' >"$tmp/range.txt"
expect_error "range.txt:2: vertex index 99999 outside" "$tmp/o8" -- "$st" encode --model "$m" \
  --mesh "$data/neutral.ply" --mask "$tmp/range.txt" --out "$tmp/o8.json"
expect_error "cannot create file" "" -- "$st" encode --model "$m" --mesh "$data/neutral.ply" \
  --out "$tmp/no/such/dir/c.json"

# a masked encode works and differs from the full one
seq 0 2 11247 >"$tmp/half.txt"
"$st" encode --model "$m" --mesh "$data/identity/identity001.ply" --mask "$tmp/half.txt" --out "$tmp/ch.json" \
  2>/dev/null && ok || bad "masked encode"
cmp -s "$tmp/c.json" "$tmp/ch.json" && bad "masked code equals full code" || ok

# map-topology: the canonical itself maps onto itself; a far-away mesh is refused
"$st" map-topology --model "$m" --mesh "$data/neutral.ply" --out "$tmp/mapped.ply" | grep -q "max 0 mm" &&
  ok || bad "map-topology of the canonical"
/usr/bin/python3 - "$data/neutral.ply" "$tmp/shifted.ply" <<'PY2'
import sys
d = open(sys.argv[1], 'rb').read()
e = d.index(b'end_header\n') + 11
import struct
n = int([l for l in d[:e].decode().splitlines() if l.startswith('element vertex')][0].split()[2])
v = list(struct.unpack('<%df' % (3 * n), d[e:e + 12 * n]))
for i in range(0, 3 * n, 3): v[i] += 100.0
open(sys.argv[2], 'wb').write(d[:e] + struct.pack('<%df' % (3 * n), *v) + d[e + 12 * n:])
PY2
expect_error "from the canonical surface" "$tmp/far" -- "$st" map-topology --model "$m" --mesh "$tmp/shifted.ply" \
  --out "$tmp/far.ply"

# train -> evaluate on a small ICT-bench set, and train's failure modes
"$st" synth ict --out "$tmp/ict" --count 12 --per-subject 4 --val-count 4 --seed 1 2>/dev/null && ok || bad "synth ict"
"$st" prepare --manifest "$tmp/ict/manifest.json" --out "$tmp/store" 2>/dev/null && ok || bad "prepare"
echo '{"width": 16, "heads": 2, "encoder_blocks": 1, "decoder_blocks": 1, "mlp_ratio": 2, "code_size": 8}' \
  >"$tmp/tiny.json"
train=("$st" train --data "$tmp/store" --config "$tmp/tiny.json" --batch 2 --encoder-samples 200 --decoder-points 300)
"${train[@]}" --out "$tmp/t.safetensors" --steps 6 --log-json "$tmp/log.jsonl" 2>/dev/null && ok || bad "train"
[ "$(wc -l <"$tmp/log.jsonl")" = 7 ] && ok || bad "log-json has $(wc -l <"$tmp/log.jsonl") lines, not 6 + summary"
tail -1 "$tmp/log.jsonl" | grep -q '"val_mm"' && ok || bad "no val_mm at the last step"
[ -s "$tmp/t.curves.svg" ] && ok || bad "no curves picture"
# the encoder targets kept in memory change nothing but what is read from the store (12 steps of 2:
# every training scan visited twice)
"${train[@]}" --out "$tmp/tk.safetensors" --steps 12 --log-json "$tmp/logk.jsonl" 2>/dev/null &&
  "${train[@]}" --out "$tmp/t0.safetensors" --steps 12 --target-cache 0 --log-json "$tmp/log0.jsonl" 2>/dev/null &&
  cmp -s "$tmp/tk.safetensors" "$tmp/t0.safetensors" && ok || bad "--target-cache 0 changed the model"
/usr/bin/python3 -c "import json; a = json.loads(open('$tmp/logk.jsonl').readlines()[-1]); b = json.loads(open('$tmp/log0.jsonl').readlines()[-1])
assert a['target_cache_mib'] > 0 and b['target_cache_mib'] == 0 and a['store_read_mib'] < b['store_read_mib'], (a, b)" &&
  ok || bad "--target-cache: the summary's store reads"
expect_error "--target-cache must be non-negative" "$tmp/tc.safetensors" -- "${train[@]}" --out "$tmp/tc.safetensors" \
  --steps 1 --target-cache -1
"$st" evaluate --model "$tmp/t.safetensors" --manifest "$tmp/ict/manifest.json" --split val --json "$tmp/e.json" \
  2>/dev/null | grep -q "4 scans (val)" && ok || bad "evaluate"
grep -q '"median_mm"' "$tmp/e.json" && ok || bad "evaluate --json lacks median_mm"
# experiments: a perturbation of size zero changes nothing; the spatial context runs on probes
"$st" evaluate --model "$tmp/t.safetensors" --manifest "$tmp/ict/manifest.json" --split val --perturb scale=1 \
  --json "$tmp/p1.json" >/dev/null 2>&1 &&
  /usr/bin/python3 -c "import json; a = json.load(open('$tmp/e.json')); b = json.load(open('$tmp/p1.json'))
assert a['mean_mm'] == b['mean_mm'], (a['mean_mm'], b['mean_mm'])" && ok || bad "--perturb scale=1 changed the error"
"$st" evaluate --model "$tmp/t.safetensors" --manifest "$tmp/ict/manifest.json" --split val --perturb rotate=5 \
  --json "$tmp/p2.json" >/dev/null 2>&1 &&
  /usr/bin/python3 -c "import json; a = json.load(open('$tmp/e.json')); b = json.load(open('$tmp/p2.json'))
assert a['mean_mm'] != b['mean_mm'] and b['perturb'] == 'rotate=5'" && ok || bad "--perturb rotate=5"
"$st" evaluate --model "$tmp/t.safetensors" --manifest "$tmp/ict/manifest.json" --split val --context-radius 20 \
  --probes 7 --json "$tmp/cr.json" 2>/dev/null | grep -q "7 probes per scan" &&
  /usr/bin/python3 -c "import json; d = json.load(open('$tmp/cr.json')); assert d['vertices'] == 4 * 7 and d['context_points'] > 1" &&
  ok || bad "--context-radius"
"$st" evaluate --model "$tmp/t.safetensors" --manifest "$tmp/ict/manifest.json" --split val --resample poisson=500 \
  --json "$tmp/rs.json" 2>/dev/null | grep -q "resampled (poisson=500) to 500 points" &&
  /usr/bin/python3 -c "import json; d = json.load(open('$tmp/rs.json')); assert d['vertices'] == 4 * 500" &&
  ok || bad "--resample poisson=500"
"$st" evaluate --model "$tmp/t.safetensors" --manifest "$tmp/ict/manifest.json" --split val --resample subdivide \
  2>/dev/null | grep -q "resampled (subdivide) to 44786 points" && ok || bad "--resample subdivide"
expect_error "--resample must be subdivide or poisson=N" "" -- "$st" evaluate --model "$tmp/t.safetensors" \
  --manifest "$tmp/ict/manifest.json" --resample remesh
expect_error "--perturb: cannot read 'twist=3'" "" -- "$st" evaluate --model "$tmp/t.safetensors" \
  --manifest "$tmp/ict/manifest.json" --perturb twist=3
# the PCA baseline through the same evaluate (its modes fitted to the scan by least squares)
"$st" baseline pca --data "$tmp/store" --out "$tmp/pca.safetensors" --components 4 2>/dev/null && ok ||
  bad "baseline pca"
"$st" evaluate --model "$tmp/pca.safetensors" --manifest "$tmp/ict/manifest.json" --split val --json "$tmp/pe.json" \
  2>/dev/null | grep -q "4 scans (val)" && grep -q '"mean_mm"' "$tmp/pe.json" && ok || bad "evaluate of a PCA model"
expect_error "are for transformers" "" -- "$st" evaluate --model "$tmp/pca.safetensors" \
  --manifest "$tmp/ict/manifest.json" --markers 10
# the PCA baseline at the transformer's 200 encoder samples: its input, one JSON key, no transformer model
"$st" evaluate --model "$tmp/pca.safetensors" --manifest "$tmp/ict/manifest.json" --split val \
  --encoder-set "$tmp/t.safetensors" --json "$tmp/pes.json" 2>/dev/null | grep -q "200 encoder points" &&
  /usr/bin/python3 -c "import json; a = json.load(open('$tmp/pe.json')); b = json.load(open('$tmp/pes.json'))
assert b['encoder_set'].endswith('t.safetensors') and a['encoder_points'] > 200 and a['mean_mm'] != b['mean_mm']" &&
  ok || bad "evaluate --encoder-set"
expect_error "--encoder-set is for the baselines" "$tmp/es.json" -- "$st" evaluate --model "$tmp/t.safetensors" \
  --manifest "$tmp/ict/manifest.json" --encoder-set "$tmp/t.safetensors" --json "$tmp/es.json"
expect_error "nothere.safetensors" "$tmp/es.json" -- "$st" evaluate --model "$tmp/pca.safetensors" \
  --manifest "$tmp/ict/manifest.json" --encoder-set "$tmp/nothere.safetensors" --json "$tmp/es.json"
expect_error "--seed must be non-negative" "$tmp/pcaneg" -- "$st" baseline pca --data "$tmp/store" \
  --out "$tmp/pcaneg.safetensors" --seed -1
expect_error "--components must be at least 1" "$tmp/pca0" -- "$st" baseline pca --data "$tmp/store" \
  --out "$tmp/pca0.safetensors" --components 0
# a residual over a linear basis (format 2): with no network steps the model is the PCA baseline of the
# same store exactly (the same modes, the same fit), through every command that encodes or decodes
"$st" baseline pca --data "$tmp/store" --out "$tmp/pca6.safetensors" --components 6 2>/dev/null && ok ||
  bad "baseline pca --components 6"
"$st" evaluate --model "$tmp/pca6.safetensors" --manifest "$tmp/ict/manifest.json" --split val --json "$tmp/pe6.json" \
  >/dev/null 2>&1 && ok || bad "evaluate of PCA-6"
"${train[@]}" --out "$tmp/lin.safetensors" --linear 6 --steps 0 2>"$tmp/lin.err" && ok || bad "train --linear 6 --steps 0"
grep -q "no network steps" "$tmp/lin.err" && ok || bad "train --steps 0 does not say the model is its basis"
head -c 2000 "$tmp/lin.safetensors" | grep -aq 'shape-transformer/2' && ok || bad "a linear model is not format 2"
"$st" evaluate --model "$tmp/lin.safetensors" --manifest "$tmp/ict/manifest.json" --split val --json "$tmp/le.json" \
  >/dev/null 2>&1 && /usr/bin/python3 -c "import json; a = json.load(open('$tmp/pe6.json')); b = json.load(open('$tmp/le.json'))
assert abs(a['mean_mm'] - b['mean_mm']) <= 1e-5 * a['mean_mm'], (a['mean_mm'], b['mean_mm'])" && ok ||
  bad "a format-2 model at step 0 is not its PCA basis"
# encode -> decode of a val scan is the evaluate's reconstruction; other topologies are located on the canonical
vscan="$(grep -o '"path": *"[^"]*"' "$tmp/ict/manifest.json" | tail -1 | sed 's/.*"\([^"]*\)"$/\1/')"
"$st" encode --model "$tmp/lin.safetensors" --mesh "$tmp/ict/$vscan" --out "$tmp/lc.json" 2>/dev/null &&
  "$st" decode --model "$tmp/lin.safetensors" --code "$tmp/lc.json" --topology "$tmp/store/canonical.0.ply" \
    --out "$tmp/ld.ply" --reference "$tmp/ict/$vscan" 2>/dev/null >"$tmp/ld.txt" && ok || bad "format 2 encode/decode"
/usr/bin/python3 -c "
import json, re; e = json.load(open('$tmp/le.json'))
row = [r for r in e['per_scan'] if r['path'].endswith('$(basename "$vscan")')][0]
got = float(re.search(r'mean ([0-9.e+-]+)', open('$tmp/ld.txt').read()).group(1))
assert abs(got - row['mean_mm']) <= 1e-4 * row['mean_mm'], (got, row['mean_mm'])" && ok ||
  bad "format 2: decode of the encoded scan differs from evaluate's"
"$st" evaluate --model "$tmp/lin.safetensors" --manifest "$tmp/ict/manifest.json" --split val --resample subdivide \
  --json "$tmp/lrs.json" >/dev/null 2>&1 && /usr/bin/python3 -c "import json
a = json.load(open('$tmp/le.json')); b = json.load(open('$tmp/lrs.json')); assert b['mean_mm'] < 1.1 * a['mean_mm'], (a, b)" &&
  ok || bad "format 2 on a subdivided topology"
"$st" fit --model "$tmp/lin.safetensors" --target "$tmp/ict/$vscan" --out "$tmp/lf.json" --iterations 4 \
  --decoded "$tmp/lf.ply" 2>/dev/null | grep -q "fit: mean error" && [ -s "$tmp/lf.ply" ] && ok || bad "format 2 fit"
# fit --points: the global stage on a random vertex subset; a subset as large as the mesh is the whole fit (0)
"$st" fit --model "$tmp/lin.safetensors" --target "$tmp/ict/$vscan" --out "$tmp/lfa.json" --iterations 4 \
  --points 0 2>/dev/null &&
  "$st" fit --model "$tmp/lin.safetensors" --target "$tmp/ict/$vscan" --out "$tmp/lfb.json" --iterations 4 \
    --points 100000000 2>/dev/null && cmp -s "$tmp/lfa.json" "$tmp/lfb.json" &&
  "$st" fit --model "$tmp/lin.safetensors" --target "$tmp/ict/$vscan" --out "$tmp/lfc.json" --iterations 4 \
    --points 200 2>/dev/null && ! cmp -s "$tmp/lfa.json" "$tmp/lfc.json" &&
  "$st" fit --model "$tmp/lin.safetensors" --target "$tmp/ict/$vscan" --out "$tmp/lfd.json" --iterations 4 \
    --points 200 2>/dev/null && cmp -s "$tmp/lfc.json" "$tmp/lfd.json" && ok || bad "fit --points"
expect_error "--points must be non-negative" "$tmp/lfe.json" -- "$st" fit --model "$tmp/lin.safetensors" \
  --target "$tmp/ict/$vscan" --out "$tmp/lfe.json" --points -1
"$st" sample --model "$tmp/lin.safetensors" --count 2 --topology "$data/neutral.ply" --out-dir "$tmp/ls" \
  2>/dev/null && [ -s "$tmp/ls/sample_001.ply" ] && ok || bad "format 2 sample"
"$st" export-offsets --model "$tmp/lin.safetensors" --code "$tmp/lc.json" --uv-mesh "$data/neutral_uv.obj" \
  --out "$tmp/ldisp" --resolution 16 >/dev/null 2>&1 && [ -s "$tmp/ldisp.1001.exr" ] && ok || bad "format 2 export-offsets"
# train --uv-mesh: the model carries the canonical's UVs (per corner, with seams), so export-offsets needs no --uv-mesh
"${train[@]}" --out "$tmp/linuv.safetensors" --linear 6 --steps 0 --uv-mesh "$data/neutral_uv.obj" 2>/dev/null &&
  "$st" export-offsets --model "$tmp/linuv.safetensors" --code "$tmp/lc.json" --out "$tmp/luv" --resolution 16 \
    >/dev/null 2>&1 && cmp -s "$tmp/luv.base.obj" "$tmp/ldisp.base.obj" &&
  "$st" displace --mesh "$tmp/luv.base.obj" --maps "$tmp/luv" --vector --out "$tmp/luv.v.obj" 2>/dev/null &&
  "$st" displace --mesh "$tmp/luv.base.obj" --maps "$tmp/ldisp" --vector --out "$tmp/ldisp.v.obj" 2>/dev/null &&
  cmp -s "$tmp/luv.v.obj" "$tmp/ldisp.v.obj" && ok || bad "train --uv-mesh, then export-offsets with the model's own UVs"
expect_error "the model has no UVs; give --uv-mesh" "$tmp/nouvm" -- "$st" export-offsets \
  --model "$tmp/lin.safetensors" --code "$tmp/lc.json" --out "$tmp/nouvm"
expect_error "the UV mesh must be in the canonical topology" "$tmp/badu" -- "${train[@]}" --out "$tmp/badu.safetensors" \
  --linear 6 --steps 0 --uv-mesh "$root/tests/assets/triangle.ply"
# the PyTorch reference encodes what train wrote (encoder samples, statistics, format 2) as encode does
for mm in t lin; do
  "$st" encode --model "$tmp/$mm.safetensors" --mesh "$tmp/ict/$vscan" --out "$tmp/$mm.enc.json" 2>/dev/null &&
    /usr/bin/python3 "$root/scripts/torch_reference.py" encode "$tmp/$mm.safetensors" "$tmp/ict/$vscan" \
      >"$tmp/$mm.torch.json" 2>/dev/null && /usr/bin/python3 -c "import json
a = json.load(open('$tmp/$mm.enc.json'))['code']; b = json.load(open('$tmp/$mm.torch.json'))['code']
assert len(a) == len(b) and max(abs(x - y) for x, y in zip(a, b)) <= 1e-5 * max(1, max(abs(x) for x in a)), (a, b)" &&
    ok || bad "torch_reference encode of $mm.safetensors differs from encode"
done
# no recipe flags: train chooses (and says) a recipe for the store, and records it in the model.
# Not under the sanitizers (ST_TEST_QUICK): there the recipe's checks (16 PCA fits) take 20 s a
# store, and the gtests Train.ChosenRecipe* run the same code instrumented.
if [ "${ST_TEST_QUICK:-0}" != 1 ]; then
"$st" train --data "$tmp/store" --out "$tmp/auto.safetensors" 2>"$tmp/auto.err" && ok || bad "train with no recipe"
grep -q "train: recipe: 12 training scans of 11248 vertices, 3 subjects: a linear basis of 64 modes" "$tmp/auto.err" &&
  grep -q "local basis of 6 regions" "$tmp/auto.err" && ok || bad "train's recipe lines: $(head -3 "$tmp/auto.err")"
head -c 4000 "$tmp/auto.safetensors" | grep -aq '"training_recipe"' && ok || bad "the recipe is not in the model"
"$st" evaluate --model "$tmp/auto.safetensors" --manifest "$tmp/ict/manifest.json" --split val --json "$tmp/ae.json" \
  >/dev/null 2>&1 && /usr/bin/python3 -c "import json
a = json.load(open('$tmp/pe6.json')); b = json.load(open('$tmp/ae.json')); assert b['mean_mm'] < a['mean_mm'], (a, b)" &&
  ok || bad "the chosen recipe is not below PCA-6"
fi
expect_error "--linear does not combine with --disentangle" "$tmp/lx1" -- "${train[@]}" --out "$tmp/lx1.safetensors" \
  --linear 4 --disentangle --steps 1
expect_error "--gradient-groups must be at least 1" "$tmp/gg" -- "${train[@]}" --out "$tmp/gg.safetensors" \
  --gradient-groups 0
expect_error "--linear-similarity needs --linear" "$tmp/lx2" -- "${train[@]}" --out "$tmp/lx2.safetensors" \
  --linear-similarity --steps 1
expect_error "--linear 9 is above the code size 8" "$tmp/lx3" -- "${train[@]}" --out "$tmp/lx3.safetensors" \
  --linear 9 --steps 1
expect_error "--linear-regions must be at least 1" "$tmp/lx4" -- "${train[@]}" --out "$tmp/lx4.safetensors" \
  --linear 4 --linear-regions 0 --steps 1
expect_error "--regions 7 needs at least one component per region" "$tmp/pr7" -- "$st" baseline pca \
  --data "$tmp/store" --out "$tmp/pr7.safetensors" --components 6 --regions 7
# mirror images: refused for the store's default canonical (the scans' mean, not symmetric); with the
# manifest's symmetric neutral as the canonical they double the modes the scans span
expect_error "--mirror needs a mirror-symmetric canonical" "$tmp/pm1" -- "$st" baseline pca \
  --data "$tmp/store" --out "$tmp/pm1.safetensors" --components 30 --mirror
"$st" prepare --manifest "$tmp/ict/manifest.json" --out "$tmp/store-sym" --canonical manifest 2>/dev/null &&
  "$st" baseline pca --data "$tmp/store-sym" --out "$tmp/pm.safetensors" --components 30 --mirror 2>&1 |
  grep -q "12 training scans and their mirror images, 22 components" && ok || bad "baseline pca --mirror: 12 scans and their images span 22 modes"
expect_error "--linear-region-seed needs --linear-regions" "$tmp/lx5" -- "${train[@]}" --out "$tmp/lx5.safetensors" \
  --linear 4 --linear-region-seed 2 --steps 1
if [ "${ST_TEST_QUICK:-0}" != 1 ]; then  # the recipe again (see above)
  "$st" train --data "$tmp/store-sym" --out "$tmp/auto-sym.safetensors" 2>"$tmp/autosym.err" &&
    grep -Eq "train: recipe: mirror images (taken|left out): a basis of half the scans" "$tmp/autosym.err" &&
    grep -q "train: recipe: the regions of k-means seed" "$tmp/autosym.err" && ok ||
    bad "train's recipe for a symmetric canonical: $(grep recipe "$tmp/autosym.err")"
fi
# the implicit per-point MLP baseline: trained on the store, its codes fitted by evaluate
"$st" baseline implicit --data "$tmp/store" --out "$tmp/imp.safetensors" --steps 20 --batch 2 --points 300 \
  --width 80 --layers 4 --skip 2 --code-size 8 2>"$tmp/imp.err" && grep -q "20 steps" "$tmp/imp.err" && ok ||
  bad "baseline implicit"
"$st" evaluate --model "$tmp/imp.safetensors" --manifest "$tmp/ict/manifest.json" --split val --fit 20 \
  --json "$tmp/ie.json" 2>/dev/null | grep -q "implicit model: code fit of 20 iterations" &&
  /usr/bin/python3 -c "import json; d = json.load(open('$tmp/ie.json')); assert d['scans'] == 4 and d['mean_mm'] > 0" &&
  ok || bad "evaluate of an implicit model"
expect_error "are for transformers" "" -- "$st" evaluate --model "$tmp/imp.safetensors" \
  --manifest "$tmp/ict/manifest.json" --markers 10
expect_error "width must exceed 3 + code_size" "$tmp/imp0" -- "$st" baseline implicit --data "$tmp/store" \
  --out "$tmp/imp0.safetensors" --width 10
expect_error "store.json" "$tmp/imp1" -- "$st" baseline implicit --data "$tmp/nostore" --out "$tmp/imp1.safetensors"
head -c 100 "$tmp/imp.safetensors" >"$tmp/impcut.safetensors"
expect_error "impcut.safetensors" "" -- "$st" evaluate --model "$tmp/impcut.safetensors" \
  --manifest "$tmp/ict/manifest.json"
# error maps: the mean and the worst scan's, as coloured PLYs of the canonical and PNG renders
"$st" evaluate --model "$tmp/t.safetensors" --manifest "$tmp/ict/manifest.json" --split val --error-map "$tmp/em" \
  --json "$tmp/em.json" >/dev/null 2>&1 && [ -s "$tmp/em.mean.png" ] && [ -s "$tmp/em.worst.png" ] &&
  head -c 300 "$tmp/em.mean.ply" | grep -aq "property uchar red" && ok || bad "evaluate --error-map"
/usr/bin/python3 -c "
import json; d = json.load(open('$tmp/em.json'))
for r in d['per_scan']: assert r['median_mm'] <= r['p95_mm'] <= r['max_mm'] and r['mean_mm'] <= r['rms_mm'], r" &&
  ok || bad "per-scan statistics out of order"
expect_error "store.json" "$tmp/t2" -- "$st" train --data "$tmp/nostore" --out "$tmp/t2.safetensors"
expect_error "--resume needs --checkpoint-dir" "$tmp/t3" -- "${train[@]}" --out "$tmp/t3.safetensors" --resume
expect_error "--steps must be at least 1" "$tmp/t4" -- "${train[@]}" --out "$tmp/t4.safetensors" --steps 0
expect_error "--resume takes no value" "$tmp/t5" -- "${train[@]}" --out "$tmp/t5.safetensors" --resume=yes
# output folders are checked before any work: one line, no training output, no checkpoint folder
expect_error "no folder '$tmp/nodir'" "$tmp/nodir" -- "${train[@]}" --out "$tmp/nodir/t.safetensors" --steps 2 \
  --checkpoint-dir "$tmp/ckx"
[ ! -e "$tmp/ckx" ] && ok || bad "train with a missing --out folder made its checkpoint folder"
expect_error "no folder '$tmp/nodir'" "$tmp/t8" -- "${train[@]}" --out "$tmp/t8.safetensors" --steps 2 \
  --log-json "$tmp/nodir/log.jsonl"
expect_error "$tmp: cannot create file (it is a folder)" "" -- "$st" evaluate --model "$tmp/t.safetensors" \
  --manifest "$tmp/ict/manifest.json" --split val --json "$tmp"
# every output kind of the flag table is checked before the work: a PREFIX, a picture, an output folder
expect_error "no folder '$tmp/nodir'" "" -- "$st" evaluate --model "$tmp/t.safetensors" \
  --manifest "$tmp/ict/manifest.json" --split val --error-map "$tmp/nodir/em"
touch "$tmp/afile"
expect_error "$tmp/afile: cannot create folder (a file of that name exists)" "" -- "$st" prepare \
  --manifest "$tmp/ict/manifest.json" --out "$tmp/afile"
expect_error "cannot create folder ('$tmp/afile' is a file)" "" -- "$st" synth ict --out "$tmp/afile/sub" --count 2
expect_error "$tmp/afile: cannot create folder" "" -- "${train[@]}" --out "$tmp/t9.safetensors" --steps 2 \
  --checkpoint-dir "$tmp/afile"
[ ! -e "$tmp/t9.safetensors" ] && ok || bad "train with a bad --checkpoint-dir wrote a model"
# the disentangled variant: train, encode (identity and expression beside the code), decode with other blend
# weights, the swap check; and its failure modes
"${train[@]}" --out "$tmp/dis.safetensors" --steps 4 --disentangle 2>/dev/null && ok || bad "train --disentangle"
"$st" encode --model "$tmp/dis.safetensors" --mesh "$(ls "$tmp/ict/scans"/*.ply | head -1)" --out "$tmp/dis.json" \
  2>/dev/null && grep -q '"identity"' "$tmp/dis.json" && grep -q '"expression"' "$tmp/dis.json" && ok ||
  bad "encode of a disentangled model: no identity / expression"
/usr/bin/python3 -c "import json; d = json.load(open('$tmp/dis.json')); assert d['identity'] + d['expression'] == d['code']" &&
  ok || bad "identity + expression is not the code"
/usr/bin/python3 -c "
import json; s = json.load(open('$tmp/ict/manifest.json'))['scans'][1]
json.dump({'blendweights': s['blendweights']}, open('$tmp/bw.json', 'w'))"
"$st" decode --model "$tmp/dis.safetensors" --code "$tmp/dis.json" --blendweights "$tmp/bw.json" \
  --topology "$tmp/ict/neutral.ply" --out "$tmp/dis.ply" 2>/dev/null && [ -s "$tmp/dis.ply" ] && ok ||
  bad "decode --blendweights"
"$st" evaluate --model "$tmp/dis.safetensors" --manifest "$tmp/ict/manifest.json" --split val --swap-expressions \
  2>/dev/null | grep -q "expression swap, 4 pairs" && ok || bad "evaluate --swap-expressions"
# the identity fitted to A first: A's own decode can only get closer to A (the fit keeps its best code)
"$st" evaluate --model "$tmp/dis.safetensors" --manifest "$tmp/ict/manifest.json" --split val --swap-expressions \
  --json "$tmp/sw0.json" >/dev/null 2>&1 &&
  "$st" evaluate --model "$tmp/dis.safetensors" --manifest "$tmp/ict/manifest.json" --split val --swap-expressions \
    --fit 3 --json "$tmp/sw3.json" 2>/dev/null | grep -q "identity fitted to A (3 iterations)" && /usr/bin/python3 -c "
import json; a = json.load(open('$tmp/sw0.json')); b = json.load(open('$tmp/sw3.json'))
assert b['fit_iterations'] == 3 and b['own_mean_mm'] <= a['own_mean_mm'] + 1e-9 and b['swap_mean_mm'] != a['swap_mean_mm'], (a, b)
assert 0 < a['static_shift_mm'] <= a['static_move_mm'] * (1 + 1e-6), a
assert 0 < a['transfer_median_mm'] <= a['transfer_p95_mm'] and a['transfer_mean_mm'] > 0 < a['change_mean_mm'], a
assert a['transfer_encoded_mean_mm'] > 0, a" &&
  ok || bad "evaluate --swap-expressions --fit"
# --fit-per-vertex: per-vertex identity codes after the same global fit: A's own decode only gets closer
"$st" evaluate --model "$tmp/dis.safetensors" --manifest "$tmp/ict/manifest.json" --split val --swap-expressions \
  --fit 3 --fit-per-vertex --json "$tmp/sw3v.json" 2>/dev/null | grep -q "fitted to A (3 iterations, then per vertex)" &&
  /usr/bin/python3 -c "
import json; g = json.load(open('$tmp/sw3.json')); v = json.load(open('$tmp/sw3v.json'))
assert v['fit_per_vertex'] and not g['fit_per_vertex'], (g, v)
assert v['own_mean_mm'] <= g['own_mean_mm'] + 1e-9 and v['swap_mean_mm'] != g['swap_mean_mm'], (g, v)" &&
  ok || bad "evaluate --swap-expressions --fit --fit-per-vertex"
# --local-prior 1e6 holds the per-vertex codes at the global fit: the swap returns to the global fit's
"$st" evaluate --model "$tmp/dis.safetensors" --manifest "$tmp/ict/manifest.json" --split val --swap-expressions \
  --fit 3 --fit-per-vertex --local-prior 1e6 --json "$tmp/sw3p.json" 2>/dev/null |
  grep -q "fitted to A (3 iterations, then per vertex, local prior 1e+06)" && /usr/bin/python3 -c "
import json; g, v, p = (json.load(open('$tmp/sw3%s.json' % k)) for k in ('', 'v', 'p'))
assert p['local_prior'] == 1e6 and v['local_prior'] == 0, (v, p)
assert abs(p['swap_mean_mm'] - g['swap_mean_mm']) < abs(v['swap_mean_mm'] - g['swap_mean_mm']), (g, v, p)" &&
  ok || bad "evaluate --fit-per-vertex --local-prior"
expect_error "--local-prior goes with --fit-per-vertex" "" -- "$st" evaluate --model "$tmp/dis.safetensors" \
  --manifest "$tmp/ict/manifest.json" --swap-expressions --fit 3 --local-prior 1
expect_error "--local-prior must be non-negative" "" -- "$st" evaluate --model "$tmp/dis.safetensors" \
  --manifest "$tmp/ict/manifest.json" --swap-expressions --fit 3 --fit-per-vertex --local-prior -2
# --fit-subject: A's identity fitted to all its subject's val scans (synth's 4 are one subject), each at its weights
"$st" evaluate --model "$tmp/dis.safetensors" --manifest "$tmp/ict/manifest.json" --split val --swap-expressions \
  --fit 3 --fit-subject --json "$tmp/sw3s.json" 2>/dev/null | grep -q "jointly to its subject's 4.0 scans on average" &&
  /usr/bin/python3 -c "
import json; g = json.load(open('$tmp/sw3.json')); s = json.load(open('$tmp/sw3s.json'))
assert s['fit_subject_scans'] == 4 and g['fit_subject_scans'] == 1 and s['swap_mean_mm'] != g['swap_mean_mm'], (g, s)" &&
  ok || bad "evaluate --swap-expressions --fit --fit-subject"
expect_error "--fit-subject goes with --swap-expressions and --fit N" "" -- "$st" evaluate \
  --model "$tmp/dis.safetensors" --manifest "$tmp/ict/manifest.json" --swap-expressions --fit-subject
expect_error "--fit-per-vertex goes with --swap-expressions and --fit N" "" -- "$st" evaluate \
  --model "$tmp/dis.safetensors" --manifest "$tmp/ict/manifest.json" --swap-expressions --fit-per-vertex
# --pool-identity: A's identity is the mean over its subject's val scans (synth ict's 4 val scans are one subject)
"$st" evaluate --model "$tmp/dis.safetensors" --manifest "$tmp/ict/manifest.json" --split val --swap-expressions \
  --pool-identity --json "$tmp/swp.json" 2>/dev/null | grep -q "pooled over its subject's scans (4.0 on average)" &&
  /usr/bin/python3 -c "
import json; a = json.load(open('$tmp/sw0.json')); p = json.load(open('$tmp/swp.json'))
assert a['pooled_scans'] == 1 and p['pooled_scans'] == 4 and p['swap_mean_mm'] != a['swap_mean_mm'], (a, p)" &&
  ok || bad "evaluate --swap-expressions --pool-identity"
expect_error "--pool-identity goes with --swap-expressions" "" -- "$st" evaluate --model "$tmp/dis.safetensors" \
  --manifest "$tmp/ict/manifest.json" --pool-identity
# encode of several scans of one subject: the identity is the mean of their identities, the expression the first's
scansA=($(ls "$tmp/ict/scans"/*.ply | head -3))
"$st" encode --model "$tmp/dis.safetensors" --mesh "${scansA[1]}" --out "$tmp/pool1.json" 2>/dev/null &&
  "$st" encode --model "$tmp/dis.safetensors" --mesh "${scansA[2]}" --out "$tmp/pool2.json" 2>/dev/null &&
  "$st" encode --model "$tmp/dis.safetensors" --mesh "${scansA[0]},${scansA[1]},${scansA[2]}" --out "$tmp/pool012.json" \
    2>/dev/null && /usr/bin/python3 -c "
import json; l = lambda n: json.load(open('$tmp/' + n + '.json'))
d, a, b, c = l('dis'), l('pool1'), l('pool2'), l('pool012')
assert c['expression'] == d['expression'] and c['identity'] + c['expression'] == c['code'], c
assert all(abs(x - (u + v + w) / 3) < 1e-5 for x, u, v, w in zip(c['identity'], d['identity'], a['identity'], b['identity']))
assert c['identity'] != d['identity'], c" && ok || bad "encode --mesh A,B,C: the pooled identity"
expect_error "needs a disentangled model" "$tmp/pool3.json" -- "$st" encode --model "$tmp/t.safetensors" \
  --mesh "${scansA[0]},${scansA[1]}" --out "$tmp/pool3.json"
expect_error "$tmp/none.ply" "$tmp/pool4.json" -- "$st" encode --model "$tmp/dis.safetensors" \
  --mesh "${scansA[0]},$tmp/none.ply" --out "$tmp/pool4.json"
# retarget: a target onto its own encoded frame is its plain decode, byte for byte
/usr/bin/python3 -c "import json; json.dump({'codes': {'own': json.load(open('$tmp/dis.json'))['code']}}, open('$tmp/src.json', 'w'))"
"$st" retarget --model "$tmp/dis.safetensors" --source-codes "$tmp/src.json" --targets "$tmp/dis.json" \
  --topology "$tmp/ict/neutral.ply" --out-dir "$tmp/rtg" 2>/dev/null &&
  "$st" decode --model "$tmp/dis.safetensors" --code "$tmp/dis.json" --topology "$tmp/ict/neutral.ply" \
    --out "$tmp/dis_own.ply" 2>/dev/null && cmp -s "$tmp/rtg/dis_own.ply" "$tmp/dis_own.ply" && ok ||
  bad "retarget onto the own frame is not the plain decode"
# identity-only interpolation ends at [to's identity ; from's expression]; the samples share one expression
"$st" encode --model "$tmp/dis.safetensors" --mesh "$(ls "$tmp/ict/scans"/*.ply | tail -1)" --out "$tmp/dis2.json" \
  2>/dev/null
"$st" interpolate --model "$tmp/dis.safetensors" --from "$tmp/dis.json" --to "$tmp/dis2.json" --steps 3 \
  --part identity --topology "$tmp/ict/neutral.ply" --out-dir "$tmp/ipi" 2>/dev/null &&
  /usr/bin/python3 -c "
import json; a = json.load(open('$tmp/dis.json')); b = json.load(open('$tmp/dis2.json'))
last = json.load(open('$tmp/ipi/codes.json'))['codes']['interp_002']
assert all(abs(x - y) < 1e-6 for x, y in zip(last, b['identity'] + a['expression'])), last" && ok ||
  bad "interpolate --part identity"
"$st" sample --model "$tmp/dis.safetensors" --count 3 --blendweights "$tmp/bw.json" \
  --topology "$tmp/ict/neutral.ply" --out-dir "$tmp/smp" 2>/dev/null && /usr/bin/python3 -c "
import json; c = list(json.load(open('$tmp/smp/codes.json'))['codes'].values())
assert c[0][4:] == c[1][4:] == c[2][4:] and c[0][:4] != c[1][:4], c" && ok || bad "sample --blendweights"
# fit --blendweights: the identity alone is fitted, the expression is the one these weights give (as sample's)
"$st" fit --model "$tmp/dis.safetensors" --target "$(ls "$tmp/ict/scans"/*.ply | head -1)" --blendweights "$tmp/bw.json" \
  --iterations 3 --out "$tmp/fitid.json" 2>/dev/null && /usr/bin/python3 -c "
import json; f = json.load(open('$tmp/fitid.json')); e = json.load(open('$tmp/dis.json'))
s = list(json.load(open('$tmp/smp/codes.json'))['codes'].values())[0]
assert f['expression'] == s[4:] and f['identity'] + f['expression'] == f['code'] and f['identity'] != e['identity'], f" &&
  ok || bad "fit --blendweights"
# retarget --scans: the target's own expression gives back its scan, another frame moves the scan by the decoded
# change (the difference of the plain retargets)
scan1="$(ls "$tmp/ict/scans"/*.ply | head -1)"
/usr/bin/python3 -c "
import json; w = json.load(open('$tmp/bw.json'))['blendweights']
o = json.load(open('$tmp/ict/manifest.json'))['scans'][2]['blendweights']
json.dump({'frames': {'own': w, 'other': o}}, open('$tmp/frames2.json', 'w'))"
"$st" retarget --model "$tmp/dis.safetensors" --frames "$tmp/frames2.json" --targets "$tmp/fitid.json" \
  --topology "$tmp/ict/neutral.ply" --out-dir "$tmp/rts" --scans "$scan1" 2>/dev/null &&
  "$st" retarget --model "$tmp/dis.safetensors" --frames "$tmp/frames2.json" --targets "$tmp/fitid.json" \
    --topology "$tmp/ict/neutral.ply" --out-dir "$tmp/rtp" 2>/dev/null &&
  /usr/bin/python3 - "$scan1" "$tmp" <<'PY3' && ok || bad "retarget --scans"
import struct, sys
def verts(path):
    d = open(path, 'rb').read()
    e = d.index(b'end_header\n') + 11
    n = int([l for l in d[:e].decode().splitlines() if l.startswith('element vertex')][0].split()[2])
    return struct.unpack('<%df' % (3 * n), d[e:e + 12 * n])
t = sys.argv[2]
scan, own, other = verts(sys.argv[1]), verts(t + '/rts/fitid_own.ply'), verts(t + '/rts/fitid_other.ply')
p_own, p_other = verts(t + '/rtp/fitid_own.ply'), verts(t + '/rtp/fitid_other.ply')
assert max(abs(a - b) for a, b in zip(own, scan)) < 1e-3
assert max(abs((a - s) - (b - c)) for a, s, b, c in zip(other, scan, p_other, p_own)) < 1e-3
assert max(abs(a - s) for a, s in zip(other, scan)) > 1e-3
PY3
expect_error "--scans: 2 scans for 1 targets" "$tmp/rt2" -- "$st" retarget --model "$tmp/dis.safetensors" \
  --frames "$tmp/frames2.json" --targets "$tmp/fitid.json" --topology "$tmp/ict/neutral.ply" --out-dir "$tmp/rt2" \
  --scans "$scan1,$scan1"
expect_error "triangle.ply: 3 vertices, the topology" "$tmp/rt3" -- "$st" retarget --model "$tmp/dis.safetensors" \
  --frames "$tmp/frames2.json" --targets "$tmp/fitid.json" --topology "$tmp/ict/neutral.ply" --out-dir "$tmp/rt3" \
  --scans "$root/tests/assets/triangle.ply"
# a per-vertex target (fit --per-vertex --blendweights): retarget decodes each vertex's identity code with the
# frame's expression, as decode --per-vertex --blendweights does; no codes.json (no one code per mesh)
/usr/bin/python3 -c "
import json; o = json.load(open('$tmp/ict/manifest.json'))['scans'][2]['blendweights']
json.dump({'blendweights': o}, open('$tmp/bwo.json', 'w'))
json.dump({'codes': {'0': [0] * 8, '1': [0] * 8}}, open('$tmp/pv2.json', 'w'))"
"$st" fit --model "$tmp/dis.safetensors" --target "$scan1" --blendweights "$tmp/bw.json" --per-vertex \
  --iterations 2 --out "$tmp/pvid.json" 2>/dev/null &&
  "$st" retarget --model "$tmp/dis.safetensors" --frames "$tmp/frames2.json" --targets "$tmp/pvid.json" \
    --topology "$tmp/ict/neutral.ply" --out-dir "$tmp/rtv" 2>/dev/null &&
  "$st" decode --model "$tmp/dis.safetensors" --code "$tmp/pvid.json" --per-vertex --blendweights "$tmp/bwo.json" \
    --topology "$tmp/ict/neutral.ply" --out "$tmp/pvid_other.ply" 2>/dev/null &&
  cmp -s "$tmp/rtv/pvid_other.ply" "$tmp/pvid_other.ply" && [ ! -e "$tmp/rtv/codes.json" ] && ok ||
  bad "retarget onto a per-vertex target"
# --local-prior: a strong pull keeps the per-vertex codes at the global fit (they hardly spread, where the free
# fit's spread); it needs a per-vertex or per-region stage
"$st" fit --model "$tmp/dis.safetensors" --target "$scan1" --blendweights "$tmp/bw.json" --per-vertex \
  --iterations 2 --local-prior 1e6 --out "$tmp/pvprior.json" 2>/dev/null && /usr/bin/python3 -c "
import json
def spread(p):
    c = list(json.load(open(p))['codes'].values()); n = len(c); m = [sum(r[i] for r in c) / n for i in range(len(c[0]))]
    return sum((r[i] - m[i]) ** 2 for r in c for i in range(len(m))) / n
free, held = spread('$tmp/pvid.json'), spread('$tmp/pvprior.json')
assert free > 0 and held < 1e-2 * free, (free, held)" && ok || bad "fit --per-vertex --local-prior"
expect_error "--local-prior goes with --per-vertex or --regions" "$tmp/pvp2.json" -- "$st" fit \
  --model "$tmp/dis.safetensors" --target "$scan1" --local-prior 1 --out "$tmp/pvp2.json"
expect_error "--local-prior must be non-negative" "$tmp/pvp3.json" -- "$st" fit --model "$tmp/dis.safetensors" \
  --target "$scan1" --per-vertex --local-prior -1 --out "$tmp/pvp3.json"
# several scans of one subject (fit --target A1,A2 --blendweights W1,W2): one identity, each scan at its own
# expression; one scan listed twice is its single fit, byte for byte, and the code carries the first expression
scan2="$(/usr/bin/python3 -c "
import json, os; m = '$tmp/ict/manifest.json'; print(os.path.join(os.path.dirname(m), json.load(open(m))['scans'][2]['path']))")"
"$st" fit --model "$tmp/dis.safetensors" --target "$scan1" --blendweights "$tmp/bw.json" --iterations 3 \
  --out "$tmp/fj1.json" >/dev/null 2>&1 &&
  "$st" fit --model "$tmp/dis.safetensors" --target "$scan1,$scan1" --blendweights "$tmp/bw.json,$tmp/bw.json" \
    --iterations 3 --out "$tmp/fj11.json" >/dev/null 2>&1 && cmp -s "$tmp/fj1.json" "$tmp/fj11.json" && ok ||
  bad "fit of one scan listed twice is not its single fit"
"$st" fit --model "$tmp/dis.safetensors" --target "$scan1,$scan2" --blendweights "$tmp/bw.json,$tmp/bwo.json" \
  --iterations 3 --out "$tmp/fj12.json" --decoded "$tmp/fj12.ply" >"$tmp/fj12.txt" 2>&1 && [ -s "$tmp/fj12.ply" ] &&
  /usr/bin/python3 -c "
import json; a = json.load(open('$tmp/fj1.json')); b = json.load(open('$tmp/fj12.json'))
assert b['expression'] == a['expression'] and b['identity'] != a['identity'], (a, b)" && ok ||
  bad "fit --target A1,A2 --blendweights W1,W2"
# ... and it reports each scan's error, whose mean is the error it reports overall
/usr/bin/python3 -c "
import re; t = open('$tmp/fj12.txt').read()
each = [float(x) for x in re.findall(r'fit: \S+ \(at \S+\): mean error \S+ -> (\S+)', t)]
overall = float(re.search(r'fit: mean error \S+ \S+ \(encoder code\) -> (\S+)', t).group(1))
assert len(each) == 2 and abs(sum(each) / 2 - overall) < 2e-4, (each, overall)" && ok ||
  bad "fit --target A1,A2: each scan's error"
expect_error "2 meshes need as many --blendweights files" "$tmp/fj3.json" -- "$st" fit --model "$tmp/dis.safetensors" \
  --target "$scan1,$scan2" --blendweights "$tmp/bw.json" --out "$tmp/fj3.json"
expect_error "2 files for one --target mesh" "$tmp/fj4.json" -- "$st" fit --model "$tmp/dis.safetensors" \
  --target "$scan1" --blendweights "$tmp/bw.json,$tmp/bwo.json" --out "$tmp/fj4.json"
expect_error "pv2.json: 2 codes; per-vertex codes need one per vertex" "$tmp/rtv2" -- "$st" retarget \
  --model "$tmp/dis.safetensors" --frames "$tmp/frames2.json" --targets "$tmp/pv2.json" \
  --topology "$tmp/ict/neutral.ply" --out-dir "$tmp/rtv2"
# the expression support: train --disentangle stores one (from its store), expression-support recomputes it from
# the manifest's meshes; --hold-static scales each vertex's change by min(1, support / threshold)
"$st" expression-support --model "$tmp/dis.safetensors" --manifest "$tmp/ict/manifest.json" \
  --out "$tmp/dis_es.safetensors" --map "$tmp/esmap" 2>/dev/null && [ -s "$tmp/esmap.png" ] && [ -s "$tmp/esmap.back.png" ] &&
  head -c 300 "$tmp/esmap.ply" | grep -aq "property uchar red" && ok || bad "expression-support"
"$st" decode --model "$tmp/dis.safetensors" --code "$tmp/dis.json" --blendweights "$tmp/bw.json" --hold-static \
  --topology "$tmp/ict/neutral.ply" --out "$tmp/dis_held.ply" 2>/dev/null &&
  "$st" retarget --model "$tmp/dis.safetensors" --frames "$tmp/frames2.json" --targets "$tmp/fitid.json" \
    --topology "$tmp/ict/neutral.ply" --out-dir "$tmp/rth" --scans "$scan1" --hold-static 2>/dev/null &&
  "$st" evaluate --model "$tmp/dis.safetensors" --manifest "$tmp/ict/manifest.json" --split val --swap-expressions \
    --json "$tmp/swh.json" 2>/dev/null | grep -q "held to the model's expression support" &&
  "$st" mask --mesh "$tmp/ict/neutral.ply" --keep "x>0" --out "$tmp/halfh.txt" 2>/dev/null &&
  "$st" decode --model "$tmp/dis.safetensors" --code "$tmp/dis.json" --mask "$tmp/halfh.txt" \
    --topology "$tmp/ict/neutral.ply" --out "$tmp/dis_own_half.ply" 2>/dev/null &&
  "$st" decode --model "$tmp/dis.safetensors" --code "$tmp/dis.json" --blendweights "$tmp/bw.json" --hold-static \
    --mask "$tmp/halfh.txt" --topology "$tmp/ict/neutral.ply" --out "$tmp/dis_held_half.ply" 2>/dev/null &&
  /usr/bin/python3 - "$tmp" "$scan1" <<'PY3' && ok || bad "--hold-static"
import json, struct, sys
t = sys.argv[1]
def tensor(path, name):
    d = open(path, 'rb').read()
    n = struct.unpack('<Q', d[:8])[0]
    h = json.loads(d[8:8 + n])
    a, b = h[name]['data_offsets']
    return struct.unpack('<%df' % ((b - a) // 4), d[8 + n + a:8 + n + b]), json.loads(h['__metadata__']['shape_transformer'])
def verts(path):
    d = open(path, 'rb').read()
    e = d.index(b'end_header\n') + 11
    n = int([l for l in d[:e].decode().splitlines() if l.startswith('element vertex')][0].split()[2])
    v = struct.unpack('<%df' % (3 * n), d[e:e + 12 * n])
    return [v[3 * i:3 * i + 3] for i in range(n)]
s, cfg = tensor(t + '/dis.safetensors', 'statistics.expression_support')
s2, _ = tensor(t + '/dis_es.safetensors', 'statistics.expression_support')
assert max(abs(a - b) for a, b in zip(s, s2)) < 1e-3 and max(s) > 1, max(s)
tau = 1e-3 * cfg['position_scale']
w = [min(1.0, x / tau) for x in s]
still = [i for i, x in enumerate(s) if x == 0]
assert len(still) > 100 and any(x >= tau for x in s), len(still)
own, bw, held = verts(t + '/dis_own.ply'), verts(t + '/dis.ply'), verts(t + '/dis_held.ply')
for i in range(len(s)):
    for k in range(3):
        assert abs(held[i][k] - (own[i][k] + w[i] * (bw[i][k] - own[i][k]))) < 1e-3, (i, held[i], own[i], bw[i])
assert max(abs(held[i][k] - own[i][k]) for i in still for k in range(3)) == 0
assert max(abs(bw[i][k] - own[i][k]) for i in still for k in range(3)) > 1e-4
# with --mask: the kept vertices that nothing moves are the masked own decode's
kept = [int(l) for l in open(t + '/halfh.txt') if l.strip() and not l.startswith('#')]
oh, hh = verts(t + '/dis_own_half.ply'), verts(t + '/dis_held_half.ply')
stillset = set(still)
pairs = [(j, v) for j, v in enumerate(kept) if v in stillset]
assert len(pairs) > 10 and max(abs(hh[j][k] - oh[j][k]) for j, v in pairs for k in range(3)) == 0, len(pairs)
assert max(abs(hh[j][k] - oh[j][k]) for j in range(len(kept)) for k in range(3)) > 1e-4
# retarget --scans --hold-static: where nothing moves the scan stays, elsewhere it is the plain transfer
scan, plain, rh = verts(sys.argv[2]), verts(t + '/rts/fitid_other.ply'), verts(t + '/rth/fitid_other.ply')
assert max(abs(rh[i][k] - scan[i][k]) for i in still for k in range(3)) < 1e-5
free = [i for i in range(len(s)) if w[i] == 1]
assert len(free) > 100 and max(abs(rh[i][k] - plain[i][k]) for i in free for k in range(3)) < 1e-3
j = json.load(open(t + '/swh.json'))
assert j['static_move_mm'] > 1e-4 and j['held_static_move_mm'] < 1e-6 and j['held_swap_mean_mm'] > 0, j
assert abs(j['static_threshold'] - tau) < 1e-9, j
PY3
/usr/bin/python3 - "$tmp/dis.safetensors" "$tmp/dis_nos.safetensors" <<'PY3'
import json, struct, sys
d = open(sys.argv[1], 'rb').read()
n = struct.unpack('<Q', d[:8])[0]
h = json.loads(d[8:8 + n])
del h['statistics.expression_support']
data, at = b'', 0
for k in sorted((k for k in h if k != '__metadata__'), key=lambda k: h[k]['data_offsets'][0]):
    a, b = h[k]['data_offsets']
    data += d[8 + n + a:8 + n + b]
    h[k]['data_offsets'] = [at, at + b - a]
    at += b - a
head = json.dumps(h).encode()
head += b' ' * (-len(head) % 8)
open(sys.argv[2], 'wb').write(struct.pack('<Q', len(head)) + head + data)
PY3
expect_error "has no expression support" "$tmp/hs1" -- "$st" decode --model "$tmp/dis_nos.safetensors" \
  --code "$tmp/dis.json" --blendweights "$tmp/bw.json" --hold-static --topology "$tmp/ict/neutral.ply" \
  --out "$tmp/hs1.ply"
expect_error "--hold-static holds what --blendweights changes" "$tmp/hs2" -- "$st" decode \
  --model "$tmp/dis.safetensors" --code "$tmp/dis.json" --hold-static --topology "$tmp/ict/neutral.ply" \
  --out "$tmp/hs2.ply"
expect_error "--static-threshold is for --hold-static" "$tmp/hs3" -- "$st" decode --model "$tmp/dis.safetensors" \
  --code "$tmp/dis.json" --blendweights "$tmp/bw.json" --static-threshold 1 --topology "$tmp/ict/neutral.ply" \
  --out "$tmp/hs3.ply"
expect_error "--static-threshold must be positive" "$tmp/hs4" -- "$st" retarget --model "$tmp/dis.safetensors" \
  --frames "$tmp/frames2.json" --targets "$tmp/fitid.json" --topology "$tmp/ict/neutral.ply" --out-dir "$tmp/hs4" \
  --hold-static --static-threshold -1
expect_error "--static-threshold goes with --swap-expressions" "" -- "$st" evaluate --model "$tmp/dis.safetensors" \
  --manifest "$tmp/ict/manifest.json" --static-threshold 1
expect_error "--static-threshold: the model has no expression support" "$tmp/hs7" -- "$st" evaluate \
  --model "$tmp/dis_nos.safetensors" --manifest "$tmp/ict/manifest.json" --split val --swap-expressions \
  --static-threshold 1 --json "$tmp/hs7.json"
expect_error "expression-support needs a disentangled model" "$tmp/hs5" -- "$st" expression-support \
  --model "$tmp/t.safetensors" --manifest "$tmp/ict/manifest.json" --out "$tmp/hs5.safetensors"
expect_error "no subject has two scans in split 'test'" "$tmp/hs6" -- "$st" expression-support \
  --model "$tmp/dis.safetensors" --manifest "$tmp/ict/manifest.json" --split test --out "$tmp/hs6.safetensors"
"$st" mask --mesh "$tmp/ict/neutral.ply" --keep "x>0" --out "$tmp/half.txt" 2>/dev/null
"$st" interpolate --model "$tmp/dis.safetensors" --from "$tmp/dis.json" --to "$tmp/dis2.json" --steps 2 \
  --part expression --mask "$tmp/half.txt" --topology "$tmp/ict/neutral.ply" --out-dir "$tmp/ipm" 2>/dev/null &&
  [ -s "$tmp/ipm/interp_001.ply" ] && ok || bad "interpolate --mask"
expect_error "needs a disentangled model" "$tmp/ipx" -- "$st" interpolate --model "$tmp/t.safetensors" \
  --from "$tmp/dis.json" --to "$tmp/dis.json" --steps 2 --part identity --topology "$tmp/ict/neutral.ply" \
  --out-dir "$tmp/ipx"
name="$(/usr/bin/python3 -c "import json; print(sorted(json.load(open('$tmp/bw.json'))['blendweights'])[0])")"
echo "{\"frames\": {\"f0\": {\"$name\": \"wide\"}}}" >"$tmp/frames_bad.json"
expect_error "frames_bad.json: frame 'f0': blend weight '$name' is not a finite number" "$tmp/rtx" -- \
  "$st" retarget --model "$tmp/dis.safetensors" --frames "$tmp/frames_bad.json" --targets "$tmp/dis.json" \
  --topology "$tmp/ict/neutral.ply" --out-dir "$tmp/rtx"
echo '{"notAShape": 1}' >"$tmp/bw2.json"
expect_error "blend weight 'notAShape' is not one of the model's" "$tmp/dd2" -- "$st" decode \
  --model "$tmp/dis.safetensors" --code "$tmp/dis.json" --blendweights "$tmp/bw2.json" \
  --topology "$tmp/ict/neutral.ply" --out "$tmp/dd2.ply"
expect_error "needs a disentangled model" "$tmp/dd3" -- "$st" decode --model "$tmp/t.safetensors" \
  --code "$tmp/dis.json" --blendweights "$tmp/bw.json" --topology "$tmp/ict/neutral.ply" --out "$tmp/dd3.ply"
expect_error "needs a disentangled model" "" -- "$st" evaluate --model "$tmp/t.safetensors" \
  --manifest "$tmp/ict/manifest.json" --swap-expressions
expect_error "needs a disentangled model" "$tmp/fx.json" -- "$st" fit --model "$tmp/t.safetensors" \
  --target "$(ls "$tmp/ict/scans"/*.ply | head -1)" --blendweights "$tmp/bw.json" --out "$tmp/fx.json"
expect_error "--disentangle needs --batch of at least 2" "$tmp/t6" -- "$st" train --data "$tmp/store" \
  --out "$tmp/t6.safetensors" --disentangle --batch 1
expect_error "--split must be" "$tmp/e2" -- "$st" evaluate --model "$tmp/t.safetensors" \
  --manifest "$tmp/ict/manifest.json" --split dev --json "$tmp/e2.json"
# Ctrl-C: the run stops after the step in progress, checkpoints, writes no model, exits 130; --resume finishes it
"${train[@]}" --out "$tmp/int.safetensors" --steps 100000 --checkpoint-dir "$tmp/ck" --checkpoint-every 1000 \
  2>"$tmp/int.err" &
pid=$!
for _ in $(seq 200); do grep -q "^step 1/" "$tmp/int.err" 2>/dev/null && break; sleep 0.05; done
kill -INT $pid
wait $pid
rc=$?
[ $rc = 130 ] && ok || bad "interrupted train exited $rc, not 130"
[ ! -e "$tmp/int.safetensors" ] && ok || bad "interrupted train wrote its model"
ls "$tmp/ck"/step-*.safetensors >/dev/null 2>&1 && ok || bad "interrupted train left no checkpoint"
grep -q "interrupted after step" "$tmp/int.err" && ok || bad "no interruption message"
last=$(ls "$tmp/ck" | sed -n 's/step-0*\([0-9]*\).safetensors/\1/p' | sort -n | tail -1)
"${train[@]}" --out "$tmp/int.safetensors" --steps $((last + 2)) --checkpoint-dir "$tmp/ck" --checkpoint-every 1000 \
  --resume 2>"$tmp/res.err" && ok || bad "resume after Ctrl-C"
grep -q "resuming from .*step-0*$last.safetensors at step $last" "$tmp/res.err" && ok || bad "resume message"

# the applications, on the model trained above (t.safetensors: 8-d codes, 1 decoder block)
tm="$tmp/t.safetensors"
scan="$(ls "$tmp/ict/scans"/*.ply | head -1)"
scan2="$(ls "$tmp/ict/scans"/*.ply | sed -n 2p)"
"$st" encode --model "$tm" --mesh "$scan" --out "$tmp/a.json" 2>/dev/null && ok || bad "encode a"
"$st" encode --model "$tm" --mesh "$scan2" --out "$tmp/b.json" 2>/dev/null && ok || bad "encode b"
"$st" encode --model "$tm" --mesh "$scan" --landmarks "$data/landmarks68.txt" --out "$tmp/lm.json" 2>&1 |
  grep -q "68 landmark vertices" && ok || bad "encode --landmarks"
"$st" encode --model "$tm" --mesh "$scan" --markers 160 --out "$tmp/mk.json" 2>&1 | grep -q "160 markers" &&
  ok || bad "encode --markers"
"$st" encode --model "$tm" --mesh "$scan" --points 100 --out "$tmp/p100.json" 2>&1 | grep -q "^encode: 100 " &&
  ok || bad "encode --points"
"$st" mask --mesh "$data/neutral.ply" --keep "x>0" --out "$tmp/right.txt" 2>/dev/null && ok || bad "mask"
[ "$(grep -vc '^#' "$tmp/right.txt")" -gt 1000 ] && ok || bad "mask kept too few vertices"
expect_error "cannot read 'q>0'" "$tmp/m2" -- "$st" mask --mesh "$data/neutral.ply" --keep "q>0" --out "$tmp/m2.txt"
"$st" encode --model "$tm" --mesh "$scan" --mask "$tmp/right.txt" --out "$tmp/half.json" 2>/dev/null &&
  ok || bad "encode --mask"
"$st" fit --model "$tm" --target "$scan" --out "$tmp/fit.json" --decoded "$tmp/fit.ply" --iterations 15 \
  --log-json "$tmp/fit.jsonl" 2>/dev/null | grep -q "fit: mean error" && ok || bad "fit"
[ "$(wc -l <"$tmp/fit.jsonl")" = 16 ] && ok || bad "fit --log-json has $(wc -l <"$tmp/fit.jsonl") lines, not 16"
[ -s "$tmp/fit.ply" ] && ok || bad "fit --decoded"
echo "{\"regions\": {\"right\": [$(grep -v '^#' "$tmp/right.txt" | paste -sd,)]}}" >"$tmp/regions.json"
"$st" fit --model "$tm" --target "$scan" --out "$tmp/fitr.json" --iterations 5 --regions "$tmp/regions.json" >/dev/null \
  2>/dev/null && ok || bad "fit --regions"
grep -q '"right"' "$tmp/fitr.json" && grep -q '"rest"' "$tmp/fitr.json" && ok || bad "region codes not named"
"$st" decode --model "$tm" --code "$tmp/fitr.json" --regions "$tmp/regions.json" --topology "$data/neutral.ply" \
  --out "$tmp/dr.ply" 2>/dev/null && ok || bad "decode --regions"
"$st" decode --model "$tm" --code "$tmp/a.json" --local-code "$tmp/b.json" --local-mask "$tmp/right.txt" \
  --topology "$data/neutral.ply" --out "$tmp/dl.ply" 2>/dev/null && ok || bad "decode --local-code"
"$st" decode --model "$tm" --code "$tmp/a.json" --mask "$tmp/right.txt" --topology "$data/neutral.ply" \
  --out "$tmp/dm.ply" 2>/dev/null && ok || bad "decode --mask"
[ "$(head -c 300 "$tmp/dm.ply" | grep -a -c "element vertex $(grep -vc '^#' "$tmp/right.txt")")" = 1 ] &&
  ok || bad "decode --mask: wrong vertex count"
"$st" decode --model "$tm" --code "$tmp/a.json" --context-size 2000 --topology "$data/neutral.ply" \
  --out "$tmp/dg.ply" 2>/dev/null && ok || bad "decode --context-size"
"$st" interpolate --model "$tm" --from "$tmp/a.json" --to "$tmp/b.json" --steps 4 --topology "$data/neutral.ply" \
  --out-dir "$tmp/interp" 2>/dev/null && ok || bad "interpolate"
[ "$(ls "$tmp/interp"/interp_*.ply | wc -l)" = 4 ] && [ -s "$tmp/interp/codes.json" ] && ok || bad "interpolate files"
"$st" decode --model "$tm" --code "$tmp/a.json" --topology "$data/neutral.ply" --out "$tmp/da.ply" 2>/dev/null
cmp -s "$tmp/da.ply" "$tmp/interp/interp_000.ply" && ok || bad "interpolation start differs from decode of A"
"$st" sample --model "$tm" --count 3 --seed 2 --topology "$data/neutral.ply" --out-dir "$tmp/samples" --format obj \
  2>/dev/null && ok || bad "sample"
[ "$(ls "$tmp/samples"/sample_*.obj | wc -l)" = 3 ] && ok || bad "sample files"
expect_error "holds no code distribution" "$tmp/s2" -- "$st" sample --model "$m" --count 2 \
  --topology "$data/neutral.ply" --out-dir "$tmp/s2"
"$st" code-distribution --model "$m" --manifest "$tmp/ict/manifest.json" --out "$tmp/md.safetensors" 2>/dev/null &&
  ok || bad "code-distribution"
"$st" sample --model "$tmp/md.safetensors" --count 1 --topology "$data/neutral.ply" --out-dir "$tmp/s3" 2>/dev/null &&
  ok || bad "sample after code-distribution"
"$st" mix --model "$tm" --block-codes "$tmp/a.json" --topology "$data/neutral.ply" --out "$tmp/mix.ply" 2>/dev/null &&
  ok || bad "mix"
cmp -s "$tmp/da.ply" "$tmp/mix.ply" && ok || bad "mix with one code differs from decode"
expect_error "2 codes for 1 decoder blocks" "$tmp/mix2" -- "$st" mix --model "$tm" \
  --block-codes "$tmp/a.json,$tmp/b.json" --topology "$data/neutral.ply" --out "$tmp/mix2.ply"
/usr/bin/python3 - "$tmp/a.json" "$tmp/b.json" "$tmp/batch.json" "$tmp/badname.json" <<'PY3'
import json, sys
a = json.load(open(sys.argv[1]))["code"]; b = json.load(open(sys.argv[2]))["code"]
json.dump({"codes": {"frame_0000": a, "frame_0001": b, "frame_0002": a}}, open(sys.argv[3], "w"))
json.dump({"codes": {"ok": a, "../evil": b}}, open(sys.argv[4], "w"))
PY3
"$st" decode-batch --model "$tm" --codes "$tmp/batch.json" --topology "$data/neutral.ply" --out-dir "$tmp/batch" \
  2>/dev/null && ok || bad "decode-batch"
cmp -s "$tmp/da.ply" "$tmp/batch/frame_0000.ply" && cmp -s "$tmp/da.ply" "$tmp/batch/frame_0002.ply" &&
  ok || bad "decode-batch differs from decode"
expect_error "'../evil' cannot be a file name" "$tmp/batch2" -- "$st" decode-batch --model "$tm" \
  --codes "$tmp/badname.json" --topology "$data/neutral.ply" --out-dir "$tmp/batch2"
"$st" evaluate --model "$tm" --manifest "$tmp/ict/manifest.json" --split val --mask "$tmp/right.txt" --fit 3 \
  --landmarks "$data/landmarks68.txt" 2>/dev/null >/dev/null && bad "evaluate accepted --mask with --landmarks" || ok
"$st" evaluate --model "$tm" --manifest "$tmp/ict/manifest.json" --split val --mask "$tmp/right.txt" --fit 3 \
  --limit 2 --json "$tmp/ev.json" 2>/dev/null | grep -q "masked-in (visible) vertices mean" && ok || bad "evaluate --mask"
grep -q '"visible_mean_mm"' "$tmp/ev.json" && grep -q '"fit_seconds_per_scan"' "$tmp/ev.json" && grep -q '"scans": 2' \
  "$tmp/ev.json" && ok || bad "evaluate --mask --fit --limit JSON"
"$st" evaluate --model "$tm" --manifest "$tmp/ict/manifest.json" --split val --markers 50 --context-size 3000 \
  2>/dev/null | grep -q "50 encoder points" && ok || bad "evaluate --markers --context-size"
# decoded offsets as displacement EXRs over the bundled UV layout: one file per UDIM tile
"$st" export-offsets --model "$tm" --code "$tmp/a.json" --uv-mesh "$data/neutral_uv.obj" --out "$tmp/disp" \
  --resolution 32 2>/dev/null >/dev/null && ok || bad "export-offsets"
[ -s "$tmp/disp.1001.exr" ] && [ -s "$tmp/disp.1002.exr" ] && ok || bad "export-offsets: UDIM files missing"
# the map set: the scalar map (Y) and the coverage (Y) beside the vector one (R, G, B), the base they
# displace; the header has the namespaced attributes and no absolute path
[ -s "$tmp/disp.disp.1001.exr" ] && [ -s "$tmp/disp.disp.1002.exr" ] && [ -s "$tmp/disp.mask.1001.exr" ] &&
  [ -s "$tmp/disp.base.obj" ] && grep -aq "shapeTransformer:midlevel" "$tmp/disp.1001.exr" && ! grep -aq "$tmp" "$tmp/disp.1001.exr" && ok ||
  bad "export-offsets: the scalar maps, the base or the header"
# the vector map applied to the base (displace --vector, as a DCC's vector displacement) is decode on the base,
# with a midlevel taken off again; the texels decoded as their own set are farther from it
"$st" decode --model "$tm" --code "$tmp/a.json" --topology "$tmp/disp.base.obj" --out "$tmp/dbase.obj" 2>/dev/null &&
  "$st" export-offsets --model "$tm" --code "$tmp/a.json" --uv-mesh "$data/neutral_uv.obj" --out "$tmp/dm" \
    --resolution 256 --midlevel 40 >/dev/null 2>&1 &&
  "$st" export-offsets --model "$tm" --code "$tmp/a.json" --uv-mesh "$data/neutral_uv.obj" --out "$tmp/dmt" \
    --resolution 256 --texel-context >/dev/null 2>&1 &&
  "$st" displace --mesh "$tmp/dm.base.obj" --maps "$tmp/dm" --vector --out "$tmp/dmv.obj" 2>/dev/null &&
  "$st" displace --mesh "$tmp/dm.base.obj" --maps "$tmp/dmt" --vector --out "$tmp/dmtv.obj" 2>/dev/null &&
  "$st" displace --mesh "$tmp/dm.base.obj" --maps "$tmp/dm" --out "$tmp/dmn.obj" 2>/dev/null &&
  /usr/bin/python3 -c "import numpy as np
v = lambda p: np.array([[float(x) for x in l.split()[1:4]] for l in open(p) if l.startswith('v ')])
d, base = v('$tmp/dbase.obj'), v('$tmp/dm.base.obj')
e, et = (np.linalg.norm(v(f) - d, axis=1).mean() for f in ('$tmp/dmv.obj', '$tmp/dmtv.obj'))
scale = np.linalg.norm(d - base, axis=1).mean()
n = np.linalg.norm(v('$tmp/dmn.obj') - base, axis=1).mean()  # the scalar map moves the base too
assert e < 0.02 * scale and e < 0.5 * et and n > 0.1 * scale, (e, et, scale, n)" && ok ||
  bad "export-offsets: the map applied to its base is not decode on it"
expect_error "exclude each other" "$tmp/dmx" -- "$st" export-offsets --model "$tm" --code "$tmp/a.json" \
  --uv-mesh "$data/neutral_uv.obj" --out "$tmp/dmx" --texel-context --context-mesh "$data/neutral.ply"
expect_error "--midlevel must be a finite number" "$tmp/dmy" -- "$st" export-offsets --model "$tm" \
  --code "$tmp/a.json" --uv-mesh "$data/neutral_uv.obj" --out "$tmp/dmy" --midlevel nan
# decode --context-mesh: a crop decoded against the whole topology keeps the whole decode's offsets
"$st" mask --mesh "$data/neutral.ply" --keep "x>0" --out "$tmp/crop.txt" 2>/dev/null &&
  "$st" decode --model "$tm" --code "$tmp/a.json" --topology "$data/neutral.ply" --out "$tmp/full.obj" 2>/dev/null &&
  "$st" decode --model "$tm" --code "$tmp/a.json" --topology "$data/neutral.ply" --mask "$tmp/crop.txt" \
    --context-mesh "$data/neutral.ply" --out "$tmp/cropc.obj" 2>/dev/null &&
  "$st" decode --model "$tm" --code "$tmp/a.json" --topology "$data/neutral.ply" --mask "$tmp/crop.txt" \
    --out "$tmp/crop.obj" 2>/dev/null && /usr/bin/python3 -c "import numpy as np
v = lambda p: np.array([[float(x) for x in l.split()[1:4]] for l in open(p) if l.startswith('v ')])
keep = [int(l) for l in open('$tmp/crop.txt') if l.strip() and not l.startswith('#')]
full = v('$tmp/full.obj')[keep]
a, b = (np.abs(v(f) - full).max() for f in ('$tmp/cropc.obj', '$tmp/crop.obj'))
assert a < 1e-4 and b > 10 * a, (a, b)" && ok || bad "decode --context-mesh on a crop"
expect_error "DWA is lossy" "$tmp/dwa" -- "$st" export-offsets --model "$tm" --code "$tmp/a.json" \
  --uv-mesh "$data/neutral_uv.obj" --out "$tmp/dwa" --compression dwa
expect_error "the UV mesh must be in the canonical topology" "$tmp/tri" -- "$st" export-offsets --model "$tm" \
  --code "$tmp/a.json" --uv-mesh "$root/tests/assets/triangle.ply" --out "$tmp/tri"
/usr/bin/python3 -c "import sys
lines = open('$data/neutral_uv.obj').read().splitlines()
i = next(k for k, l in enumerate(lines) if l.startswith('f '))
c = lines[i].split()
lines[i] = ' '.join(c[:3] + ['7/' + c[3].split('/')[1]])  # the first face's last corner on another vertex
open('$tmp/otherfaces.obj', 'w').write(chr(10).join(lines) + chr(10))"
expect_error "its faces are not the canonical's" "$tmp/of" -- "$st" export-offsets --model "$tm" --code "$tmp/a.json" \
  --uv-mesh "$tmp/otherfaces.obj" --out "$tmp/of"
expect_error "no texture coordinates" "$tmp/nouv" -- "$st" export-offsets --model "$tm" --code "$tmp/a.json" \
  --uv-mesh "$data/neutral.ply" --out "$tmp/nouv"
# bake: a decoded face (the model and a code on the neutral's vertices) onto the bundled UV layout
"$st" bake --base "$data/neutral_uv.obj" --dense "$data/neutral.ply" --model "$tm" --code "$tmp/a.json" \
  --out "$tmp/bake" --resolution 32 --space object 2>"$tmp/bake.err" >/dev/null && ok || bad "bake"
[ -s "$tmp/bake.1001.exr" ] && [ -s "$tmp/bake.1002.exr" ] && grep -q "missed" "$tmp/bake.err" && ok ||
  bad "bake: files or summary missing"
# the bake's set: R, G, B, the scalar (Y) and the coverage (Y); a midlevel is taken off again by displace
[ -s "$tmp/bake.disp.1001.exr" ] && [ -s "$tmp/bake.mask.1002.exr" ] &&
  "$st" bake --base "$data/neutral_uv.obj" --dense "$data/neutral.ply" --model "$tm" --code "$tmp/a.json" \
    --out "$tmp/bakem" --resolution 32 --space object --midlevel 25 >/dev/null 2>&1 &&
  "$st" displace --mesh "$data/neutral_uv.obj" --maps "$tmp/bake" --vector --out "$tmp/bv.obj" 2>/dev/null &&
  "$st" displace --mesh "$data/neutral_uv.obj" --maps "$tmp/bakem" --vector --out "$tmp/bvm.obj" 2>/dev/null &&
  /usr/bin/python3 -c "import numpy as np
v = lambda p: np.array([[float(x) for x in l.split()[1:4]] for l in open(p) if l.startswith('v ')])
a, b, base = v('$tmp/bv.obj'), v('$tmp/bvm.obj'), v('$data/neutral_uv.obj')
assert np.abs(a - b).max() < 1e-4 and np.abs(a - base).max() > 1e-3, (np.abs(a - b).max(), np.abs(a - base).max())" &&
  ok || bad "bake: the map set or --midlevel"
"$st" bake --base "$data/neutral_uv.obj" --dense "$data/neutral.ply" --out "$tmp/bt" --resolution 16 >/dev/null 2>&1
expect_error "reads object space" "$tmp/bvt" -- "$st" displace --mesh "$data/neutral_uv.obj" --maps "$tmp/bt" \
  --vector --out "$tmp/bvt.obj"
# displace the base by the baked map: the round trip lands near the decoded face
"$st" displace --mesh "$data/neutral_uv.obj" --maps "$tmp/bake" --out "$tmp/displaced.ply" 2>/dev/null &&
  ok || bad "displace"
# the same on the base subdivided twice: 16 times the triangles, and the baked seconds reported
"$st" displace --mesh "$data/neutral_uv.obj" --maps "$tmp/bake" --out "$tmp/displaced2.ply" --subdivide 2 \
  2>"$tmp/dsub.err" && grep -q "$((16 * $(grep -c '^f ' "$data/neutral_uv.obj"))) triangles" "$tmp/dsub.err" &&
  grep -q "bake: seconds: read" "$tmp/bake.err" && ok || bad "displace --subdivide 2"
expect_error "--subdivide must be in 0..8" "$tmp/dp3" -- "$st" displace --mesh "$data/neutral_uv.obj" \
  --maps "$tmp/bake" --out "$tmp/dp3.ply" --subdivide 9
expect_error "no tile found" "$tmp/dp2" -- "$st" displace --mesh "$data/neutral_uv.obj" --maps "$tmp/nomaps" \
  --out "$tmp/dp2.ply"
expect_error "has no faces" "$tmp/bk2" -- "$st" bake --base "$data/neutral_uv.obj" \
  --dense "$data/identity/identity003.ply" --out "$tmp/bk2"
expect_error "no ray from the base hit it" "$tmp/bk3" -- "$st" bake --base "$data/neutral_uv.obj" \
  --dense "$tmp/shifted.ply" --out "$tmp/bk3" --resolution 16 --search-distance 1
expect_error "--tangent-order must be tbn or tnb" "$tmp/bk5" -- "$st" bake --base "$data/neutral_uv.obj" \
  --dense "$data/neutral.ply" --out "$tmp/bk5" --tangent-order nbt
expect_error "--tangent-order needs --space tangent" "$tmp/bk6" -- "$st" bake --base "$data/neutral_uv.obj" \
  --dense "$data/neutral.ply" --out "$tmp/bk6" --space object --tangent-order tnb
expect_error "--space must be tangent or object" "$tmp/bk4" -- "$st" bake --base "$data/neutral_uv.obj" \
  --dense "$data/neutral.ply" --out "$tmp/bk4" --space world
# evaluate-surface: a decode against a (vertices-only) scan given its faces, both ways, with pictures
"$st" evaluate-surface --mesh "$tmp/da.ply" --reference "$scan" --reference-faces "$data/neutral.ply" \
  --out-ply "$tmp/err.ply" --png "$tmp/err.png" --json "$tmp/es.json" --size 64 2>/dev/null |
  grep -q "symmetric mean" && ok || bad "evaluate-surface"
[ -s "$tmp/err.ply" ] && [ "$(head -c 8 "$tmp/err.png" | od -An -c | tr -d ' ')" = '211PNG\r\n032\n' ] &&
  grep -q '"miss_fraction"' "$tmp/es.json" && ok || bad "evaluate-surface outputs"
expect_error "give --reference-faces" "$tmp/es2" -- "$st" evaluate-surface --mesh "$tmp/da.ply" --reference "$scan" \
  --json "$tmp/es2.json"
expect_error "--format must be ply or obj" "$tmp/batch3" -- "$st" decode-batch --model "$tm" \
  --codes "$tmp/batch.json" --topology "$data/neutral.ply" --out-dir "$tmp/batch3" --format stl

# option conflicts are found before any file is read (here: the files do not exist)
expect_error "--local-prior goes with --per-vertex or --regions" "$tmp/lp.json" -- "$st" fit --model "$tmp/none.safetensors" \
  --target "$tmp/none.ply" --out "$tmp/lp.json" --local-prior 1
expect_error "--error-map needs the canonical vertices (not --resample)" "" -- "$st" evaluate \
  --model "$tmp/none.safetensors" --manifest "$tmp/none.json" --error-map "$tmp/em2" --resample subdivide
# the library names its parameters as members; the command line as its flags, renamed ones included
expect_error "--count must be at least 1" "$tmp/da0" -- "$st" synth dense-actor --out "$tmp/da0" --count 0
expect_error "--lr must be positive" "$tmp/lr0" -- "${train[@]}" --out "$tmp/lr0.safetensors" --lr 0
# docs/CLI.md is the flag table's Markdown
if "$st" help --markdown | diff -q - "$root/docs/CLI.md" >/dev/null; then ok; else
  bad "docs/CLI.md differs from 'shape-transformer help --markdown' (regenerate it: build/shape-transformer help --markdown > docs/CLI.md)"
fi
echo "$pass passed, $fail failed"
[ $fail -eq 0 ]

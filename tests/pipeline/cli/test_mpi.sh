#!/usr/bin/env bash
# train, decode-batch and sample under mpirun (docs/CLUSTER.md) on this machine:
# the same weights and files for 1, 2, 3 and 4 ranks as for one process, resume
# with another rank count, a killed rank ending the job, the batch system's stop
# signal, and the errors. Usage: test_mpi.sh SHAPE_TRANSFORMER_BINARY MPIEXEC
set -uo pipefail
st="$1"
mpiexec="$2"
# Under ASan (scripts/test's second pass) memory errors are still caught, but not leaks:
# Open MPI's plug-ins leave allocations at MPI_Finalize that LeakSanitizer reports from
# unloaded modules (no name to suppress). The rest of the suite checks the project's leaks.
export ASAN_OPTIONS="${ASAN_OPTIONS:+$ASAN_OPTIONS:}detect_leaks=0"
tmp="$(mktemp -d)"
trap '[ -n "${KEEP:-}" ] || rm -rf "$tmp"' EXIT; echo "tmp $tmp"
fails=0
bad() {
  echo "FAIL: $*"
  fails=$((fails + 1))
}
# one machine, loopback only: no remote launch agent (ssh) needed, shared memory
# without the kernel's cross-memory attach (refused in many containers), TCP on lo
mpi=("$mpiexec" --allow-run-as-root --oversubscribe --mca plm isolated --mca btl self,vader,tcp
  --mca btl_tcp_if_include lo --mca btl_vader_single_copy_mechanism none)
on() {  # on N COMMAND...: COMMAND across N ranks
  local n="$1"
  shift
  "${mpi[@]}" -np "$n" "$@"
}

"$st" synth ict --out "$tmp/ict" --count 16 --per-subject 4 --val-count 4 --seed 1 2>/dev/null || bad "synth ict"
"$st" prepare --manifest "$tmp/ict/manifest.json" --out "$tmp/store" 2>/dev/null || bad "prepare"
echo '{"width": 16, "heads": 2, "encoder_blocks": 1, "decoder_blocks": 1, "mlp_ratio": 2, "code_size": 8}' \
  >"$tmp/tiny.json"
train=(train --data "$tmp/store" --config "$tmp/tiny.json" --encoder-samples 200 --decoder-points 300
  --val-every 4 --seed 3)

# --- the same weights for any rank count: one process with G gradient groups against 1-4 ranks
# (3 ranks over 4 groups: an uneven split), for each kind of step
same_weights() {  # same_weights NAME RANKS... -- TRAIN OPTIONS
  local name="$1" ranks=()
  shift
  while [ "$1" != "--" ]; do
    ranks+=("$1")
    shift
  done
  shift
  "$st" "${train[@]}" "$@" --out "$tmp/$name.1p.safetensors" 2>/dev/null || {
    bad "$name: one process"
    return
  }
  for n in "${ranks[@]}"; do
    if ! on "$n" "$st" "${train[@]}" "$@" --out "$tmp/$name.$n.safetensors" 2>"$tmp/$name.$n.err"; then
      bad "$name: $n ranks failed: $(grep -m1 error "$tmp/$name.$n.err")"
      continue
    fi
    cmp -s "$tmp/$name.1p.safetensors" "$tmp/$name.$n.safetensors" || bad "$name: $n ranks give other weights"
  done
}
# (ST_TEST_QUICK, scripts/test's sanitizer pass: one uneven split per kind of step)
if [ -n "${ST_TEST_QUICK:-}" ]; then
  same_weights plain 3 -- --batch 8 --steps 8 --gradient-groups 4
  same_weights linear 2 -- --batch 6 --steps 6 --gradient-groups 6 --linear 4
  same_weights disentangled 3 -- --batch 8 --steps 6 --disentangle --expression-delta 0.5 --augment-blend 0.5
  same_weights table 3 -- --batch 8 --steps 6 --code-table
else
  same_weights plain 1 2 3 4 -- --batch 8 --steps 8 --gradient-groups 4
  same_weights linear 2 3 -- --batch 6 --steps 6 --gradient-groups 6 --linear 4
  same_weights sampling 2 3 -- --batch 6 --steps 6 --gradient-groups 3 --vary-sampling --augment-blend 0.5
  # the disentangled and code-table steps use 8 groups in one process already: mpirun needs no flag
  same_weights disentangled 2 3 -- --batch 8 --steps 6 --disentangle --expression-delta 0.5 --augment-blend 0.5
  same_weights table 2 4 -- --batch 8 --steps 6 --code-table
fi
# under mpirun the default is 8 groups, whatever the rank count
"$st" "${train[@]}" --batch 8 --steps 6 --gradient-groups 8 --out "$tmp/g8.safetensors" 2>/dev/null || bad "g8"
on 2 "$st" "${train[@]}" --batch 8 --steps 6 --out "$tmp/default.2.safetensors" 2>"$tmp/default.err" ||
  bad "2 ranks, default groups"
cmp -s "$tmp/g8.safetensors" "$tmp/default.2.safetensors" || bad "mpirun's default is not 8 gradient groups"
grep -q "8 gradient groups over 2 ranks" "$tmp/default.err" || bad "train does not say how the step is split"
# one process without --gradient-groups: its automatic groups (4 here), the same run to float rounding
"$st" "${train[@]}" --batch 8 --steps 6 --log-json "$tmp/plain.log" --out "$tmp/one.safetensors" 2>/dev/null
"$st" "${train[@]}" --batch 8 --steps 6 --gradient-groups 8 --log-json "$tmp/g8.log" --out "$tmp/g8b.safetensors" \
  2>/dev/null
a=$(grep -o '"loss":[^,]*' "$tmp/plain.log" | tail -1 | cut -d: -f2)
b=$(grep -o '"loss":[^,]*' "$tmp/g8.log" | tail -1 | cut -d: -f2)
awk -v a="$a" -v b="$b" 'BEGIN { d = a - b; if (d < 0) d = -d; exit !(a > 0 && d <= 1e-5 * a) }' ||
  bad "grouped and batched steps disagree beyond float rounding: loss $a against $b"
# only rank 0 writes the log: one line per validation, not one per rank
[ "$(grep -c '"val_mm"' "$tmp/g8.log")" = "$(grep -c '"val_mm"' "$tmp/plain.log")" ] || bad "log lines"

# --- checkpoints: written by rank 0; --resume with another rank count continues exactly
ck=(--batch 8 --gradient-groups 8 --checkpoint-every 5)
on 2 "$st" "${train[@]}" "${ck[@]}" --steps 10 --checkpoint-dir "$tmp/ck" --out "$tmp/half.safetensors" \
  2>/dev/null || bad "2 ranks, 10 steps"
[ -f "$tmp/ck/step-00000010.safetensors" ] || bad "no checkpoint of step 10"
on 3 "$st" "${train[@]}" "${ck[@]}" --steps 20 --checkpoint-dir "$tmp/ck" --resume --out "$tmp/resumed.safetensors" \
  2>"$tmp/resume.err" || bad "3 ranks resuming"
grep -q "resuming from .*step-00000010" "$tmp/resume.err" || bad "3 ranks did not resume from step 10"
"$st" "${train[@]}" "${ck[@]}" --steps 20 --out "$tmp/straight.safetensors" 2>/dev/null
cmp -s "$tmp/straight.safetensors" "$tmp/resumed.safetensors" || bad "2 ranks + resume on 3 differs from one run"

# (not in the sanitizer pass, ST_TEST_QUICK: the two runs below wait on endless runs, slow to
# start when instrumented; the Release pass runs them)
if [ -z "${ST_TEST_QUICK:-}" ]; then
# --- a rank that dies ends the job, naming it; the last checkpoint resumes
long=(train --data "$tmp/store" --config "$tmp/tiny.json" --encoder-samples 200 --decoder-points 300 --seed 3
  --batch 8 --gradient-groups 8 --checkpoint-every 20 --val-every 1000)
start_long() {  # start_long NAME: an endless run on 2 ranks in the background (mpirun's pid in $job),
  # returning once it wrote its first checkpoint (or after 30 s)
  "${mpi[@]}" -np 2 "$st" "${long[@]}" --steps 1000000 --checkpoint-dir "$tmp/ck-$1" --out "$tmp/$1.safetensors" \
    2>"$tmp/$1.err" &
  job=$!
  for _ in $(seq 300); do
    compgen -G "$tmp/ck-$1/step-*.safetensors" >/dev/null && break
    sleep 0.1
  done
}
start_long fault
victim=""
for c in $(pgrep -P "$job"); do
  tr '\0' '\n' <"/proc/$c/environ" 2>/dev/null | grep -qx 'OMPI_COMM_WORLD_RANK=1' && victim=$c
done
if [ -n "$victim" ]; then
  kill -9 "$victim"
  for _ in $(seq 300); do  # at most 30 s for the job to end
    kill -0 "$job" 2>/dev/null || break
    sleep 0.1
  done
  if kill -0 "$job" 2>/dev/null; then
    bad "the job did not end within 30 s of rank 1's death"
    kill -9 "$job"
  fi
  wait "$job" && bad "the job exited 0 after a rank died"
  grep -q "rank 1 .*exited on signal 9" "$tmp/fault.err" || bad "the message does not name rank 1: $(tail -3 "$tmp/fault.err")"
  [ -f "$tmp/fault.safetensors" ] && bad "a model was written by a job that failed"
  last=$(ls "$tmp/ck-fault" | tail -1)
  on 3 "$st" "${long[@]}" --steps $((10#${last:5:8} + 3)) --checkpoint-dir "$tmp/ck-fault" --resume \
    --out "$tmp/recovered.safetensors" 2>"$tmp/recover.err" || bad "resume after the fault"
  grep -q "resuming from .*$last" "$tmp/recover.err" || bad "the resume did not start from $last"
else
  bad "no rank 1 process found under mpirun"
  kill -9 "$job"
  wait "$job"
fi

# --- SIGUSR1 (forwarded by mpirun; what a batch system sends before the end of a job): the
# ranks stop after the same step, rank 0 checkpoints, exit status 130, no model
start_long stop
kill -USR1 "$job"
wait "$job"
rc=$?
[ "$rc" = 130 ] || bad "SIGUSR1: exit status $rc, not 130"
grep -q "interrupted after step" "$tmp/stop.err" || bad "SIGUSR1: no interruption line"
n=$(grep -o "interrupted after step [0-9]*" "$tmp/stop.err" | grep -o "[0-9]*$")
[ -n "$n" ] && [ -f "$tmp/ck-stop/step-$(printf %08d "$n").safetensors" ] || bad "SIGUSR1: no checkpoint of step $n"
[ -f "$tmp/stop.safetensors" ] && bad "SIGUSR1: a model was written"
fi

# --- batch decoding: the codes split over the ranks, the same files as one process
"$st" sample --model "$tmp/g8.safetensors" --count 7 --seed 2 --topology "$tmp/store/canonical.0.ply" \
  --out-dir "$tmp/s1" 2>/dev/null || bad "sample"
on 3 "$st" sample --model "$tmp/g8.safetensors" --count 7 --seed 2 --topology "$tmp/store/canonical.0.ply" \
  --out-dir "$tmp/s3" 2>/dev/null || bad "sample on 3 ranks"
diff -rq "$tmp/s1" "$tmp/s3" >/dev/null || bad "sample on 3 ranks writes other files"
for n in 2 4; do
  on "$n" "$st" decode-batch --model "$tmp/g8.safetensors" --codes "$tmp/s1/codes.json" \
    --topology "$tmp/store/canonical.0.ply" --out-dir "$tmp/d$n" 2>"$tmp/d$n.err" || bad "decode-batch on $n ranks"
  [ "$(ls "$tmp/d$n" | wc -l)" = 7 ] || bad "decode-batch on $n ranks: $(ls "$tmp/d$n" | wc -l) files, not 7"
  for f in "$tmp"/s1/*.ply; do
    cmp -s "$f" "$tmp/d$n/$(basename "$f")" || bad "decode-batch on $n ranks: $(basename "$f") differs"
  done
  [ "$(grep -c "7 meshes of" "$tmp/d$n.err")" = 1 ] || bad "decode-batch on $n ranks: not one summary line"
done

# --- errors: one line, exit status 2
on 2 "$st" "${train[@]}" --batch 8 --steps 2 --gradient-groups 1 --out "$tmp/x.safetensors" 2>"$tmp/e1.err"
[ $? = 2 ] && grep -q "gradient groups per step: give --gradient-groups 2" "$tmp/e1.err" ||
  bad "more ranks than gradient groups: $(grep -m1 error "$tmp/e1.err")"
on 3 "$st" "${train[@]}" --batch 2 --steps 2 --out "$tmp/x.safetensors" 2>"$tmp/e2.err"
[ $? = 2 ] && grep -q "raise --batch or start fewer ranks" "$tmp/e2.err" || bad "more ranks than scans"
on 2 "$st" evaluate --model "$tmp/g8.safetensors" --manifest "$tmp/ict/manifest.json" 2>"$tmp/e3.err"
[ $? = 2 ] && [ "$(grep -c "error: runs in one process" "$tmp/e3.err")" = 1 ] ||
  bad "a one-process command under mpirun: $(head -2 "$tmp/e3.err")"
on 2 "$st" decode-batch --model "$tmp/missing.safetensors" --codes "$tmp/s1/codes.json" \
  --topology "$tmp/store/canonical.0.ply" --out-dir "$tmp/dx" 2>"$tmp/e4.err"
[ $? = 2 ] && grep -q "rank [01]: decode-batch: error: .*missing.safetensors" "$tmp/e4.err" ||
  bad "a missing model under mpirun: $(grep -m1 error "$tmp/e4.err")"
# ranks that set up different runs (here another store on rank 1, by mpirun's MPMD form) are refused
"$st" synth ict --out "$tmp/ict2" --count 16 --per-subject 4 --val-count 4 --seed 2 2>/dev/null &&
  "$st" prepare --manifest "$tmp/ict2/manifest.json" --out "$tmp/store2" 2>/dev/null || bad "second store"
tail=(--config "$tmp/tiny.json" --encoder-samples 200 --decoder-points 300 --seed 3 --batch 8 --steps 2
  --out "$tmp/x.safetensors")
"${mpi[@]}" -np 1 "$st" train --data "$tmp/store" "${tail[@]}" : -np 1 "$st" train --data "$tmp/store2" "${tail[@]}" \
  2>"$tmp/e5.err"
[ $? = 2 ] && grep -q "rank 1 set up another run than rank 0" "$tmp/e5.err" ||
  bad "ranks with different stores: $(grep -m1 error "$tmp/e5.err")"
[ -f "$tmp/x.safetensors" ] && bad "a failed run wrote its model"

if [ "$fails" -ne 0 ]; then
  echo "$fails MPI check(s) failed"
  exit 1
fi
echo "all MPI checks passed"

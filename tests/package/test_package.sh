#!/usr/bin/env bash
# The installed package from outside the project: `cmake --install` into a fresh
# prefix, a separate CMake project built against it with find_package, and the
# installed executable run from there. Neither may read the source tree: the
# bundled data must come from PREFIX/share/shape-transformer.
# Usage: test_package.sh BUILD_DIR SOURCE_DIR
set -euo pipefail
build="$1"
src="$2"
work="$(mktemp -d)"
trap 'rm -rf "$work"' EXIT
prefix="$work/prefix"
fail() { echo "FAIL: $*" >&2; exit 1; }

cmake --install "$build" --prefix "$prefix" >/dev/null
for f in bin/shape-transformer lib/cmake/ShapeTransformer/ShapeTransformerConfig.cmake \
         include/shape-transformer/pipeline/train/train.h include/shape-transformer/geometry/projection.h \
         share/shape-transformer/ict-face/ict-face-model.safetensors; do
  [ -e "$prefix/$f" ] || fail "not installed: $f"
done
[ ! -e "$prefix/include/shape-transformer/pipeline/cli" ] || fail "the CLI's headers were installed"

unset ST_DATA_DIR
cmake -S "$src/tests/package" -B "$work/consumer" -DCMAKE_PREFIX_PATH="$prefix" -DCMAKE_BUILD_TYPE=Release \
  >"$work/configure.log" 2>&1 || { cat "$work/configure.log"; fail "configure against the package"; }
cmake --build "$work/consumer" -j2 >"$work/build.log" 2>&1 || { cat "$work/build.log"; fail "build against the package"; }
out="$("$work/consumer/consumer")" || fail "the consumer failed"
echo "$out"
grep -qx "data $prefix/share/shape-transformer" <<<"$out" || fail "the consumer did not use the installed data"

# The installed executable finds the installed data (there is no compiled-in path to the source tree).
"$prefix/bin/shape-transformer" synth ict --count 2 --out "$work/synth" >/dev/null 2>&1 ||
  fail "the installed shape-transformer could not synthesise from its data"
[ -s "$work/synth/manifest.json" ] || fail "synth ict wrote no manifest"
# ... and ST_DATA_DIR overrides it, with a one-line error when it holds no data.
set +e
msg="$(ST_DATA_DIR="$work/nowhere" "$prefix/bin/shape-transformer" synth ict --count 2 --out "$work/s2" 2>&1)"
rc=$?
set -e
[ "$rc" = 2 ] || fail "ST_DATA_DIR without data: exit $rc, expected 2 ($msg)"
grep -q "ST_DATA_DIR holds no ict-face" <<<"$msg" || fail "ST_DATA_DIR without data: '$msg'"
[ "$(wc -l <<<"$msg")" = 1 ] || fail "ST_DATA_DIR without data: more than one line: $msg"
[ ! -e "$work/s2/manifest.json" ] || fail "ST_DATA_DIR without data left a manifest"
echo "package: ok"

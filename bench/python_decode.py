#!/usr/bin/python3
"""Decoding many codes from Python against `decode-batch` on the same work
(docs/PERFORMANCE.md, "Python"): 32 codes on the model's canonical vertices.

  PYTHONPATH=build/python /usr/bin/python3 bench/python_decode.py --cli build/shape-transformer \
      [--model M] [--codes 32] [--repeats 3] [--out python_decode.json]

Without --model a fresh model of the default config on the bundled ICT face
(`init`) is used: timing depends only on the config and the point count. Every
figure is the best of --repeats runs. decode-batch's is the time it reports for
decoding and writing the meshes (its model load is not counted), and the Python
loops are timed the same way: decode alone, and decode plus write_mesh of a PLY.
"""
import argparse
import json
import os
import re
import subprocess
import tempfile
import time

import numpy as np

import shape_transformer as st


def best(f, repeats):
    times = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        f()
        times.append(time.perf_counter() - t0)
    return min(times)


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--cli", default="build/shape-transformer")
    ap.add_argument("--model")
    ap.add_argument("--codes", type=int, default=32)
    ap.add_argument("--repeats", type=int, default=3)
    ap.add_argument("--out")
    a = ap.parse_args()
    root = os.path.join(os.path.dirname(os.path.abspath(__file__)), "..")
    with tempfile.TemporaryDirectory() as d:
        model = a.model
        if model is None:
            model = os.path.join(d, "m.safetensors")
            subprocess.run([a.cli, "init", "--canonical", os.path.join(root, "data/ict-face/neutral.ply"),
                            "--out", model], check=True, capture_output=True)
        m = st.Model.load(model)
        p = np.ascontiguousarray(m.canonical_vertices)
        faces = np.ascontiguousarray(m.canonical_faces)
        codes = (0.1 * np.random.default_rng(0).standard_normal((a.codes, m.code_size))).astype(np.float32)
        with open(os.path.join(d, "codes.json"), "w") as f:
            json.dump({"codes": {f"c{i:03d}": c.tolist() for i, c in enumerate(codes)}}, f)
        topo = os.path.join(d, "topo.ply")
        st.write_mesh(topo, p, faces)

        def cli_run():
            r = subprocess.run([a.cli, "decode-batch", "--model", model, "--codes", os.path.join(d, "codes.json"),
                                "--topology", topo, "--out-dir", os.path.join(d, "cli")],
                               check=True, capture_output=True, text=True)
            return float(re.search(r"\(([0-9.]+) s\)\s*$", r.stderr.strip()).group(1))

        cli = min(cli_run() for _ in range(a.repeats))
        os.makedirs(os.path.join(d, "py"), exist_ok=True)

        def loop():
            for c in codes:
                m.decode(c, p)

        def loop_write():
            for i, c in enumerate(codes):
                st.write_mesh(os.path.join(d, "py", f"c{i:03d}.ply"), p + m.decode(c, p), faces)

        py_loop = best(loop, a.repeats)
        py_loop_write = best(loop_write, a.repeats)
        py_batched = best(lambda: m.decode(codes, p), a.repeats)
        # the same meshes either way
        same = all(np.array_equal(st.read_mesh(os.path.join(d, "cli", f"c{i:03d}.ply")).vertices,
                                  st.read_mesh(os.path.join(d, "py", f"c{i:03d}.ply")).vertices)
                   for i in range(a.codes))
    n = len(p) * a.codes
    result = {"codes": a.codes, "points": len(p), "config": {k: m.config[k] for k in ("width", "encoder_blocks",
                                                                                    "decoder_blocks", "code_size")},
              "decode_batch_s": cli, "python_loop_s": py_loop, "python_loop_write_s": py_loop_write,
              "python_batched_s": py_batched, "python_loop_write_over_decode_batch": py_loop_write / cli,
              "python_loop_points_per_s": n / py_loop, "same_meshes": same}
    text = json.dumps(result, indent=1)
    print(text)
    if a.out:
        with open(a.out, "w") as f:
            f.write(text + "\n")


if __name__ == "__main__":
    main()

#!/usr/bin/python3
"""shape_transformer from Python: load a model, encode a scan held in a numpy array,
decode it on another topology (a denser sampling of the surface), fit a code, and
plot the fit's error map (with matplotlib, when it is installed).

  PYTHONPATH=build/python /usr/bin/python3 examples/python/quickstart.py MODEL SCAN.ply [OUT_DIR]

SCAN.ply is a mesh in the model's canonical topology (e.g. one of `synth ict`'s scans).
"""
import os
import sys

import numpy as np

import shape_transformer as st

model_path, scan_path = sys.argv[1], sys.argv[2]
out_dir = sys.argv[3] if len(sys.argv) > 3 else "."
os.makedirs(out_dir, exist_ok=True)

m = st.Model.load(model_path)
print(m)

# Any loader will do: the encoder takes a (V, 3) array. Here the scan goes through a .npy file.
np.save(os.path.join(out_dir, "scan.npy"), st.read_mesh(scan_path).vertices)
scan = np.load(os.path.join(out_dir, "scan.npy"))
code = m.encode_mesh(scan)
print(f"code: {code.shape[0]} numbers, |code| = {np.linalg.norm(code):.3f}")

# Another topology: 50,000 random points on the canonical triangles (a point cloud
# denser than the mesh), decoded with the same code.
rng = np.random.default_rng(0)
tri = m.canonical_faces[rng.integers(0, len(m.canonical_faces), 50_000)]
w = rng.dirichlet(np.ones(3), 50_000).astype(np.float32)
points = np.einsum("nk,nkc->nc", w, m.canonical_vertices[tri])
dense = points + m.decode(code, points)
st.write_mesh(os.path.join(out_dir, "dense_points.ply"), dense)
print(f"decoded {len(points)} points on another topology -> {out_dir}/dense_points.ply")

# Fitting: the code that best reproduces the scan through the decoder.
fit = m.fit(scan, iterations=100)
p = m.canonical_vertices
encoded = np.linalg.norm(p + m.decode(code, p) - scan, axis=1)
fitted = np.linalg.norm(p + m.decode(fit.codes, p) - scan, axis=1)
print(f"mean error: encoder {encoded.mean():.4f} {m.units}, fit {fitted.mean():.4f} {m.units} "
      f"({fit.stages[0].iterations} iterations, {fit.seconds:.2f} s)")

try:
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
except ImportError:
    print("matplotlib is not installed: no error map picture (apt install python3-matplotlib)")
else:
    fig, ax = plt.subplots(figsize=(5, 5))
    s = ax.scatter(p[:, 0], p[:, 1], c=fitted, s=1, cmap="magma")
    fig.colorbar(s, label=f"fit error ({m.units})")
    ax.set_aspect("equal")
    ax.set_axis_off()
    fig.savefig(os.path.join(out_dir, "fit_error.png"), dpi=150, bbox_inches="tight")
    print(f"error map -> {out_dir}/fit_error.png")

#!/usr/bin/env python3
"""What a 64-d code can reach on ICT-bench: error floors from the generator itself.

ICT-bench faces are neutral + sum_k a_k I_k + sum_j b_j E_j with a ~ N(0,1)^100
clipped to [-3, 3] and each of the 57 b_j active with probability 0.1, U(0,1)
(docs/DATA.md). The coefficients are independent with equal variances, so the
population PCA of each part is the SVD of its mode matrix. This prints, as the
mean per-vertex Euclidean error in mm over fresh faces:

  - joint PCA-k: the best linear k-d code of the faces;
  - identity alone at rank k: the floor for a model that gives k code
    dimensions to the identity and recovers the expression exactly with the
    other 64 - k (an oracle no model can beat with a linear identity code);
  - the share of faces with at least m active expressions: with m code
    dimensions for the expression, those faces' expressions cannot all be
    recovered exactly (an m-sparse vector needs more than m numbers);
  - for train --disentangle, whose decoder is given the true blend weights:
    the floor of the expression swap for each identity_code_size (the
    identity alone at that rank; the expression's own error only adds to it).

Usage: bench/ict_bounds.py [data/ict-face/ict-face-model.safetensors] [faces]
"""
import json
import struct
import sys

import numpy as np


def load(path):
    with open(path, "rb") as f:
        (n,) = struct.unpack("<Q", f.read(8))
        header = json.loads(f.read(n))
        blob = f.read()
    kinds = {"F16": np.float16, "F32": np.float32, "I32": np.int32}
    out = {}
    for name, t in header.items():
        if name == "__metadata__":
            continue
        a, b = t["data_offsets"]
        out[name] = np.frombuffer(blob[a:b], dtype=kinds[t["dtype"]]).reshape(t["shape"])
    return out


def main():
    path = sys.argv[1] if len(sys.argv) > 1 else "data/ict-face/ict-face-model.safetensors"
    faces = int(sys.argv[2]) if len(sys.argv) > 2 else 2000
    m = load(path)
    I = m["identity"].astype(np.float64).reshape(len(m["identity"]), -1)
    E = m["expression"].astype(np.float64).reshape(len(m["expression"]), -1)
    V = I.shape[1] // 3
    rng = np.random.default_rng(1)
    a = np.clip(rng.standard_normal((faces, I.shape[0])), -3, 3)
    b = (rng.random((faces, E.shape[0])) < 0.1) * rng.random((faces, E.shape[0]))
    va, vb = a.var(0).mean(), b.var(0).mean()
    Yi = a @ I
    Yi -= Yi.mean(0)
    Ye = b @ E
    Ye -= Ye.mean(0)

    def error(R):
        return np.linalg.norm(R.reshape(R.shape[0], V, 3), axis=2).mean()

    def residual(X, W, k):
        return X - (X @ W[:k].T) @ W[:k]

    _, Sj, Wj = np.linalg.svd(np.vstack([np.sqrt(va) * I, np.sqrt(vb) * E]), full_matrices=False)
    _, Si, Wi = np.linalg.svd(I, full_matrices=False)
    _, _, We = np.linalg.svd(E, full_matrices=False)
    share = vb * (np.linalg.norm(E) ** 2) / (va * np.linalg.norm(I) ** 2 + vb * np.linalg.norm(E) ** 2)
    print(f"{faces} fresh faces, {V} vertices; {I.shape[0]} identity modes, {E.shape[0]} expressions "
          f"({share:.1%} of the variance)")
    print("| code | mean error |")
    print("|---|---|")
    print(f"| mean shape | {error(Yi + Ye):.3f} mm |")
    for k in (64, 100, 128):
        print(f"| joint PCA-{k} | {error(residual(Yi + Ye, Wj, k)):.3f} mm |")
    print()
    active = (b > 0).sum(1)
    print("| identity dims | identity alone at that rank | expression dims left (m) | faces with >= m active expressions |")
    print("|---|---|---|---|")
    for k in (64, 60, 58, 56, 52, 48, 44, 40):
        left = 64 - k
        print(f"| {k} | {error(residual(Yi, Wi, k)):.3f} mm | {left} | {(active >= left).mean():.0%} |")
    print()
    # train --disentangle: the decoder gets the true blend weights, so only the identity is coded
    print("| identity_code_size (train --disentangle) | floor of the expression swap (identity alone at that rank) |")
    print("|---|---|")
    for k in (16, 24, 32, 40, 48, 64, 80):
        print(f"| {k} | {error(residual(Yi, Wi, k)):.3f} mm |")


if __name__ == "__main__":
    main()

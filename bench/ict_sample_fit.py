#!/usr/bin/env python3
"""How much a model's encoder set tells a linear model (ICT-bench, docs/RESULTS.md).

The encoder of a model trained with `--encoder-samples N` sees the offsets at
its N fixed surface samples only. This fits, on fresh ICT-bench faces:

  - PCA-64 (of 2,000 training faces) by least squares on all vertices;
  - the same PCA-64 by least squares on the model's N samples only (what the
    transformer's encoder sees), with a few ridge weights;
  - the linear MMSE estimate of all 157 generator coefficients from the N
    samples (the generator known): whether the samples determine the face.

Usage: bench/ict_sample_fit.py MODEL.safetensors [data/ict-face/ict-face-model.safetensors]
"""
import sys

import numpy as np

from ict_bounds import load  # the safetensors reader (same folder)


def main():
    model = load(sys.argv[1])
    gen = load(sys.argv[2] if len(sys.argv) > 2 else "data/ict-face/ict-face-model.safetensors")
    faces, sf = model["canonical.faces"], model["encoder.samples.face"]
    sb = model["encoder.samples.barycentric"].astype(np.float64)
    S, V = len(sf), model["canonical.vertices"].shape[0]
    A = np.zeros((S, V))  # the samples' barycentric interpolation of the vertices
    for s in range(S):
        for k in range(3):
            A[s, faces[sf[s], k]] += sb[s, k]
    I = gen["identity"].astype(np.float64).reshape(len(gen["identity"]), -1)
    E = gen["expression"].astype(np.float64).reshape(len(gen["expression"]), -1)
    rng = np.random.default_rng(2)

    def draw(n):
        a = np.clip(rng.standard_normal((n, len(I))), -3, 3)
        b = (rng.random((n, len(E))) < 0.1) * rng.random((n, len(E)))
        return a, b, a @ I + b @ E

    atr, btr, Xtr = draw(2000)
    _, _, Xva = draw(200)
    mu = Xtr.mean(0)
    P = np.linalg.svd(Xtr - mu, full_matrices=False)[2][:64]

    def error(R):
        return np.linalg.norm((R - Xva).reshape(len(Xva), V, 3), axis=2).mean()

    def sampled(X):  # rows of 3V -> rows of 3S
        X = X.reshape(len(X), V, 3).transpose(1, 0, 2).reshape(V, -1)
        return (A @ X).reshape(S, len(X[0]) // 3, 3).transpose(1, 0, 2).reshape(-1, 3 * S)

    print(f"{S} encoder samples of {sys.argv[1]}; 200 fresh faces")
    print("| fit | mean error |")
    print("|---|---|")
    print(f"| PCA-64 on all {V} vertices | {error(mu + ((Xva - mu) @ P.T) @ P):.3f} mm |")
    Ps, ms, Ys = sampled(P), sampled(mu[None])[0], sampled(Xva)
    G = Ps @ Ps.T
    for ridge in (1e-6, 1e-3):
        c = np.linalg.solve(G + ridge * np.trace(G) / 64 * np.eye(64), Ps @ (Ys - ms).T).T
        print(f"| PCA-64 on the {S} samples (ridge {ridge:g} x mean eigenvalue) | {error(mu + c @ P):.3f} mm |")
    B = np.concatenate([I, E])
    Bs = sampled(B)
    cov = np.diag(np.r_[atr.var(0), btr.var(0)])
    m0 = np.r_[atr.mean(0), btr.mean(0)]
    K = cov @ Bs @ np.linalg.inv(Bs.T @ cov @ Bs + 1e-9 * np.eye(Bs.shape[1]))
    coef = m0 + (Ys - m0 @ Bs) @ K.T
    print(f"| all {len(B)} generator coefficients from the {S} samples (linear MMSE) | {error(coef @ B):.3f} mm |")


if __name__ == "__main__":
    main()

#!/usr/bin/python3
"""A model trained by shape-transformer, fine-tuned in PyTorch and brought back.

  PYTHONPATH=build/python /usr/bin/python3 examples/python/finetune_torch.py MODEL STORE OUT [--steps N]

The network is MODEL-SPEC's in PyTorch (shape_transformer.torch_network), loaded
with to_torch_state_dict; it trains with Adam on the store's training scans
(random encoder and decoder points, the mean squared error on normalised offsets
that `train` uses by default); from_torch_state_dict returns the weights to a
model that every command and the module use. A format-1 model (a network alone):
a format-2 model's network is a residual over its linear basis, which this
small loop does not model.
"""
import argparse

import numpy as np
import torch

import shape_transformer as st
from shape_transformer.torch_network import ShapeTransformer

ap = argparse.ArgumentParser()
ap.add_argument("model")
ap.add_argument("store")
ap.add_argument("out")
ap.add_argument("--steps", type=int, default=100)
ap.add_argument("--points", type=int, default=256)
ap.add_argument("--lr", type=float, default=1e-4)
a = ap.parse_args()

m = st.Model.load(a.model)
if m.linear_code_size:
    raise SystemExit(f"{a.model}: a format-2 model (a linear basis under the network); this example fine-tunes "
                     "format-1 networks")
store = st.Store(a.store)
canonical, _ = store.canonical(0)
train = [i for i in range(len(store)) if store.scan_info(i)["split"] == "train"]
offsets = {i: store.offsets(i) for i in train}

net = ShapeTransformer(m.config)
net.load_state_dict(st.to_torch_state_dict(m), strict=False)  # strict=False: `center` is a buffer, not a tensor
opt = torch.optim.Adam(net.parameters(), lr=a.lr)


def training_error(model):
    """Mean per-vertex distance over the training scans, encoded and decoded by `model`."""
    e = [np.linalg.norm(model.decode(model.encode_mesh(canonical + offsets[i]), canonical) - offsets[i], axis=1).mean()
         for i in train]
    return float(np.mean(e))


before = training_error(m)
rng = np.random.default_rng(0)
P = torch.from_numpy(canonical)
for step in range(a.steps):
    i = train[rng.integers(len(train))]
    o = torch.from_numpy(offsets[i])
    enc = torch.from_numpy(rng.choice(len(canonical), a.points, replace=False))
    dec = torch.from_numpy(rng.choice(len(canonical), a.points, replace=False))
    loss = net.loss(P[enc], o[enc], P[dec], o[dec])
    opt.zero_grad()
    loss.backward()
    opt.step()
    if step % 25 == 0 or step == a.steps - 1:
        print(f"step {step + 1}/{a.steps}  loss {loss.item():.5f}")

tuned = st.from_torch_state_dict(m, net.state_dict())
tuned.save(a.out)
after = training_error(st.Model.load(a.out))
print(f"training scans' mean error: {before:.4f} -> {after:.4f} {m.units}; wrote {a.out}")

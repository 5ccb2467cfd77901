#!/usr/bin/python3
"""An independent PyTorch implementation of MODEL-SPEC.md that loads the
project's model.safetensors files.

It is written the way a PyTorch user would write the network (nn.Modules whose
parameter names are the spec's tensor names, XCA in the usual XCiT form with
F.normalize over tokens), not by translating the C++ engine, so that it checks
the spec's details: tensor names and layouts, normalisation, the GELU form,
LayerNorm eps, the softmax axis, the query token first.

  torch_reference.py compare DIR     check a case written by st_reference_case
  torch_reference.py bench [--steps N] [--decode-points N] [--small SxNExND,...]
                                     time the spec's training step and decoding
                                     (the peer numbers in docs/PERFORMANCE.md)
  torch_reference.py encode MODEL MESH.ply   print the code of a mesh in the canonical topology
                                             (the model's encoder samples, or every vertex)

Needs numpy and PyTorch: Debian's /usr/bin/python3 with python3-numpy and
python3-torch (scripts/setup installs them); run it with that interpreter.
"""
import argparse
import json
import os
import struct
import sys
import time

try:
    import numpy as np
    import torch
    import torch.nn as nn
    import torch.nn.functional as F
except ImportError as e:  # another python3 first on PATH, without Debian's packages
    print(f"torch_reference.py: {e.name} is missing from {sys.executable}; run it with /usr/bin/python3 "
          "(python3-numpy, python3-torch: scripts/setup installs them)", file=sys.stderr)
    sys.exit(2)

# The network itself is the Python package's (python/shape_transformer/torch_network.py),
# imported as a plain module so that the compiled part of the package is not needed.
sys.path.insert(0, os.path.join(os.path.dirname(os.path.abspath(__file__)), "..", "python", "shape_transformer"))
from torch_network import ShapeTransformer  # noqa: E402

DTYPES = {"F32": np.float32, "F64": np.float64, "I32": np.int32, "I64": np.int64, "F16": np.float16,
          "U8": np.uint8, "I8": np.int8, "I16": np.int16, "U16": np.uint16, "U32": np.uint32,
          "U64": np.uint64, "BOOL": np.bool_}


def load_safetensors(path):
    """Returns ({name: np.ndarray}, metadata dict), parsing the format by hand."""
    with open(path, "rb") as f:
        data = f.read()
    (n,) = struct.unpack("<Q", data[:8])
    header = json.loads(data[8:8 + n])
    meta = header.pop("__metadata__", {})
    base = 8 + n
    tensors = {}
    for name, e in header.items():
        b, end = e["data_offsets"]
        arr = np.frombuffer(data[base + b:base + end], dtype=DTYPES[e["dtype"]]).reshape(e["shape"])
        tensors[name] = arr.copy()
    return tensors, meta


NOT_WEIGHTS = ("canonical.", "encoder.samples.", "statistics.", "linear.")


def load_model(path):
    """The network (format 1 or 2) and every tensor of the file; a format-2 model's
    linear basis stays in the tensors (linear.mean [V, 3], linear.basis [L, V, 3])."""
    tensors, meta = load_safetensors(path)
    config = json.loads(meta["shape_transformer"])
    if config["format"] not in ("shape-transformer/1", "shape-transformer/2"):
        raise SystemExit(f"{path}: unknown format {config['format']}")
    model = ShapeTransformer(config)
    weights = {k: torch.from_numpy(v) for k, v in tensors.items() if not k.startswith(NOT_WEIGHTS)}
    missing, unexpected = model.load_state_dict(weights, strict=False)
    missing = [m for m in missing if m != "center"]
    if missing or unexpected:
        raise SystemExit(f"{path}: missing tensors {missing}, unexpected tensors {unexpected}")
    return model, tensors


def basis_at(basis, corners, weights):
    """MODEL-SPEC "Linear basis": the modes (L, V, 3) interpolated at surface points
    (corners N x 3 vertex indices, weights N x 3) -> (N, 3, L)."""
    b = torch.from_numpy(basis).permute(1, 2, 0)  # V, 3, L
    return sum(weights[:, k, None, None] * b[corners[:, k]] for k in range(3))


def linear_fit(tensors, corners, weights, offsets):
    """The linear coefficients: ridge least squares of the offsets at the points (ridge 1e-6
    of the mean diagonal of the normal matrix), in double."""
    mean = torch.from_numpy(tensors["linear.mean"]).double()
    B = basis_at(tensors["linear.basis"].astype(np.float64), corners, weights.double())  # N, 3, L
    r = offsets.double() - sum(weights[:, k, None].double() * mean[corners[:, k]] for k in range(3))
    G = torch.einsum("nci,ncj->ij", B, B)
    G = G + 1e-6 * torch.trace(G) / G.shape[0] * torch.eye(G.shape[0], dtype=G.dtype)
    return torch.linalg.solve(G, torch.einsum("nci,nc->i", B, r)).float()


def linear_offsets(tensors, corners, weights, a):
    mean = torch.from_numpy(tensors["linear.mean"])
    B = basis_at(tensors["linear.basis"], corners, weights)
    return sum(weights[:, k, None] * mean[corners[:, k]] for k in range(3)) + torch.einsum("nci,i->nc", B, a)


def read_f32(path, cols):
    return torch.from_numpy(np.fromfile(path, dtype="<f4").reshape(-1, cols))


def rel(a, b):
    return float((a - b).norm() / b.norm().clamp_min(1e-30))


def cmd_compare(d):
    model, _ = load_model(os.path.join(d, "model.safetensors"))
    ep, eo = read_f32(os.path.join(d, "enc_positions.f32"), 3), read_f32(os.path.join(d, "enc_offsets.f32"), 3)
    dp = read_f32(os.path.join(d, "dec_positions.f32"), 3)
    cpp_code = read_f32(os.path.join(d, "code.f32"), model.config["code_size"])[0]
    cpp_off = read_f32(os.path.join(d, "offsets.f32"), 3)
    with torch.no_grad():
        z = model.encode(ep, eo)
        off = model.decode(cpp_code, dp)
    ez, eoff = rel(cpp_code, z), rel(cpp_off, off)
    print(f"code: relative difference {ez:.3g}; offsets: relative difference {eoff:.3g} "
          f"({ep.shape[0]} encoded, {dp.shape[0]} decoded points)")
    ok = ez <= 1e-4 and eoff <= 1e-4
    passed = [ok]
    qp = read_f32(os.path.join(d, "context_queries.f32"), 3)
    with torch.no_grad():
        qoff = model.decode(cpp_code, qp, model.decoder_context(cpp_code, dp))
    ec = rel(read_f32(os.path.join(d, "context_offsets.f32"), 3), qoff)
    print(f"decoding against a context: offsets: relative difference {ec:.3g} "
          f"({qp.shape[0]} points against {dp.shape[0]})")
    passed.append(ec <= 1e-4)
    lin = os.path.join(d, "linear")
    if os.path.isdir(lin):  # a format-2 model: the basis fitted to a mesh, the network on the residual
        model, t = load_model(os.path.join(lin, "model.safetensors"))
        L = model.config["linear_code_size"]
        canon = torch.from_numpy(t["canonical.vertices"])
        V = canon.shape[0]
        vid = torch.arange(V)[:, None].repeat(1, 3)
        ones = torch.tensor([[1.0, 0.0, 0.0]]).repeat(V, 1)
        mesh_off = read_f32(os.path.join(lin, "mesh.f32"), 3) - canon
        corners = torch.from_numpy(np.fromfile(os.path.join(lin, "corners.i32"), dtype="<i4").reshape(-1, 3)).long()
        weights = read_f32(os.path.join(lin, "weights.f32"), 3)
        cpp_code = read_f32(os.path.join(lin, "code.f32"), model.config["code_size"])[0]
        cpp_off = read_f32(os.path.join(lin, "offsets.f32"), 3)
        with torch.no_grad():
            a = linear_fit(t, vid, ones, mesh_off)
            rest = model.encode(canon, mesh_off - linear_offsets(t, vid, ones, a))[L:]
            z = torch.cat([a, rest])
            pts = sum(weights[:, k, None] * canon[corners[:, k]] for k in range(3))
            off = model.decode(cpp_code, pts) + linear_offsets(t, corners, weights, cpp_code[:L])
        lz, loff = rel(cpp_code, z), rel(cpp_off, off)
        print(f"format 2: code: relative difference {lz:.3g}; offsets: relative difference {loff:.3g} "
              f"({L} linear of {model.config['code_size']} code entries, {V} vertices, {pts.shape[0]} points)")
        passed.append(lz <= 1e-4 and loff <= 1e-4)
    print(f"{sum(passed)} passed, {len(passed) - sum(passed)} failed")
    return 0 if all(passed) else 1


def cmd_bench(args):
    torch.set_num_threads(args.threads)
    torch.manual_seed(0)
    c = {"width": 64, "heads": 4, "encoder_blocks": 4, "decoder_blocks": 4, "mlp_ratio": 4, "code_size": 64,
         "layer_norm_eps": 1e-6, "position_center": [0, 0, 0], "position_scale": 1.0, "offset_scale": 1.0}
    model = ShapeTransformer(c)
    opt = torch.optim.AdamW(model.parameters(), lr=1e-4)
    n = 20000
    ep, eo, dp, do = (torch.randn(n, 3) for _ in range(4))
    times = []
    for i in range(args.steps + 1):
        t0 = time.perf_counter()
        opt.zero_grad()
        loss = model.loss(ep, eo, dp, do)
        loss.backward()
        opt.step()
        if i:
            times.append(time.perf_counter() - t0)
    step = float(np.median(times))
    small = {}
    for shape in filter(None, args.small.split(",")):  # S shapes x (NE + ND) points, their losses summed
        S, ne, nd = (int(v) for v in shape.split("x"))
        sets = [tuple(torch.randn(k, 3) for k in (ne, ne, nd, nd)) for _ in range(S)]
        times = []
        for i in range(args.steps + 1):
            t0 = time.perf_counter()
            opt.zero_grad()
            loss = sum(model.loss(*x) for x in sets) / S
            loss.backward()
            opt.step()
            if i:
                times.append(time.perf_counter() - t0)
        small[shape] = float(np.median(times))
    with torch.no_grad():
        z = torch.randn(64)
        pts = torch.randn(args.decode_points, 3)
        model.decode(z, pts[:1000])
        t0 = time.perf_counter()
        model.decode(z, pts)
        dec = time.perf_counter() - t0
    print(json.dumps({"torch": torch.__version__, "threads": args.threads, "train_step_s": step,
                      "small_step_s": small,
                      "decode_points": args.decode_points, "decode_points_per_s": args.decode_points / dec}))


def read_ply_vertices(path):
    with open(path, "rb") as f:
        data = f.read()
    end = data.index(b"end_header\n") + len(b"end_header\n")
    count = int([l for l in data[:end].decode().splitlines() if l.startswith("element vertex")][0].split()[2])
    return torch.from_numpy(np.frombuffer(data[end:end + 12 * count], "<f4").reshape(count, 3).copy())


def cmd_encode(model_path, mesh):
    """MODEL-SPEC "Encoding a mesh": the encoder's tokens are the model's fixed surface samples
    when it has them (offsets interpolated barycentrically), else every vertex; a format-2
    model fits its basis at every vertex first and encodes what it leaves."""
    model, t = load_model(model_path)
    canon = torch.from_numpy(t["canonical.vertices"])
    off = read_ply_vertices(mesh) - canon
    V = canon.shape[0]
    if off.shape[0] != V:
        raise SystemExit(f"{mesh}: {off.shape[0]} vertices, the model's canonical has {V}")
    if "encoder.samples.face" in t:
        faces = torch.from_numpy(t["canonical.faces"]).long()
        corners = faces[torch.from_numpy(t["encoder.samples.face"]).long()]
        weights = torch.from_numpy(t["encoder.samples.barycentric"])
    else:
        corners, weights = torch.arange(V)[:, None].repeat(1, 3), torch.tensor([[1.0, 0.0, 0.0]]).repeat(V, 1)
    at = lambda x: sum(weights[:, k, None] * x[corners[:, k]] for k in range(3))
    with torch.no_grad():
        L = model.config.get("linear_code_size", 0)
        if L == 0:
            z = model.encode(at(canon), at(off))
        else:
            vid, ones = torch.arange(V)[:, None].repeat(1, 3), torch.tensor([[1.0, 0.0, 0.0]]).repeat(V, 1)
            a = linear_fit(t, vid, ones, off)
            z = a if L == model.config["code_size"] else torch.cat(
                [a, model.encode(at(canon), at(off) - linear_offsets(t, corners, weights, a))[L:]])
    print(json.dumps({"code": z.tolist()}))


def main():
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    sub = ap.add_subparsers(dest="cmd", required=True)
    c = sub.add_parser("compare")
    c.add_argument("dir")
    b = sub.add_parser("bench")
    b.add_argument("--steps", type=int, default=3)
    b.add_argument("--decode-points", type=int, default=200000)
    b.add_argument("--threads", type=int, default=os.cpu_count())
    b.add_argument("--small", default="16x64x64,24x125x375",
                   help="training steps of S shapes x (NE + ND) points (README recipes), comma-separated")
    e = sub.add_parser("encode")
    e.add_argument("model")
    e.add_argument("mesh")
    a = ap.parse_args()
    if a.cmd == "compare":
        return cmd_compare(a.dir)
    if a.cmd == "bench":
        return cmd_bench(a)
    return cmd_encode(a.model, a.mesh)


if __name__ == "__main__":
    sys.exit(main())

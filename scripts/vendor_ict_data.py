#!/usr/bin/env python3
"""Builds data/ict-face/ from the ICT-FaceKit files in ../shared/data/ict-face.

What is kept (see data/ict-face/README.md):
- neutral.ply: the face + head-and-neck region's neutral mesh, triangulated
  (each quad split along its 0-2 diagonal), float32, millimetres;
- neutral_uv.obj: the same mesh with its UV layout (one texture coordinate
  per corner; the layout has seams);
- identity/ and expression/: the first 10 identity modes and 12 expression
  blendshapes as full meshes (neutral + mode), float32 PLY, millimetres;
- ict-face-model.safetensors: the whole linear model for `synth ict`:
  neutral F32 [V, 3], faces I32 [F, 3], identity F16 [100, V, 3] and
  expression F16 [57, V, 3] offsets from the neutral (millimetres), the
  expression names in the metadata.

Usage: scripts/vendor_ict_data.py [SOURCE_DIR] [DEST_DIR]
"""
import json
import os
import struct
import sys

import numpy as np

EXPRESSIONS = ["jawOpen", "mouthSmile_L", "mouthSmile_R", "eyeBlink_L", "eyeBlink_R", "browInnerUp_L",
               "browInnerUp_R", "mouthFunnel", "mouthPucker", "cheekPuff_L", "noseSneer_L", "mouthFrown_R"]


def read_obj(path):
    verts, faces = [], []
    with open(path) as f:
        for line in f:
            parts = line.split()
            if not parts:
                continue
            if parts[0] == "v":
                verts.append([float(x) for x in parts[1:4]])
            elif parts[0] == "f":
                idx = [int(p.split("/")[0]) - 1 for p in parts[1:]]
                for j in range(1, len(idx) - 1):
                    faces.append([idx[0], idx[j], idx[j + 1]])
    return np.array(verts, np.float32), np.array(faces, np.int32)


def write_uv_obj(src_obj, path, comment, verts_mm):
    """The neutral with its UV layout: the same vertices (mm) and triangles as
    neutral.ply (each polygon fanned from its first corner), with one
    texture coordinate per corner (the layout has seams)."""
    uvs, tris = [], []
    with open(src_obj) as f:
        for line in f:
            parts = line.split()
            if not parts:
                continue
            if parts[0] == "vt":
                uvs.append([float(x) for x in parts[1:3]])
            elif parts[0] == "f":
                corners = [(int(p.split("/")[0]), int(p.split("/")[1])) for p in parts[1:]]
                for j in range(1, len(corners) - 1):
                    tris.append([corners[0], corners[j], corners[j + 1]])
    with open(path, "w") as f:
        f.write("# " + comment + "\n")
        for v in verts_mm:  # the float32 values of neutral.ply, printed exactly
            f.write("v %.9g %.9g %.9g\n" % tuple(float(x) for x in v))
        for t in uvs:
            f.write("vt %.9g %.9g\n" % tuple(t))
        for t in tris:
            f.write("f " + " ".join("%d/%d" % c for c in t) + "\n")


def read_ply_vertices(path):
    with open(path, "rb") as f:
        data = f.read()
    end = data.index(b"end_header\n") + len(b"end_header\n")
    header = data[:end].decode()
    count = int([l for l in header.splitlines() if l.startswith("element vertex")][0].split()[2])
    assert "binary_little_endian" in header and header.count("property float") == 3
    return np.frombuffer(data[end:end + count * 12], "<f4").reshape(count, 3)


def write_ply(path, verts, faces, comment):
    header = ["ply", "format binary_little_endian 1.0", "comment " + comment,
              f"element vertex {len(verts)}", "property float x", "property float y", "property float z"]
    if faces is not None:
        header += [f"element face {len(faces)}", "property list uchar int vertex_indices"]
    header.append("end_header")
    with open(path, "wb") as f:
        f.write(("\n".join(header) + "\n").encode())
        f.write(np.ascontiguousarray(verts, "<f4").tobytes())
        if faces is not None:
            rec = np.zeros(len(faces), dtype=[("n", "u1"), ("i", "<i4", 3)])
            rec["n"] = 3
            rec["i"] = faces
            f.write(rec.tobytes())


def main():
    here = os.path.dirname(os.path.abspath(__file__))
    src = sys.argv[1] if len(sys.argv) > 1 else os.path.join(here, "..", "..", "shared", "data", "ict-face")
    dst = sys.argv[2] if len(sys.argv) > 2 else os.path.join(here, "..", "data", "ict-face")
    os.makedirs(os.path.join(dst, "identity"), exist_ok=True)
    os.makedirs(os.path.join(dst, "expression"), exist_ok=True)
    verts, faces = read_obj(os.path.join(src, "neutral.obj"))
    note = "ICT-FaceKit (MIT), face+head region, units mm"
    write_ply(os.path.join(dst, "neutral.ply"), verts * 10.0, faces, note + ", triangulated")
    write_uv_obj(os.path.join(src, "neutral.obj"), os.path.join(dst, "neutral_uv.obj"),
                 note + ", triangulated like neutral.ply, with its UV layout", verts * 10.0)
    for k in range(10):
        v = read_ply_vertices(os.path.join(src, "identity", f"identity{k:03d}.ply"))
        assert v.shape == verts.shape
        write_ply(os.path.join(dst, "identity", f"identity{k:03d}.ply"), v * 10.0, None, note)
    for name in EXPRESSIONS:
        v = read_ply_vertices(os.path.join(src, "expression", name + ".ply"))
        write_ply(os.path.join(dst, "expression", name + ".ply"), v * 10.0, None, note)
    with open(os.path.join(src, "LICENSE")) as f, open(os.path.join(dst, "LICENSE"), "w") as g:
        g.write(f.read())
    write_model(src, os.path.join(dst, "ict-face-model.safetensors"), verts * 10.0, faces)


def write_model(src, path, neutral, faces):
    ids = sorted(f for f in os.listdir(os.path.join(src, "identity")) if f.endswith(".ply"))
    exps = sorted(f[:-4] for f in os.listdir(os.path.join(src, "expression")) if f.endswith(".ply"))
    identity = np.stack([read_ply_vertices(os.path.join(src, "identity", f)) * 10.0 - neutral for f in ids])
    expression = np.stack([read_ply_vertices(os.path.join(src, "expression", e + ".ply")) * 10.0 - neutral
                           for e in exps])
    tensors = [("neutral", "F32", np.ascontiguousarray(neutral, "<f4")),
               ("faces", "I32", np.ascontiguousarray(faces, "<i4")),
               ("identity", "F16", np.ascontiguousarray(identity, "<f2")),
               ("expression", "F16", np.ascontiguousarray(expression, "<f2"))]
    header, offset = {}, 0
    for name, dtype, arr in tensors:
        header[name] = {"dtype": dtype, "shape": list(arr.shape), "data_offsets": [offset, offset + arr.nbytes]}
        offset += arr.nbytes
    header["__metadata__"] = {"source": "ICT-FaceKit (MIT), face+head region (vertices 0..11247)",
                              "units": "mm", "expression_names": json.dumps(exps),
                              "identity_names": json.dumps([f[:-4] for f in ids])}
    h = json.dumps(header, separators=(",", ":")).encode()
    h += b" " * ((8 - len(h) % 8) % 8)
    with open(path, "wb") as f:
        f.write(struct.pack("<Q", len(h)))
        f.write(h)
        for _, _, arr in tensors:
            f.write(arr.tobytes())
    err = np.abs(identity.astype(np.float16).astype(np.float32) - identity).max()
    print(f"{path}: {len(ids)} identity and {len(exps)} expression modes, float16 rounding <= {err:.4f} mm")


if __name__ == "__main__":
    main()

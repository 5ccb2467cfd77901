"""The Python module against the command line on the same inputs (docs/PYTHON.md).

Run by ctest (python.module) with PYTHONPATH=<build>/python and ST_CLI set to the
shape-transformer binary; by hand:
  PYTHONPATH=build/python ST_CLI=build/shape-transformer /usr/bin/python3 -m pytest -q tests/python
"""
import json
import re
import os
import signal
import subprocess
import sys
import textwrap

import numpy as np
import pytest

import shape_transformer as st

CLI = os.environ.get("ST_CLI", "build/shape-transformer")


def run(*args):
    r = subprocess.run([CLI, *map(str, args)], capture_output=True, text=True)
    assert r.returncode == 0, f"{args[0]} failed: {r.stderr}"
    return r


def code_file(path):
    return np.array(json.load(open(path))["code"], dtype=np.float32)


def codes_file(path):
    return {k: np.array(v, dtype=np.float32) for k, v in json.load(open(path))["codes"].items()}


@pytest.fixture(scope="session")
def work(tmp_path_factory):
    """A small ICT set, its store, a tiny format-1 network trained a few steps and the
    format-2 model that train picks for the store."""
    d = tmp_path_factory.mktemp("st")
    run("synth", "ict", "--out", d / "ict", "--count", 12, "--per-subject", 4, "--val-count", 4, "--seed", 1)
    run("prepare", "--manifest", d / "ict/manifest.json", "--out", d / "store")
    (d / "tiny.json").write_text('{"width": 16, "heads": 2, "encoder_blocks": 1, "decoder_blocks": 1, '
                                 '"mlp_ratio": 2, "code_size": 8}')
    run("train", "--data", d / "store", "--config", d / "tiny.json", "--batch", 2, "--encoder-samples", 200,
        "--decoder-points", 300, "--steps", 6, "--out", d / "f1.safetensors")
    run("train", "--data", d / "store", "--out", d / "f2.safetensors")
    manifest = json.load(open(d / "ict/manifest.json"))
    scans = [os.path.join(d / "ict", s["path"]) for s in manifest["scans"]]
    m = st.Model.load(d / "f1.safetensors")
    st.write_mesh(d / "canonical.ply", m.canonical_vertices, m.canonical_faces)
    return {"dir": d, "scans": scans}


@pytest.fixture(scope="session", params=["f1", "f2"])
def model(request, work):
    path = work["dir"] / f"{request.param}.safetensors"
    return path, st.Model.load(path)


def close(a, b, tol=1e-6):
    a, b = np.asarray(a, np.float64), np.asarray(b, np.float64)
    assert a.shape == b.shape
    scale = max(1.0, float(np.abs(b).max()))
    assert float(np.abs(a - b).max()) <= tol * scale


# ---------------------------------------------------------------- the model's arrays

def test_load_exposes_the_models_arrays_read_only(work, model):
    path, m = model
    c = m.config
    assert c["code_size"] == m.code_size and c["format"].startswith("shape-transformer/")
    assert (m.linear_code_size > 0) == (path.stem == "f2")
    store = st.Store(work["dir"] / "store")
    v, f = store.canonical(0)
    close(m.canonical_vertices, v, 0)
    assert np.array_equal(m.canonical_faces, f)
    assert not m.canonical_vertices.flags.writeable
    with pytest.raises(ValueError):
        m.canonical_vertices[0, 0] = 1.0
    faces, bary = m.encoder_samples
    assert faces.shape[0] == bary.shape[0] and bary.shape[1] == 3
    close(bary.sum(axis=1), np.ones(len(bary)), 1e-5)
    mean, cov = m.code_distribution
    assert mean.shape == (m.code_size,) and cov.shape == (m.code_size, m.code_size)
    # a view keeps the model alive
    view = st.Model.load(path).canonical_vertices
    close(view, v, 0)


# ---------------------------------------------------------------- encode and decode

def test_encode_mesh_equals_the_cli(work, model, tmp_path):
    path, m = model
    scan = work["scans"][5]
    run("encode", "--model", path, "--mesh", scan, "--out", tmp_path / "c.json")
    code = m.encode_mesh(st.read_mesh(scan).vertices)
    assert code.dtype == np.float32 and code.shape == (m.code_size,)
    close(code, code_file(tmp_path / "c.json"))
    # a partial scan (mask) and sparse landmarks, as the CLI reads them from files
    keep = np.zeros(len(m.canonical_vertices), bool)
    keep[: len(keep) // 2] = True
    (tmp_path / "mask.txt").write_text("\n".join(map(str, np.flatnonzero(keep))) + "\n")
    run("encode", "--model", path, "--mesh", scan, "--mask", tmp_path / "mask.txt", "--out", tmp_path / "m.json")
    close(m.encode_mesh(st.read_mesh(scan).vertices, mask=keep), code_file(tmp_path / "m.json"))
    lm = np.loadtxt(os.path.join(os.environ.get("ST_SOURCE_DIR", "."), "data/ict-face/landmarks68.txt"),
                    dtype=np.int64, comments="#")
    if len(m.canonical_vertices) > lm.max():
        run("encode", "--model", path, "--mesh", scan, "--landmarks",
            os.path.join(os.environ.get("ST_SOURCE_DIR", "."), "data/ict-face/landmarks68.txt"),
            "--out", tmp_path / "l.json")
        close(m.encode_mesh(st.read_mesh(scan).vertices, landmarks=lm), code_file(tmp_path / "l.json"))


def test_encode_of_points_equals_the_cli_with_a_topology(work, model, tmp_path):
    path, m = model
    scan = work["scans"][2]
    canonical = work["dir"] / "canonical.ply"
    run("encode", "--model", path, "--mesh", scan, "--topology", canonical, "--out", tmp_path / "t.json")
    p = m.canonical_vertices
    code = m.encode(p, st.read_mesh(scan).vertices - p)
    close(code, code_file(tmp_path / "t.json"))


def test_decode_equals_the_cli_and_batches_equal_single_decodes(work, model, tmp_path):
    path, m = model
    run("encode", "--model", path, "--mesh", work["scans"][1], "--out", tmp_path / "c.json")
    run("decode", "--model", path, "--code", tmp_path / "c.json", "--topology", work["dir"] / "canonical.ply",
        "--out", tmp_path / "d.ply")
    code = code_file(tmp_path / "c.json")
    p = m.canonical_vertices
    off = m.decode(code, p)
    assert off.shape == (len(p), 3) and off.dtype == np.float32 and off.flags.owndata is False
    close(p + off, st.read_mesh(tmp_path / "d.ply").vertices)
    codes = np.stack([code, 0.5 * code, m.sample(1, seed=3)[0]])
    many = m.decode(codes, p)
    assert many.shape == (3, len(p), 3)
    for b in range(3):
        assert np.array_equal(many[b], m.decode(codes[b], p))
    # float64 and non-contiguous inputs are converted, with the same result
    assert np.array_equal(m.decode(code.astype(np.float64), np.asfortranarray(p.astype(np.float64))), off)
    # smaller tiles and a memory budget that forces recomputation: the same offsets
    close(m.decode(code, p, chunk=64, memory_budget=0), off, 1e-5)


def test_decode_against_a_context_equals_the_cli(work, model, tmp_path):
    path, m = model
    run("encode", "--model", path, "--mesh", work["scans"][3], "--out", tmp_path / "c.json")
    rng = np.random.default_rng(0)
    ctx_rows = rng.choice(len(m.canonical_vertices), 500, replace=False)
    st.write_mesh(tmp_path / "ctx.ply", m.canonical_vertices[ctx_rows])
    run("decode", "--model", path, "--code", tmp_path / "c.json", "--topology", work["dir"] / "canonical.ply",
        "--context-mesh", tmp_path / "ctx.ply", "--out", tmp_path / "d.ply")
    p = m.canonical_vertices
    off = m.decode(code_file(tmp_path / "c.json"), p, context=m.canonical_vertices[ctx_rows])
    close(p + off, st.read_mesh(tmp_path / "d.ply").vertices)


# ---------------------------------------------------------------- fit, sample, interpolate

def test_fit_equals_the_cli(work, model, tmp_path):
    path, m = model
    scan = work["scans"][6]
    run("fit", "--model", path, "--target", scan, "--iterations", 15, "--out", tmp_path / "g.json",
        "--decoded", tmp_path / "g.ply")
    seen = []
    r = m.fit(st.read_mesh(scan).vertices, iterations=15, progress=lambda s, i, e: seen.append((s, i, e)))
    close(r.codes, code_file(tmp_path / "g.json"))
    assert r.code_of_point is None and r.stages[0].name == "global"
    # one call per iteration, from the initial code's error on
    assert [i for _, i, _ in seen] == list(range(r.stages[0].iterations + 1))
    assert [e for _, _, e in seen[:len(r.stages[0].error)]] == pytest.approx(list(r.stages[0].error))
    close(m.canonical_vertices + m.decode(r.codes, m.canonical_vertices), st.read_mesh(tmp_path / "g.ply").vertices)


def test_fit_per_region_equals_the_cli(work, model, tmp_path):
    path, m = model
    scan = work["scans"][7]
    V = len(m.canonical_vertices)
    region = (m.canonical_vertices[:, 0] > np.median(m.canonical_vertices[:, 0])).astype(np.int32)
    (tmp_path / "r.json").write_text(json.dumps({"regions": {"right": np.flatnonzero(region == 1).tolist()}}))
    run("fit", "--model", path, "--target", scan, "--iterations", 8, "--regions", tmp_path / "r.json",
        "--out", tmp_path / "r_codes.json", "--decoded", tmp_path / "r.ply")
    # the CLI names the vertices in no region "rest" and lists the named regions first
    r = m.fit(st.read_mesh(scan).vertices, iterations=8, regions=np.where(region == 1, 0, 1))
    want = codes_file(tmp_path / "r_codes.json")
    assert r.codes.shape == (2, m.code_size) and r.code_of_point.shape == (V,)
    close(r.codes[0], want["right"])
    close(r.codes[1], want["rest"])
    decoded = m.canonical_vertices + m.decode(r.codes, m.canonical_vertices, code_of_point=r.code_of_point)
    close(decoded, st.read_mesh(tmp_path / "r.ply").vertices)


def test_fit_per_vertex_equals_the_cli(work, model, tmp_path):
    path, m = model
    scan = work["scans"][8]
    run("fit", "--model", path, "--target", scan, "--iterations", 5, "--per-vertex", "--out", tmp_path / "v.json",
        "--decoded", tmp_path / "v.ply")
    r = m.fit(st.read_mesh(scan).vertices, iterations=5, per_vertex=True)
    V = len(m.canonical_vertices)
    assert r.codes.shape == (V, m.code_size) and np.array_equal(r.code_of_point, np.arange(V))
    want = codes_file(tmp_path / "v.json")
    close(r.codes, np.stack([want[str(i)] for i in range(V)]))
    decoded = m.canonical_vertices + m.decode(r.codes, m.canonical_vertices, code_of_point=r.code_of_point)
    close(decoded, st.read_mesh(tmp_path / "v.ply").vertices)


def test_sample_and_interpolate_equal_the_cli(work, model, tmp_path):
    path, m = model
    run("sample", "--model", path, "--count", 3, "--seed", 5, "--topology", work["dir"] / "canonical.ply",
        "--out-dir", tmp_path / "s")
    want = codes_file(tmp_path / "s/codes.json")
    got = m.sample(3, seed=5)
    for i, name in enumerate(sorted(want)):
        close(got[i], want[name])
    a, b = got[0], got[1]
    steps = m.interpolate(a, b, 5)
    close(steps, a + (b - a) * np.arange(5)[:, None] / 4, 1e-6)


# ---------------------------------------------------------------- meshes and stores

def test_meshes_round_trip_and_errors_name_the_file(work, tmp_path):
    mesh = st.read_mesh(work["scans"][0])
    for ext in ("ply", "obj"):
        st.write_mesh(tmp_path / f"a.{ext}", mesh)
        back = st.read_mesh(tmp_path / f"a.{ext}")
        close(back.vertices, mesh.vertices, 1e-6 if ext == "obj" else 0)
        assert np.array_equal(back.faces, mesh.faces)
    with pytest.raises(st.IoError, match="nowhere.ply") as e:
        st.read_mesh(tmp_path / "nowhere.ply")
    assert isinstance(e.value, OSError)
    (tmp_path / "junk.ply").write_text("ply\nformat ascii 1.0\nelement vertex 3\nend_header\n1 2\n")
    with pytest.raises(st.FormatError, match="junk.ply"):
        st.read_mesh(tmp_path / "junk.ply")
    with pytest.raises(ValueError, match="faces"):
        st.write_mesh(tmp_path / "bad.ply", mesh.vertices, np.array([[0, 1, len(mesh.vertices)]]))
    assert not (tmp_path / "bad.ply").exists()


def test_the_store_gives_each_scans_offsets_in_vertex_order(work):
    store = st.Store(work["dir"] / "store")
    assert len(store) == len(work["scans"])
    v, _ = store.canonical(0)
    manifest = json.load(open(work["dir"] / "ict/manifest.json"))
    for i in (0, 7):
        info = store.scan_info(i)
        assert info["split"] == manifest["scans"][i].get("split", "train")
        close(v + store.offsets(i), st.read_mesh(work["scans"][i]).vertices, 1e-5)
    with pytest.raises(IndexError):
        store.offsets(len(store))
    with pytest.raises(st.IoError):
        st.Store(work["dir"] / "no-store")


# ---------------------------------------------------------------- bad input

def test_bad_arrays_are_type_and_value_errors(model):
    _, m = model
    p = m.canonical_vertices
    code = np.zeros(m.code_size, np.float32)
    with pytest.raises(TypeError, match="points: dtype int64"):
        m.decode(code, p.astype(np.int64))
    with pytest.raises(TypeError, match="codes"):
        m.decode("abc", p)
    with pytest.raises(ValueError, match=r"points: shape \(5, 2\)"):
        m.decode(code, np.zeros((5, 2), np.float32))
    with pytest.raises(ValueError, match="entries per code"):
        m.decode(np.zeros(m.code_size + 1, np.float32), p)
    bad = p.copy()
    bad[7, 1] = np.nan
    with pytest.raises(ValueError, match="points: row 7 holds NaN"):
        m.decode(code, bad)
    with pytest.raises(ValueError, match="offsets"):
        m.encode(p, np.zeros((3, 3), np.float32))
    with pytest.raises(TypeError, match="mask: dtype"):
        m.encode_mesh(p, mask=np.ones(len(p), np.int32))
    with pytest.raises(ValueError, match="vertices"):
        m.encode_mesh(p[:10])
    with pytest.raises(ValueError, match="code_of_point"):
        m.decode(np.zeros((2, m.code_size), np.float32), p, code_of_point=np.full(len(p), 2))
    with pytest.raises(ValueError, match="init"):
        m.fit(p, init="random")
    with pytest.raises(ValueError, match="faces go with points"):
        m.fit(p, faces=m.canonical_faces)


# ---------------------------------------------------------------- PyTorch

torch = pytest.importorskip("torch")


def test_torch_state_dict_round_trip(work, tmp_path):
    from shape_transformer.torch_network import ShapeTransformer
    m = st.Model.load(work["dir"] / "f1.safetensors")
    sd = st.to_torch_state_dict(m)
    net = ShapeTransformer(m.config)
    missing, unexpected = net.load_state_dict(sd, strict=False)
    assert missing == ["center"] and unexpected == []
    p = m.canonical_vertices
    code = m.encode_mesh(st.read_mesh(work["scans"][4]).vertices)
    with torch.no_grad():
        ref = net.decode(torch.from_numpy(code), torch.from_numpy(np.array(p))).numpy()
    close(m.decode(code, p), ref, 1e-4)
    # a change made in PyTorch comes back and survives the file
    with torch.no_grad():
        net.decoder.offset[3].bias += torch.tensor([1.0, 0.0, 0.0])
    m2 = st.from_torch_state_dict(m, net.state_dict())
    m2.save(tmp_path / "m2.safetensors")
    shift = m2.decode(code, p) - m.decode(code, p)
    close(shift, np.tile([m.config["offset_scale"], 0, 0], (len(p), 1)), 1e-4)
    np.savetxt(tmp_path / "unused.txt", [0])
    (tmp_path / "c.json").write_text(json.dumps({"code": code.tolist()}))
    run("decode", "--model", tmp_path / "m2.safetensors", "--code", tmp_path / "c.json", "--topology",
        work["dir"] / "canonical.ply", "--out", tmp_path / "d.ply")
    close(p + m2.decode(code, p), st.read_mesh(tmp_path / "d.ply").vertices)
    with pytest.raises(ValueError, match="missing"):
        m.with_state_dict({})
    bad = dict(sd)
    bad["decoder.norm.weight"] = torch.zeros(3)
    with pytest.raises(ValueError, match="decoder.norm.weight: shape"):
        st.from_torch_state_dict(m, bad)


# ---------------------------------------------------------------- train

def test_train_reports_progress_and_a_raising_callback_stops_it(work, tmp_path):
    seen = []
    r = st.train(work["dir"] / "store", tmp_path / "t.safetensors", config=work["dir"] / "tiny.json", batch=2,
                 encoder_samples=200, decoder_points=300, steps=4, val_every=2, quiet=True, progress=seen.append)
    assert r["steps"] == 4 and [s["step"] for s in seen] == [1, 2, 3, 4]
    assert r["val_every"] == 2 and r["validation_seconds"] >= 0
    assert seen[1]["val_mm"] is not None and seen[2]["val_mm"] is None and seen[3]["val_mm"] is not None
    assert st.Model.load(tmp_path / "t.safetensors").code_size == 8

    def stop(s):
        raise KeyError("stop here")
    with pytest.raises(KeyError, match="stop here"):
        st.train(work["dir"] / "store", tmp_path / "u.safetensors", config=work["dir"] / "tiny.json", batch=2,
                 encoder_samples=200, decoder_points=300, steps=50, quiet=True, progress=stop)
    assert not (tmp_path / "u.safetensors").exists()
    with pytest.raises(TypeError, match="no_such_option"):
        st.train(work["dir"] / "store", tmp_path / "v.safetensors", no_such_option=1)


# ---------------------------------------------------------------- bounded memory

def test_a_four_million_point_decode_stays_in_bounded_memory_and_reads_its_points_in_place(work):
    """In a fresh interpreter: the peak resident size of a 4M-point decode grows by its
    output (46 MiB) and the engine's tiles; a copy of the input would add 46 MiB more,
    and the decoder's stored block inputs 4M x width x 4 bytes per block."""
    # VmHWM (this process's own peak) and not ru_maxrss, which keeps the forking parent's peak across exec
    script = textwrap.dedent(f"""
        import numpy as np, shape_transformer as st
        def peak_kib():
            return next(int(l.split()[1]) for l in open("/proc/self/status") if l.startswith("VmHWM:"))
        m = st.Model.load({str(work["dir"] / "f1.safetensors")!r})
        rng = np.random.default_rng(0)
        p = np.empty((4_000_000, 3), np.float32)
        for a in range(0, len(p), 100_000):  # no large temporaries before the measurement
            p[a:a + 100_000] = m.canonical_vertices[rng.integers(0, len(m.canonical_vertices), 100_000)]
        code = m.sample(1, seed=1)[0]
        before = peak_kib()
        off = m.decode(code, p, memory_budget=16 << 20)
        after = peak_kib()
        print((after - before) / 1024, int(np.isfinite(off).all()), off.shape[0])
    """)
    out = subprocess.run([sys.executable, "-c", script], capture_output=True, text=True, env=os.environ)
    assert out.returncode == 0, out.stderr
    grown_mib, finite, n = out.stdout.split()
    assert int(n) == 4_000_000 and finite == "1"
    assert 40 < float(grown_mib) < 70, f"peak grew by {grown_mib} MiB"


# ---------------------------------------------------------------- the examples

EXAMPLES = os.path.join(os.environ.get("ST_SOURCE_DIR", "."), "examples/python")


def test_the_quickstart_example_runs(work, tmp_path):
    out = subprocess.run([sys.executable, os.path.join(EXAMPLES, "quickstart.py"), work["dir"] / "f1.safetensors",
                          work["scans"][0], tmp_path], capture_output=True, text=True, env=os.environ)
    assert out.returncode == 0, out.stderr
    assert "decoded 50000 points on another topology" in out.stdout
    assert len(st.read_mesh(tmp_path / "dense_points.ply").vertices) == 50000


def test_the_pytorch_fine_tuning_example_lowers_the_training_error(work, tmp_path):
    out = subprocess.run([sys.executable, os.path.join(EXAMPLES, "finetune_torch.py"), work["dir"] / "f1.safetensors",
                          work["dir"] / "store", tmp_path / "ft.safetensors", "--steps", "60", "--lr", "1e-3"],
                         capture_output=True, text=True, env=os.environ)
    assert out.returncode == 0, out.stderr
    before, after = map(float, re.search(r"mean error: ([0-9.]+) -> ([0-9.]+)", out.stdout).groups())
    assert after < before
    # the tuned model works with the command line too
    run("encode", "--model", tmp_path / "ft.safetensors", "--mesh", work["scans"][0], "--out", tmp_path / "c.json")


# ---------------------------------------------------------------- the disentangled variant

def test_a_disentangled_models_codes_equal_the_cli(work, tmp_path):
    d = work["dir"]
    path = d / "dis.safetensors"
    run("train", "--data", d / "store", "--config", d / "tiny.json", "--batch", 2, "--encoder-samples", 200,
        "--decoder-points", 300, "--steps", 4, "--disentangle", "--out", path)
    m = st.Model.load(path)
    scan = work["scans"][0]
    run("encode", "--model", path, "--mesh", scan, "--out", tmp_path / "c.json")
    c = json.load(open(tmp_path / "c.json"))
    code = m.encode_mesh(st.read_mesh(scan).vertices)
    identity, expression = m.split_code(code)
    close(identity, c["identity"])
    close(expression, c["expression"])
    weights = json.load(open(d / "ict/manifest.json"))["scans"][1]["blendweights"]
    (tmp_path / "bw.json").write_text(json.dumps({"blendweights": weights}))
    run("decode", "--model", path, "--code", tmp_path / "c.json", "--blendweights", tmp_path / "bw.json",
        "--topology", d / "canonical.ply", "--out", tmp_path / "d.ply")
    p = m.canonical_vertices
    swapped = m.expression_code(identity, weights)
    close(swapped[: m.identity_code_size], identity, 0)
    close(p + m.decode(swapped, p), st.read_mesh(tmp_path / "d.ply").vertices)
    # the identity fitted with the expression known
    run("fit", "--model", path, "--target", scan, "--blendweights", tmp_path / "bw.json", "--iterations", 6,
        "--out", tmp_path / "f.json")
    close(m.fit(st.read_mesh(scan).vertices, blendweights=weights, iterations=6).codes, code_file(tmp_path / "f.json"))
    with pytest.raises(ValueError, match="not one of the model's expression names"):
        m.expression_code(identity, {"noSuchShape": 1.0})


# ---------------------------------------------------------------- Ctrl-C

def test_ctrl_c_stops_train_with_keyboard_interrupt_and_writes_nothing(work, tmp_path):
    d = work["dir"]
    script = textwrap.dedent(f"""
        import sys, shape_transformer as st
        def progress(p):
            if p["step"] == 1:
                print("started", flush=True)
        try:
            st.train({str(d / "store")!r}, {str(tmp_path / "int.safetensors")!r}, config={str(d / "tiny.json")!r},
                     batch=2, encoder_samples=200, decoder_points=300, steps=100000, quiet=True, progress=progress)
        except KeyboardInterrupt:
            print("interrupted", flush=True)
            sys.exit(3)
    """)
    proc = subprocess.Popen([sys.executable, "-c", script], stdout=subprocess.PIPE, stderr=subprocess.PIPE,
                            text=True, env=os.environ)
    assert proc.stdout.readline().strip() == "started"
    proc.send_signal(signal.SIGINT)
    out, err = proc.communicate(timeout=60)
    assert proc.returncode == 3, err
    assert "interrupted" in out
    assert not (tmp_path / "int.safetensors").exists()

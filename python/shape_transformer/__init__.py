"""shape-transformer on numpy arrays: load a model, encode, decode, fit, sample and
train without files between the steps (docs/PYTHON.md).

    import shape_transformer as st
    m = st.Model.load("model.safetensors")
    mesh = st.read_mesh("scan.ply")
    code = m.encode_mesh(mesh.vertices)            # a scan in the canonical topology
    offsets = m.decode(code, other_points)          # on any points of the canonical surface

Arrays in are float32 (other floating types are converted once); arrays out own
their buffers; the model's own arrays (canonical surface, encoder samples, code
distribution) are read-only views. The engine runs with the GIL released. Errors
are the command line's one-line messages: IoError (an OSError), FormatError and
ShapeError (ValueErrors), ValueError, TypeError for a wrong dtype.
"""
import json
from dataclasses import dataclass, field
from typing import Callable, List, Optional

import numpy as np

from ._core import FormatError, IoError, ShapeError, Store, __version__
from ._core import Model as _CoreModel
from ._core import TrainOptions as _TrainOptions
from ._core import _train
from ._core import read_mesh as _read_mesh
from ._core import write_mesh as _write_mesh

__all__ = ["Model", "Mesh", "FitResult", "FitStage", "Store", "read_mesh", "write_mesh", "train",
           "to_torch_state_dict", "from_torch_state_dict", "IoError", "FormatError", "ShapeError",
           "__version__"]


@dataclass
class Mesh:
    """A triangle mesh: vertices (V, 3) float32, faces (F, 3) int32, uv (V, 2) or None."""
    vertices: np.ndarray
    faces: np.ndarray
    uv: Optional[np.ndarray] = None


def read_mesh(path) -> Mesh:
    """Reads a .ply or .obj mesh with the command line's checks (IoError, FormatError naming the file)."""
    vertices, faces, uv, _ = _read_mesh(str(path))
    return Mesh(vertices, faces, uv)


def write_mesh(path, vertices, faces=None, uv=None):
    """Writes a .ply (binary) or .obj mesh atomically; `vertices` may also be a Mesh."""
    if isinstance(vertices, Mesh):
        vertices, faces, uv = vertices.vertices, vertices.faces if faces is None else faces, vertices.uv
    _write_mesh(str(path), vertices, faces, uv)


@dataclass
class FitStage:
    name: str              # "global", "regions" or "per-vertex"
    iterations: int
    stop_reason: str       # "iterations", "tolerance" or "time limit"
    seconds: float
    error: np.ndarray      # mean distance per iteration, model units


@dataclass
class FitResult:
    """codes: one code (C,) for a global fit, else (K, C) with code_of_point (N,) saying
    which code each point decodes with: pass both to Model.decode."""
    codes: np.ndarray
    code_of_point: Optional[np.ndarray]
    stages: List[FitStage] = field(default_factory=list)
    seconds: float = 0.0

    @property
    def error(self) -> float:
        """The last stage's final mean distance (on the fitted points, model units)."""
        return float(self.stages[-1].error[-1])


class Model:
    """A model file's network (and format 2's linear basis) with its canonical surface.

    Read-only views: canonical_vertices (V, 3), canonical_faces (F, 3), canonical_uv or
    None, encoder_samples (faces (S,), barycentric (S, 3)) or None, code_distribution
    (mean (C,), covariance (C, C)) or None. config is MODEL-SPEC's config object.

    encode(points, offsets, mask=None): the code of any point set on the canonical
    surface (canonical positions and offsets, N x 3 each). encode_mesh(vertices, mask=,
    landmarks=, markers=, points=): a mesh in the canonical topology, as `encode --mesh`.
    decode(codes, points, context=None, code_of_point=None, chunk=256, memory_budget=bytes):
    offsets (N, 3) for one code (C,), (B, N, 3) for codes (B, C). sample(count, seed, scale),
    interpolate(a, b, steps), expression_code(identity, blendweights), state_dict(),
    save(path): see docs/PYTHON.md.
    """
    __slots__ = ("_m",)

    def __init__(self, core):
        self._m = core

    @classmethod
    def load(cls, path) -> "Model":
        return cls(_CoreModel.load(str(path)))

    def __getattr__(self, name):
        return getattr(self._m, name)

    def with_state_dict(self, tensors) -> "Model":
        """A copy with every network tensor replaced (MODEL-SPEC names, the layout's shapes, finite)."""
        return Model(self._m.with_state_dict(tensors))

    @property
    def config(self) -> dict:
        return json.loads(self.config_json)

    @property
    def recipe(self) -> Optional[dict]:
        """How `train` made the model, when it recorded it."""
        return json.loads(self.recipe_json) if self.recipe_json else None

    def __repr__(self):
        c = self.config
        return (f"<shape_transformer.Model {self.path!r}: {c['format']}, code {c['code_size']}, width {c['width']}, "
                f"{len(self.canonical_vertices)} canonical vertices, units {c['units']}>")

    def fit(self, target, points=None, *, faces=None, init="encoder", regions=None, per_vertex=False,
            blendweights=None, iterations=300, time_limit=0.0, tolerance=1e-4, lr=0.03, local_lr=0.1,
            local_prior=0.0, subset=4096, subset_seed=0, chunk=256,
            progress: Optional[Callable[[str, int, float], None]] = None) -> FitResult:
        """Codes that decode to `target` (N, 3 vertex positions), by Adam through the decoder,
        as `shape-transformer fit` does (the same defaults).

        points: the canonical positions of the target's vertices (N, 3); None: the target is
        in the model's canonical topology. init: "encoder", "zero" or a code. regions: a region
        index per point (then one code per region), or per_vertex=True (one per point).
        blendweights: a disentangled model's known expression (fits the identity only).
        subset: the global stage fits on this many random points (0: all). progress is called
        with (stage, iteration, mean distance) after each iteration; Ctrl-C stops the fit.
        """
        if blendweights is not None:
            blendweights = self._weights(blendweights)
        r = self._fit(target, points, faces, init, regions, per_vertex, blendweights, iterations, time_limit,
                      tolerance, lr, local_lr, local_prior, subset, subset_seed, chunk, progress)
        stages = [FitStage(s["name"], s["iterations"], s["stop_reason"], s["seconds"], s["error"])
                  for s in r["stages"]]
        return FitResult(r["codes"], r["code_of_point"], stages, r["seconds"])

    def _weights(self, blendweights):
        """Blend weights as an array in expression_names' order, from a dict {name: weight}
        (missing names are 0) or an array of that order."""
        if not isinstance(blendweights, dict):
            return blendweights
        names = self.expression_names
        unknown = sorted(set(blendweights) - set(names))
        if unknown:
            raise ValueError(f"blendweights: {unknown[0]!r} is not one of the model's expression names")
        return np.array([blendweights.get(n, 0.0) for n in names], dtype=np.float32)

    def expression_code(self, identity, blendweights):
        """A disentangled model's code: `identity` (identity_code_size,) with the expression
        that `blendweights` (a dict by name, or an array in expression_names' order) give."""
        return self._m.expression_code(identity, self._weights(blendweights))

    def split_code(self, code):
        """A disentangled model's code as (identity, expression) views."""
        k = self.identity_code_size
        if k == 0:
            raise ValueError(f"{self.path}: not a disentangled model (train --disentangle)")
        code = np.asarray(code)
        return code[..., :k], code[..., k:]


def to_torch_state_dict(model: Model) -> dict:
    """The network's tensors as a PyTorch state dict (MODEL-SPEC names), loadable into
    shape_transformer.torch_network.ShapeTransformer(model.config)."""
    import torch
    return {name: torch.from_numpy(a) for name, a in model.state_dict().items()}


def from_torch_state_dict(model: Model, state_dict: dict) -> Model:
    """A copy of `model` with the network's tensors taken from a PyTorch state dict
    (extra entries such as buffers are ignored; every network tensor must be there)."""
    names = set(model.state_dict().keys())
    tensors = {}
    for name, t in state_dict.items():
        if name not in names:
            continue
        if hasattr(t, "detach"):
            t = t.detach().to("cpu").float().numpy()
        tensors[name] = t
    return model.with_state_dict(tensors)


# train's options that make a recipe: with none of them, train picks one for the store
_RECIPE_OPTIONS = {"config", "init", "steps", "batch", "encoder_samples", "decoder_points", "lr", "warmup",
                   "lr_half_life", "weight_decay", "loss", "disentangle", "vary_sampling", "code_table", "code_lr",
                   "augment_blend", "expression_delta", "linear", "linear_similarity", "linear_regions",
                   "linear_softness", "linear_mirror", "linear_region_seed", "resume"}


def train(data, out, *, progress: Optional[Callable[[dict], None]] = None, **options) -> dict:
    """Trains a model on a dataset store (`prepare`'s output) and writes it to `out`, with
    the command line's flow graph and options (docs/CLI.md, train; --time-limit is
    time_limit, --memory-limit memory_limit and --target-cache target_cache in MiB, --loss
    loss="squared"|"distance").
    With no recipe option, train picks the recipe for the store and says why.

    progress is called on this thread with a dict per step (step, steps, loss, lr, val_mm
    or None, elapsed, steps_per_second). Ctrl-C (or an exception in progress) stops the
    run after the step in progress and raises; nothing is written to `out` then.
    Returns steps, final_loss, final_val_mm, early_stopped, data_wait_fraction, store_read_mib.
    """
    o = _TrainOptions()
    o.data, o.out = str(data), str(out)
    for name, value in options.items():
        if name == "loss":
            if value not in ("squared", "distance"):
                raise ValueError(f"loss must be 'squared' or 'distance', not {value!r}")
            o.distance_loss = value == "distance"
            continue
        if name in ("auto_recipe", "data", "out") or not hasattr(o, name):
            raise TypeError(f"train() got an unexpected option {name!r}")
        setattr(o, name, str(value) if name in ("config", "init", "checkpoint_dir", "log_json", "uv_mesh")
                else value)
    o.auto_recipe = not (_RECIPE_OPTIONS & options.keys())
    return _train(o, progress)

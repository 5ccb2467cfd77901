// The Python module `shape_transformer._core`: the engine's models, meshes,
// stores and training on numpy arrays (docs/PYTHON.md). The pure-Python
// package shape_transformer/__init__.py wraps it (the config as a dict, the
// mesh and fit result types, PyTorch interop).
//
// Conventions:
//  - Arrays in: any floating dtype (float32 C-contiguous is read in place, others
//    are converted once), the shape and finiteness checked with a ValueError that
//    names the argument; other dtypes are a TypeError.
//  - Arrays out own their buffers (the engine's result, moved, not copied); the
//    model's own tensors are read-only views that keep the model alive.
//  - The GIL is released while the engine runs; fit and train check for Ctrl-C.
//  - The project's errors become Python exceptions with the same one-line message:
//    IoError (an OSError), FormatError and ShapeError (ValueErrors), ValueError.
#include <pybind11/functional.h>
#include <pybind11/numpy.h>
#include <pybind11/pybind11.h>
#include <pybind11/stl.h>
#include <pybind11/stl/filesystem.h>

#include <atomic>
#include <chrono>
#include <cmath>
#include <condition_variable>
#include <cstring>
#include <deque>
#include <filesystem>
#include <mutex>
#include <optional>
#include <thread>

#include "io/dataset_store.h"
#include "io/mesh_io.h"
#include "io/model_file.h"
#include "model/errors.h"
#include "model/network.h"
#include "pipeline/apps/applications.h"
#include "pipeline/apps/model_codes.h"
#include "pipeline/apps/model_input.h"
#include "pipeline/train/train.h"
#include "pipeline/option_names.h"
#include "pipeline/version.h"

namespace py = pybind11;
using namespace st;

namespace {

// ---------------------------------------------------------------- arrays in

std::string typeName(py::handle h) { return py::str(py::type::handle_of(h).attr("__name__")); }

/// A float32 C-contiguous view of `h` (converted when it is another floating
/// dtype or layout); TypeError for a non-array or a non-floating dtype.
py::array_t<float, py::array::c_style> floatArray(py::handle h, const std::string& name) {
  if (h.is_none()) throw py::type_error(name + ": expected a float32 array, got None");
  py::array a = py::array::ensure(h);
  if (!a) throw py::type_error(name + ": expected a float32 array, got " + typeName(h));
  const char kind = a.dtype().kind();
  if (kind != 'f')
    throw py::type_error(name + ": dtype " + std::string(py::str(a.dtype())) +
                         ", expected float32 (or another floating type)");
  return py::array_t<float, py::array::c_style | py::array::forcecast>::ensure(a);
}

void checkFinite(const float* p, size_t n, const std::string& name, Index cols) {
  for (size_t i = 0; i < n; ++i)
    if (!std::isfinite(p[i]))
      throw py::value_error(name + ": row " + std::to_string(i / size_t(cols)) + " holds NaN or Inf");
}

std::string shapeText(const py::array& a) {
  std::string s = "(";
  for (py::ssize_t k = 0; k < a.ndim(); ++k) s += (k ? ", " : "") + std::to_string(a.shape(k));
  return s + (a.ndim() == 1 ? ",)" : ")");
}

/// An N x cols float matrix (cols = 3 for points and offsets).
Mat<float> matrixArg(py::handle h, const std::string& name, Index cols) {
  auto a = floatArray(h, name);
  if (a.ndim() != 2 || a.shape(1) != cols)
    throw py::value_error(name + ": shape " + shapeText(a) + ", expected (N, " + std::to_string(cols) + ")");
  const Index n = a.shape(0);
  checkFinite(a.data(), size_t(n * cols), name, cols);
  return Eigen::Map<const Mat<float>>(a.data(), n, cols);
}

/// Points read in place: the array (float32 C-contiguous: the caller's own buffer when it
/// was one, else one converted copy) and the engine's view of it.
struct PointsArg {
  py::array_t<float, py::array::c_style> array;
  Eigen::Map<const Mat<float>> map;
};
PointsArg pointsArg(py::handle h, const std::string& name) {
  auto a = floatArray(h, name);
  if (a.ndim() != 2 || a.shape(1) != 3)
    throw py::value_error(name + ": shape " + shapeText(a) + ", expected (N, 3)");
  const Index n = a.shape(0);
  checkFinite(a.data(), size_t(n * 3), name, 3);
  const float* data = a.data();
  return PointsArg{std::move(a), Eigen::Map<const Mat<float>>(data, n, 3)};
}

/// Codes: (C,) is one code, (B, C) several; ValueError for another code size.
Mat<float> codesArg(py::handle h, const std::string& name, int C, bool* single) {
  auto a = floatArray(h, name);
  if (a.ndim() != 1 && a.ndim() != 2)
    throw py::value_error(name + ": shape " + shapeText(a) + ", expected (" + std::to_string(C) + ",) or (B, " +
                          std::to_string(C) + ")");
  const Index n = a.ndim() == 1 ? 1 : a.shape(0), c = a.shape(a.ndim() - 1);
  if (c != C)
    throw py::value_error(name + ": " + std::to_string(c) + " entries per code, the model's code has " +
                          std::to_string(C));
  if (n == 0) throw py::value_error(name + ": no codes");
  if (single) *single = a.ndim() == 1;
  checkFinite(a.data(), size_t(n * c), name, c);
  return Eigen::Map<const Mat<float>>(a.data(), n, c);
}

RowVec<float> codeArg(py::handle h, const std::string& name, int C) {
  bool single = false;
  const Mat<float> m = codesArg(h, name, C, &single);
  if (!single) throw py::value_error(name + ": expected one code of shape (" + std::to_string(C) + ",)");
  return m.row(0);
}

/// Integers (int or uint dtypes), 1-d of length n (n < 0: any), each in [0, limit).
std::vector<int64_t> indexArg(py::handle h, const std::string& name, Index n, Index limit) {
  py::array a = py::array::ensure(h);
  if (!a) throw py::type_error(name + ": expected an integer array, got " + typeName(h));
  if (a.dtype().kind() != 'i' && a.dtype().kind() != 'u')
    throw py::type_error(name + ": dtype " + std::string(py::str(a.dtype())) + ", expected an integer type");
  auto ai = py::array_t<int64_t, py::array::c_style | py::array::forcecast>::ensure(a);
  if (ai.ndim() != 1 || (n >= 0 && ai.shape(0) != n))
    throw py::value_error(name + ": shape " + shapeText(ai) + ", expected (" + (n >= 0 ? std::to_string(n) : "N") +
                          ",)");
  std::vector<int64_t> out(ai.data(), ai.data() + ai.shape(0));
  for (size_t i = 0; i < out.size(); ++i)
    if (out[i] < 0 || out[i] >= limit)
      throw py::value_error(name + ": entry " + std::to_string(i) + " is " + std::to_string(out[i]) +
                            ", outside [0, " + std::to_string(limit) + ")");
  return out;
}

/// A boolean mask of n entries (dtype bool).
std::vector<char> maskArg(py::handle h, const std::string& name, Index n) {
  py::array a = py::array::ensure(h);
  if (!a) throw py::type_error(name + ": expected a boolean array, got " + typeName(h));
  if (a.dtype().kind() != 'b')
    throw py::type_error(name + ": dtype " + std::string(py::str(a.dtype())) + ", expected bool");
  auto ab = py::array_t<bool, py::array::c_style | py::array::forcecast>::ensure(a);
  if (ab.ndim() != 1 || ab.shape(0) != n)
    throw py::value_error(name + ": shape " + shapeText(ab) + ", expected (" + std::to_string(n) + ",)");
  std::vector<char> keep(static_cast<size_t>(n));
  for (Index i = 0; i < n; ++i) keep[size_t(i)] = ab.data()[i] ? 1 : 0;
  if (std::find(keep.begin(), keep.end(), char(1)) == keep.end())
    throw py::value_error(name + ": the mask keeps no point");
  return keep;
}

io::Faces facesArg(py::handle h, const std::string& name, Index vertices) {
  py::array a = py::array::ensure(h);
  if (!a) throw py::type_error(name + ": expected an integer array, got " + typeName(h));
  if (a.dtype().kind() != 'i' && a.dtype().kind() != 'u')
    throw py::type_error(name + ": dtype " + std::string(py::str(a.dtype())) + ", expected an integer type");
  auto ai = py::array_t<int64_t, py::array::c_style | py::array::forcecast>::ensure(a);
  if (ai.ndim() != 2 || ai.shape(1) != 3)
    throw py::value_error(name + ": shape " + shapeText(ai) + ", expected (F, 3)");
  io::Faces f(ai.shape(0), 3);
  for (py::ssize_t i = 0; i < ai.shape(0) * 3; ++i) {
    const int64_t v = ai.data()[i];
    if (v < 0 || v >= vertices)
      throw py::value_error(name + ": face " + std::to_string(i / 3) + " names vertex " + std::to_string(v) +
                            ", outside [0, " + std::to_string(vertices) + ")");
    f.data()[i] = int32_t(v);
  }
  return f;
}

// ---------------------------------------------------------------- arrays out

template <class M>
py::array ownedArray(M&& value, std::vector<py::ssize_t> shape) {
  using Scalar = typename std::decay_t<M>::Scalar;
  auto* p = new std::decay_t<M>(std::forward<M>(value));
  py::capsule owner(p, [](void* q) { delete static_cast<std::decay_t<M>*>(q); });
  return py::array_t<Scalar>(shape, p->data(), owner);
}

py::array ownedMatrix(Mat<float>&& m) {
  const py::ssize_t r = m.rows(), c = m.cols();
  return ownedArray(std::move(m), {r, c});
}

/// A read-only view of `data` that keeps `owner` alive.
template <class T>
py::array readOnlyView(const T* data, std::vector<py::ssize_t> shape, py::handle owner) {
  py::array a = py::array_t<T>(shape, data, owner);
  a.attr("flags").attr("writeable") = false;
  return a;
}

// ---------------------------------------------------------------- Ctrl-C

/// Raises KeyboardInterrupt (or another pending signal's exception) in the thread that holds the GIL.
void checkSignals() {
  if (PyErr_CheckSignals() != 0) throw py::error_already_set();
}

// ---------------------------------------------------------------- the model

struct PyModel {
  io::Model m;
  std::string path;
  std::mutex workspaceMutex;
  Workspace<float> workspace;  // reused by decode calls that find it free

  int C() const { return m.config().codeSize; }
  ChunkOptions chunkOf(long chunk, double memoryBudget) const {
    if (chunk < 1) throw py::value_error("chunk must be at least 1");
    if (!(memoryBudget >= 0)) throw py::value_error("memory_budget must be non-negative (bytes)");
    ChunkOptions c;
    c.chunk = chunk;
    c.memoryBudget = size_t(memoryBudget);
    return c;
  }
  /// Where points lie on the canonical surface (format 2 only; empty otherwise).
  std::vector<SurfacePoint> located(PointsRef<float> points, const io::Faces* faces, const std::string& what) const {
    if (m.config().linearCodeSize == 0) return {};
    return pipeline::canonicalLocations(m, points, faces, what);
  }
};

std::shared_ptr<PyModel> loadModel(const std::filesystem::path& file) {
  const std::string path = file.string();
  auto p = std::make_shared<PyModel>();
  {
    py::gil_scoped_release release;
    p->m = io::loadModel(path);
  }
  p->path = path;
  return p;
}

std::shared_ptr<PyModel> copyModel(const PyModel& from) {
  auto p = std::make_shared<PyModel>();
  p->m = from.m;
  p->path = from.path;
  return p;
}

py::array encodeImpl(PyModel& self, py::handle points, py::handle offsets, py::handle mask, long chunk) {
  pipeline::PointSet in;
  in.positions = matrixArg(points, "points", 3);
  in.offsets = matrixArg(offsets, "offsets", 3);
  if (in.positions.rows() != in.offsets.rows())
    throw py::value_error("offsets: " + std::to_string(in.offsets.rows()) + " rows, points has " +
                          std::to_string(in.positions.rows()));
  if (in.positions.rows() == 0) throw py::value_error("points: no points");
  if (!mask.is_none()) {
    const std::vector<char> keep = maskArg(mask, "mask", in.positions.rows());
    std::vector<Index> rows;
    for (size_t i = 0; i < keep.size(); ++i)
      if (keep[i]) rows.push_back(Index(i));
    in.positions = Mat<float>(in.positions(rows, Eigen::all));
    in.offsets = Mat<float>(in.offsets(rows, Eigen::all));
  }
  const ChunkOptions opt = self.chunkOf(chunk, 0);
  RowVec<float> z;
  {
    py::gil_scoped_release release;
    in.at = self.located(in.positions, nullptr, "points");
    z = pipeline::encodeCode(self.m, in, nullptr, opt);
  }
  if (!z.allFinite()) throw py::value_error(self.path + ": the encoder produced a non-finite code");
  return ownedArray(std::move(z), {py::ssize_t(self.C())});
}

py::array encodeMeshImpl(PyModel& self, py::handle vertices, py::handle mask, py::handle landmarks, long markers,
                         long markerSeed, long points, long pointsSeed, long chunk) {
  const Index V = self.m.canonical.vertices.rows();
  const Mat<float> v = matrixArg(vertices, "vertices", 3);
  if (v.rows() != V)
    throw py::value_error("vertices: " + std::to_string(v.rows()) + " rows, the model's canonical has " +
                          std::to_string(V) + " vertices (encode a mesh of another topology with encode(points, offsets))");
  if (markers < 0 || points < 0) throw py::value_error("markers and points must be non-negative");
  if (markerSeed < 0 || pointsSeed < 0) throw py::value_error("seeds must be non-negative");
  pipeline::EncoderSelection sel;
  if (!mask.is_none()) sel.keep = maskArg(mask, "mask", V);
  if (!landmarks.is_none()) {
    for (int64_t i : indexArg(landmarks, "landmarks", -1, V)) sel.vertices.push_back(Index(i));
    if (sel.vertices.empty()) throw py::value_error("landmarks: no vertex given");
  }
  sel.markers = markers;
  sel.markerSeed = uint64_t(markerSeed);
  sel.subset = points;
  sel.subsetSeed = uint64_t(pointsSeed);
  const ChunkOptions opt = self.chunkOf(chunk, 0);
  RowVec<float> z;
  {
    py::gil_scoped_release release;
    z = pipeline::encodeMesh(self.m, v, sel, "vertices", opt);
  }
  if (!z.allFinite()) throw py::value_error(self.path + ": the encoder produced a non-finite code");
  return ownedArray(std::move(z), {py::ssize_t(self.C())});
}

py::array decodeImpl(PyModel& self, py::handle codes, py::handle points, py::handle context, py::handle codeOfPoint,
                     py::handle faces, long chunk, double memoryBudget) {
  bool single = false;
  const Mat<float> table = codesArg(codes, "codes", self.C(), &single);
  const PointsArg pa = pointsArg(points, "points");  // read in place, not copied
  const Eigen::Map<const Mat<float>>& p = pa.map;
  if (p.rows() == 0) throw py::value_error("points: no points");
  const ChunkOptions opt = self.chunkOf(chunk, memoryBudget);
  std::optional<io::Faces> f;
  if (!faces.is_none()) f = facesArg(faces, "faces", p.rows());
  std::optional<PointsArg> ctx;
  if (!context.is_none()) {
    ctx.emplace(pointsArg(context, "context"));
    if (ctx->map.rows() == 0) throw py::value_error("context: no points");
  }
  std::vector<DecoderCodes<float>> list;
  if (!codeOfPoint.is_none()) {  // one decode: a code per point from the table (regions, per-vertex fits)
    const std::vector<int64_t> idx = indexArg(codeOfPoint, "code_of_point", p.rows(), table.rows());
    DecoderCodes<float> c;
    c.tables.push_back(table);
    c.tokenCode.assign(idx.begin(), idx.end());
    if (!context.is_none())
      throw py::value_error("context decodes against one code per decode; it does not combine with code_of_point");
    list.push_back(std::move(c));
    single = true;
  } else {
    for (Index b = 0; b < table.rows(); ++b) list.push_back(DecoderCodes<float>::global(table.row(b)));
  }
  const Index N = p.rows();
  const py::ssize_t B = py::ssize_t(list.size());
  Mat<float> one;
  py::array_t<float> many;
  if (!single) many = py::array_t<float>({B, py::ssize_t(N), py::ssize_t(3)});
  float* manyData = single ? nullptr : many.mutable_data();
  bool finite = true;
  {
    py::gil_scoped_release release;
    const std::vector<SurfacePoint> at = self.located(p, f ? &*f : nullptr, "points");
    // the model's workspace when no other call holds it (Python threads may decode at once)
    std::unique_lock<std::mutex> lock(self.workspaceMutex, std::try_to_lock);
    Workspace<float> own;
    Workspace<float>* ws = lock.owns_lock() ? &self.workspace : &own;
    for (size_t b = 0; b < list.size(); ++b) {
      Mat<float> off;
      if (ctx) {
        off = decode(self.m.params, list[b], p, decoderContext(self.m.params, list[b], ctx->map, opt, ws), opt, ws);
        if (!at.empty()) off += pipeline::linearPart(self.m, list[b], at);
      } else {
        off = pipeline::decodeOffsets(self.m, list[b], p, opt, ws, &at);
      }
      finite = finite && off.allFinite();
      if (single)
        one = std::move(off);
      else
        std::memcpy(manyData + size_t(b) * size_t(N) * 3, off.data(), sizeof(float) * size_t(N) * 3);
    }
  }
  if (!finite) throw py::value_error(self.path + ": the decoder produced non-finite offsets");
  if (single) return ownedMatrix(std::move(one));
  return many;
}

py::dict fitImpl(PyModel& self, py::handle target, py::handle points, py::handle faces, py::handle init,
                 py::handle regions, bool perVertex, py::handle blendweights, long iterations, double timeLimit,
                 double tolerance, double lr, double localLr, double localPrior, long subset, long subsetSeed,
                 long chunk, py::handle progress) {
  const io::Model& m = self.m;
  const int C = self.C();
  const Mat<float> t = matrixArg(target, "target", 3);
  const bool canonical = points.is_none();
  const Mat<float> pos = canonical ? m.canonical.vertices : matrixArg(points, "points", 3);
  if (t.rows() != pos.rows())
    throw py::value_error("target: " + std::to_string(t.rows()) + " rows, " +
                          (canonical ? std::string("the model's canonical has ") : std::string("points has ")) +
                          std::to_string(pos.rows()) + (canonical ? " vertices (give points= for another topology)" : ""));
  if (canonical && !faces.is_none())
    throw py::value_error("faces: the target is in the canonical topology (faces go with points=)");
  std::optional<io::Faces> f = canonical ? std::optional<io::Faces>(m.canonical.faces) : std::nullopt;
  if (!faces.is_none()) f = facesArg(faces, "faces", pos.rows());
  if (iterations < 0) throw py::value_error("iterations must be non-negative");
  if (!(timeLimit >= 0)) throw py::value_error("time_limit must be non-negative");
  if (subset < 0 || subsetSeed < 0) throw py::value_error("subset and subset_seed must be non-negative");
  if (perVertex && !regions.is_none()) throw py::value_error("per_vertex and regions exclude each other");
  if (localPrior > 0 && regions.is_none() && !perVertex)
    throw py::value_error("local_prior goes with per_vertex or regions");
  std::vector<int32_t> region;
  if (!regions.is_none())
    for (int64_t r : indexArg(regions, "regions", pos.rows(), std::numeric_limits<int32_t>::max()))
      region.push_back(int32_t(r));
  const Index Cid = m.config().identityCodeSize;
  std::vector<float> known;
  if (!blendweights.is_none()) {
    if (!m.config().disentangled())
      throw py::value_error(self.path + ": blendweights needs a disentangled model (train --disentangle)");
    const Mat<float> w = matrixArg(floatArray(blendweights, "blendweights").reshape({py::ssize_t(1), py::ssize_t(-1)}),
                                   "blendweights", Index(m.expressionNames.size()));
    known.assign(w.data(), w.data() + w.size());
  }
  const ChunkOptions opt = self.chunkOf(chunk, double(ChunkOptions{}.memoryBudget));
  const Mat<float> offsets = t - pos;
  RowVec<float> initial;
  if (py::isinstance<py::str>(init)) {
    const std::string s = py::str(init);
    if (s == "zero") {
      initial = RowVec<float>::Zero(C);
    } else if (s == "encoder") {
      py::gil_scoped_release release;
      if (canonical) {
        initial = pipeline::encodeMesh(m, t, pipeline::EncoderSelection{}, "target", opt);
      } else {
        pipeline::PointSet in = pipeline::topologyEncoderInput(pos, t, {}, "target");
        in.at = self.located(in.positions, nullptr, "points");
        initial = pipeline::encodeCode(m, in, nullptr, opt);
      }
    } else {
      throw py::value_error("init must be 'encoder', 'zero' or a code, not '" + s + "'");
    }
  } else {
    initial = codeArg(init, "init", C);
  }
  pipeline::FitOptions fo;
  if (!known.empty()) {
    initial = disentangledCode(m.params, RowVec<float>(initial.head(Cid)),
                               RowVec<float>(Eigen::Map<const RowVec<float>>(known.data(), Index(known.size()))));
    fo.fixedTail = C - Cid;
  }
  fo.iterations = iterations;
  fo.timeLimit = timeLimit;
  fo.tolerance = tolerance;
  fo.learningRate = lr;
  fo.localLearningRate = localLr;
  fo.localPrior = localPrior;
  fo.points = subset;
  fo.pointsSeed = uint64_t(subsetSeed);
  fo.chunk = opt;
  if (m.linear) fo.linear = &*m.linear;
  // progress and Ctrl-C: the fit runs on this thread, so the callback takes the GIL back
  std::optional<py::error_already_set> raised;
  py::object callback = py::reinterpret_borrow<py::object>(progress);
  std::atomic<bool> failed{false};
  fo.progress = [&](const std::string& stage, long it, double err) {
    if (failed) throw std::runtime_error("fit stopped");
    py::gil_scoped_acquire gil;
    try {
      checkSignals();
      if (!callback.is_none()) callback(stage, it, err);
    } catch (py::error_already_set& e) {
      raised.emplace(std::move(e));
      failed = true;
      throw std::runtime_error("fit stopped");
    }
  };
  pipeline::FitResult r;
  try {
    py::gil_scoped_release release;
    if (m.linear) fo.linearAt = self.located(pos, f ? &*f : nullptr, "points");
    r = pipeline::fitCodes(m.params, initial, pos, offsets, fo, region.empty() ? nullptr : &region, perVertex);
  } catch (const std::runtime_error&) {
    if (raised) throw *raised;
    throw;
  }
  py::dict out;
  Mat<float> table = r.codes.tables[0];
  const bool one = table.rows() == 1 && r.codes.tokenCode.empty();
  if (one)
    out["codes"] = ownedArray(RowVec<float>(table.row(0)), {py::ssize_t(C)});
  else
    out["codes"] = ownedMatrix(std::move(table));
  if (r.codes.tokenCode.empty())
    out["code_of_point"] = py::none();
  else
    out["code_of_point"] = ownedArray(Eigen::Matrix<int32_t, Eigen::Dynamic, 1>(Eigen::Map<const Eigen::Matrix<int32_t, Eigen::Dynamic, 1>>(
                                          r.codes.tokenCode.data(), Index(r.codes.tokenCode.size()))),
                                      {py::ssize_t(r.codes.tokenCode.size())});
  py::list stages;
  for (const pipeline::FitStage& s : r.stages) {
    py::dict d;
    d["name"] = s.name;
    d["iterations"] = s.iterations;
    d["stop_reason"] = s.stopReason;
    d["seconds"] = s.seconds;
    d["error"] = py::array_t<double>(py::ssize_t(s.error.size()), s.error.data());
    stages.append(d);
  }
  out["stages"] = stages;
  out["seconds"] = r.seconds;
  return out;
}

py::dict stateDict(const PyModel& self) {
  py::dict d;
  const float* base = self.m.params.data();
  for (const TensorSlot& s : self.m.params.layout->tensors()) {
    std::vector<py::ssize_t> shape(s.shape.begin(), s.shape.end());
    py::array_t<float> a(shape);
    std::memcpy(a.mutable_data(), base + s.offset, sizeof(float) * size_t(s.size()));
    d[py::str(s.name)] = a;
  }
  return d;
}

std::shared_ptr<PyModel> withStateDict(const PyModel& self, const py::dict& tensors) {
  auto out = copyModel(self);
  const ParameterLayout& layout = *self.m.params.layout;
  for (auto item : tensors) {
    const std::string name = py::str(item.first);
    if (!layout.find(name)) throw py::value_error(name + ": not a tensor of this model's layout (MODEL-SPEC names)");
  }
  float* base = out->m.params.data();
  for (const TensorSlot& s : layout.tensors()) {
    if (!tensors.contains(s.name)) throw py::value_error(s.name + ": missing from the state dict");
    auto a = floatArray(tensors[py::str(s.name)], s.name);
    bool same = a.ndim() == py::ssize_t(s.shape.size());
    for (size_t k = 0; same && k < s.shape.size(); ++k) same = a.shape(py::ssize_t(k)) == s.shape[k];
    if (!same) {
      std::string want = "(";
      for (size_t k = 0; k < s.shape.size(); ++k) want += (k ? ", " : "") + std::to_string(s.shape[k]);
      throw py::value_error(s.name + ": shape " + shapeText(a) + ", the layout's is " + want + (s.shape.size() == 1 ? ",)" : ")"));
    }
    checkFinite(a.data(), size_t(s.size()), s.name, s.shape.back());
    std::memcpy(base + s.offset, a.data(), sizeof(float) * size_t(s.size()));
  }
  return out;
}

// ---------------------------------------------------------------- meshes and stores

py::tuple readMesh(const std::filesystem::path& file) {
  const std::string path = file.string();
  io::Mesh mesh;
  {
    py::gil_scoped_release release;
    mesh = io::readMesh(path);
  }
  const py::ssize_t V = mesh.vertices.rows(), F = mesh.faces.rows();
  py::object uv = py::none();
  if (mesh.uv.rows() > 0) uv = ownedMatrix(std::move(mesh.uv));
  return py::make_tuple(ownedMatrix(std::move(mesh.vertices)), ownedArray(std::move(mesh.faces), {F, 3}), uv, V);
}

void writeMesh(const std::filesystem::path& file, py::handle vertices, py::handle faces, py::handle uv) {
  io::Mesh mesh;
  mesh.vertices = matrixArg(vertices, "vertices", 3);
  if (!faces.is_none()) mesh.faces = facesArg(faces, "faces", mesh.vertices.rows());
  if (!uv.is_none()) {
    mesh.uv = matrixArg(uv, "uv", 2);
    if (mesh.uv.rows() != mesh.vertices.rows())
      throw py::value_error("uv: " + std::to_string(mesh.uv.rows()) + " rows, vertices has " +
                            std::to_string(mesh.vertices.rows()));
  }
  py::gil_scoped_release release;
  io::writeMesh(file.string(), mesh);
}

struct PyStore {
  std::unique_ptr<io::DatasetStore> store;
  size_t check(long scan) const {
    if (scan < 0 || size_t(scan) >= store->scans().size())
      throw py::index_error("scan " + std::to_string(scan) + " outside [0, " + std::to_string(store->scans().size()) +
                            ")");
    return size_t(scan);
  }
  /// Scan s's offsets in the canonical's vertex order (the store keeps them permuted).
  Mat<float> offsets(size_t s) const {
    const io::StoreTopology& t = store->topologies()[size_t(store->scans()[s].topology)];
    const Mat<float> rows = store->offsets(s, 0, t.vertices);
    Mat<float> out(t.vertices, 3);
    for (Index r = 0; r < t.vertices; ++r) out.row(t.permutation[size_t(r)]) = rows.row(r);
    return out;
  }
};

// ---------------------------------------------------------------- train

py::dict trainImpl(const pipeline::TrainOptions& given, py::handle progress) {
  pipeline::TrainOptions o = given;
  std::atomic<bool> stop{false};
  o.stop = &stop;
  std::mutex mu;
  std::condition_variable cv;
  std::deque<pipeline::TrainProgress> queue;
  bool done = false;
  if (!progress.is_none())
    o.onStep = [&](const pipeline::TrainProgress& p) {
      std::lock_guard<std::mutex> l(mu);
      queue.push_back(p);
      cv.notify_one();
    };
  pipeline::TrainResult result;
  std::exception_ptr failure;
  // training runs on its own thread; this one keeps the GIL's side: the callback and Ctrl-C
  std::thread worker([&] {
    try {
      result = pipeline::runTrain(o);
    } catch (...) {
      failure = std::current_exception();
    }
    std::lock_guard<std::mutex> l(mu);
    done = true;
    cv.notify_one();
  });
  std::optional<py::error_already_set> raised;
  py::object callback = py::reinterpret_borrow<py::object>(progress);
  for (bool finished = false; !finished;) {
    std::deque<pipeline::TrainProgress> batch;
    {
      py::gil_scoped_release release;
      std::unique_lock<std::mutex> l(mu);
      cv.wait_for(l, std::chrono::milliseconds(50), [&] { return done || !queue.empty(); });
      batch.swap(queue);
      finished = done;
    }
    try {
      for (const pipeline::TrainProgress& p : batch) {
        if (raised) break;
        py::dict d;
        d["step"] = p.step;
        d["steps"] = p.steps;
        d["loss"] = p.loss;
        d["lr"] = p.lr;
        d["val_mm"] = p.valMm >= 0 ? py::object(py::float_(p.valMm)) : py::object(py::none());
        d["elapsed"] = p.elapsed;
        d["steps_per_second"] = p.stepsPerSecond;
        callback(d);
      }
      if (!raised) checkSignals();
    } catch (py::error_already_set& e) {
      if (!raised) raised.emplace(std::move(e));
      stop = true;
    }
  }
  {
    py::gil_scoped_release release;
    worker.join();
  }
  if (raised) throw *raised;
  if (failure) std::rethrow_exception(failure);
  if (result.interrupted) throw std::runtime_error("train: stopped");  // a stop is always a raised error, above
  py::dict out;
  out["steps"] = result.steps;
  out["final_loss"] = result.finalLoss;
  out["final_val_mm"] = result.finalValMm >= 0 ? py::object(py::float_(result.finalValMm)) : py::object(py::none());
  out["early_stopped"] = result.earlyStopped;
  out["data_wait_fraction"] = result.dataWaitFraction;
  out["val_every"] = result.valEvery;
  out["validation_seconds"] = result.validationSeconds;
  out["store_read_mib"] = double(result.storeBytesRead) / 1048576.0;
  return out;
}

}  // namespace

PYBIND11_MODULE(_core, mod) {
  mod.doc() = "shape-transformer's engine on numpy arrays (docs/PYTHON.md); use the package shape_transformer";
  mod.attr("__version__") = pipeline::version();

  static py::exception<IoError> ioError(mod, "IoError", PyExc_OSError);
  static py::exception<FormatError> formatError(mod, "FormatError", PyExc_ValueError);
  static py::exception<ShapeError> shapeError(mod, "ShapeError", PyExc_ValueError);
  py::register_exception_translator([](std::exception_ptr p) {
    try {
      if (p) std::rethrow_exception(p);
    } catch (const IoError& e) {
      PyErr_SetString(ioError.ptr(), e.what());
    } catch (const FormatError& e) {
      PyErr_SetString(formatError.ptr(), e.what());
    } catch (const ShapeError& e) {
      PyErr_SetString(shapeError.ptr(), e.what());
    } catch (const st::ParameterError& e) {  // named as the keyword arguments are
      PyErr_SetString(PyExc_ValueError, pipeline::renderOptions(e, "", '_').c_str());
    } catch (const st::ValueError& e) {
      PyErr_SetString(PyExc_ValueError, e.what());
    } catch (const st::Error& e) {
      PyErr_SetString(PyExc_RuntimeError, e.what());
    }
  });

  py::class_<PyModel, std::shared_ptr<PyModel>>(mod, "Model")
      .def_static("load", &loadModel, py::arg("path"), "Reads a model file (format 1 or 2).")
      .def_readonly("path", &PyModel::path)
      .def_property_readonly("config_json", [](const PyModel& s) { return io::configToJson(s.m.config()); })
      .def_property_readonly("code_size", [](const PyModel& s) { return s.C(); })
      .def_property_readonly("identity_code_size", [](const PyModel& s) { return s.m.config().identityCodeSize; })
      .def_property_readonly("linear_code_size", [](const PyModel& s) { return s.m.config().linearCodeSize; })
      .def_property_readonly("units", [](const PyModel& s) { return s.m.config().units; })
      .def_property_readonly("expression_names", [](const PyModel& s) { return s.m.expressionNames; })
      .def_property_readonly("recipe_json", [](const PyModel& s) { return s.m.recipe; })
      .def_property_readonly("parameter_count", [](const PyModel& s) { return s.m.params.values.size(); })
      .def_property_readonly("canonical_vertices",
                             [](py::object self) {
                               const PyModel& s = self.cast<const PyModel&>();
                               const Mat<float>& v = s.m.canonical.vertices;
                               return readOnlyView(v.data(), {v.rows(), 3}, self);
                             })
      .def_property_readonly("canonical_faces",
                             [](py::object self) {
                               const PyModel& s = self.cast<const PyModel&>();
                               const io::Faces& f = s.m.canonical.faces;
                               return readOnlyView(f.data(), {f.rows(), 3}, self);
                             })
      .def_property_readonly("canonical_uv",
                             [](py::object self) -> py::object {
                               const PyModel& s = self.cast<const PyModel&>();
                               const Mat<float>& uv = s.m.canonical.uv;
                               if (uv.rows() == 0) return py::none();
                               return readOnlyView(uv.data(), {uv.rows(), 2}, self);
                             })
      .def_property_readonly("encoder_samples",
                             [](py::object self) -> py::object {
                               const PyModel& s = self.cast<const PyModel&>();
                               if (!s.m.samples) return py::none();
                               const io::EncoderSamples& e = *s.m.samples;
                               return py::make_tuple(
                                   readOnlyView(e.face.data(), {py::ssize_t(e.face.size())}, self),
                                   readOnlyView(e.barycentric.data(), {e.barycentric.rows(), 3}, self));
                             })
      .def_property_readonly("code_distribution",
                             [](py::object self) -> py::object {
                               const PyModel& s = self.cast<const PyModel&>();
                               if (!s.m.codeDistribution) return py::none();
                               const io::CodeDistribution& d = *s.m.codeDistribution;
                               return py::make_tuple(
                                   readOnlyView(d.mean.data(), {d.mean.size()}, self),
                                   readOnlyView(d.covariance.data(), {d.covariance.rows(), d.covariance.cols()}, self));
                             })
      .def("encode", &encodeImpl, py::arg("points"), py::arg("offsets"), py::arg("mask") = py::none(),
           py::arg("chunk") = 256)
      .def("encode_mesh", &encodeMeshImpl, py::arg("vertices"), py::arg("mask") = py::none(),
           py::arg("landmarks") = py::none(), py::arg("markers") = 0, py::arg("marker_seed") = 0,
           py::arg("points") = 0, py::arg("points_seed") = 0, py::arg("chunk") = 256)
      .def("decode", &decodeImpl, py::arg("codes"), py::arg("points"), py::arg("context") = py::none(),
           py::arg("code_of_point") = py::none(), py::arg("faces") = py::none(), py::arg("chunk") = 256,
           py::arg("memory_budget") = double(ChunkOptions{}.memoryBudget))
      .def("_fit", &fitImpl, py::arg("target"), py::arg("points"), py::arg("faces"), py::arg("init"),
           py::arg("regions"), py::arg("per_vertex"), py::arg("blendweights"), py::arg("iterations"),
           py::arg("time_limit"), py::arg("tolerance"), py::arg("lr"), py::arg("local_lr"), py::arg("local_prior"),
           py::arg("subset"), py::arg("subset_seed"), py::arg("chunk"), py::arg("progress"))
      .def(
          "sample",
          [](const PyModel& s, long count, long seed, double scale) {
            if (!s.m.codeDistribution)
              throw py::value_error(s.path + ": the model holds no code distribution (train writes one)");
            if (count < 1) throw py::value_error("count must be at least 1");
            if (seed < 0) throw py::value_error("seed must be non-negative");
            const std::vector<RowVec<float>> codes =
                pipeline::sampleCodes(*s.m.codeDistribution, count, uint64_t(seed), scale);
            Mat<float> out(Index(codes.size()), s.C());
            for (size_t i = 0; i < codes.size(); ++i) out.row(Index(i)) = codes[i];
            return ownedMatrix(std::move(out));
          },
          py::arg("count"), py::arg("seed") = 0, py::arg("scale") = 1.0)
      .def(
          "interpolate",
          [](const PyModel& s, py::handle a, py::handle b, long steps) {
            if (steps < 2) throw py::value_error("steps must be at least 2");
            const std::vector<RowVec<float>> codes =
                pipeline::interpolateCodes(codeArg(a, "a", s.C()), codeArg(b, "b", s.C()), steps);
            Mat<float> out(Index(codes.size()), s.C());
            for (size_t i = 0; i < codes.size(); ++i) out.row(Index(i)) = codes[i];
            return ownedMatrix(std::move(out));
          },
          py::arg("a"), py::arg("b"), py::arg("steps"))
      .def(
          "expression_code",
          [](const PyModel& s, py::handle identity, py::handle weights) {
            if (!s.m.config().disentangled())
              throw py::value_error(s.path + ": not a disentangled model (train --disentangle)");
            const Index Cid = s.m.config().identityCodeSize;
            const Mat<float> id = matrixArg(floatArray(identity, "identity").reshape({py::ssize_t(1), py::ssize_t(-1)}),
                                            "identity", Cid);
            const Mat<float> w = matrixArg(floatArray(weights, "blendweights").reshape({py::ssize_t(1), py::ssize_t(-1)}),
                                           "blendweights", Index(s.m.expressionNames.size()));
            RowVec<float> z = disentangledCode(s.m.params, RowVec<float>(id.row(0)), RowVec<float>(w.row(0)));
            return ownedArray(std::move(z), {py::ssize_t(s.C())});
          },
          py::arg("identity"), py::arg("blendweights"))
      .def("state_dict", &stateDict, "The network's tensors by MODEL-SPEC name (float32 copies).")
      .def("with_state_dict", &withStateDict, py::arg("tensors"),
           "A copy of the model with every network tensor replaced (all names, the layout's shapes, finite).")
      .def(
          "save",
          [](const PyModel& s, const std::filesystem::path& path) {
            py::gil_scoped_release release;
            io::saveModel(path.string(), s.m);
          },
          py::arg("path"));

  py::class_<PyStore>(mod, "Store")
      .def(py::init([](const std::filesystem::path& dir) {
             PyStore s;
             s.store = std::make_unique<io::DatasetStore>(dir.string());
             return s;
           }),
           py::arg("path"))
      .def("__len__", [](const PyStore& s) { return s.store->scans().size(); })
      .def_property_readonly("units", [](const PyStore& s) { return s.store->units(); })
      .def_property_readonly("topology_count", [](const PyStore& s) { return s.store->topologies().size(); })
      .def("scan_info",
           [](const PyStore& s, long i) {
             const io::StoreScan& sc = s.store->scans()[s.check(i)];
             py::dict d;
             d["path"] = sc.path;
             d["subject"] = sc.subject;
             d["expression"] = sc.expression;
             d["split"] = sc.split;
             d["topology"] = sc.topology;
             py::dict w;
             for (const auto& [name, value] : sc.blendweights) w[py::str(name)] = value;
             d["blendweights"] = w;
             return d;
           })
      .def("offsets", [](const PyStore& s, long i) {
        const size_t scan = s.check(i);
        Mat<float> off;
        {
          py::gil_scoped_release release;
          off = s.offsets(scan);
        }
        return ownedMatrix(std::move(off));
      })
      .def("canonical", [](const PyStore& s, long t) {
        if (t < 0 || size_t(t) >= s.store->topologies().size())
          throw py::index_error("topology " + std::to_string(t) + " outside [0, " +
                                std::to_string(s.store->topologies().size()) + ")");
        const io::Mesh& m = s.store->topologies()[size_t(t)].canonical;
        return py::make_tuple(ownedMatrix(Mat<float>(m.vertices)), ownedArray(io::Faces(m.faces), {m.faces.rows(), 3}));
      });

  mod.def("read_mesh", &readMesh, py::arg("path"));
  mod.def("write_mesh", &writeMesh, py::arg("path"), py::arg("vertices"), py::arg("faces") = py::none(),
          py::arg("uv") = py::none());

  py::class_<pipeline::TrainOptions>(mod, "TrainOptions")
      .def(py::init<>())
      .def_readwrite("data", &pipeline::TrainOptions::data)
      .def_readwrite("out", &pipeline::TrainOptions::out)
      .def_readwrite("config", &pipeline::TrainOptions::config)
      .def_readwrite("checkpoint_dir", &pipeline::TrainOptions::checkpointDir)
      .def_readwrite("log_json", &pipeline::TrainOptions::logJson)
      .def_readwrite("uv_mesh", &pipeline::TrainOptions::uvMesh)
      .def_readwrite("init", &pipeline::TrainOptions::init)
      .def_readwrite("steps", &pipeline::TrainOptions::steps)
      .def_readwrite("time_limit", &pipeline::TrainOptions::timeLimit)
      .def_readwrite("seed", &pipeline::TrainOptions::seed)
      .def_readwrite("resume", &pipeline::TrainOptions::resume)
      .def_readwrite("batch", &pipeline::TrainOptions::batch)
      .def_readwrite("encoder_samples", &pipeline::TrainOptions::encoderSamples)
      .def_readwrite("decoder_points", &pipeline::TrainOptions::decoderPoints)
      .def_readwrite("lr", &pipeline::TrainOptions::learningRate)
      .def_readwrite("warmup", &pipeline::TrainOptions::warmup)
      .def_readwrite("lr_half_life", &pipeline::TrainOptions::lrHalfLife)
      .def_readwrite("weight_decay", &pipeline::TrainOptions::weightDecay)
      .def_readwrite("distance_loss", &pipeline::TrainOptions::distanceLoss)
      .def_readwrite("val_every", &pipeline::TrainOptions::valEvery)
      .def_readwrite("val_scans", &pipeline::TrainOptions::valScans)
      .def_readwrite("checkpoint_every", &pipeline::TrainOptions::checkpointEvery)
      .def_readwrite("keep", &pipeline::TrainOptions::keep)
      .def_readwrite("patience", &pipeline::TrainOptions::patience)
      .def_readwrite("memory_limit", &pipeline::TrainOptions::memoryLimitMiB)
      .def_readwrite("target_cache", &pipeline::TrainOptions::targetCacheMiB)
      .def_readwrite("chunk", &pipeline::TrainOptions::chunk)
      .def_readwrite("disentangle", &pipeline::TrainOptions::disentangle)
      .def_readwrite("vary_sampling", &pipeline::TrainOptions::varySampling)
      .def_readwrite("code_table", &pipeline::TrainOptions::codeTable)
      .def_readwrite("code_lr", &pipeline::TrainOptions::codeLr)
      .def_readwrite("augment_blend", &pipeline::TrainOptions::augmentBlend)
      .def_readwrite("expression_delta", &pipeline::TrainOptions::expressionDelta)
      .def_readwrite("linear", &pipeline::TrainOptions::linear)
      .def_readwrite("linear_similarity", &pipeline::TrainOptions::linearSimilarity)
      .def_readwrite("linear_regions", &pipeline::TrainOptions::linearRegions)
      .def_readwrite("linear_softness", &pipeline::TrainOptions::linearSoftness)
      .def_readwrite("linear_mirror", &pipeline::TrainOptions::linearMirror)
      .def_readwrite("linear_region_seed", &pipeline::TrainOptions::linearRegionSeed)
      .def_readwrite("auto_recipe", &pipeline::TrainOptions::autoRecipe)
      .def_readwrite("quiet", &pipeline::TrainOptions::quiet);
  mod.def("_train", &trainImpl, py::arg("options"), py::arg("progress"));
}

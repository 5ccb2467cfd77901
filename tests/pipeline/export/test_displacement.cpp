// Direct offset export (the offset maps against the decoder), baking,
// displacing, and the mesh diagnostics.
#include <gtest/gtest.h>

#include <tbb/global_control.h>

#include <cmath>
#include <functional>
#include <set>

#include "geometry/normals.h"
#include "geometry/subdivision.h"
#include "geometry/uv_raster.h"
#include "io/mesh_io.h"
#include "model/errors.h"
#include "model/init.h"
#include "pipeline/export/displacement.h"
#include "tests/common/meshes.h"
#include "tests/common/temp_dir.h"

namespace st::pipeline {
namespace {

using st::test::expectThrowContaining;
using st::test::grid;
using st::test::uvMesh;

TEST(UvRaster, DiagnosticsCountDegenerateUvsAndNonManifoldEdges) {
  io::Mesh m = uvMesh({{0, 0}, {1, 0}, {0, 1}, {0.5f, 0.5f}, {0.2f, 0.2f}}, {{0, 1, 2}, {0, 1, 3}, {0, 1, 4}, {2, 3, 4}});
  m.uv.row(4) = m.uv.row(3) * 0.4f;  // (0.2, 0.2): on the line from (0, 0) to (0.5, 0.5)
  m.uv.row(2) << 0.1f, 0.1f;         // triangle 2, 3, 4 collinear in UV
  const MeshDiagnostics d = diagnose(m);
  EXPECT_EQ(d.nonManifoldEdges, 1u);  // edge 0-1 in three triangles
  EXPECT_EQ(d.degenerateUvTriangles, 1u);
}

/// A small initialised model (width 16, 2 heads, 8-d codes) and a global code of it.
struct SmallModel {
  Parameters<float> params;
  DecoderCodes<float> codes;
};
SmallModel smallModel(int blocks, uint64_t seed, float step, float first) {
  ModelConfig c;
  c.width = 16;
  c.heads = 2;
  c.encoderBlocks = c.decoderBlocks = blocks;
  c.mlpRatio = 2;
  c.codeSize = 8;
  RowVec<float> z(8);
  for (int i = 0; i < 8; ++i) z[i] = step * float(i) + first;
  return {initializeParameters(std::make_shared<const ParameterLayout>(c), seed), DecoderCodes<float>::global(z)};
}

TEST(OffsetMaps, TexelsHoldTheDecodedOffsetsAndTheNormalComponent) {
  const SmallModel sm = smallModel(1, 3, 0.3f, -1.0f);
  const Parameters<float>& p = sm.params;
  const DecoderCodes<float>& codes = sm.codes;
  const io::Mesh m = uvMesh({{0.1f, 0.1f}, {0.9f, 0.1f}, {0.9f, 0.9f}, {0.1f, 0.9f}, {1.2f, 0.2f}, {1.8f, 0.2f},
                             {1.5f, 0.8f}},
                            {{0, 1, 2}, {0, 2, 3}, {4, 5, 6}});
  OffsetMapOptions o;
  o.resolution = 32;
  o.gutter = 2;
  const std::map<int, io::ExrImage> maps = offsetMaps(p, codes, m.vertices, m, o);
  ASSERT_EQ(maps.size(), 2u);
  // the same texels decoded directly
  const std::vector<geometry::TexelSample> s = geometry::rasterizeUv(m, 32);
  Mat<float> P(Index(s.size()), 3);
  for (size_t i = 0; i < s.size(); ++i) {
    P.row(Index(i)).setZero();
    for (int k = 0; k < 3; ++k) P.row(Index(i)) += s[i].bary[k] * m.vertices.row(m.faces(s[i].face, k));
  }
  const Mat<float> off = decode(p, codes, P);
  const Mat<float> normals = geometry::vertexNormals(m.vertices, m.faces);
  for (size_t i = 0; i < s.size(); ++i) {
    const io::ExrImage& im = maps.at(s[i].udim);
    const size_t t = size_t(s[i].y) * 32 + size_t(s[i].x);
    for (int k = 0; k < 3; ++k) EXPECT_EQ(im.channel(std::string(1, "RGB"[k]), "t")[t], off(Index(i), k));
    EXPECT_EQ(im.channel("mask", "t")[t], 1.0f);
    Eigen::RowVector3f n = Eigen::RowVector3f::Zero();
    for (int k = 0; k < 3; ++k) n += s[i].bary[k] * normals.row(m.faces(s[i].face, k));
    EXPECT_NEAR(im.channel("disp", "t")[t], off.row(Index(i)).dot(n.normalized()), 1e-5f);
  }
  // gutter: uncovered texels next to covered ones hold values, far ones stay 0
  const io::ExrImage& a = maps.at(1001);
  const std::vector<float>& mask = a.channel("mask", "t");
  const std::vector<float>& r = a.channel("R", "t");
  EXPECT_EQ(mask[0], 0.0f);  // the corner texel is 3 texels from the covered square: beyond 2 rings
  EXPECT_EQ(r[0], 0.0f);
  size_t padded = 0;
  for (size_t t = 0; t < mask.size(); ++t) padded += mask[t] == 0.0f && r[t] != 0.0f;
  EXPECT_GT(padded, 0u);
}

TEST(OffsetMaps, AMapDecodedAgainstTheVerticesHoldsTheMeshDecodeAtThem) {
  // a 6 x 6 grid whose vertices sit at texel centres: the map sampled at the
  // vertices' UVs is decode on the mesh, when the texels are decoded against the
  // vertices (the default of export-offsets); as their own set they are not
  const SmallModel sm = smallModel(2, 4, 0.25f, -0.9f);
  const Parameters<float>& p = sm.params;
  const DecoderCodes<float>& codes = sm.codes;
  constexpr int R = 32, n = 6;
  std::vector<std::array<float, 2>> uv;
  std::vector<std::array<int32_t, 3>> tris;
  for (int j = 0; j < n; ++j)
    for (int i = 0; i < n; ++i) uv.push_back({(4.0f * float(i) + 2.5f) / R, (4.0f * float(j) + 2.5f) / R});
  for (int j = 0; j + 1 < n; ++j)
    for (int i = 0; i + 1 < n; ++i) {
      const int32_t a = j * n + i;
      tris.push_back({a, a + 1, a + n + 1});
      tris.push_back({a, a + n + 1, a + n});
    }
  io::Mesh m = uvMesh(uv, tris);
  for (Index v = 0; v < m.vertices.rows(); ++v) m.vertices(v, 2) = 0.3f * std::sin(4.0f * m.vertices(v, 0));
  const Mat<float> mesh = decode(p, codes, m.vertices);
  OffsetMapOptions o;
  o.resolution = R;
  o.gutter = 1;
  o.context = &m.vertices;
  const io::ExrImage withContext = offsetMaps(p, codes, m.vertices, m, o).at(1001);
  o.context = nullptr;
  const io::ExrImage alone = offsetMaps(p, codes, m.vertices, m, o).at(1001);
  double worstContext = 0, worstAlone = 0;
  for (Index v = 0; v < m.vertices.rows(); ++v)
    for (int k = 0; k < 3; ++k) {
      const std::string ch(1, "RGB"[k]);
      const double d = mesh(v, k);
      worstContext = std::max(worstContext, std::abs(sampleMap(withContext, withContext.channel(ch, "t"), m.uv(v, 0),
                                                               m.uv(v, 1)) - d));
      worstAlone = std::max(worstAlone, std::abs(sampleMap(alone, alone.channel(ch, "t"), m.uv(v, 0), m.uv(v, 1)) - d));
    }
  const double scale = mesh.cwiseAbs().maxCoeff();
  ASSERT_GT(scale, 1e-3);
  EXPECT_LT(worstContext, 1e-5 * scale);
  EXPECT_GT(worstAlone, 1e-3 * scale);  // the texels' own set is another context
}

}  // namespace
}  // namespace st::pipeline

namespace st::pipeline {
namespace {

using st::test::grid;

TEST(Bake, ADisplacedPlaneBakesToItsHeightInBothSpaces) {
  const auto height = [](double x, double y) { return 0.02 * std::sin(6.283185307 * x) * std::sin(6.283185307 * y); };
  const io::Mesh base = grid(8, 0, 1, [](double, double) { return 0.0; });
  const io::Mesh dense = grid(96, -0.05, 1.05, height);
  BakeOptions o;
  o.resolution = 48;
  o.gutter = 1;
  o.searchDistance = 0.1;
  const BakeResult tangent = bakeDisplacement(base, dense, o);
  ASSERT_EQ(tangent.tiles.size(), 1u);
  EXPECT_EQ(tangent.misses, 0u);
  EXPECT_EQ(tangent.texels, size_t(48 * 48));
  const io::ExrImage& im = tangent.tiles.at(1001);
  double worst = 0;
  for (int y = 0; y < 48; ++y)
    for (int x = 0; x < 48; ++x) {
      double u, v;
      io::texelCentre({1001, x, y}, 48, 48, u, v);
      const size_t t = size_t(y) * 48 + size_t(x);
      worst = std::max(worst, std::abs(double(im.channel("disp", "t")[t]) - height(u, v)));
      // the base is the xy plane: T = +x, B = +y, N = +z, so the vector is (0, 0, disp)
      EXPECT_NEAR(im.channel("R", "t")[t], 0.0f, 1e-6f);
      EXPECT_NEAR(im.channel("G", "t")[t], 0.0f, 1e-6f);
      EXPECT_EQ(im.channel("B", "t")[t], im.channel("disp", "t")[t]);
      EXPECT_EQ(im.channel("mask", "t")[t], 1.0f);
    }
  EXPECT_LT(worst, 0.01 * 0.04);  // 1 % of the displacement range
  EXPECT_NEAR(tangent.maxDisp, 0.02, 0.002);
  EXPECT_NEAR(tangent.minDisp, -0.02, 0.002);
  o.space = BakeSpace::Object;
  const BakeResult object = bakeDisplacement(base, dense, o);
  EXPECT_EQ(object.tiles.at(1001).channel("B", "t"), im.channel("B", "t"));
  // Blender's order (T, N, B): the normal component moves to G
  o.space = BakeSpace::Tangent;
  o.tangentOrder = TangentOrder::TNB;
  const BakeResult tnbBake = bakeDisplacement(base, dense, o);
  const io::ExrImage& tnb = tnbBake.tiles.at(1001);
  EXPECT_EQ(tnb.channel("G", "t"), im.channel("B", "t"));
  EXPECT_EQ(tnb.channel("B", "t"), im.channel("G", "t"));
  EXPECT_EQ(tnb.channel("R", "t"), im.channel("R", "t"));
}

TEST(Bake, OnACurvedBaseTheTangentVectorIsAlongTheNormalInEitherOrder) {
  // rays run along the interpolated normal, so the tangent-space vector has no T or B
  // component on any base: the tangent frame cannot change it, only the order can
  const io::Mesh base = io::readMesh(std::string(ST_SOURCE_DIR) + "/data/ict-face/neutral_uv.obj");
  geometry::Subdivided s = geometry::subdivideLinear(base, 1);
  for (Index v = 0; v < s.mesh.vertices.rows(); ++v) s.mesh.vertices.row(v) += 0.4f * s.normals.row(v);
  BakeOptions o;
  o.resolution = 64;
  for (const TangentOrder order : {TangentOrder::TBN, TangentOrder::TNB}) {
    o.tangentOrder = order;
    const BakeResult r = bakeDisplacement(base, s.mesh, o);
    size_t checked = 0;
    for (const auto& [udim, im] : r.tiles) {
      const std::vector<float>& mask = im.channel("mask", "t");
      const std::vector<float>& n = im.channel(order == TangentOrder::TBN ? "B" : "G", "t");
      const std::vector<float>& other = im.channel(order == TangentOrder::TBN ? "G" : "B", "t");
      for (size_t t = 0; t < mask.size(); ++t) {
        if (mask[t] == 0) continue;
        ++checked;
        EXPECT_NEAR(im.channel("R", "t")[t], 0.0f, 1e-5f);
        EXPECT_NEAR(other[t], 0.0f, 1e-5f);
        EXPECT_NEAR(n[t], im.channel("disp", "t")[t], 1e-6f);
      }
    }
    EXPECT_GT(checked, 1000u);
  }
}

TEST(Bake, RoundTripASubdividedBaseDisplacedByTheMapMatchesTheDenseSurface) {
  // the issue's check, at test size: within 1 % of the displacement range
  const auto height = [](double x, double y) { return 0.02 * std::sin(6.283185307 * x) * std::sin(6.283185307 * y); };
  const io::Mesh base = grid(8, 0, 1, [](double, double) { return 0.0; });
  const io::Mesh dense = grid(128, -0.05, 1.05, height);
  BakeOptions o;
  o.resolution = 128;
  o.searchDistance = 0.1;
  const BakeResult r = bakeDisplacement(base, dense, o);
  const geometry::Subdivided sub = geometry::subdivideLinear(base, 3);  // 8 x 8 cells -> 64 x 64
  const io::Mesh& fine = sub.mesh;
  ASSERT_EQ(fine.vertices.rows(), 65 * 65);
  const Mat<float> moved = displaceAlongNormals(fine, r.tiles, sub.normals);
  double sum = 0;
  for (Index v = 0; v < fine.vertices.rows(); ++v)
    sum += std::abs(double(moved(v, 2)) - height(double(fine.vertices(v, 0)), double(fine.vertices(v, 1))));
  EXPECT_LT(sum / double(fine.vertices.rows()), 0.01 * 0.04);
  // a UV in a tile that is not there
  io::Mesh other = fine;
  other.uv.col(0).array() += 1.0f;
  expectThrowContaining<ValueError>([&] { displaceAlongNormals(other, r.tiles); }, "UDIM tile 1002");
}

TEST(Bake, AKnownDisplacementOfTheFaceBakesBackAtFoldsToo) {
  // The bundled face subdivided twice and moved along its normals by a known h in
  // [-0.5, 0.5] mm: the covered texels of every tile bake back to h at their point
  // (lips, eyelids and ears, where a ray from one sheet meets another, included),
  // all but 0.1 %, and at most 0.1 % are missed
  const io::Mesh base = io::readMesh(std::string(ST_SOURCE_DIR) + "/data/ict-face/neutral_uv.obj");
  auto h = [](const Eigen::RowVector3f& p) {
    return 0.5 * std::sin(0.5 * p.x() + 0.3 * p.y()) * std::cos(0.17 * p.z());  // wavelengths >= 11 mm
  };
  geometry::Subdivided s = geometry::subdivideLinear(base, 2);
  for (Index v = 0; v < s.mesh.vertices.rows(); ++v)
    s.mesh.vertices.row(v) += float(h(s.mesh.vertices.row(v))) * s.normals.row(v);
  BakeOptions o;
  o.resolution = 512;
  o.space = BakeSpace::Object;
  const BakeResult r = bakeDisplacement(base, s.mesh, o);
  const std::vector<geometry::TexelSample> texels = geometry::rasterizeUv(base, o.resolution);
  std::map<int, std::array<size_t, 3>> perTile;  // covered, beyond 0.6 mm, missed
  for (const geometry::TexelSample& t : texels) {
    Eigen::RowVector3f p = Eigen::RowVector3f::Zero();
    for (int k = 0; k < 3; ++k) p += t.bary[k] * base.vertices.row(base.faces(t.face, k));
    const io::ExrImage& im = r.tiles.at(t.udim);
    const size_t px = size_t(t.y) * size_t(o.resolution) + size_t(t.x);
    auto& c = perTile[t.udim];
    ++c[0];
    if (im.channel("mask", "t")[px] == 0.0f)
      ++c[2];
    else if (std::abs(double(im.channel("disp", "t")[px]) - h(p)) > 0.6)
      ++c[1];
  }
  ASSERT_EQ(perTile.size(), 2u);
  for (const auto& [udim, c] : perTile) {
    EXPECT_LE(double(c[1]), 1e-3 * double(c[0])) << "tile " << udim << ": " << c[1] << " of " << c[0] << " beyond 0.6 mm";
    EXPECT_LE(double(c[2]), 1e-3 * double(c[0])) << "tile " << udim << ": " << c[2] << " of " << c[0] << " missed";
  }
}

/// Two grids as one mesh; `flipSecond`: the second wound the other way round.
io::Mesh twoSheets(const io::Mesh& a, const io::Mesh& b, bool flipSecond) {
  io::Mesh m = a;
  const Index V = a.vertices.rows(), F = a.faces.rows();
  m.vertices.conservativeResize(V + b.vertices.rows(), 3);
  m.vertices.bottomRows(b.vertices.rows()) = b.vertices;
  io::Faces fb = b.faces;
  if (flipSecond) fb.col(1).swap(fb.col(2));
  m.faces.conservativeResize(F + fb.rows(), 3);
  m.faces.bottomRows(fb.rows()) = fb.array() + int32_t(V);
  return m;
}

TEST(Bake, AtAFoldTheSheetFacingTheBasesWayWinsOverANearerOneFacingAway) {
  // lips: the base's own sheet lies 0.3 below it, wound like the base; over x > 0.7
  // the other lip lies 0.2 above it, wound the other way (facing the base): the
  // nearer hit there is the other lip's, the answer -0.3 everywhere
  const io::Mesh base = grid(4, 0, 1, [](double, double) { return 0.0; });
  auto bake = [&](const io::Mesh& dense) {
    BakeOptions o;
    o.resolution = 16;
    o.searchDistance = 1;
    return bakeDisplacement(base, dense, o);
  };
  for (const bool flipAll : {false, true}) {  // a dense mesh wound the other way round throughout: the same
    io::Mesh dense = twoSheets(grid(8, -0.1, 1.1, [](double, double) { return -0.3; }),
                               grid(4, 0.7, 1.1, [](double, double) { return 0.2; }), true);
    if (flipAll) dense.faces.col(1).swap(dense.faces.col(2));
    const BakeResult r = bake(dense);
    const std::vector<float>& d = r.tiles.at(1001).channel("disp", "t");
    const std::vector<float>& mask = r.tiles.at(1001).channel("mask", "t");
    size_t covered = 0;
    for (size_t t = 0; t < d.size(); ++t)
      if (mask[t] > 0) {
        ++covered;
        EXPECT_NEAR(d[t], -0.3f, 1e-5f) << "texel " << t << (flipAll ? " (wound the other way)" : "");
      }
    EXPECT_GT(covered, 100u);
    EXPECT_EQ(r.backFacing, 0u);
  }
  // where only a sheet facing away is in reach (the own sheet ends at x = 0.6), its
  // hit is kept and counted
  const BakeResult r = bake(twoSheets(grid(8, -0.1, 0.6, [](double, double) { return -0.3; }),
                                     grid(4, 0.7, 1.1, [](double, double) { return 0.2; }), true));
  const std::vector<float>& d = r.tiles.at(1001).channel("disp", "t");
  const std::vector<float>& mask = r.tiles.at(1001).channel("mask", "t");
  size_t own = 0, away = 0;
  for (size_t t = 0; t < d.size(); ++t) {
    if (mask[t] == 0) continue;
    own += std::abs(d[t] + 0.3f) < 1e-5f;
    away += std::abs(d[t] - 0.2f) < 1e-5f;
  }
  EXPECT_GT(own, 50u);
  EXPECT_GT(away, 20u);
  EXPECT_EQ(own + away, r.texels - r.misses);
  EXPECT_EQ(r.backFacing, away);
}

TEST(Bake, TheNearerSurfaceWinsWhicheverSideItIsOn) {
  const io::Mesh base = grid(4, 0, 1, [](double, double) { return 0.0; });
  for (const double nearer : {0.01, -0.01}) {
    // two layers: the nearer one at `nearer`, a farther one on the other side
    io::Mesh dense = grid(8, -0.1, 1.1, [&](double, double) { return nearer; });
    const io::Mesh far = grid(8, -0.1, 1.1, [&](double, double) { return -3 * nearer; });
    const Index V = dense.vertices.rows();
    dense.vertices.conservativeResize(2 * V, 3);
    dense.vertices.bottomRows(V) = far.vertices;
    dense.faces.conservativeResize(2 * far.faces.rows(), 3);
    dense.faces.bottomRows(far.faces.rows()) = far.faces.array() + int32_t(V);
    BakeOptions o;
    o.resolution = 16;
    o.searchDistance = 0.1;
    const BakeResult r = bakeDisplacement(base, dense, o);
    EXPECT_EQ(r.misses, 0u);
    EXPECT_NEAR(r.minDisp, nearer, 1e-6);
    EXPECT_NEAR(r.maxDisp, nearer, 1e-6);
  }
}

TEST(Bake, OneAndTwoThreadsBakeTheSameMaps) {
  const auto height = [](double x, double y) { return 0.02 * std::sin(6.283185307 * x) * std::cos(3.0 * y); };
  const io::Mesh base = grid(8, 0, 1, [](double, double) { return 0.0; });
  const io::Mesh dense = grid(64, -0.05, 1.05, height);
  BakeOptions o;
  o.resolution = 96;
  o.searchDistance = 0.1;
  auto bakeWith = [&](int threads) {
    tbb::global_control limit(tbb::global_control::max_allowed_parallelism, size_t(threads));
    return bakeDisplacement(base, dense, o);
  };
  const BakeResult one = bakeWith(1), two = bakeWith(2);
  ASSERT_EQ(one.tiles.size(), two.tiles.size());
  EXPECT_EQ(one.texels, two.texels);
  EXPECT_EQ(one.misses, two.misses);
  EXPECT_EQ(one.minDisp, two.minDisp);
  EXPECT_EQ(one.maxDisp, two.maxDisp);
  for (const auto& [udim, im] : one.tiles) EXPECT_EQ(im.channels, two.tiles.at(udim).channels) << udim;
  // and the rasteriser's texels are the bake's: every covered texel is masked
  const std::vector<geometry::TexelSample> texels = geometry::rasterizeUv(base, 96);
  EXPECT_EQ(texels.size(), one.texels);
}

TEST(Bake, MissesAreMaskedAndCounted) {
  const io::Mesh base = grid(4, 0, 1, [](double, double) { return 0.0; });
  const io::Mesh half = grid(16, -0.1, 0.5, [](double, double) { return 0.01; });  // covers x < 0.5 only
  BakeOptions o;
  o.resolution = 32;
  o.gutter = 0;
  o.searchDistance = 0.05;
  const BakeResult r = bakeDisplacement(base, half, o);
  EXPECT_EQ(r.misses, size_t(32 * 16));  // the right half of the columns
  const std::vector<float>& mask = r.tiles.at(1001).channel("mask", "t");
  EXPECT_EQ(mask[0], 1.0f);
  EXPECT_EQ(mask[31], 0.0f);
  EXPECT_NEAR(r.tiles.at(1001).channel("disp", "t")[0], 0.01f, 1e-6f);
  // too short a search finds nothing
  o.searchDistance = 0.005;
  EXPECT_EQ(bakeDisplacement(base, half, o).misses, size_t(32 * 32));
  io::Mesh empty;
  expectThrowContaining<ValueError>([&] { bakeDisplacement(base, empty, o); }, "no faces");
}

}  // namespace
}  // namespace st::pipeline

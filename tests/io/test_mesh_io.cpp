// Mesh files by extension (io/mesh_io.h): .ply and .obj written and read back
// alike, the extension decides, anything else is an IoError naming the file.
#include "io/mesh_io.h"

#include <gtest/gtest.h>

#include <filesystem>

#include "model/errors.h"
#include "tests/common/temp_dir.h"

namespace st::io {
namespace {

using test::expectThrowContaining;
using test::TempDir;

Mesh square() {
  Mesh m;
  m.vertices.resize(4, 3);
  m.vertices << 0, 0, 0, 1, 0, 0, 1, 1, 0.5f, 0, 1, -0.25f;
  m.faces.resize(2, 3);
  m.faces << 0, 1, 2, 0, 2, 3;
  return m;
}

TEST(MeshIo, PlyAndObjRoundTripTheSameMesh) {
  TempDir dir;
  const Mesh m = square();
  for (const char* name : {"m.ply", "m.obj", "M.PLY"}) {
    const std::string path = dir.file(name);
    writeMesh(path, m);
    const Mesh back = readMesh(path);
    EXPECT_EQ(back.vertices, m.vertices) << name;
    EXPECT_EQ(back.faces, m.faces) << name;
  }
  // the two formats hold the same mesh
  EXPECT_EQ(readMesh(dir.file("m.ply")).vertices, readMesh(dir.file("m.obj")).vertices);
}

TEST(MeshIo, OtherExtensionsAndMissingFilesAreNamed) {
  TempDir dir;
  expectThrowContaining<IoError>([&] { writeMesh(dir.file("m.stl"), square()); }, "m.stl");
  EXPECT_FALSE(std::filesystem::exists(dir.file("m.stl")));
  expectThrowContaining<IoError>([&] { readMesh(dir.file("m.off")); }, "m.off");
  expectThrowContaining<IoError>([&] { readMesh(dir.file("missing.ply")); }, "missing.ply");
}

}  // namespace
}  // namespace st::io

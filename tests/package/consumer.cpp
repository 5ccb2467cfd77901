// Uses every installed library once: the bundled face model found at run time
// (pipeline), Poisson-disk samples (geometry, OpenVDB), a projection onto the
// neutral (geometry, Embree), and a randomly initialised network's encode and
// decode (model). Prints the data folder it found; exits 1 when a result is wrong.
#include <cstdio>
#include <memory>
#include <string>
#include <vector>

#include "geometry/projection.h"
#include "geometry/surface_samples.h"
#include "io/embree/scene.h"
#include "io/linear_model.h"
#include "model/init.h"
#include "model/network.h"
#include "pipeline/data/bundled.h"

int main() {
  using namespace st;
  try {
    const std::string dir = pipeline::bundledDataDir();
    if (dir != ST_PACKAGE_DATA_DIR && std::getenv("ST_DATA_DIR") == nullptr) {
      std::fprintf(stderr, "found the data in %s, the package says %s\n", dir.c_str(), ST_PACKAGE_DATA_DIR);
      return 1;
    }
    const io::LinearShapeModel face = io::readLinearShapeModel(pipeline::bundledFaceModel());
    std::vector<double> a(5, 0.0), b;
    a[0] = 1.5;
    const Mat<float> shape = face.evaluate(a, b);

    const geometry::SurfaceSamples s = geometry::poissonDiskSamples(face.neutral, face.faces, 500, 7);
    const Mat<float> canonical = geometry::samplePositions(face.neutral, face.faces, s);
    const Mat<float> target = geometry::samplePositions(shape, face.faces, s);

    io::embree::Device device;
    const io::embree::TriangleScene scene(device, face.neutral, face.faces);
    const geometry::SurfaceProjection p = geometry::projectOntoSurface(scene, canonical);
    if (p.missed >= 0 || p.max > 1e-3) {
      std::fprintf(stderr, "samples of the neutral lie %g from it\n", p.max);
      return 1;
    }

    ModelConfig c;
    c.width = 16;
    c.heads = 2;
    c.encoderBlocks = c.decoderBlocks = 1;
    c.codeSize = 8;
    c.positionScale = 100;
    const Parameters<float> params = initializeParameters(std::make_shared<const ParameterLayout>(c), 1);
    const RowVec<float> code = encode(params, canonical, Mat<float>(target - canonical));
    const Mat<float> offsets = decode(params, DecoderCodes<float>::global(code), face.neutral);
    if (offsets.rows() != face.neutral.rows() || offsets.cols() != 3 || !offsets.allFinite()) {
      std::fprintf(stderr, "decode gave %ld x %ld offsets\n", long(offsets.rows()), long(offsets.cols()));
      return 1;
    }
    std::printf("data %s\ndecoded %ld points\n", dir.c_str(), long(offsets.rows()));
    return 0;
  } catch (const std::exception& e) {
    std::fprintf(stderr, "consumer: %s\n", e.what());
    return 1;
  }
}

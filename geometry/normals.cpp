#include "geometry/normals.h"

#include <cmath>
#include <vector>

namespace st::geometry {

Mat<float> vertexNormals(const Mat<float>& v, const io::Faces& faces) {
  std::vector<double> n(size_t(v.rows()) * 3, 0.0);
  for (Index f = 0; f < faces.rows(); ++f) {
    double e1[3], e2[3];
    for (int k = 0; k < 3; ++k) {
      e1[k] = double(v(faces(f, 1), k)) - double(v(faces(f, 0), k));
      e2[k] = double(v(faces(f, 2), k)) - double(v(faces(f, 0), k));
    }
    const double w[3] = {e1[1] * e2[2] - e1[2] * e2[1], e1[2] * e2[0] - e1[0] * e2[2],
                         e1[0] * e2[1] - e1[1] * e2[0]};  // twice the area, along the normal
    for (int c = 0; c < 3; ++c)
      for (int k = 0; k < 3; ++k) n[size_t(faces(f, c)) * 3 + size_t(k)] += w[k];
  }
  Mat<float> out(v.rows(), 3);
  for (Index i = 0; i < v.rows(); ++i) {
    const double* r = &n[size_t(i) * 3];
    const double len = std::sqrt(r[0] * r[0] + r[1] * r[1] + r[2] * r[2]);
    for (int k = 0; k < 3; ++k) out(i, k) = len > 0 ? float(r[k] / len) : 0.0f;
  }
  return out;
}

}  // namespace st::geometry

#include "pipeline/eval/plot.h"

#include <algorithm>
#include <cmath>
#include <cstdio>
#include <sstream>

#include "io/atomic_file.h"

namespace st::pipeline {
namespace {

std::string num(double v) {
  char b[32];
  std::snprintf(b, sizeof b, "%.4g", v);
  return b;
}

}  // namespace

void writeTrainingCurves(const std::string& path, const std::vector<double>& steps, const std::vector<double>& loss,
                         const std::vector<double>& valSteps, const std::vector<double>& valMm,
                         const std::string& valLabel) {
  const double W = 800, H = 420, left = 70, right = 70, top = 40, bottom = 50;
  const double pw = W - left - right, ph = H - top - bottom;
  double s0 = 0, s1 = 1;
  if (!steps.empty()) {
    s0 = std::min(steps.front(), valSteps.empty() ? steps.front() : valSteps.front());
    s1 = std::max(steps.back(), valSteps.empty() ? steps.back() : valSteps.back());
  }
  if (s1 <= s0) s1 = s0 + 1;
  // loss: log10 axis over whole decades
  double l0 = 1e300, l1 = -1e300;
  for (double l : loss)
    if (l > 0 && std::isfinite(l)) {
      l0 = std::min(l0, std::log10(l));
      l1 = std::max(l1, std::log10(l));
    }
  if (l0 > l1) l0 = l1 = 0;
  l0 = std::floor(l0);
  l1 = std::max(std::ceil(l1), l0 + 1);
  double v1 = 0;
  for (double v : valMm)
    if (std::isfinite(v)) v1 = std::max(v1, v);
  v1 = v1 > 0 ? v1 * 1.1 : 1;
  auto X = [&](double s) { return left + pw * (s - s0) / (s1 - s0); };
  auto YL = [&](double l) { return top + ph * (1 - (std::log10(l) - l0) / (l1 - l0)); };
  auto YV = [&](double v) { return top + ph * (1 - v / v1); };
  std::ostringstream o;
  o << "<svg xmlns=\"http://www.w3.org/2000/svg\" width=\"" << W << "\" height=\"" << H
    << "\" font-family=\"sans-serif\" font-size=\"12\">\n<rect width=\"100%\" height=\"100%\" fill=\"white\"/>\n";
  o << "<text x=\"" << W / 2 << "\" y=\"22\" text-anchor=\"middle\" font-size=\"15\">shape-transformer training</text>\n";
  o << "<rect x=\"" << left << "\" y=\"" << top << "\" width=\"" << pw << "\" height=\"" << ph
    << "\" fill=\"none\" stroke=\"#444\"/>\n";
  for (double d = l0; d <= l1 + 1e-9; d += 1) {
    const double y = top + ph * (1 - (d - l0) / (l1 - l0));
    o << "<line x1=\"" << left << "\" x2=\"" << left + pw << "\" y1=\"" << y << "\" y2=\"" << y
      << "\" stroke=\"#ddd\"/><text x=\"" << left - 6 << "\" y=\"" << y + 4 << "\" text-anchor=\"end\" fill=\"#1f5fa8\">1e"
      << num(d) << "</text>\n";
  }
  for (int k = 0; k <= 5; ++k) {
    const double v = v1 * k / 5, y = YV(v);
    o << "<text x=\"" << left + pw + 6 << "\" y=\"" << y + 4 << "\" fill=\"#c0392b\">" << num(v) << "</text>\n";
    const double s = s0 + (s1 - s0) * k / 5;
    char label[32];
    std::snprintf(label, sizeof label, "%.0f", std::round(s));
    o << "<text x=\"" << X(s) << "\" y=\"" << top + ph + 18 << "\" text-anchor=\"middle\">" << label << "</text>\n";
  }
  o << "<text x=\"" << left + pw / 2 << "\" y=\"" << H - 12 << "\" text-anchor=\"middle\">step</text>\n";
  o << "<text transform=\"translate(18," << top + ph / 2 << ") rotate(-90)\" text-anchor=\"middle\" fill=\"#1f5fa8\">"
    << "training loss (normalised MSE, log)</text>\n";
  o << "<text transform=\"translate(" << W - 14 << "," << top + ph / 2
    << ") rotate(90)\" text-anchor=\"middle\" fill=\"#c0392b\">" << valLabel << "</text>\n";
  // the raw loss, light (at most ~2000 points: a long run is thinned evenly),
  // and its running mean over 2 % of the run, dark
  const size_t n = std::min(steps.size(), loss.size());
  const size_t stride = std::max<size_t>(1, n / 2000);
  o << "<polyline fill=\"none\" stroke=\"#9dbbe0\" stroke-width=\"1\" points=\"";
  for (size_t i = 0; i < n; i += stride)
    if (loss[i] > 0 && std::isfinite(loss[i])) o << X(steps[i]) << "," << YL(loss[i]) << " ";
  o << "\"/>\n<polyline fill=\"none\" stroke=\"#1f5fa8\" stroke-width=\"2\" points=\"";
  const size_t window = std::max<size_t>(1, n / 50);
  double run = 0;
  size_t inRun = 0;
  for (size_t i = 0; i < n; ++i) {
    if (loss[i] > 0 && std::isfinite(loss[i])) {
      run += loss[i];
      ++inRun;
    }
    if (i >= window && loss[i - window] > 0 && std::isfinite(loss[i - window])) {
      run -= loss[i - window];
      --inRun;
    }
    if (inRun && (i % stride == 0 || i + 1 == n) && run > 0) o << X(steps[i]) << "," << YL(run / double(inRun)) << " ";
  }
  o << "\"/>\n<polyline fill=\"none\" stroke=\"#c0392b\" stroke-width=\"2\" points=\"";
  for (size_t i = 0; i < valSteps.size() && i < valMm.size(); ++i)
    if (std::isfinite(valMm[i])) o << X(valSteps[i]) << "," << YV(valMm[i]) << " ";
  o << "\"/>\n";
  for (size_t i = 0; i < valSteps.size() && i < valMm.size(); ++i)
    if (std::isfinite(valMm[i]))
      o << "<circle cx=\"" << X(valSteps[i]) << "\" cy=\"" << YV(valMm[i]) << "\" r=\"3\" fill=\"#c0392b\"/>\n";
  if (!valMm.empty())
    o << "<text x=\"" << left + pw - 6 << "\" y=\"" << top + 16 << "\" text-anchor=\"end\" fill=\"#c0392b\">last: "
      << num(valMm.back()) << " mm</text>\n";
  o << "</svg>\n";
  const std::string text = o.str();
  io::AtomicFile f(path);
  f.write(text.data(), text.size());
  f.commit();
}

}  // namespace st::pipeline

// The command line, export-offsets, bake, evaluate-surface, displace: displacement maps and surfaces.
#include <vector>

#include "model/errors.h"
#include "pipeline/cli/commands.h"
#include "pipeline/cli/flags.h"

namespace st::cli {

void addExportCommands(std::vector<Command>& c) {
  using ExportOffsets = pipeline::ExportOffsetsOptions;
  using Bake = pipeline::BakeCommandOptions;
  using EvaluateSurface = pipeline::EvaluateSurfaceOptions;
  using Displace = pipeline::DisplaceOptions;
  c.push_back({"export-offsets",
               "decoded offsets rasterised over a UV layout as displacement EXRs (PREFIX.<udim>.exr, no rays)",
               "export-offsets --model M --code CODE.json [--uv-mesh MESH] --out PREFIX [--resolution R] [--gutter G] "
               "[--midlevel M] [--context-mesh MESH | --texel-context] [--compression zip|piz] [--tiled]",
               {Flag{"--model", "M", "model file", true}.to(&ExportOffsets::model),
                Flag{"--code", "CODE.json", "the shape code to decode", true}.to(&ExportOffsets::code),
                Flag{"--uv-mesh", "MESH",
                 "the canonical topology with UVs (e.g. data/ict-face/neutral_uv.obj; default: the model's own UVs)",
                 false}.to(&ExportOffsets::uvMesh),
                Flag{"--out", "PREFIX",
                 "writes PREFIX.<udim>.exr (R, G, B: the offset), PREFIX.disp.<udim>.exr (Y: along the normal) and "
                 "PREFIX.mask.<udim>.exr (Y: coverage) for every UDIM tile the layout touches, and PREFIX.base.obj "
                 "(the surface they displace)",
                 true, Kind::OutPrefix}.to(&ExportOffsets::out),
                Flag{"--midlevel", "M", "added to every stored value, for hosts that clamp negatives (default 0)", false}
                 .to(&ExportOffsets::midlevel),
                Flag{"--context-mesh", "MESH",
                 "decode the texels against these canonical points (default: the canonical's vertices)", false}
                  .to(&ExportOffsets::contextMesh),
                Flag{"--texel-context", "", "decode the texels as their own set (no context)", false}
                 .to(&ExportOffsets::texelContext),
                Flag{"--resolution", "R", "texels per tile side (default 1024)", false}.to(&ExportOffsets::resolution),
                Flag{"--gutter", "G", "rings of gutter padding (default 4)", false}.to(&ExportOffsets::gutter),
                Flag{"--compression", "zip|piz", "lossless EXR compression (default zip)", false}
                 .to(&ExportOffsets::compression),
                Flag{"--tiled", "", "tiled instead of scanline EXR", false}.to(&ExportOffsets::tiled),
                Flag{"--chunk", "N", "tokens per tile (default 256)", false}.to(&ExportOffsets::chunk)},
               [](const auto& a) {
                 pipeline::ExportOffsetsOptions o;
                 a.into(o);
                 pipeline::runExportOffsets(o);
               }});
  c.back().doc = R"md(The decoded offsets as displacement maps, without rays: every texel of the
UV layout of `MESH` (the canonical topology with per-corner or per-vertex
UVs, e.g. `data/ict-face/neutral_uv.obj`) whose centre lies in a UV
triangle becomes the canonical surface point at the same barycentric
position, decoded **against the canonical's vertices** (MODEL-SPEC
"Decoding against a context"): each texel holds the offset that `decode` of
the canonical topology gives at that point, so the map sampled at the
mesh's vertices is that decode (docs/MAPS.md measures how closely). A format-2
model's basis is added at every texel. `--context-mesh MESH` decodes
against another point set; `--texel-context` decodes the texels as their own
set, which no longer agrees exactly with the mesh decode.

Written per UDIM tile (1001 + floor(u) + 10 floor(v); row 0 is the top,
v = 1), 32-bit float, channels a DCC tool's file-texture node reads:

| file | channels | holds |
|---|---|---|
| `PREFIX.<udim>.exr` | R, G, B | the offset in object space (model units) + midlevel |
| `PREFIX.disp.<udim>.exr` | Y | its component along the base's interpolated unit normal + midlevel |
| `PREFIX.mask.<udim>.exr` | Y | 1 on covered texels, 0 in the gutter and outside |
| `PREFIX.base.obj` | | the surface the offsets displace: the model's canonical vertices with `MESH`'s UVs and faces |

No alpha channel (hosts premultiply it; Blender divides it out when it
samples). `--midlevel M` (default 0) is added to every R, G, B and Y value,
for hosts whose texture sampling clamps negatives (Blender's Displace
modifier): set the host's midlevel to the same M. `--gutter` rings (default
4) of padding around the islands. Header attributes are namespaced
(`shapeTransformer:units`, `:space`, `:sign`, `:midlevel`, `:context`,
`:base`, `:model`, `:code`, `:source`, `:colorSpace` = data) and paths in
them are relative to the prefix's folder. Compression is lossless only (ZIP
default, PIZ); DWA, lossy on R, G, B even for float data, is refused.
`--tiled` writes tiled files with mip-map levels (2 × 2 box means, sizes
rounded down) for renderers that filter textures. Every
file is encoded before any is written: the set appears whole or not at all.
)md";
  c.back().excludes = {{"--texel-context", "--context-mesh"}};
  c.push_back({"bake",
               "displacement EXRs of a dense surface on a base mesh's UVs, by Embree ray casting (PREFIX.<udim>.exr)",
               "bake --base LOW.obj --dense HIGH.ply --out PREFIX [--resolution R] [--search-distance D] "
               "[--space tangent|object [--tangent-order tbn|tnb]] [--midlevel M] [--model M --code CODE.json]",
               {Flag{"--base", "LOW.obj", "the base mesh with UVs (per corner or per vertex)", true}.to(&Bake::base),
                Flag{"--dense", "HIGH.ply", "the dense surface (any topology); with --model: the topology to decode", true}
                 .to(&Bake::dense),
                Flag{"--dense-faces", "MESH", "faces for a vertices-only --dense (same vertex count)", false}
                 .to(&Bake::denseFaces),
                Flag{"--out", "PREFIX", "writes PREFIX.<udim>.exr for every UDIM tile of the base's layout", true, Kind::OutPrefix}
                 .to(&Bake::out),
                Flag{"--resolution", "R", "texels per tile side (default 1024)", false}.to(&Bake::resolution),
                Flag{"--search-distance", "D", "ray length each way (default 5 % of the base's bounding-box diagonal)",
                 false}.to(&Bake::searchDistance),
                Flag{"--space", "SPACE", "vector displacement in tangent (default) or object space", false}
                 .to(&Bake::space),
                Flag{"--tangent-order", "tbn|tnb",
                 "tangent space's channel order: R, G, B = T, B, N (default) or T, N, B (Blender's Vector "
                 "Displacement node)",
                 false}.to(&Bake::tangentOrder),
                Flag{"--midlevel", "M", "added to every stored R, G, B and disp value, for hosts that clamp negatives "
                                    "(default 0)", false}.to(&Bake::midlevel),
                Flag{"--gutter", "G", "rings of gutter padding (default 4)", false}.to(&Bake::gutter),
                Flag{"--compression", "zip|piz", "lossless EXR compression (default zip)", false}
                 .to(&Bake::compression),
                Flag{"--tiled", "", "tiled instead of scanline EXR", false}.to(&Bake::tiled),
                Flag{"--model", "M", "decode the dense surface from this model ...", false}.to(&Bake::model),
                Flag{"--code", "CODE.json", "... and this code, at --dense's vertices", false}.to(&Bake::code),
                Flag{"--units", "U", "units attribute for a mesh --dense (default mm)", false}.to(&Bake::units),
                Flag{"--chunk", "N", "tokens per tile when decoding (default 256)", false}.to(&Bake::chunk)},
               [](const auto& a) {
                 pipeline::BakeCommandOptions o;
                 a.into(o);
                 pipeline::runBake(o);
               }});
  c.back().doc = R"md(Displacement maps of a dense surface on the base mesh's UV layout, by
Embree ray casting: from each covered texel's point p on the base, along the
interpolated unit normal n, both ways up to `--search-distance` (default
5 % of the base's bounding-box diagonal), the nearest hit h on the dense
surface (any topology; `RTC_SCENE_FLAG_ROBUST`, packets of 16 rays across
threads) **among the triangles that face the base's way**. At a fold (the
lips, an eyelid, an ear) the nearest hit can lie on the other sheet, which
faces the other way: such hits are stepped over. Which way the dense mesh is
wound relative to the base is taken from the majority of rays from the
base's vertices, so a mesh wound the other way round throughout bakes the
same. A texel whose rays meet only sheets facing away keeps the nearest of
them and is counted in the summary.

The set has export-offsets' layout: `PREFIX.<udim>.exr` R, G, B the vector
h − p in tangent space (default: T = dP/du of the base triangle made
orthogonal to n, B = n × T, N = n; R, G, B = the T, B, N components, or with
`--tangent-order tnb` the T, N, B components that Blender's Vector
Displacement node reads) or object space. The vector runs along n (the rays
do), so its T and B components are zero in any tangent frame, MikkTSpace's
included: only the order and the host's normal matter.
`PREFIX.disp.<udim>.exr` Y the signed distance (h = p + Y · n,
positive along the normal of counter-clockwise triangles),
`PREFIX.mask.<udim>.exr` Y 1 where a ray hit; `--midlevel` as above. With
`--model` and `--code` the dense surface is decoded on the fly at `--dense`'s
vertices (e.g. a subdivided canonical); a vertices-only `--dense` scan takes
its faces from `--dense-faces`. Prints the miss fraction, the fraction from
sheets facing away, the displacement range and the seconds per stage (read,
layout, scene, rays and texels, gutter, encode + write); a bake in which no
ray hits is an error (the meshes are not aligned, or the search distance is
too short). The texels are processed in bands of 16 rows, in parallel,
without whole-layout buffers; each band's inward rays only search as far as
its outward hits (a nearer hit is all that can win).
)md";
  c.push_back({"evaluate-surface",
               "ray-tested distances between a mesh and a reference of any topology, both ways; error map PLY/PNG",
               "evaluate-surface --mesh DECODED.ply --reference SCAN.ply [--search-distance D] [--out-ply ERR.ply] "
               "[--png ERR.png] [--json OUT] [--max-error E]",
               {Flag{"--mesh", "MESH", "the mesh to test (e.g. a decode)", true}.to(&EvaluateSurface::mesh),
                Flag{"--reference", "SCAN", "the reference surface, any topology", true}
                 .to(&EvaluateSurface::reference),
                Flag{"--reference-faces", "MESH", "faces for a vertices-only reference (same vertex count)", false}
                 .to(&EvaluateSurface::referenceFaces),
                Flag{"--search-distance", "D", "ray length each way (default 5 % of the mesh's bounding-box diagonal)",
                 false}.to(&EvaluateSurface::searchDistance),
                Flag{"--out-ply", "ERR.ply", "the mesh with per-vertex error colours", false, Kind::OutFile}
                 .to(&EvaluateSurface::outPly),
                Flag{"--png", "ERR.png", "a rendered front view of the error map with a colour bar", false, Kind::OutFile}
                 .to(&EvaluateSurface::png),
                Flag{"--size", "W", "PNG width in pixels (default 1024; height 3/4 of it)", false}
                 .to(&EvaluateSurface::size),
                Flag{"--max-error", "E", "the top of the colour scale (default: the p95 error)", false}
                 .to(&EvaluateSurface::maxError),
                Flag{"--json", "OUT", "the statistics as JSON", false, Kind::OutFile}.to(&EvaluateSurface::json),
                Flag{"--units", "U", "units to print (default mm)", false}.to(&EvaluateSurface::units)},
               [](const auto& a) {
                 pipeline::EvaluateSurfaceOptions o;
                 a.into(o);
                 pipeline::runEvaluateSurface(o);
               }});
  c.back().doc = R"md(How far a mesh (a decode) is from a reference surface of any topology, and
back: from every vertex along its area-weighted normal, both ways up to
`--search-distance` (default 5 % of the mesh's bounding-box diagonal), the
nearer Embree hit. Prints mean, median, p95 and max per direction, the
fraction of vertices whose rays hit nothing, and the symmetric mean;
`--json` holds them. `--out-ply` writes the mesh with per-vertex colours
(blue 0 … red at `--max-error`, default the p95 error; magenta: no hit);
`--png` renders a front view of that error map (orthographic, looking along
−z, Embree primary rays, headlight shading) with the colour bar on the right,
labelled 0, half and the maximum with the units, and a magenta "no hit" key
(images too narrow for the labels get the bar alone); the scale is also
printed and stored in the PNG's text chunk. A vertices-only
reference (the `synth` scans) takes its faces from `--reference-faces`.
)md";
  c.push_back({"displace",
               "a mesh with UVs moved by displacement maps: along its normals by the scalar map, or by the "
               "object-space vector (checks a bake or an export)",
               "displace --mesh MESH --maps PREFIX --out OUT.ply [--subdivide N | --vector]",
               {Flag{"--mesh", "MESH", "the base mesh with UVs (the one the maps were baked on)", true}
                .to(&Displace::mesh),
                Flag{"--maps", "PREFIX", "reads PREFIX.<udim>.exr (bake's or export-offsets' output)", true}
                 .to(&Displace::maps),
                Flag{"--out", "OUT.ply", "the displaced mesh", true, Kind::OutFile}.to(&Displace::out),
                Flag{"--subdivide", "N", "first split every triangle into 4, N times, along the base's interpolated "
                                     "normals (as bake casts its rays; default 0)", false}.to(&Displace::subdivide),
                Flag{"--vector", "",
                 "move each vertex by R, G, B (object space: export-offsets' map, bake --space object) instead of "
                 "along its normal",
                 false}.to(&Displace::vector)},
               [](const auto& a) {
                 pipeline::DisplaceOptions o;
                 a.into(o);
                 pipeline::runDisplace(o);
               }});
  c.back().doc = R"md(Moves every vertex of a mesh with UVs by a map set of `bake` or
`export-offsets` (bilinear at the vertex's UV; at a seam the first corner's
UV), its header's midlevel taken off: by default along its area-weighted
normal by the scalar map (`PREFIX.disp.<udim>.exr`, or the `disp` channel of
maps written by earlier releases), as a renderer does with a scalar
displacement map; with `--vector` by the object-space R, G, B (export-offsets'
map or `bake --space object`; a tangent-space bake is refused), as a DCC
tool's vector displacement does. `--subdivide N` first splits every triangle
into four at its edge midpoints, N times (positions and UVs linearly, seams
kept), and moves the new vertices along the base's interpolated normal,
which is the direction `bake` cast its rays along; N = 3 takes the bundled
11k-vertex head to 714k vertices. With the base and `bake`'s maps,
`evaluate-surface --mesh OUT.ply --reference DENSE` checks the bake end to
end (`bench/bake.sh` does all of it). `scripts/check-dcc` does the same
through Blender (docs/MAPS.md).
)md";
}

}  // namespace st::cli

#!/usr/bin/env python3
"""Expression swap, static-vertex movement (and, where evaluate reports it, the
transfer onto A's scan) against the training step, for
disentangled runs: `evaluate --swap-expressions` on every checkpoint of each
run whose step is a multiple of --every, then one SVG with two or three panels and a
table on stdout (markdown).

  bench/swap_curves.py --st build/shape-transformer --manifest ictb2/manifest.json \
      --every 2000 --out curves.svg "own points=disb/ck" "delta 4=u4/ck"

Each run is LABEL=CHECKPOINT_DIR. Uses only the standard library."""
import argparse
import json
import os
import re
import subprocess
import sys
import tempfile

COLOURS = ["#1f77b4", "#d62728", "#2ca02c", "#9467bd", "#ff7f0e", "#8c564b"]


def evaluate(st, manifest, model, split):
    with tempfile.NamedTemporaryFile(suffix=".json", delete=False) as f:
        path = f.name
    try:
        subprocess.run([st, "evaluate", "--model", model, "--manifest", manifest, "--split", split,
                        "--swap-expressions", "--json", path], check=True, stdout=subprocess.DEVNULL,
                       stderr=subprocess.DEVNULL)
        with open(path) as f:
            return json.load(f)
    finally:
        os.unlink(path)


def panel(x0, y0, w, h, title, runs, key, steps_max):
    values = [v for r in runs for v in (p[key] for p in r["points"])]
    lo, hi = 0.0, max(values) * 1.1
    out = [f'<rect x="{x0}" y="{y0}" width="{w}" height="{h}" fill="none" stroke="#999"/>',
           f'<text x="{x0 + w / 2}" y="{y0 - 8}" text-anchor="middle" font-size="14">{title}</text>']
    for k in range(6):
        v = lo + (hi - lo) * k / 5
        y = y0 + h - h * k / 5
        out.append(f'<line x1="{x0}" y1="{y}" x2="{x0 + w}" y2="{y}" stroke="#eee"/>')
        out.append(f'<text x="{x0 - 6}" y="{y + 4}" text-anchor="end" font-size="11">{v:.2f}</text>')
    for k in range(5):
        s = steps_max * k / 4
        x = x0 + w * k / 4
        out.append(f'<text x="{x}" y="{y0 + h + 16}" text-anchor="middle" font-size="11">{int(s)}</text>')
    for i, r in enumerate(runs):
        pts = " ".join(f'{x0 + w * p["step"] / steps_max:.1f},{y0 + h - h * (p[key] - lo) / (hi - lo):.1f}'
                       for p in r["points"])
        colour = COLOURS[i % len(COLOURS)]
        out.append(f'<polyline points="{pts}" fill="none" stroke="{colour}" stroke-width="2"/>')
        for xy in pts.split():
            x, y = xy.split(",")
            out.append(f'<circle cx="{x}" cy="{y}" r="3" fill="{colour}"/>')
    return out


def main():
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--st", required=True, help="the shape-transformer binary")
    ap.add_argument("--manifest", required=True)
    ap.add_argument("--split", default="val")
    ap.add_argument("--every", type=int, default=2000, help="checkpoint steps used (multiples of this)")
    ap.add_argument("--max-step", type=int, default=0, help="ignore later checkpoints (0: none ignored)")
    ap.add_argument("--out", required=True, help="the SVG written")
    ap.add_argument("runs", nargs="+", help="LABEL=CHECKPOINT_DIR")
    a = ap.parse_args()
    runs = []
    for spec in a.runs:
        if "=" not in spec:
            sys.exit(f"swap_curves: '{spec}' is not LABEL=CHECKPOINT_DIR")
        label, folder = spec.split("=", 1)
        if not os.path.isdir(folder):
            sys.exit(f"swap_curves: {folder}: no such checkpoint folder")
        found = sorted((int(m.group(1)), os.path.join(folder, n)) for n in os.listdir(folder)
                       if (m := re.fullmatch(r"step-(\d+)\.safetensors", n)) and int(m.group(1)) % a.every == 0
                       and (a.max_step <= 0 or int(m.group(1)) <= a.max_step))
        if not found:
            sys.exit(f"swap_curves: {folder}: no checkpoint at a multiple of {a.every} steps")
        points = []
        for step, path in found:
            j = evaluate(a.st, a.manifest, path, a.split)
            points.append({"step": step, "swap": j["swap_mean_mm"], "median": j["swap_median_mm"],
                           "static": j["static_move_mm"], "transfer": j.get("transfer_mean_mm")})
            print(f"swap_curves: {label} step {step}: swap {j['swap_mean_mm']:.3f} mm, "
                  f"static {j['static_move_mm']:.3f} mm", file=sys.stderr)
        runs.append({"label": label, "points": points})
    steps_max = max(p["step"] for r in runs for p in r["points"])
    # the transfer onto A's scan (A + the decoded change) when every evaluation reports it
    transfer = all(p["transfer"] is not None for r in runs for p in r["points"])
    W, H = (1340 if transfer else 900), 380
    svg = [f'<svg xmlns="http://www.w3.org/2000/svg" width="{W}" height="{H}" font-family="sans-serif">',
           f'<rect width="{W}" height="{H}" fill="white"/>']
    svg += panel(70, 40, 340, 260, "expression swap vs the generator (mean, mm)", runs, "swap", steps_max)
    svg += panel(530, 40, 340, 260, "vertices no blendshape moves: moved (mm)", runs, "static", steps_max)
    if transfer:
        svg += panel(970, 40, 340, 260, "transferred onto A's scan (mean, mm)", runs, "transfer", steps_max)
    svg.append(f'<text x="{W / 2}" y="{330}" text-anchor="middle" font-size="12">training step</text>')
    for i, r in enumerate(runs):
        x = 70 + 200 * i
        svg.append(f'<line x1="{x}" y1="358" x2="{x + 24}" y2="358" stroke="{COLOURS[i % len(COLOURS)]}" '
                   f'stroke-width="3"/>')
        svg.append(f'<text x="{x + 30}" y="362" font-size="12">{r["label"]}</text>')
    svg.append("</svg>")
    tmp = a.out + ".tmp"
    with open(tmp, "w") as f:
        f.write("\n".join(svg) + "\n")
    os.replace(tmp, a.out)
    steps = sorted({p["step"] for r in runs for p in r["points"]})
    what = "swap (median) / static" + (" / transfer" if transfer else "")
    print("| step | " + " | ".join(f"{r['label']}: {what}" for r in runs) + " |")
    print("|---|" + "---|" * len(runs))
    for s in steps:
        cells = []
        for r in runs:
            p = next((p for p in r["points"] if p["step"] == s), None)
            tail = f" / {p['transfer']:.2f}" if p and transfer else ""
            cells.append(f"{p['swap']:.2f} ({p['median']:.2f}) / {p['static']:.2f}{tail} mm" if p else "")
        print(f"| {s:,} | " + " | ".join(cells) + " |")


if __name__ == "__main__":
    main()

#!/usr/bin/env python3
"""Training against held-out error over a run's checkpoints, as an SVG.

usage: fidelity_curves.py ST MANIFEST CKPT_DIR OUT.svg [--limit N] [--line NAME=MM ...]

Evaluates every checkpoint in CKPT_DIR (step-XXXXXXXX.safetensors) with
`ST evaluate` on the manifest's train split (--limit N scans, evenly spread)
and its val split (all), and draws both curves against the step, with
horizontal reference lines (e.g. --line PCA-64=4.347). Writes OUT.svg and
OUT.json (the numbers). Standard library only."""
import argparse
import glob
import json
import os
import re
import subprocess
import sys
import tempfile


def evaluate(st, model, manifest, split, limit):
    with tempfile.NamedTemporaryFile(suffix=".json") as f:
        cmd = [st, "evaluate", "--model", model, "--manifest", manifest, "--split", split, "--json", f.name]
        if limit:
            cmd += ["--limit", str(limit)]
        subprocess.run(cmd, check=True, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
        return json.load(open(f.name))["mean_mm"]


def svg(rows, lines, path, title):
    W, H, L, R, T, B = 720, 420, 70, 150, 40, 50
    steps = [r["step"] for r in rows]
    values = [v for r in rows for v in (r["train_mm"], r["val_mm"])] + [v for _, v in lines]
    lo, hi = 0.0, max(values) * 1.05
    x = lambda s: L + (W - L - R) * (s - min(steps)) / max(max(steps) - min(steps), 1)
    y = lambda v: T + (H - T - B) * (1 - (v - lo) / (hi - lo))
    out = [f'<svg xmlns="http://www.w3.org/2000/svg" width="{W}" height="{H}" font-family="sans-serif" font-size="12">',
           f'<rect width="{W}" height="{H}" fill="white"/>',
           f'<text x="{W / 2}" y="22" text-anchor="middle" font-size="14">{title}</text>',
           f'<line x1="{L}" y1="{H - B}" x2="{W - R}" y2="{H - B}" stroke="black"/>',
           f'<line x1="{L}" y1="{T}" x2="{L}" y2="{H - B}" stroke="black"/>',
           f'<text x="{(L + W - R) / 2}" y="{H - 12}" text-anchor="middle">step</text>',
           f'<text x="16" y="{(T + H - B) / 2}" transform="rotate(-90 16 {(T + H - B) / 2})" '
           f'text-anchor="middle">mean error (mm)</text>']
    for k in range(6):
        v = lo + (hi - lo) * k / 5
        out.append(f'<text x="{L - 6}" y="{y(v) + 4}" text-anchor="end">{v:.0f}</text>')
        out.append(f'<line x1="{L}" y1="{y(v)}" x2="{W - R}" y2="{y(v)}" stroke="#ddd"/>')
    for s in (min(steps), max(steps)):
        out.append(f'<text x="{x(s)}" y="{H - B + 16}" text-anchor="middle">{s}</text>')
    for key, colour, name in (("train_mm", "#1f77b4", "training scans"), ("val_mm", "#d62728", "held-out scans")):
        pts = " ".join(f"{x(r['step']):.1f},{y(r[key]):.1f}" for r in rows)
        out.append(f'<polyline points="{pts}" fill="none" stroke="{colour}" stroke-width="2"/>')
        out.append(f'<text x="{W - R + 6}" y="{y(rows[-1][key]) + 4}" fill="{colour}">{name}</text>')
    for name, v in lines:
        out.append(f'<line x1="{L}" y1="{y(v)}" x2="{W - R}" y2="{y(v)}" stroke="#2ca02c" stroke-dasharray="5,4"/>')
        out.append(f'<text x="{W - R + 6}" y="{y(v) + 4}" fill="#2ca02c">{name} {v:.2f}</text>')
    out.append("</svg>")
    open(path, "w").write("\n".join(out) + "\n")


def main():
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("st")
    ap.add_argument("manifest")
    ap.add_argument("ckpt_dir")
    ap.add_argument("out")
    ap.add_argument("--limit", type=int, default=24)
    ap.add_argument("--line", action="append", default=[])
    ap.add_argument("--title", default="training against held-out error")
    a = ap.parse_args()
    files = sorted(glob.glob(os.path.join(a.ckpt_dir, "step-*.safetensors")))
    if not files:
        sys.exit(f"{a.ckpt_dir}: no checkpoints")
    rows = []
    for f in files:
        step = int(re.search(r"step-(\d+)", f).group(1))
        rows.append({"step": step, "train_mm": evaluate(a.st, f, a.manifest, "train", a.limit),
                     "val_mm": evaluate(a.st, f, a.manifest, "val", 0)})
        print(json.dumps(rows[-1]), flush=True)
    lines = [(l.split("=")[0], float(l.split("=")[1])) for l in a.line]
    svg(rows, lines, a.out, a.title)
    json.dump({"checkpoints": rows, "lines": dict(lines)}, open(os.path.splitext(a.out)[0] + ".json", "w"), indent=1)


if __name__ == "__main__":
    main()

#!/usr/bin/env python3
"""Validation curves of several `train` runs in one SVG.

usage: curves_svg.py OUT.svg NAME=TRAIN.log [NAME=TRAIN.log ...] [--title T]

Reads each log's progress lines ("step N/M ... val X mm ..."), keeps the
validations (the first line of each new value) and the run's last line
("validation error X mm (S scans)", on all validation scans), and draws
validation error against step, one polyline per run; runs whose NAME has
the same prefix before "/" share a colour (e.g. kernel/s0, kernel/s1).
Writes OUT.svg and OUT.json (the numbers). Standard library only."""
import argparse
import json
import re
import sys

STEP = re.compile(r"^step (\d+)/\d+ .*\bval ([\d.]+) mm")
FINAL = re.compile(r"^train: (\d+) steps .*validation error ([\d.]+) mm")
COLOURS = ["#1f77b4", "#d62728", "#2ca02c", "#9467bd", "#ff7f0e", "#8c564b"]


def read(path):
    points, last = [], None
    final = None
    for line in open(path):
        m = STEP.match(line)
        if m:
            step, val = int(m.group(1)), float(m.group(2))
            if val != last:
                points.append((step, val))
                last = val
            continue
        m = FINAL.match(line)
        if m:
            final = (int(m.group(1)), float(m.group(2)))
    if not points:
        sys.exit(f"curves_svg.py: {path}: no progress lines with a validation")
    return points[1:], final  # the first line's value is the untrained model's


def svg(runs, path, title):
    W, H, L, R, T, B = 720, 420, 60, 150, 40, 45
    xs = [s for r in runs.values() for s, _ in r["points"]]
    ys = [v for r in runs.values() for _, v in r["points"]]
    x0, x1, y0, y1 = 0, max(xs), min(ys) * 0.97, max(ys) * 1.02
    X = lambda s: L + (W - L - R) * (s - x0) / (x1 - x0)
    Y = lambda v: T + (H - T - B) * (1 - (v - y0) / (y1 - y0))
    out = [f'<svg xmlns="http://www.w3.org/2000/svg" width="{W}" height="{H}" font-family="sans-serif" font-size="12">',
           f'<rect width="{W}" height="{H}" fill="white"/>',
           f'<text x="{L}" y="22" font-size="14">{title}</text>',
           f'<line x1="{L}" y1="{H - B}" x2="{W - R}" y2="{H - B}" stroke="black"/>',
           f'<line x1="{L}" y1="{T}" x2="{L}" y2="{H - B}" stroke="black"/>',
           f'<text x="{(L + W - R) / 2}" y="{H - 10}" text-anchor="middle">step</text>',
           f'<text x="14" y="{(T + H - B) / 2}" transform="rotate(-90 14 {(T + H - B) / 2})" text-anchor="middle">validation error (mm)</text>']
    for k in range(6):
        v = y0 + (y1 - y0) * k / 5
        out.append(f'<text x="{L - 6}" y="{Y(v) + 4:.1f}" text-anchor="end">{v:.2f}</text>')
        out.append(f'<line x1="{L}" y1="{Y(v):.1f}" x2="{W - R}" y2="{Y(v):.1f}" stroke="#ddd"/>')
    for k in range(5):
        s = x0 + (x1 - x0) * k / 4
        out.append(f'<text x="{X(s):.1f}" y="{H - B + 16}" text-anchor="middle">{int(s)}</text>')
    groups = []
    for i, (name, r) in enumerate(runs.items()):
        g = name.split("/")[0]
        if g not in groups:
            groups.append(g)
        c = COLOURS[groups.index(g) % len(COLOURS)]
        pts = " ".join(f"{X(s):.1f},{Y(v):.1f}" for s, v in r["points"])
        out.append(f'<polyline points="{pts}" fill="none" stroke="{c}" stroke-width="1.5" opacity="0.8"/>')
        if r["final"]:
            s, v = r["final"]
            out.append(f'<circle cx="{X(s):.1f}" cy="{Y(v):.1f}" r="3" fill="{c}"/>')
        out.append(f'<text x="{W - R + 8}" y="{T + 16 * i + 4}" fill="{c}">{name}'
                   + (f' {r["final"][1]:.3f}' if r["final"] else "") + "</text>")
    out.append(f'<text x="{W - R + 8}" y="{T + 16 * len(runs) + 12}" fill="#555">dots: all val scans</text>')
    out.append("</svg>")
    open(path, "w").write("\n".join(out) + "\n")


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("out")
    ap.add_argument("runs", nargs="+")
    ap.add_argument("--title", default="validation error during training")
    a = ap.parse_args()
    runs = {}
    for spec in a.runs:
        name, _, path = spec.partition("=")
        if not path:
            sys.exit(f"curves_svg.py: {spec}: expected NAME=TRAIN.log")
        points, final = read(path)
        runs[name] = {"points": points, "final": final}
    svg(runs, a.out, a.title)
    json.dump(runs, open(a.out.rsplit(".", 1)[0] + ".json", "w"), indent=1)


if __name__ == "__main__":
    main()

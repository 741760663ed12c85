"""Draws the per-pass speed accuracy against time in range (the CSV `wakeline-trainer passes
--out FILE.md` writes beside FILE.md) as an SVG, one line per case; seconds with fewer than 20
passes still in range are left out.

    python3 tools/curve_svg.py results/unseen/shipped.csv docs/figures/pass-accuracy.svg

Standard library only.
"""

import csv
import sys

W, H, L, R, T, B = 640, 360, 60, 20, 30, 50
XMAX = 40.0
COLOURS = ["#1f77b4", "#d62728", "#2ca02c", "#9467bd"]


def main(src, dst):
    series = {}
    with open(src) as fh:
        for row in csv.DictReader(fh):
            if int(row["passes"]) < 20:
                continue
            series.setdefault(row["y_mm"], []).append((float(row["seconds"]), float(row["accuracy"])))

    def px(x):
        return L + (W - L - R) * min(x, XMAX) / XMAX

    def py(y):
        return T + (H - T - B) * (1.0 - y)

    out = [f'<svg xmlns="http://www.w3.org/2000/svg" width="{W}" height="{H}" font-family="sans-serif" font-size="12">',
           f'<rect width="{W}" height="{H}" fill="white"/>']
    for k in range(0, 11):
        y = k / 10
        out.append(f'<line x1="{L}" y1="{py(y):.1f}" x2="{W - R}" y2="{py(y):.1f}" stroke="#eee"/>')
        out.append(f'<text x="{L - 8}" y="{py(y) + 4:.1f}" text-anchor="end">{y:.1f}</text>')
    for s in range(0, int(XMAX) + 1, 5):
        out.append(f'<text x="{px(s):.1f}" y="{H - B + 18}" text-anchor="middle">{s}</text>')
    out.append(f'<line x1="{L}" y1="{py(0.2):.1f}" x2="{W - R}" y2="{py(0.2):.1f}" stroke="#999" stroke-dasharray="4 4"/>')
    out.append(f'<text x="{W - R - 4}" y="{py(0.2) - 4:.1f}" text-anchor="end" fill="#666">chance (5 classes)</text>')
    out.append(f'<rect x="{L}" y="{T}" width="{W - L - R}" height="{H - T - B}" fill="none" stroke="black"/>')
    out.append(f'<text x="{(L + W - R) / 2}" y="{H - 12}" text-anchor="middle">seconds since the leader entered the effective range (|x| ≤ 120 mm)</text>')
    out.append(f'<text x="16" y="{(T + H - B) / 2}" text-anchor="middle" transform="rotate(-90 16 {(T + H - B) / 2})">per-pass speed accuracy</text>')
    for i, (y, pts) in enumerate(sorted(series.items())):
        c = COLOURS[i % len(COLOURS)]
        path = " ".join(f"{px(x):.1f},{py(a):.1f}" for x, a in pts)
        out.append(f'<polyline points="{path}" fill="none" stroke="{c}" stroke-width="2"/>')
        out.append(f'<text x="{L + 10}" y="{T + 16 + 16 * i}" fill="{c}">y = {y} mm</text>')
    out.append("</svg>")
    with open(dst, "w") as fh:
        fh.write("\n".join(out) + "\n")


if __name__ == "__main__":
    main(sys.argv[1], sys.argv[2])

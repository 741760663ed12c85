"""Table I on trials the models never saw, from the reports `tools/unseen-trials.sh` writes.

    python3 tools/table_unseen.py results/unseen/reports

For each case, split and estimate (single window, fused, per pass): speed accuracy after 5, 10 and
20 s in range and at the end of the pass, direction 5 s in range and at the end of the pass, x̂
RMSE and g over
every labelled window; each the mean over training seeds, ± the 95 % interval over those seeds
(Student's t), and in brackets the mean 95 % half-width over fresh trials within a seed.
Standard library only.
"""

import glob
import json
import math
import os
import sys

T975 = {1: 12.706, 2: 4.303, 3: 3.182, 4: 2.776, 5: 2.571, 6: 2.447, 7: 2.365, 8: 2.306, 9: 2.262}
SOURCES = ["single window", "fused", "per pass"]


def ci(values):
    n = len(values)
    m = sum(values) / n
    if n < 2:
        return m, float("nan")
    s = math.sqrt(sum((v - m) ** 2 for v in values) / (n - 1))
    return m, T975.get(n - 1, 1.96) * s / math.sqrt(n)


def fmt(values, within=None):
    m, h = ci(values)
    out = f"{m:.3f}" if math.isnan(h) else f"{m:.3f} ± {h:.3f}"
    if within:
        out += f" [±{sum(within) / len(within):.3f}]"
    return out


def main(folder):
    runs = {}
    for path in sorted(glob.glob(os.path.join(folder, "*.json"))):
        name = os.path.basename(path)[: -len(".json")]
        split, _, seed = name.rpartition("-s")
        with open(path) as fh:
            body = json.load(fh)
        for case in body["cases"]:
            runs.setdefault(case["y_mm"], {}).setdefault(split, []).append((seed, case["report"]))
    for y in sorted(runs):
        print(f"\n### y = {y:.0f} mm\n")
        print("| split | estimate | seeds | speed 5 s | 10 s | 20 s | end of pass | direction 5 s | direction, end | RMSE | g |")
        print("|---|---|---|---|---|---|---|---|---|---|---|")
        for split in ("trial", "round-trip", "random"):
            reps = runs[y].get(split)
            if not reps:
                continue
            for k, src in enumerate(SOURCES):
                cells = []
                for c in range(4):
                    vals = [r["speed"][k][c][0] for _, r in reps]
                    within = [r["speed"][k][c][1] for _, r in reps]
                    cells.append(fmt(vals, within))
                end = len(reps[0][1]["checkpoints"]) - 1
                cells.append(fmt([r["direction"][k][0][0] for _, r in reps]))
                cells.append(fmt([r["direction"][k][end][0] for _, r in reps]))
                cells.append(fmt([r["windows"][k]["rmse"] for _, r in reps]))
                cells.append(fmt([r["windows"][k]["fitness"] for _, r in reps]))
                seeds = ",".join(s for s, _ in reps)
                trials = reps[0][1]["trials"]
                print(f"| {split} | {src} | {seeds} ({trials} trials) | " + " | ".join(cells) + " |")


if __name__ == "__main__":
    main(sys.argv[1] if len(sys.argv) > 1 else "results/unseen/reports")

#!/usr/bin/env python3
"""What a column's offsets are made of, from the truth CSV of `wakeline formation --report R.json`
(R.json.truth.csv: t_s, then each robot's x in mm, the head first, each follower behind the one
before): per follower, the RMS and mean of its offset from the robot ahead and from the head, and
the mean offset from the robot ahead in each quarter of the run (a bias that wanders is drift, a
bias that stays is the estimate's own), from `--from` s (default 13: the leader starts at 8 s and
the testbed scores from 5 s after) to the end.

    python3 tools/formation_bias.py RUN.json.truth.csv [RUN.json.truth.csv ...] [--from 13]
"""
import argparse
import csv
import math


def stats(v):
    n = len(v)
    mean = sum(v) / n
    return math.sqrt(sum(x * x for x in v) / n), mean


def main():
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("runs", nargs="+")
    ap.add_argument("--from", dest="t0", type=float, default=13.0)
    a = ap.parse_args()
    for path in a.runs:
        with open(path, newline="") as f:
            rows = [r for r in csv.DictReader(f) if float(r["t_s"]) >= a.t0]
        names = [k for k in rows[0] if k != "t_s"]
        x = {k: [float(r[k]) for r in rows] for k in names}
        q = len(rows) // 4
        print(path)
        print("| follower | RMS from ahead [mm] | mean | RMS from the head [mm] | mean | mean from ahead per quarter [mm] |")
        print("|---|---|---|---|---|---|")
        for ahead, me in zip(names, names[1:]):
            link = [b - a_ for a_, b in zip(x[ahead], x[me])]
            head = [b - h for h, b in zip(x[names[0]], x[me])]
            (lr, lm), (hr, hm) = stats(link), stats(head)
            quarters = " ".join(f"{stats(link[i * q:(i + 1) * q])[1]:+.1f}" for i in range(4))
            print(f"| {me} | {lr:.1f} | {lm:+.1f} | {hr:.1f} | {hm:+.1f} | {quarters} |")


if __name__ == "__main__":
    main()

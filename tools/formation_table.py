#!/usr/bin/env python3
"""The table of tools/formation-runs: per N and loop, mean (min–max over seeds) of the first
follower's true RMS offset from the robot ahead, the last follower's, the last follower's RMS
offset from the head, and the sample-to-actuator latency p50 / p99 over every command applied."""

import json
import math
import pathlib
import re
import sys


def pct(v, p):
    if not v:
        return math.nan
    s = sorted(v)
    return s[max(1, math.ceil(p / 100 * len(s))) - 1]


def span(v):
    return f"{sum(v) / len(v):.1f} ({min(v):.1f}–{max(v):.1f})" if v else "-"


def main(out):
    rows = {}
    for f in sorted(pathlib.Path(out).glob("n*-seed*-*.json")):
        m = re.fullmatch(r"n(\d+)-seed(\d+)-(closed|open)\.json", f.name)
        if not m:
            continue
        col = json.loads(f.read_text())["column"]
        sc = col["scores"]
        lat = [x for fl in col["followers"] for x in fl["sample_to_actuator_ms"]]
        r = rows.setdefault((int(m[1]), m[3]), {"first": [], "last": [], "head": [], "lat": [], "seeds": 0})
        r["first"].append(sc[0]["rms_mm"])
        r["last"].append(sc[-1]["rms_mm"])
        r["head"].append(sc[-1]["from_head_rms_mm"])
        r["lat"] += lat
        r["seeds"] += 1
        r.setdefault("chain", []).append([(x["rms_mm"], x["from_head_rms_mm"]) for x in sc])
    print("| N | loop | seeds | first follower RMS [mm] | last follower RMS [mm] | last from head RMS [mm] | sample→actuator p50 / p99 [ms] |")
    print("|---|---|---|---|---|---|---|")
    for (n, mode), r in sorted(rows.items()):
        lat = f"{pct(r['lat'], 50):.0f} / {pct(r['lat'], 99):.0f}" if r["lat"] else "-"
        print(f"| {n} | {mode} | {r['seeds']} | {span(r['first'])} | {span(r['last'])} | {span(r['head'])} | {lat} |")
    for (n, mode), r in sorted(rows.items()):
        if mode != "closed" or n < 3:
            continue
        print(f"\nN = {n}, closed loop, down the column (mean over {r['seeds']} seeds):\n")
        print("| follower | RMS from the robot ahead [mm] | RMS from the head [mm] |")
        print("|---|---|---|")
        for i in range(n - 1):
            link = [c[i][0] for c in r["chain"]]
            head = [c[i][1] for c in r["chain"]]
            print(f"| f{i + 1} | {span(link)} | {span(head)} |")


if __name__ == "__main__":
    main(sys.argv[1] if len(sys.argv) > 1 else "results/formation")

#!/usr/bin/env python3
"""Where a follower's error comes from: regress its true offset from the robot ahead on that
robot's velocity (the part that is a lag behind it) and the controller's filtered offset's error
on the same velocity (the part of that lag the estimate carries), from a `wakeline formation
--report R.json` run (R.json and R.json.truth.csv).

    python3 tools/formation_lag.py RUN.json [RUN.json ...] [--follower f1]

Prints per run: the RMS offset, `lag` in `e = lag·v_ahead + residual` with the residual's RMS,
and the filtered offset's error `= lag·v_ahead + residual`, from 5 s after the leader starts to
the leader's end.
"""
import argparse
import csv
import json
import math


def regress(xs, ys):
    n = len(xs)
    mx, my = sum(xs) / n, sum(ys) / n
    b = sum((x - mx) * (y - my) for x, y in zip(xs, ys)) / sum((x - mx) ** 2 for x in xs)
    res = [y - my - b * (x - mx) for x, y in zip(xs, ys)]
    return b, math.sqrt(sum(r * r for r in res) / n)


def main():
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("runs", nargs="+")
    ap.add_argument("--follower", default="f1")
    a = ap.parse_args()
    for run in a.runs:
        d = json.load(open(run))
        rows = list(csv.reader(open(run + ".truth.csv")))
        names = rows[0][1:]
        data = [[float(x) for x in r] for r in rows[1:]]
        col = d["column"]
        ms, end = col["move_start_s"], col["end_s"]
        fi = names.index(a.follower)
        score = next(s for s in col["scores"] if s["follower"] == fi)
        li = score["leader"]
        t = [r[0] for r in data]
        dt = t[1] - t[0]
        pos = lambda i, k: data[k][1 + i]
        vel = lambda i, k: (pos(i, k + 1) - pos(i, k - 1)) / (2 * dt)
        ks = [k for k in range(1, len(t) - 1) if ms + 5 <= t[k] <= end]
        e = [pos(li, k) - pos(fi, k) for k in ks]
        v = [vel(li, k) for k in ks]
        lag, res = regress(v, e)
        rms = math.sqrt(sum(x * x for x in e) / len(e))
        xs, ys = [], []
        for s in d["states"]:
            ts = s["t_s"] + ms
            k = int(round(ts / dt))
            link = next((l for l in s["links"] if l["follower"] == a.follower), None)
            if link is None or s["t_s"] <= 5 or ts >= end or not 1 <= k < len(t) - 1:
                continue
            xs.append(vel(li, k))
            ys.append(link["offset_mm"] - (pos(li, k) - pos(fi, k)))
        elag, eres = regress(xs, ys)
        print(f"{run}: {a.follower} RMS {rms:.1f} mm = lag {lag:.3f} s x v_ahead + residual "
              f"{res:.1f} mm; filtered offset's error = {elag:.3f} s x v_ahead + {eres:.1f} mm")


if __name__ == "__main__":
    main()

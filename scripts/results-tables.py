#!/usr/bin/env python3
"""Print the Markdown tables of docs/results.md from the measured reports/*.json
(closed-loop rows and the paired differences that hold). Usage:
scripts/results-tables.py reports/NAME.json ..."""
import json
import sys


def fmt(v, nd=2):
    return "-" if v is None else f"{v:.{nd}f}"


def summ(a, key):
    s = a.get(key)
    return s if isinstance(s, dict) else None


print("| scenario | planner | episodes / scenes | d mean / p90 | d final | \\|d_lat\\| mean | \\|d_lon\\| mean | OL d | TTD s | collision % | off-road % |")
print("|---|---|---|---|---|---|---|---|---|---|---|")
pairs = []
for path in sys.argv[1:]:
    r = json.load(open(path))
    name = r["scenario"]
    for p in r["planners"]:
        a = p["aggregate"]
        d = summ(a, "d_mean")
        lat, lon = summ(a, "d_lat_mean"), summ(a, "d_lon_mean")
        o = a["offroad_rate"]
        offroad = "-" if o is None else f"{100 * o:.1f}"
        print(
            f"| `{name}` | {p['name']} | {r['episodes_per_planner']} / {r['scenes']} | "
            f"{fmt(d['mean'])} / {fmt(d['p90'])} | {fmt(summ(a, 'd_final')['mean'])} | "
            f"{fmt(lat and lat['mean'])} | {fmt(lon and lon['mean'])} | {fmt(summ(a, 'ol_d_mean')['mean'], 3)} | "
            f"{fmt(summ(a, 'time_to_divergence_s')['mean'])} | {100 * a['collision_rate']:.1f} | "
            f"{offroad} |"
        )
    for q in r.get("paired", []):
        if q["metric"] in ("d_mean", "d_lat_mean", "d_lon_mean", "collision_rate"):
            pairs.append((name, q))
print()
print("| scenario | row − reference | metric | mean diff [scene-bootstrap 95% CI] | scenes | per-seed | verdict |")
print("|---|---|---|---|---|---|---|")
for name, q in pairs:
    seeds = " ".join(f"{v:+.2f}" for v in q["per_seed"])
    v = q["verdict"]
    print(
        f"| `{name}` | {q['planner']} − {q['baseline']} | {q['metric']} | {q['mean_diff']:+.2f} "
        f"[{q['ci95'][0]:+.2f}, {q['ci95'][1]:+.2f}] | {q['scenes']} | {seeds} | {v} |"
    )

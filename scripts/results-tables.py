#!/usr/bin/env python3
"""Print the Markdown tables of docs/results.md from the measured reports/*.json: the
closed-loop rows (a row that reads a privileged input is marked †), then every primary
comparison (Holm-adjusted, with its replication), then the privileged inputs.
Usage: scripts/results-tables.py reports/NAME.json ..."""
import json
import sys


def fmt(v, nd=2):
    return "-" if v is None else f"{v:.{nd}f}"


def summ(a, key):
    s = a.get(key)
    return s if isinstance(s, dict) else None


def verdict(t):
    v = t["verdict"]
    if v == "too_few_scenes":
        return f"too few scenes ({t['scenes']})"
    return {"holds_lower": "holds: lower", "holds_higher": "holds: higher"}.get(v, "not distinguishable")


def ci(t):
    lo, hi = t["ci95"]
    return "[-, -]" if lo is None or hi is None else f"[{lo:+.2f}, {hi:+.2f}]"


def p(v):
    return "-" if v is None else ("<0.001" if v < 0.001 else f"{v:.3f}")


print("| scenario | planner | episodes / scenes | d mean / p90 | d final | \\|d_lat\\| mean | \\|d_lon\\| mean | OL d | TTD s | collision % | off-road % | stall % | comfortable % |")
print("|---|---|---|---|---|---|---|---|---|---|---|---|---|")
pairs = []
privileged = []
for path in sys.argv[1:]:
    r = json.load(open(path))
    name = r["scenario"]
    marked = set()
    for q in r.get("privileged", []):
        privileged.append((name, q))
        marked.update(q["rows"])
    for pl in r["planners"]:
        a = pl["aggregate"]
        d = summ(a, "d_mean")
        lat, lon = summ(a, "d_lat_mean"), summ(a, "d_lon_mean")
        o = a["offroad_rate"]
        offroad = "-" if o is None else f"{100 * o:.1f}"
        print(
            f"| `{name}` | {pl['name']}{'†' if pl['name'] in marked else ''} | {r['episodes_per_planner']} / {r['scenes']} | "
            f"{fmt(d['mean'])} / {fmt(d['p90'])} | {fmt(summ(a, 'd_final')['mean'])} | "
            f"{fmt(lat and lat['mean'])} | {fmt(lon and lon['mean'])} | {fmt(summ(a, 'ol_d_mean')['mean'], 3)} | "
            f"{fmt(summ(a, 'time_to_divergence_s')['mean'])} | {100 * a['collision_rate']:.1f} | "
            f"{offroad} | {100 * a['stall_rate']:.1f} | {100 * a['comfortable_rate']:.1f} |"
        )
    for q in r.get("paired", []):
        if q.get("family") == "primary":
            pairs.append((name, q))
print()
print("| scenario | row − reference | metric | mean diff [95% CI] | p (Holm) | scenes / clusters | per-seed | verdict | replication |")
print("|---|---|---|---|---|---|---|---|---|")
for name, q in pairs:
    seeds = " ".join(f"{v:+.2f}" for v in q["per_seed"])
    rep = q.get("replication")
    if rep:
        s = rep["seeds"]
        rep_text = (
            f"seeds {s[0]}–{s[-1]}: {rep['mean_diff']:+.2f} {ci(rep)}, {verdict(rep)} "
            f"({'replicated' if rep['replicated'] else 'not replicated'})"
        )
    else:
        rep_text = "-"
    print(
        f"| `{name}` | {q['planner']} − {q['baseline']} | {q['metric']} | {q['mean_diff']:+.2f} "
        f"{ci(q)} | {p(q['p_value'])} ({p(q.get('p_holm'))}) | {q['scenes']} / {q['clusters']} | {seeds} | "
        f"{verdict(q)} | {rep_text} |"
    )
if privileged:
    print()
    for name, q in privileged:
        print(f"- `{name}`: {q['what']}; rows {', '.join(q['rows'])}.")

"""Time the highway-env expert query: the fast path (``expert_plan``) against the reference
(``expert_plan_reference``: whole-environment copy stepped with ``env.step``), alternating at
the same states along highway-fast-v0 drives (10 Hz, 20 vehicles), and check that every pair
of answers is equal (``repr``, bit for bit). Run with the venv's python from the repository
root: ``$VIRTUAL_ENV/bin/python scripts/bench_expert_query.py [N]`` (default 300 queries)."""

import os
import statistics
import sys
import time

sys.path.insert(0, os.path.join(os.path.dirname(__file__), "..", "python"))
import sim_eval_highway as b  # noqa: E402

h = b.make("highway-fast-v0", {"lanes_count": 3, "vehicles_count": 20, "duration": 21, "simulation_frequency": 10}, 0)
fast, ref = [], []
k = 0
n = int(sys.argv[1]) if len(sys.argv) > 1 else 300
while len(fast) < n:
    t = time.perf_counter(); a = b.expert_plan(h); fast.append(time.perf_counter() - t)
    t = time.perf_counter(); r = b.expert_plan_reference(h); ref.append(time.perf_counter() - t)
    assert repr(a) == repr(r)
    for _ in range(3):
        k += 1
        if b.step(h, 0.1, 0.0)["crashed"] or k > 190:
            b.reset(h, len(fast)); k = 0
for n, v in (("fast", fast), ("reference", ref)):
    print(f"{n}: median {statistics.median(v)*1e3:.1f} ms, mean {statistics.mean(v)*1e3:.1f} ms over {len(v)} queries")
print(f"median ratio {statistics.median(r / f for f, r in zip(fast, ref)):.2f}; all {len(fast)} answers equal")

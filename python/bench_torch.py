"""PyTorch CPU reference for `sim-eval bench`: training throughput of the planner MLP.

The same network, batch, loss and optimiser as the trainers in `src/mlp_fast.rs` (the
default) and `src/model.rs` (burn):
16 -> 256 -> 256 -> 12 (ReLU), L1 loss (mean over batch and outputs, the `relative`
encoding), AdamW with burn's defaults (betas 0.9/0.999, eps 1e-5) and the crate's
lr 1e-3 / weight decay 1e-4, on random seeded data. Prints one JSON object on stdout.

    python bench_torch.py --steps 300 --batch 256 --threads 1 [--rounds 5]

Exits 3 with {"error": ...} on stdout when torch cannot be imported, so the caller can
report why it is not available.
"""

import argparse
import json
import platform
import sys
import time
import warnings


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--steps", type=int, default=200)
    ap.add_argument("--warmup", type=int, default=20)
    ap.add_argument("--rounds", type=int, default=5)
    ap.add_argument("--batch", type=int, default=256)
    ap.add_argument("--threads", type=int, default=1)
    ap.add_argument("--hidden", type=str, default="256,256")
    ap.add_argument("--n-in", type=int, default=16)
    ap.add_argument("--n-out", type=int, default=12)
    ap.add_argument("--lr", type=float, default=1e-3)
    ap.add_argument("--eps", type=float, default=1e-5)
    ap.add_argument("--weight-decay", type=float, default=1e-4)
    ap.add_argument("--seed", type=int, default=0)
    args = ap.parse_args()

    # torch warns on stderr when numpy is missing; the benchmark does not need numpy.
    warnings.filterwarnings("ignore", message=".*NumPy.*")
    try:
        import torch
    except Exception as e:  # ImportError, or a missing shared library (ValueError/OSError)
        print(json.dumps({"error": f"cannot import torch: {type(e).__name__}: {e}"}))
        return 3

    torch.set_num_threads(args.threads)
    try:
        torch.set_num_interop_threads(args.threads)
    except RuntimeError:
        pass  # already set (only possible once per process)
    torch.manual_seed(args.seed)

    hidden = [int(h) for h in args.hidden.split(",") if h]
    layers = []
    d = args.n_in
    for h in hidden:
        layers += [torch.nn.Linear(d, h), torch.nn.ReLU()]
        d = h
    layers.append(torch.nn.Linear(d, args.n_out))
    model = torch.nn.Sequential(*layers)
    opt = torch.optim.AdamW(
        model.parameters(), lr=args.lr, betas=(0.9, 0.999), eps=args.eps, weight_decay=args.weight_decay
    )

    # A small pool of batches, cycled (the burn side does the same).
    pool = [
        (torch.randn(args.batch, args.n_in), 5.0 * torch.randn(args.batch, args.n_out))
        for _ in range(8)
    ]

    def step(i: int) -> float:
        x, y = pool[i % len(pool)]
        opt.zero_grad(set_to_none=True)
        loss = torch.nn.functional.l1_loss(model(x), y)
        loss.backward()
        opt.step()
        return loss.item()

    for i in range(args.warmup):
        step(i)
    t = time.perf_counter()
    cpu = time.process_time()
    first = last = None
    # The timed steps in `rounds` chunks: the fastest chunk is the least disturbed by other
    # load on the machine.
    rounds = max(1, min(args.rounds, args.steps))
    round_wall = []
    i = 0
    for r in range(rounds):
        n = args.steps // rounds + (1 if r < args.steps % rounds else 0)
        tr = time.perf_counter()
        for _ in range(n):
            last = step(i)
            if first is None:
                first = last
            i += 1
        round_wall.append((n, time.perf_counter() - tr))
    wall = time.perf_counter() - t
    cpu = time.process_time() - cpu

    print(
        json.dumps(
            {
                "torch_version": torch.__version__,
                "python": platform.python_version(),
                "threads": torch.get_num_threads(),
                "mkldnn": bool(torch.backends.mkldnn.is_available()),
                "blas": "mkl" if torch.backends.mkl.is_available() else "other",
                "steps": args.steps,
                "warmup": args.warmup,
                "batch": args.batch,
                "wall_s": wall,
                "cpu_s": cpu,
                "samples_per_s": args.steps * args.batch / wall if wall > 0 else None,
                "round_steps": [n for n, _ in round_wall],
                "round_wall_s": [w for _, w in round_wall],
                "loss_first": first,
                "loss_last": last,
            }
        )
    )
    return 0


if __name__ == "__main__":
    sys.exit(main())

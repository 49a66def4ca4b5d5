"""The policy's map three ways: eager modules, ``torch.compile`` and the numba kernel.

Issue 28 asks whether ``torch.compile`` of the policy (or of a rollout step) comes within
2x of the numba kernels that the verification's rollouts, ``realtime()`` and the
trajectory refinement use; if so numba could go.  For one fitted LASA policy this times
one velocity evaluation at the batch sizes those callers see (1 state, the refinement's
~35, the verification's 384 and a large batch), in float64 on one thread, each the
median of ``--repeats`` calls after a warm-up, and the compile times:

- ``eager``: ``policy(x)`` (the modules);
- ``compiled``: ``torch.compile(policy, fullgraph=True, dynamic=True)`` (inductor, one
  graph for every batch size; the branch-free traced law);
- ``kernel``: :func:`lsdtorch.models.fast.velocity` (numba, state by state).

    PYTHONPATH=. OMP_NUM_THREADS=1 python benchmarks/compile_vs_kernels.py --shape Angle
"""

from __future__ import annotations

import argparse
import json
import time

import torch

from lsdtorch import fit, load_lasa
from lsdtorch.models import fast, fused


def _median_ms(fn, repeats: int) -> float:
    fn()
    times = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        fn()
        times.append(time.perf_counter() - t0)
    return 1e3 * sorted(times)[len(times) // 2]


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__)
    ap.add_argument("--shape", default="Angle")
    ap.add_argument("--sizes", default="1,35,384,4096")
    ap.add_argument("--repeats", type=int, default=21)
    ap.add_argument("--json", help="write the table here")
    args = ap.parse_args()
    torch.set_num_threads(1)
    policy = fit(load_lasa(args.shape), **{"verification.starts": 0}).policy
    t0 = time.perf_counter()
    fused.warm_up_velocity()
    kernel_compile = time.perf_counter() - t0
    compiled = torch.compile(policy, fullgraph=True, dynamic=True)
    lo, hi = policy.region
    gen = torch.Generator().manual_seed(0)
    rows, compile_s = [], None
    with torch.no_grad():
        for size in (int(s) for s in args.sizes.split(",")):
            x = lo + (hi - lo) * torch.rand(size, policy.n, generator=gen, dtype=torch.float64)
            if compile_s is None:
                t0 = time.perf_counter()
                compiled(x)
                compile_s = time.perf_counter() - t0
            eager = policy(x)
            err = float((compiled(x) - eager).abs().max() / eager.abs().max())
            row = {
                "states": size,
                "eager_ms": _median_ms(lambda x=x: policy(x), args.repeats),
                "compiled_ms": _median_ms(lambda x=x: compiled(x), args.repeats),
                "kernel_ms": _median_ms(lambda x=x: fast.velocity(policy, x), args.repeats),
                "compiled_vs_eager_rel": err,
            }
            row["compiled_over_kernel"] = row["compiled_ms"] / row["kernel_ms"]
            rows.append(row)
            print(
                f"{size:6d} states: eager {row['eager_ms']:.3f} ms, compiled "
                f"{row['compiled_ms']:.3f} ms, kernel {row['kernel_ms']:.3f} ms "
                f"(compiled / kernel {row['compiled_over_kernel']:.2f}; compiled vs eager {err:.1e})"
            )
    print(
        f"first compile: torch.compile {compile_s:.1f} s, numba (or its disk cache) {kernel_compile:.1f} s"
    )
    if args.json:
        with open(args.json, "w") as f:
            json.dump(
                {"shape": args.shape, "rows": rows, "torch_compile_s": compile_s,
                 "kernel_load_s": kernel_compile},
                f,
                indent=2,
            )  # fmt: skip


if __name__ == "__main__":
    main()

"""Checkpoint formats, measured on one fitted LASA policy: file size, load time, exactness.

Fits ``Angle`` with the default configuration, saves it three ways -- ``lsdtorch.save``
(safetensors), ``lsdtorch.save(..., format="torch")`` and a whole-module ``torch.save`` --
loads each with :func:`lsdtorch.load` (all three safely) and checks that the outputs on
1,000 states equal the original's bit for bit.

    python benchmarks/checkpoints.py [--out DIR]
"""

from __future__ import annotations

import argparse
import os
import tempfile
import time
import warnings

import torch

import lsdtorch


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--out", help="where to write the files (default: a temporary folder)")
    args = parser.parse_args()
    out = args.out or tempfile.mkdtemp()
    os.makedirs(out, exist_ok=True)
    policy = lsdtorch.fit(lsdtorch.load_lasa("Angle"), verbose=False).policy
    files = {
        "lsdtorch.save (safetensors)": "angle.lsd",
        "lsdtorch.save (format='torch')": "angle_torch.lsd",
        "torch.save (whole module)": "angle.pt",
    }
    lsdtorch.save(policy, os.path.join(out, files["lsdtorch.save (safetensors)"]))
    lsdtorch.save(
        policy, os.path.join(out, files["lsdtorch.save (format='torch')"]), format="torch"
    )
    torch.save(policy, os.path.join(out, files["torch.save (whole module)"]))
    x = 20 * torch.randn(1000, 2, generator=torch.Generator().manual_seed(0), dtype=torch.float64)
    want = policy(x)
    print("| format | bytes | lsdtorch.load (ms, best of 5) | outputs |")
    print("|---|---:|---:|---|")
    for label, name in files.items():
        path = os.path.join(out, name)
        best = float("inf")
        for _ in range(5):
            t = time.perf_counter()
            with warnings.catch_warnings():
                warnings.simplefilter("ignore")  # the whole-module file warns
                loaded = lsdtorch.load(path)
            best = min(best, time.perf_counter() - t)
        same = "equal" if torch.equal(loaded(x), want) else "DIFFERENT"
        print(f"| {label} | {os.path.getsize(path)} | {1e3 * best:.1f} | {same} |")


if __name__ == "__main__":
    main()

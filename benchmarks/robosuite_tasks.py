"""robosuite Lift and Stack: lsdtorch vs the scripted expert, a BC MLP and stabilize(MLP).

The tasks, the expert, the demonstrations and the skill sequence are those of
``examples/robosuite_tasks.py`` (imported from it): robosuite's Panda with its
``OSC_POSITION`` controller, 5 expert demonstrations per task, one policy per moving skill,
reach -> grasp -> lift (-> carry -> lower -> release), each skill's goal from the state the
last one ended in. Four ways to drive the moving skills, on the same held-out seeds:

- ``expert``: the scripted expert itself;
- ``lsdtorch``: ``lsdtorch.fit`` on the 5 demonstrations of each skill;
- ``bc_mlp``: a 3-64-64-3 tanh MLP on the goal-relative state, trained by behaviour
  cloning (mean squared error on the commanded velocities, Adam, full batch) on the same
  demonstrations;
- ``stabilized_mlp``: that same trained MLP wrapped by ``lsdtorch.stabilize(mlp, policy)``
  round the skill's fitted lsdtorch policy (its energy, goal, frame and target offset; no
  retraining).

Success: robosuite's own check at the end of the sequence. ``--spread`` and
``--init-noise`` make the held-out states harder than the demonstrations' (the cubes
placed wider, more joint noise at the start); the demonstrations stay as they are. Writes a JSON file
(``--out``, default ``outputs/robosuite/results.json``) and prints a table. Fit times are
the median of ``--repeats`` fits (one torch thread).

Run in the separate environment of ``docs/robot.md`` ("robosuite"):
``/work/rsvenv/bin/python benchmarks/robosuite_tasks.py --episodes 50``.
"""

from __future__ import annotations

import argparse
import importlib.util
import json
import statistics
import sys
import time
import warnings
from pathlib import Path

import numpy as np
import torch
from torch import nn

ROOT = Path(__file__).resolve().parents[1]
METHODS = ("expert", "lsdtorch", "bc_mlp", "stabilized_mlp")


def load_example():
    """examples/robosuite_tasks.py as a module (the tasks, the expert, the sequence)."""
    spec = importlib.util.spec_from_file_location(
        "robosuite_tasks_example", ROOT / "examples" / "robosuite_tasks.py"
    )
    module = importlib.util.module_from_spec(spec)
    sys.modules[spec.name] = module
    spec.loader.exec_module(module)
    return module


class MLP(nn.Module):
    """``x - x* -> xdot``: a 3-64-64-3 tanh network, inputs and outputs scaled."""

    def __init__(self, length: float, speed: float):
        super().__init__()
        self.length, self.speed = float(length), float(speed)
        self.net = nn.Sequential(
            nn.Linear(3, 64), nn.Tanh(), nn.Linear(64, 64), nn.Tanh(), nn.Linear(64, 3)
        ).double()

    def forward(self, e):
        return self.speed * self.net(e / self.length)


def train_bc(demos, steps: int = 2000, seed: int = 0) -> MLP:
    """Behaviour cloning on one skill's demonstrations (goal-relative states)."""
    torch.manual_seed(seed)
    e = torch.cat(demos.positions)  # (N, 3), relative to each demonstration's goal
    v = torch.cat(demos.velocities)  # (N, 3)
    speed = float(v.norm(dim=-1).mean())
    mlp = MLP(float(e.norm(dim=-1).max()), speed)
    opt = torch.optim.Adam(mlp.parameters(), lr=3e-3)
    for _ in range(steps):
        loss = ((mlp(e) - v) ** 2).mean() / speed**2
        opt.zero_grad()
        loss.backward()
        opt.step()
    return mlp


def median_time(fn, repeats: int):
    """``fn()``'s first result and the median wall time of ``repeats`` calls."""
    times, out = [], None
    for k in range(repeats):
        t0 = time.perf_counter()
        result = fn()
        times.append(time.perf_counter() - t0)
        out = result if k == 0 else out
    return out, statistics.median(times)


def run_task(
    ex, task: str, episodes: int, repeats: int, bc_steps: int, spread=None, init_noise=None
) -> dict:
    import lsdtorch

    env = ex.make_env(task)
    t0 = time.perf_counter()
    demos, offsets, seeds = ex.collect(env, task)
    collect_seconds = time.perf_counter() - t0
    methods = {"expert": ex.expert_skills(task), "lsdtorch": {}, "bc_mlp": {}, "stabilized_mlp": {}}
    fits = {m: {} for m in METHODS[1:]}
    verified = {}
    for name, d in demos.items():
        result, fits["lsdtorch"][name] = median_time(
            lambda d=d: lsdtorch.fit(d, verbose=False), repeats
        )
        policy = result.policy
        policy.target_offset = offsets[name]
        methods["lsdtorch"][name], verified[name] = policy, bool(result.verified)
        mlp, fits["bc_mlp"][name] = median_time(lambda d=d: train_bc(d, bc_steps), repeats)
        methods["bc_mlp"][name] = ex.GoalRelative(mlp, offsets[name])
        wrapped, wrap_seconds = median_time(
            lambda mlp=mlp, p=policy: lsdtorch.stabilize(mlp, p, frame="goal"), repeats
        )
        methods["stabilized_mlp"][name] = wrapped
        fits["stabilized_mlp"][name] = wrap_seconds  # on top of the BC and lsdtorch fits
    # harder held-out states than the demonstrations saw (the default: as they did)
    sampler, robot = env.placement_initializer, env.robots[0]
    if spread is not None:  # the cubes anywhere within +-spread (m) of the table centre
        sampler.x_range, sampler.y_range = [-spread, spread], [-spread, spread]
    if init_noise is not None:  # the joints' initial noise (rad, Gaussian)
        robot.initialization_noise["magnitude"] = init_noise
    held_out = list(range(ex.HELD_OUT, ex.HELD_OUT + episodes))
    out = {
        "env": ex.ENVS[task],
        "skills": [s[0] for s in ex.TASKS[task]],
        "demo_seeds": seeds,
        "n_demos": len(seeds),
        "demo_steps": {n: [len(p) for p in d.positions] for n, d in demos.items()},
        "collect_seconds": collect_seconds,
        "lsdtorch_verified": verified,
        "fit_seconds": fits,
        "held_out_seeds": [held_out[0], held_out[-1]],
        "held_out_placement_range": list(map(float, sampler.x_range)),
        "held_out_init_noise": float(robot.initialization_noise["magnitude"]),
        "methods": {},
    }
    for method in METHODS:
        t0 = time.perf_counter()
        runs = ex.evaluate(env, task, methods[method], held_out)
        ok = [r.success for r in runs]
        out["methods"][method] = {
            "success_rate": float(np.mean(ok)),
            "successes": int(sum(ok)),
            "episodes": len(ok),
            "failed_seeds": [s for s, o in zip(held_out, ok, strict=True) if not o],
            "arrived_rate": {
                n: float(np.mean([r.arrived[n] for r in runs])) for n in runs[0].arrived
            },
            "mean_steps": float(np.mean([r.steps for r in runs])),
            "run_seconds": time.perf_counter() - t0,
        }
        print(
            f"{task:6s} {method:15s} success {np.mean(ok):.2f} ({sum(ok)}/{len(ok)})  "
            f"fit {sum(fits[method].values()) if method in fits else 0.0:6.2f} s",
            flush=True,
        )
    env.close()
    return out


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--episodes", type=int, default=50, help="held-out seeds per task")
    parser.add_argument("--tasks", nargs="+", default=["lift", "stack"])
    parser.add_argument("--repeats", type=int, default=3, help="fits timed per skill")
    parser.add_argument("--bc-steps", type=int, default=2000)
    parser.add_argument("--out", type=Path, default=Path("outputs/robosuite/results.json"))
    parser.add_argument(
        "--spread",
        type=float,
        help="held-out cube placement within +-SPREAD m (default: the task's)",
    )
    parser.add_argument(
        "--init-noise", type=float, help="held-out joint noise, rad (default: robosuite's 0.02)"
    )
    args = parser.parse_args()
    ex = load_example()
    robosuite = ex.import_robosuite()[0]  # exits with a clear message when missing
    import mujoco

    import lsdtorch
    from lsdtorch.exceptions import DataWarning

    warnings.filterwarnings("ignore", category=DataWarning)
    torch.set_num_threads(1)
    results = {
        "versions": {
            "robosuite": robosuite.__version__,
            "mujoco": mujoco.__version__,
            "torch": torch.__version__,
            "lsdtorch": lsdtorch.__version__,
            "numpy": np.__version__,
        },
        "controller": "OSC_POSITION (delta, output_max 0.05 m), 20 Hz",
        "tasks": {},
    }
    t0 = time.perf_counter()
    for task in args.tasks:
        results["tasks"][task] = run_task(
            ex, task, args.episodes, args.repeats, args.bc_steps, args.spread, args.init_noise
        )
        results["seconds"] = time.perf_counter() - t0
        args.out.parent.mkdir(parents=True, exist_ok=True)
        args.out.write_text(json.dumps(results, indent=2))  # after each task
    print(f"wrote {args.out} ({results['seconds']:.0f} s)")


if __name__ == "__main__":
    main()

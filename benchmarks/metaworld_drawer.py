"""Meta-World drawer-close: does the policy push the drawer shut from new episodes (issue 25)?

Meta-World's ``drawer-close-v3`` (Sawyer arm, MuJoCo, hand positions in metres, 80 Hz,
actions ``[dx, dy, dz, grip]`` in cm per step clipped to [-1, 1]): five demonstrations of
Meta-World's scripted expert (``SawyerDrawerCloseV3Policy``; the first five tasks, recorded until 10
steps after the task succeeds, as ``../shared/data/drawer_push_demos.npz`` was), each with
its episode's target (``obs[-3:]``, the closed drawer's handle); the tasks (targets) are
those of ``MT1("drawer-close-v3", seed=0)``, the recorded file's.  The expert goes up over
the handle, back, down behind it and pushes it forward: the motion first moves *away*
from where it ends.  Five ways to drive the hand on ``--episodes`` held-out tasks (those
of ``MT1(seed=1)``; with ``--start-spread S`` the hand first moved by up to ``S`` per
axis: starts no demonstration began at), each retargeted to the episode's target:

- ``expert``: the scripted expert itself;
- ``lsdtorch``: ``lsdtorch.fit`` on the demonstrations (one policy);
- ``lsdtorch chain``: ``lsdtorch.fit_chain`` (one verified policy per leg);
- ``bc_mlp``: a behaviour-cloning MLP on the same goal-relative demonstrations;
- ``stabilized_mlp``: that MLP wrapped by ``lsdtorch.stabilize(mlp, policy)`` round the
  one-policy fit.

Success is Meta-World's own (``info["success"]`` at any step of the 500).  Also: the
path distance (symmetric Hausdorff, metres) from the expert's own path on the same episode,
and the fit times (learning + verification).  Needs Meta-World, which is no lsdtorch
dependency (``pip install metaworld``; a separate environment: ``docs/robot.md``):

    /work/mwvenv/bin/python benchmarks/metaworld_drawer.py --episodes 50 \\
        --json outputs/metaworld/drawer.json
    /work/mwvenv/bin/python benchmarks/metaworld_drawer.py --episodes 50 --start-spread 0.03 \\
        --json outputs/metaworld/drawer_spread.json
"""

from __future__ import annotations

import argparse
import json
import sys
import time
import warnings
from pathlib import Path

import numpy as np
import torch

sys.path.insert(0, str(Path(__file__).resolve().parent))
from robosuite_tasks import load_example, train_bc  # noqa: E402  (no robosuite import)

DT = 0.0125  # s: Meta-World's control period (frame_skip 5 of 2.5 ms)
SCALE = 0.01  # m per unit of action per step
SHIFT_STEPS = 10  # steps that move the hand to a shifted start
METHODS = ("expert", "lsdtorch", "lsdtorch chain", "bc_mlp", "stabilized_mlp")


def make_env():
    """The drawer-close environment and the expert; the tasks of ``MT1(seed=0)`` (the
    demonstrations', those of the recorded file) and of ``MT1(seed=1)`` (held out)."""
    try:
        import metaworld
        from metaworld.policies import SawyerDrawerCloseV3Policy
    except ImportError as e:
        raise SystemExit(f"Meta-World is not installed ({e}): pip install metaworld") from e
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        demo_tasks = metaworld.MT1("drawer-close-v3", seed=0).train_tasks
        held_out = metaworld.MT1("drawer-close-v3", seed=1).train_tasks
        env = metaworld.MT1("drawer-close-v3", seed=0).train_classes["drawer-close-v3"]()
    env.max_path_length += SHIFT_STEPS  # a shifted start's steps do not count against the 500
    return env, SawyerDrawerCloseV3Policy(), demo_tasks, held_out


def start(env, task, shift=None):
    """Reset to ``task``; with ``shift`` (m, (3,)), first move the hand by it (ten steps of
    the same action: a start no demonstration began at).  Returns the observation."""
    env.set_task(task)
    obs, _ = env.reset()
    if shift is not None:
        for _ in range(SHIFT_STEPS):
            action = np.append(np.clip(shift / (SHIFT_STEPS * SCALE), -1, 1), -1.0)
            obs = env.step(action.astype(np.float32))[0]
    return obs


def expert_episode(env, expert, obs, after: int = 10, max_steps: int = 500):
    """The expert from ``obs``: hand positions ``(T, 3)`` and whether it succeeded; recorded
    until ``after`` steps past the first success (as the recorded file was)."""
    hand, success_at = [obs[:3].copy()], None
    for k in range(max_steps):
        obs, _, _, _, info = env.step(expert.get_action(obs))
        hand.append(obs[:3].copy())
        if success_at is None and info["success"]:
            success_at = k
        if success_at is not None and k >= success_at + after:
            break
    return np.array(hand), success_at is not None


def drive(env, policy, obs, grip: float, max_steps: int = 500):
    """One episode from ``obs`` with ``policy`` retargeted to its target: hand path, success."""
    policy.target = torch.as_tensor(obs[-3:], dtype=torch.float64)
    if callable(getattr(policy, "reset", None)):  # a PolicyChain: its via points from here
        policy.reset(torch.as_tensor(obs[:3], dtype=torch.float64))
    hand, success = [obs[:3].copy()], False
    with torch.no_grad():
        for _ in range(max_steps):
            v = policy(torch.as_tensor(obs[:3], dtype=torch.float64)[None])[0].numpy()
            action = np.append(np.clip(v * DT / SCALE, -1.0, 1.0), grip)
            obs, _, _, _, info = env.step(action.astype(np.float32))
            hand.append(obs[:3].copy())
            success = success or bool(info["success"])
            if success and np.linalg.norm(hand[-1] - hand[-2]) < 1e-5:
                break  # done and at rest
    return np.array(hand), success


def hausdorff(a: np.ndarray, b: np.ndarray) -> float:
    d = np.linalg.norm(a[:, None] - b[None], axis=-1)
    return float(max(d.min(0).max(), d.min(1).max()))


def main() -> None:
    ap = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    ap.add_argument("--episodes", type=int, default=50)
    ap.add_argument("--demos", type=int, default=5)
    ap.add_argument("--bc-steps", type=int, default=2000)
    ap.add_argument(
        "--start-spread",
        type=float,
        default=0.0,
        help="move the hand by up to this much (m, per axis) before each held-out episode",
    )
    ap.add_argument("--json", default=None)
    args = ap.parse_args()
    import lsdtorch

    torch.set_num_threads(1)
    env, expert, demo_tasks, held_out = make_env()
    recorded, targets = [], []
    for task in demo_tasks[: args.demos]:
        obs = start(env, task)
        hand, ok = expert_episode(env, expert, obs)
        assert ok, "the expert failed a demonstration"
        recorded.append(hand)
        targets.append(obs[-3:].copy())
    grip = float(expert.get_action(start(env, demo_tasks[0]))[3])
    demos = lsdtorch.Demonstrations(
        [torch.as_tensor(h) for h in recorded], dt=DT, targets=torch.as_tensor(np.stack(targets))
    )
    fits, verified, policies = {}, {}, {}
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        one = lsdtorch.fit(demos, verbose=False)
        chain = lsdtorch.fit_chain(demos, verbose=False)
        t0 = time.perf_counter()
        mlp = train_bc(demos, args.bc_steps)
        bc_seconds = time.perf_counter() - t0
        wrapped = lsdtorch.stabilize(mlp, one.policy, frame="goal")
    policies["lsdtorch"], policies["lsdtorch chain"] = one.policy, chain.policy
    ex = load_example()
    policies["bc_mlp"] = ex.GoalRelative(mlp, demos.target_offset)
    policies["stabilized_mlp"] = wrapped
    for name, r in (("lsdtorch", one), ("lsdtorch chain", chain)):
        fits[name] = {"learning": r.seconds, "verification": r.verify_seconds}
        verified[name] = bool(r.verified)
    fits["bc_mlp"] = {"learning": bc_seconds, "verification": 0.0}
    rng = np.random.default_rng(0)
    episodes = [
        (task, None if not args.start_spread else rng.uniform(-1, 1, 3) * args.start_spread)
        for task in held_out[: args.episodes]
    ]
    reference = [expert_episode(env, expert, start(env, t, shift)) for t, shift in episodes]
    out = {
        "command": " ".join(["python", "benchmarks/metaworld_drawer.py", *sys.argv[1:]]),
        "env": "Meta-World drawer-close-v3",
        "demo_tasks": f"MT1('drawer-close-v3', seed=0).train_tasks[:{args.demos}]",
        "held_out_tasks": f"MT1('drawer-close-v3', seed=1).train_tasks[:{args.episodes}]",
        "start_spread_m": args.start_spread,
        "demo_steps": [len(h) for h in recorded],
        "target_offset": demos.target_offset.tolist(),
        "chain": chain.summary(),
        "fit_seconds": fits,
        "verified": verified,
        "methods": {},
    }
    for method in METHODS:
        t0 = time.perf_counter()
        ok, paths = [], []
        for (task, shift), (ref, ref_ok) in zip(episodes, reference, strict=True):
            if method == "expert":
                hand, success = ref, ref_ok
            else:
                hand, success = drive(env, policies[method], start(env, task, shift), grip)
            ok.append(success)
            paths.append(hausdorff(hand, ref))
        out["methods"][method] = {
            "success_rate": float(np.mean(ok)),
            "successes": int(sum(ok)),
            "episodes": len(ok),
            "failed_episodes": [k for k, o in enumerate(ok) if not o],
            "path_from_expert_m": {"mean": float(np.mean(paths)), "max": float(np.max(paths))},
            "run_seconds": time.perf_counter() - t0,
        }
        f = fits.get(method)
        print(
            f"{method:15s} success {np.mean(ok):.2f} ({sum(ok)}/{len(ok)})  path from the expert's "
            f"mean {np.mean(paths) * 100:.1f} cm, max {np.max(paths) * 100:.1f} cm"
            + (f"  fit {f['learning']:.2f} + {f['verification']:.2f} s" if f else ""),
            flush=True,
        )
    print(chain.summary())
    if args.json:
        Path(args.json).parent.mkdir(parents=True, exist_ok=True)
        Path(args.json).write_text(json.dumps(out, indent=1))


if __name__ == "__main__":
    main()

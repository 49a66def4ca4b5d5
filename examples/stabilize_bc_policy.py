"""Stabilize a behaviour-cloning MLP with a learned LSD-IQP energy, and train it through the wrapper.

1. Fit an LSD-IQP policy to a LASA motion (``lsdtorch.fit``); keep its energy ``V``.
2. Wrap a small MLP with that energy in one line, ``lsdtorch.stabilize(mlp, fitted_policy)``,
   and train the MLP by behaviour cloning *through* the wrapper: the loss sees the
   stabilized output ``x -> xdot``.
3. From 500 random starts in the workspace, integrate the bare MLP and the wrapped one and
   count the starts that reach the goal.  The bare network drifts off or stalls from many
   of them (BC only knows the demonstrations); the wrapped one descends ``V`` at every
   state (``grad V . xdot <= -sigma |grad V|^2``) and reaches the goal from all of them.

Writes ``outputs/stabilize_bc/streamlines.png`` (side by side: bare vs wrapped, with the
demonstrations and the rollouts from the starts) and ``outputs/stabilize_bc/counts.txt``.
Runs in about a minute on two cores: ``python examples/stabilize_bc_policy.py``.
"""

from __future__ import annotations

import time
from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import torch  # noqa: E402
from torch import nn  # noqa: E402

import lsdtorch  # noqa: E402
from lsdtorch.check.rollout import converge  # noqa: E402

SHAPE = "Angle"
OUT = Path("outputs/stabilize_bc")
N_STARTS = 500
TOL_MM = 2.0  # "reached": within 2 mm of the goal (the workspace is ~100 mm across)


class MLP(nn.Module):
    """A 2-64-64-2 tanh network on positions scaled to about [-1, 1]."""

    def __init__(self, center: torch.Tensor, scale: torch.Tensor, speed: float):
        super().__init__()
        self.register_buffer("center", center)
        self.register_buffer("scale", scale)
        self.speed = speed
        self.net = nn.Sequential(
            nn.Linear(2, 64), nn.Tanh(), nn.Linear(64, 64), nn.Tanh(), nn.Linear(64, 2)
        )

    def forward(self, x):  # (..., 2) mm -> (..., 2) mm/s
        return self.speed * self.net((x - self.center) / self.scale)


def reached(policy, starts, goal, dt, max_time):
    with torch.no_grad():
        _, arrival, finite = converge(
            policy, starts, goal, dt=dt, max_time=max_time, tol=TOL_MM, method="euler"
        )
    return torch.isfinite(arrival) & finite


def main() -> None:
    torch.set_num_threads(2)
    torch.manual_seed(0)
    OUT.mkdir(parents=True, exist_ok=True)
    demos = lsdtorch.load_lasa(SHAPE)
    t0 = time.perf_counter()
    fitted = lsdtorch.fit(demos, verbose=False).policy  # float64, data coordinates (mm)
    print(f"LSD-IQP fit of {SHAPE}: {time.perf_counter() - t0:.1f} s")

    x = (
        torch.cat([torch.as_tensor(p) for p in demos.positions]).float() + fitted.goal.float()
    )  # (N, 2)
    xdot = torch.cat([torch.as_tensor(v) for v in demos.velocities]).float()  # (N, 2)
    lo, hi = fitted.workspace.float()
    speed = float(xdot.norm(dim=-1).mean())
    mlp = MLP((lo + hi) / 2, (hi - lo) / 2, speed)
    # a descent rate 4x the fit's: where the network pushes against V, the projected
    # velocity still descends at sigma ||grad V||^2, and a larger sigma makes that brisk
    policy = lsdtorch.stabilize(
        mlp, fitted, sigma=4 * fitted.sigma
    )  # float32 like the MLP; the energy is copied

    # behaviour cloning through the wrapper: the loss sees the stabilized velocity
    opt = torch.optim.Adam(mlp.parameters(), lr=3e-3)
    t0 = time.perf_counter()
    for step in range(1500):
        idx = torch.randint(len(x), (1024,))
        loss = ((policy(x[idx]) - xdot[idx]) ** 2).mean() / speed**2
        opt.zero_grad()
        loss.backward()
        opt.step()
        if step % 500 == 0:
            print(f"  step {step:4d}  loss {loss.item():.4f}")
    print(f"BC through the wrapper: {time.perf_counter() - t0:.1f} s, final loss {loss.item():.4f}")
    lsdtorch.save(policy, OUT / "wrapped_policy.lsd")  # the whole wrapped policy, MLP included

    # 500 random starts in the workspace; the bare network vs the wrapped one
    g = torch.Generator().manual_seed(1)
    starts = lo + (hi - lo) * torch.rand(N_STARTS, 2, generator=g)
    goal = policy.goal
    horizon = 20 * float(max(t[-1] for t in demos.times))
    dt = 0.01
    bare_ok = reached(mlp, starts, goal, dt, horizon)
    wrapped_ok = reached(policy, starts, goal, dt, horizon)
    lines = [
        f"LASA {SHAPE}, {N_STARTS} random starts in the workspace, reached = within {TOL_MM} mm of the goal "
        f"within {horizon:.1f} s (Euler, dt={dt})",
        f"bare MLP:     {int(bare_ok.sum())}/{N_STARTS} reach the goal",
        f"wrapped MLP:  {int(wrapped_ok.sum())}/{N_STARTS} reach the goal",
    ]
    print("\n".join(lines))
    (OUT / "counts.txt").write_text("\n".join(lines) + "\n")

    # figure: streamlines, demonstrations, a few rollouts from the starts
    n_show = 40
    with torch.no_grad():
        paths = {
            name: lsdtorch.rollout(p, starts[:n_show], dt, int(horizon / dt / 2))
            for name, p in (("bare", mlp), ("wrapped", policy))
        }
        gx, gy = torch.meshgrid(
            torch.linspace(lo[0], hi[0], 60), torch.linspace(lo[1], hi[1], 60), indexing="xy"
        )
        grid = torch.stack([gx, gy], -1)
        fields = {"bare": mlp(grid), "wrapped": policy(grid)}
    fig, axes = plt.subplots(1, 2, figsize=(12, 5.5), sharex=True, sharey=True)
    for ax, (name, ok) in zip(axes, (("bare", bare_ok), ("wrapped", wrapped_ok)), strict=True):
        f = fields[name]
        ax.streamplot(
            gx.numpy(),
            gy.numpy(),
            f[..., 0].numpy(),
            f[..., 1].numpy(),
            color="0.75",
            density=1.2,
            linewidth=0.7,
        )
        for d in demos.positions:
            d = torch.as_tensor(d) + fitted.goal
            ax.plot(d[:, 0], d[:, 1], "k", lw=1.5)
        for i, p in enumerate(paths[name]):
            ax.plot(p[:, 0], p[:, 1], color="tab:blue" if ok[i] else "tab:red", lw=0.8)
        ax.scatter(
            starts[:, 0],
            starts[:, 1],
            s=4,
            c=["tab:blue" if o else "tab:red" for o in ok],
            zorder=3,
        )
        ax.plot(*goal.tolist(), "k*", ms=14)
        title = "bare BC MLP" if name == "bare" else "lsdtorch.stabilize(MLP, energy)"
        ax.set_title(f"{title}: {int(ok.sum())}/{N_STARTS} starts reach the goal")
        ax.set_xlim(float(lo[0]), float(hi[0]))
        ax.set_ylim(float(lo[1]), float(hi[1]))
        ax.set_aspect("equal")
    fig.suptitle(f"LASA {SHAPE}: blue = reaches the goal, red = does not (black: demonstrations)")
    fig.tight_layout()
    fig.savefig(OUT / "streamlines.png", dpi=110)
    print(f"wrote {OUT / 'streamlines.png'} and {OUT / 'counts.txt'}")


if __name__ == "__main__":
    main()

"""Orientation benchmark: LASA lifted onto the sphere S², and position + orientation (R³ × S³).

**LASA on S²** (``--sphere``, default Angle, CShape, Sine, Worm).  Each 2-D motion ``x``
(mm, goal at the origin, as LASA records it) is scaled by ``κ = θ_demo / max_k,t |x_k(t)|``
(``θ_demo = --max-angle``, default 90°: the farthest demonstrated point lies 90° from the
goal) and mapped to the sphere by the exponential map at the goal ``p* = e_3`` (north
pole), in the tangent basis ``(e_1, e_2)``: ``p = exp_{p*}(κ x_1 e_1 + κ x_2 e_2) =
cos|κx| e_3 + sin|κx| (x_1 e_1 + x_2 e_2)/|x|``, on the recorded time stamps.
:func:`lsdtorch.fit_sphere` learns it (tangent space at the goal, log map); reported per
motion:

- ``sea_rad2``: SEA of the tangent policy on the tangent coordinates (rad², the log map at
  the goal; the planar SEA's definition) and ``planar_rad2``: the plain planar fit of the
  same motion (``lsdtorch.fit(load_lasa(name))``), its SEA in mm² times ``κ²``; their ratio;
- ``geo_deg``: mean geodesic error (degrees) between each demonstration and the policy
  rolled out *on the sphere* from its first point with its own time steps (RK4 of the
  tangent flow, mapped by exp), over all samples;
- the verification (tangent certificate on R², certified angle θ_c), 2,000 random starts
  uniform on S² within θ_c integrated on the sphere from the policy's ``ṗ`` alone (RK4,
  renormalised, step horizon/200): arrivals within 1°, the worst arrival over the longest
  demonstration, how many arrived within 3× it; learning and verification seconds.

**R³ × S³** (``--pose``, default Angle+Sine, Worm+CShape).  Position: LASA lifted to 3-D
(``load_lasa_lifted(xy, z)``: ``x, y`` of one motion, ``x`` of another; mm), every 5th
sample and the last (200 per demonstration).  Orientation: ``q(t) = exp(A p(t)) ⊗ q*``,
the world-frame rotation vector a fixed linear map ``A = κ_o M`` of the goal-relative
position (``M`` the rotation of rotation vector (0.3, -0.5, 0.8), ``κ_o`` so that the
largest angle is 120°), ``q* = exp((0.2, 0.4, -0.3))``.  :func:`lsdtorch.fit_pose` fits both
(product form) and the orientation's time scaling; reported: the arrival-time lag of the
orientation behind the position from each demonstration's start (before and after the
scaling), the orientation's geodesic error along the demonstrations (°) and at the end,
θ_c and 2,000 random orientation starts within it.  Against **dependent dimensions**
(the paper's eq. 20, :func:`lsdtorch.robot.dependent.fit_dependent`, ``inputs="offset"``):
the rotation vector regressed on the goal-relative position (50 RBFs), tracked by
``ω = k Log(q_d(p) ⊗ q^{-1})`` with ``q_d = exp(h(p)) ⊗ q*`` and ``k = 40 /`` the longest
demonstration, along the same position rollouts: the same geodesic errors, and from the
2,000 random orientation starts (positions from the demonstrations' starts) the final
angle after 3× the longest demonstration (no certificate: the regression's ``h(0)`` need
not vanish).

    PYTHONPATH=. OMP_NUM_THREADS=1 python benchmarks/orientation.py [--sphere A,B] [--pose A+B,C+D] [--json out.json]

Timings: one thread (``torch.set_num_threads(1)``) on a shared 2-core machine.
"""

from __future__ import annotations

import argparse
import json
import math
import time
import warnings

import torch

import lsdtorch
from lsdtorch import fit, fit_pose, fit_sphere, load_lasa, load_lasa_lifted
from lsdtorch.check import score, verify_orientation
from lsdtorch.check.orientation import random_starts
from lsdtorch.models.rotations import (
    geodesic_distance,
    quaternion_angle,
    quaternion_conjugate,
    quaternion_exp,
    quaternion_log,
    quaternion_multiply,
    quaternion_to_matrix,
    sphere_exp,
)
from lsdtorch.robot.dependent import fit_dependent

D = torch.float64
NORTH = torch.tensor([0.0, 0.0, 1.0], dtype=D)


def _tangent_rollout(policy, x0, dts):
    """Roll ``policy`` (a manifold policy) from ``x0`` with the steps ``dts``: ``(T, dim)``."""
    out = [x0[None]]
    x = x0[None]
    with torch.no_grad():
        for h in dts.tolist():
            x = policy.step(x, h)
            out.append(x)
    return torch.cat(out)


def sphere_row(name: str, max_angle: float, n_starts: int) -> dict:
    demos = load_lasa(name)
    kappa = max_angle / max(float(p.norm(dim=-1).max()) for p in demos.positions)
    E = torch.eye(3, dtype=D)[:, :2]
    points = [sphere_exp(NORTH, (kappa * p) @ E.T) for p in demos.positions]
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", lsdtorch.DataWarning)
        planar = fit(demos)
        res = fit_sphere(points, times=demos.times, goal=NORTH, basis=E)
    sea = score(res.fit.policy, res.data.demos, dtw=False).sea
    planar_sea = score(planar.policy, demos, dtw=False).sea
    geo = []
    for k, pts in enumerate(res.data.states):
        roll = _tangent_rollout(res.policy, pts[0], res.data.demos.dts()[k])
        geo.append(geodesic_distance(roll, pts))
    geo_deg = math.degrees(float(torch.cat(geo).mean()))
    rep = verify_orientation(
        res.policy,
        tangent=res.fit.verification,
        certificate=res.certificate,
        horizon=res.data.horizon,
        n_starts=n_starts,
    )
    return {
        "motion": name,
        "kappa_rad_per_mm": kappa,
        "sea_rad2": sea,
        "planar_rad2": planar_sea * kappa**2,
        "sea_ratio": sea / (planar_sea * kappa**2),
        "geo_deg": geo_deg,
        "tangent_verified": res.fit.verification.verified,
        "certified_deg": res.certificate.degrees,
        "demo_max_deg": math.degrees(res.data.max_angle),
        "starts": rep.starts,
        "arrived_1deg": rep.converged,
        "within_3x": rep.within_budget,
        "worst_arrival_x": rep.worst_arrival / rep.horizon,
        "verified": bool(res.fit.verified and rep.verified),
        "learn_s": res.seconds,
        "certify_s": res.certificate.seconds,
        "verify_s": res.fit.verify_seconds + rep.seconds,
        "planar_learn_s": planar.seconds,
    }


def _rotation_matrix(rv) -> torch.Tensor:
    return quaternion_to_matrix(quaternion_exp(torch.tensor(rv, dtype=D)))


def pose_row(pair: str, n_starts: int) -> dict:
    a, b = pair.split("+")
    lifted = load_lasa_lifted(a, b)
    idx = sorted(set(range(0, 1000, 5)) | {999})
    positions = [p[idx] for p in lifted.positions]
    times = [t[idx] for t in lifted.times]
    M = _rotation_matrix([0.3, -0.5, 0.8])
    kappa_o = (2 * math.pi / 3) / max(float((p @ M.T).norm(dim=-1).max()) for p in positions)
    A = kappa_o * M
    goal = quaternion_exp(torch.tensor([0.2, 0.4, -0.3], dtype=D))
    quats = [quaternion_multiply(quaternion_exp(p @ A.T), goal) for p in positions]
    t0 = time.perf_counter()
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", lsdtorch.DataWarning)
        res = fit_pose(positions, quats, form="wxyz", times=times)
    learn_s = (
        time.perf_counter() - t0 - res.position.verify_seconds - res.orientation.fit.verify_seconds
    )
    horizon = float(max(float(t[-1]) for t in times))
    pose = res.policy
    ori = pose.orientation
    rep = verify_orientation(
        ori,
        tangent=res.orientation.fit.verification,
        certificate=res.orientation.certificate,
        horizon=horizon,
        n_starts=n_starts,
    )
    # eq. 20: the rotation vector regressed on the goal-relative position
    t1 = time.perf_counter()
    h = fit_dependent(
        torch.cat(positions),
        torch.zeros(3, dtype=D),
        torch.cat([p @ A.T for p in positions]),
        inputs="offset",
    )
    dep_s = time.perf_counter() - t1
    gain = 40.0 / horizon
    zero = torch.zeros(3, dtype=D)

    def desired(p):
        return quaternion_multiply(quaternion_exp(h(p, zero)), goal)

    def track(p, q, dt):  # ω = k Log(q_d q^{-1}), one Lie-Euler step
        w = gain * quaternion_log(quaternion_multiply(desired(p), quaternion_conjugate(q)))
        q = quaternion_multiply(quaternion_exp(w * dt), q)
        return q / q.norm(dim=-1, keepdim=True)

    geo_lsd, geo_dep, end_lsd, end_dep = [], [], [], []
    with torch.no_grad():
        for k in range(len(positions)):
            dts = times[k].diff()
            x = torch.cat([positions[k][0], quats[k][0]])[None]
            q_dep = quats[k][:1]
            xs, qd = [x], [q_dep]
            for dt in dts.tolist():
                p_prev = x[:, :3]
                x = pose.step(x, dt)
                q_dep = track(p_prev, q_dep, dt)
                xs.append(x)
                qd.append(q_dep)
            xs, qd = torch.cat(xs), torch.cat(qd)
            geo_lsd.append(quaternion_angle(xs[:, 3:], quats[k]))
            geo_dep.append(quaternion_angle(qd, quats[k]))
            end_lsd.append(float(ori.angle(xs[-1:, 3:])[0]))
            end_dep.append(float(quaternion_angle(qd[-1:], goal[None])[0]))
        # random orientation starts for the dependent baseline, positions from demo starts
        q0 = random_starts(ori, n_starts, rep.certificate.angle, seed=1)
        p0 = torch.stack([positions[k % len(positions)][0] for k in range(n_starts)])
        pol = pose.position
        p, q = p0.clone(), q0.clone()
        dt = horizon / 200
        for _ in range(600):  # 3x the longest demonstration
            q = track(p, q, dt)
            k1 = pol(p)
            k2 = pol(p + 0.5 * dt * k1)
            k3 = pol(p + 0.5 * dt * k2)
            k4 = pol(p + dt * k3)
            p = p + dt / 6 * (k1 + 2 * k2 + 2 * k3 + k4)
        dep_final = quaternion_angle(q, goal[None])
    lag0, lag1 = res.lag(scaled=False), res.lag()
    return {
        "motion": pair,
        "position_verified": res.position.verified,
        "orientation_verified": bool(res.orientation.verified and rep.verified),
        "certified_deg": rep.certificate.degrees,
        "demo_max_deg": math.degrees(res.orientation.data.max_angle),
        "orientation_scale": res.orientation_scale,
        "lag_unscaled_s": [round(v, 4) for v in lag0],
        "lag_scaled_s": [round(v, 4) for v in lag1],
        "mean_abs_lag_unscaled_s": sum(map(abs, lag0)) / len(lag0),
        "mean_abs_lag_scaled_s": sum(map(abs, lag1)) / len(lag1),
        "horizon_s": horizon,
        "geo_deg_lsd": math.degrees(float(torch.cat(geo_lsd).mean())),
        "geo_deg_dependent": math.degrees(float(torch.cat(geo_dep).mean())),
        "end_deg_lsd": math.degrees(max(end_lsd)),
        "end_deg_dependent": math.degrees(max(end_dep)),
        "starts": rep.starts,
        "arrived_1deg": rep.converged,
        "within_3x": rep.within_budget,
        "worst_arrival_x": rep.worst_arrival / rep.horizon,
        "dependent_final_deg_max": math.degrees(float(dep_final.max())),
        "dependent_final_deg_median": math.degrees(float(dep_final.median())),
        "dependent_within_1deg": int((dep_final < math.pi / 180).sum()),
        "learn_s": learn_s,
        "verify_s": res.position.verify_seconds + res.orientation.fit.verify_seconds + rep.seconds,
        "dependent_fit_s": dep_s,
    }


def main() -> None:
    ap = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    ap.add_argument(
        "--sphere", default="Angle,CShape,Sine,Worm", help="LASA motions on S² ('' for none)"
    )
    ap.add_argument(
        "--pose", default="Angle+Sine,Worm+CShape", help="xy+z LASA pairs for R³×S³ ('' for none)"
    )
    ap.add_argument("--max-angle", type=float, default=90.0, help="θ_demo, degrees")
    ap.add_argument("--starts", type=int, default=2000)
    ap.add_argument("--json", help="write the rows here")
    args = ap.parse_args()
    torch.set_num_threads(1)
    rows: dict[str, list] = {"sphere": [], "pose": []}
    for name in filter(None, args.sphere.split(",")):
        r = sphere_row(name, math.radians(args.max_angle), args.starts)
        rows["sphere"].append(r)
        print(
            f"S2 {name}: SEA {r['sea_rad2']:.4g} rad² (planar {r['planar_rad2']:.4g}, ratio "
            f"{r['sea_ratio']:.3f}); geodesic error {r['geo_deg']:.2f}°; tangent verified "
            f"{r['tangent_verified']}, certified {r['certified_deg']:.1f}° (demos to "
            f"{r['demo_max_deg']:.1f}°); {r['arrived_1deg']}/{r['starts']} within 1°, "
            f"{r['within_3x']} within 3×, worst {r['worst_arrival_x']:.2f}×; verified {r['verified']}; "
            f"learning {r['learn_s']:.2f} s (certified angle {r['certify_s']:.2f} s; planar "
            f"{r['planar_learn_s']:.2f} s), verification "
            f"{r['verify_s']:.2f} s",
            flush=True,
        )
    for pair in filter(None, args.pose.split(",")):
        r = pose_row(pair, args.starts)
        rows["pose"].append(r)
        print(
            f"R3xS3 {pair}: position verified {r['position_verified']}, orientation verified "
            f"{r['orientation_verified']} (certified {r['certified_deg']:.1f}°, demos to "
            f"{r['demo_max_deg']:.1f}°); scale {r['orientation_scale']:.3f}, mean |lag| "
            f"{r['mean_abs_lag_unscaled_s']:.3f} -> {r['mean_abs_lag_scaled_s']:.3f} s (horizon "
            f"{r['horizon_s']:.2f} s); geodesic error LSD {r['geo_deg_lsd']:.2f}° vs dependent "
            f"{r['geo_deg_dependent']:.2f}°, end {r['end_deg_lsd']:.3f}° vs {r['end_deg_dependent']:.3f}°; "
            f"random starts: LSD {r['arrived_1deg']}/{r['starts']} within 1° ({r['within_3x']} within "
            f"3×, worst {r['worst_arrival_x']:.2f}×), dependent {r['dependent_within_1deg']}/{r['starts']} "
            f"(final median {r['dependent_final_deg_median']:.2f}°, max {r['dependent_final_deg_max']:.2f}°); "
            f"learning {r['learn_s']:.2f} s, verification {r['verify_s']:.2f} s",
            flush=True,
        )
    if args.json:
        with open(args.json, "w") as f:
            json.dump(rows, f, indent=1)


if __name__ == "__main__":
    main()

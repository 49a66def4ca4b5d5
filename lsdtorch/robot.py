"""The robot layer: task-space policies driven through a serial chain's Jacobian.

This is the only module of lsdtorch that imports :mod:`pytorch_kinematics`.

A learned policy ``f`` maps an end-effector position to a Cartesian velocity. A
:class:`JointSpacePolicy` turns it into a joint-velocity policy ``q -> q_dot`` for a serial
arm (the paper's experiments 2 and 3, §IV-B: "motions were executed by mapping learned
Cartesian velocities to joint velocities with the pseudo-inverse of the Jacobian"):

1. forward kinematics ``p(q)``, ``R(q)`` and the geometric Jacobian ``J(q)``, shape
   ``(6, n_dof)``, linear rows first (pytorch_kinematics);
2. the task velocity ``[v; w]``: ``v`` from the task policy at ``p`` (the coordinates in
   ``position_dims``; the other position coordinates are held by proportional control),
   ``w`` a proportional law that keeps the tool pointing down (roll, pitch) and tracks a
   desired yaw about the world ``z`` axis, given by a dependent model ``h(x, g)`` (eq. 20) or
   a constant;
3. ``q_dot = J^# [v; w] + (I - J^# J) q_dot_0``, where ``J^#`` is a damped least-squares
   pseudo-inverse and ``q_dot_0`` pushes the joints toward the middle of their range;
4. joint-velocity limits (a uniform scaling, so the direction is kept) and a brake that
   stops any joint velocity that would run into a position limit.

Conventions: the end-effector *yaw* is the angle, about the world ``z`` axis, of the tool's
``x`` axis projected onto the world ``xy`` plane, ``atan2(R[1, 0], R[0, 0])``; the
"pointing down" orientation is the tool ``z`` axis along ``-z`` of the world. For the Panda
model in ``data/robots/panda.urdf`` the home configuration :data:`PANDA_HOME` points down
with yaw 0.
"""

from __future__ import annotations

import math
import os
import warnings
from pathlib import Path
from typing import NamedTuple

import torch
from torch import nn

from ._validation import as_tensor, check_finite, check_last_dim, check_positive
from .exceptions import ConfigError, ShapeError

__all__ = [
    "IKResult",
    "JointRollout",
    "JointSpacePolicy",
    "PANDA_HOME",
    "SerialRobot",
    "load_panda",
    "load_robot",
    "panda_urdf_path",
    "solve_ik",
    "yaw_of",
]

#: The Panda's usual home configuration ``[0, -pi/4, 0, -3pi/4, 0, pi/2, pi/4]`` (radians):
#: tool pointing down, yaw 0, at about ``(0.307, 0, 0.487)`` m.
PANDA_HOME = (0.0, -math.pi / 4, 0.0, -3 * math.pi / 4, 0.0, math.pi / 2, math.pi / 4)


def panda_urdf_path() -> Path:
    """Return the path of the repository's Panda model, ``data/robots/panda.urdf``.

    Returns
    -------
    path : pathlib.Path
        Where the file is (next to the package in a source checkout only; an installed
        package reads the same model from ``lsdtorch._panda_urdf``, see :func:`load_panda`).
    """
    return Path(__file__).resolve().parents[1] / "data" / "robots" / "panda.urdf"


def _read_urdf(urdf: str | os.PathLike) -> str:
    """Return URDF text from text or a path."""
    if isinstance(urdf, os.PathLike) or (isinstance(urdf, str) and "<robot" not in urdf):
        path = Path(urdf)
        if not path.is_file():
            raise ConfigError(
                f"urdf: expected URDF text or the path of a URDF file, got {str(urdf)!r} (no such file)"
            )
        return path.read_text()
    if not isinstance(urdf, str):
        raise ConfigError(f"urdf: expected URDF text or a path, got {type(urdf).__name__}")
    return urdf


def _rpy_matrix(rpy, dtype: torch.dtype) -> torch.Tensor:
    """URDF fixed-axis roll-pitch-yaw to a rotation matrix, ``Rz(y) Ry(p) Rx(r)``, in float64."""
    r, p, y = (float(a) for a in rpy)
    cr, sr, cp, sp, cy, sy = (
        math.cos(r),
        math.sin(r),
        math.cos(p),
        math.sin(p),
        math.cos(y),
        math.sin(y),
    )
    return torch.tensor(
        [
            [cy * cp, cy * sp * sr - sy * cr, cy * sp * cr + sy * sr],
            [sy * cp, sy * sp * sr + cy * cr, sy * sp * cr - cy * sr],
            [-sp, cp * sr, cp * cr],
        ],
        dtype=dtype,
    )


def _build_chain(urdf_text: str, end_link: str, dtype: torch.dtype, device):
    """Build a pytorch_kinematics serial chain whose fixed transforms are exact in ``dtype``.

    ``pytorch_kinematics.build_serial_chain_from_urdf`` converts every ``<origin rpy=...>``
    through float32, which leaves errors of ~1e-7 in the rotations even after
    ``chain.to(torch.float64)``. The chain is therefore built as usual and its joint and link
    offsets are replaced by transforms computed from the URDF numbers in float64.
    """
    import pytorch_kinematics as pk
    from pytorch_kinematics.transforms import Transform3d
    from pytorch_kinematics.urdf_parser_py.urdf import URDF

    robot = URDF.from_xml_string(urdf_text)
    links = [link.name for link in robot.links]
    if end_link not in links:
        raise ConfigError(
            f"end_link: expected one of {', '.join(map(repr, links))}, got {end_link!r}"
        )
    origins = {j.name: j.origin for j in robot.joints}
    link_origins = {link.name: link.origin for link in robot.links}

    def exact(origin):
        if origin is None:
            return Transform3d(dtype=torch.float64)
        rot = _rpy_matrix(origin.rpy or (0.0, 0.0, 0.0), torch.float64)
        pos = torch.tensor([float(c) for c in (origin.xyz or (0.0, 0.0, 0.0))], dtype=torch.float64)
        return Transform3d(rot=rot, pos=pos, dtype=torch.float64)

    full = pk.build_chain_from_urdf(urdf_text)
    stack = [full._root]
    while stack:
        frame = stack.pop()
        if frame.joint.name in origins and frame.joint.offset is not None:
            frame.joint.offset = exact(origins[frame.joint.name])
        if frame.link.offset is not None:
            frame.link.offset = exact(link_origins.get(frame.link.name))
        frame.joint.axis = frame.joint.axis.to(torch.float64)
        stack.extend(frame.children)
    chain = pk.SerialChain(full, end_link, dtype=torch.float64)
    return chain.to(dtype=dtype, device=device)


class SerialRobot(nn.Module):
    """A serial arm from a URDF: forward kinematics, Jacobian and joint limits, batched.

    The kinematic chain (pytorch_kinematics) is built from the stored URDF text when first
    needed and rebuilt whenever the module's dtype or device changes, so ``.to(...)``,
    ``torch.save`` and ``state_dict()`` all work (the URDF text and the end link travel as
    the module's extra state).

    Parameters
    ----------
    urdf : str or os.PathLike
        URDF text, or the path of a URDF file.
    end_link : str
        Name of the end-effector link; an unknown name raises :class:`ConfigError` listing
        the valid ones.
    dtype : torch.dtype, optional
        Floating dtype of the buffers and of the chain (float64 by default).

    Attributes
    ----------
    lower, upper : torch.Tensor, shape (n_dof,)
        Joint position limits (radians or metres), from the URDF.
    velocity_limit : torch.Tensor, shape (n_dof,)
        Joint speed limits, from the URDF (``inf`` where the file gives none).
    joint_names, link_names : list of str
        Movable joints of the chain, in the order of ``q``; every link of the file.

    Examples
    --------
    >>> import torch
    >>> from lsdtorch.robot import PANDA_HOME, load_panda
    >>> robot = load_panda()
    >>> position, rotation = robot.forward_kinematics(torch.tensor(PANDA_HOME, dtype=torch.float64))
    >>> [round(float(c), 3) + 0.0 for c in position]
    [0.307, 0.0, 0.487]
    """

    def __init__(
        self, urdf: str | os.PathLike, end_link: str, *, dtype: torch.dtype = torch.float64
    ):
        super().__init__()
        self._configure(_read_urdf(urdf), end_link, dtype)

    def _configure(self, urdf_text: str, end_link: str, dtype: torch.dtype, device=None) -> None:
        if not isinstance(end_link, str):
            raise ConfigError(
                f"end_link: expected a link name (str), got {type(end_link).__name__}"
            )
        chain = _build_chain(urdf_text, end_link, dtype, device or "cpu")
        self.urdf = urdf_text
        self.end_link = end_link
        self.joint_names = list(chain.get_joint_parameter_names())
        from pytorch_kinematics.urdf_parser_py.urdf import URDF

        self.link_names = [link.name for link in URDF.from_xml_string(urdf_text).links]
        lo, hi = chain.get_joint_limits()
        vel = chain.get_joint_velocity_limits()[1]
        n = len(self.joint_names)
        lower = (
            torch.tensor([-math.inf if v is None else float(v) for v in lo], dtype=dtype)
            if lo
            else torch.full((n,), -math.inf, dtype=dtype)
        )
        upper = (
            torch.tensor([math.inf if v is None else float(v) for v in hi], dtype=dtype)
            if hi
            else torch.full((n,), math.inf, dtype=dtype)
        )
        velocity = (
            torch.tensor(
                [math.inf if (v is None or v <= 0) else float(v) for v in vel], dtype=dtype
            )
            if vel
            else torch.full((n,), math.inf, dtype=dtype)
        )
        for name, value in (("lower", lower), ("upper", upper), ("velocity_limit", velocity)):
            value = value.to(device or "cpu")
            if name in self._buffers:
                self._buffers[name] = value
            else:
                self.register_buffer(name, value)
        self._chain = chain

    # -- chain cache ---------------------------------------------------------------------
    @property
    def chain(self):
        """The pytorch_kinematics ``SerialChain``, in the dtype and on the device of the module."""
        ref = self.lower
        chain = self.__dict__.get("_chain")
        if chain is None:
            chain = _build_chain(self.urdf, self.end_link, ref.dtype, ref.device)
        elif chain.dtype != ref.dtype or torch.device(chain.device) != ref.device:
            chain = chain.to(dtype=ref.dtype, device=ref.device)
        self.__dict__["_chain"] = chain
        return chain

    def __getstate__(self):
        state = self.__dict__.copy()
        state["_chain"] = None  # rebuilt from the URDF text when needed
        return state

    def __setstate__(self, state):
        super().__setstate__(state)
        self.__dict__["_chain"] = None

    def get_extra_state(self):
        return {"urdf": self.urdf, "end_link": self.end_link}

    def set_extra_state(self, state) -> None:
        if state["urdf"] != self.urdf or state["end_link"] != self.end_link:
            self._configure(state["urdf"], state["end_link"], self.lower.dtype, self.lower.device)

    # -- kinematics ----------------------------------------------------------------------
    @property
    def n_dof(self) -> int:
        """Number of movable joints."""
        return len(self.joint_names)

    def extra_repr(self) -> str:
        return f"end_link={self.end_link!r}, n_dof={self.n_dof}"

    def check_joints(self, q, name: str = "q") -> torch.Tensor:
        """Return ``q`` as a tensor of the module's dtype and device, shape ``(..., n_dof)``.

        Parameters
        ----------
        q : array-like, shape (..., n_dof)
            Joint positions.
        name : str
            Argument name used in error messages.

        Returns
        -------
        q : torch.Tensor, shape (..., n_dof)

        Raises
        ------
        ShapeError
            If the last dimension is not ``n_dof``.
        """
        q = as_tensor(q, name, dtype=self.lower.dtype, device=self.lower.device)
        if q.ndim == 0 or q.shape[-1] != self.n_dof:
            raise ShapeError(
                f"{name}: expected joint positions of shape (..., {self.n_dof}) "
                f"({self.n_dof} joints: {', '.join(self.joint_names)}), got shape {tuple(q.shape)}"
            )
        check_finite(q, name)
        return q

    def forward_kinematics(self, q) -> tuple[torch.Tensor, torch.Tensor]:
        """End-effector pose.

        Parameters
        ----------
        q : torch.Tensor, shape (..., n_dof)
            Joint positions.

        Returns
        -------
        position : torch.Tensor, shape (..., 3)
            End-effector position in the base frame.
        rotation : torch.Tensor, shape (..., 3, 3)
            End-effector orientation (columns: the tool axes in the base frame).
        """
        q = self.check_joints(q)
        lead = q.shape[:-1]
        T = self.chain.forward_kinematics(q.reshape(-1, self.n_dof)).get_matrix()  # (B, 4, 4)
        return T[:, :3, 3].reshape(*lead, 3), T[:, :3, :3].reshape(*lead, 3, 3)

    def jacobian(self, q) -> torch.Tensor:
        """Geometric Jacobian of the end effector in the base frame.

        Parameters
        ----------
        q : torch.Tensor, shape (..., n_dof)
            Joint positions.

        Returns
        -------
        jacobian : torch.Tensor, shape (..., 6, n_dof)
            Linear rows first, then angular rows.
        """
        q = self.check_joints(q)
        lead = q.shape[:-1]
        J = self.chain.jacobian(q.reshape(-1, self.n_dof))  # (B, 6, n_dof)
        return J.reshape(*lead, 6, self.n_dof)

    def kinematics(self, q) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        """Position, rotation and Jacobian in one pass.

        Parameters
        ----------
        q : torch.Tensor, shape (B, n_dof)
            Joint positions (already checked).

        Returns
        -------
        position : torch.Tensor, shape (B, 3)
        rotation : torch.Tensor, shape (B, 3, 3)
        jacobian : torch.Tensor, shape (B, 6, n_dof)
        """
        J, T = self.chain.jacobian(q, ret_eef_pose=True)  # (B, 6, n_dof), (B, 4, 4)
        if not isinstance(T, torch.Tensor):
            T = T.get_matrix()
        return T[:, :3, 3], T[:, :3, :3], J

    def forward(self, q) -> torch.Tensor:
        """End-effector position, ``(..., n_dof) -> (..., 3)``."""
        return self.forward_kinematics(q)[0]


def load_robot(
    urdf: str | os.PathLike, end_link: str, *, dtype: torch.dtype = torch.float64
) -> SerialRobot:
    """Build a serial arm from a URDF (text or path) and the name of its end-effector link.

    Parameters
    ----------
    urdf : str or os.PathLike
        URDF text, or the path of a URDF file.
    end_link : str
        End-effector link name.
    dtype : torch.dtype, optional
        Floating dtype (float64 by default).

    Returns
    -------
    robot : SerialRobot

    Raises
    ------
    ConfigError
        If ``end_link`` is not a link of the file (the message lists the valid names), or the
        file does not exist.
    """
    return SerialRobot(urdf, end_link, dtype=dtype)


def load_panda(
    end_link: str = "panda_hand_tcp", *, dtype: torch.dtype = torch.float64
) -> SerialRobot:
    """Load the Franka Emika Panda model of ``data/robots/panda.urdf``.

    The URDF text is read from ``lsdtorch._panda_urdf`` (a generated copy of the file, so
    this works from an installed package too; a test checks that the two agree).

    Parameters
    ----------
    end_link : str, optional
        End-effector link; by default the tool centre point between the fingers.
    dtype : torch.dtype, optional
        Floating dtype (float64 by default).

    Returns
    -------
    robot : SerialRobot
    """
    from ._panda_urdf import PANDA_URDF

    return SerialRobot(PANDA_URDF, end_link, dtype=dtype)


def yaw_of(rotation: torch.Tensor) -> torch.Tensor:
    """Yaw of a tool orientation: angle of its ``x`` axis about the world ``z`` axis.

    Parameters
    ----------
    rotation : torch.Tensor, shape (..., 3, 3)
        Tool orientations in the base frame.

    Returns
    -------
    yaw : torch.Tensor, shape (...)
        ``atan2(R[1, 0], R[0, 0])``, in ``(-pi, pi]``.
    """
    return torch.atan2(rotation[..., 1, 0], rotation[..., 0, 0])


def _wrap(angle: torch.Tensor) -> torch.Tensor:
    """Wrap angles to ``[-pi, pi)``."""
    return torch.remainder(angle + math.pi, 2 * math.pi) - math.pi


def _orientation_velocity(rotation, yaw_des, gain_yaw: float, gain_tilt: float) -> torch.Tensor:
    """Angular velocity ``(B, 3)`` that points the tool down and turns it to ``yaw_des``.

    Roll/pitch: ``w_xy = k_tilt (z_tool x (-e_z))_xy = k_tilt (-z_y, z_x)``, the small-angle
    rotation that takes the tool axis onto ``-e_z``. Yaw: ``w_z = k_yaw wrap(yaw_des - yaw)``.
    """
    z = rotation[..., :, 2]  # (B, 3) tool z axis
    yaw_err = _wrap(yaw_des - yaw_of(rotation))  # (B,)
    return torch.stack([-gain_tilt * z[..., 1], gain_tilt * z[..., 0], gain_yaw * yaw_err], dim=-1)


def _dls(J: torch.Tensor, damping: float, threshold: float) -> torch.Tensor:
    """Damped least-squares pseudo-inverse ``J^T (J J^T + lambda^2 I)^-1``, shape ``(B, n_dof, 6)``.

    ``lambda^2 = damping^2 (1 - (s_min / threshold)^2)`` when the smallest singular value
    ``s_min`` of ``J`` is below ``threshold`` and 0 otherwise (plus ``1e-12 damping^2`` to keep
    the solve regular): the exact pseudo-inverse away from singularities, bounded gains
    (at most ``1 / (2 lambda)``) at them.
    """
    s_min = torch.linalg.svdvals(J)[..., -1]  # (B,)
    ratio = (s_min / threshold).clamp(max=1.0)
    lam2 = damping**2 * ((1.0 - ratio**2) + 1e-12)  # (B,)
    JJt = J @ J.transpose(-1, -2)  # (B, 6, 6)
    eye = torch.eye(J.shape[-2], dtype=J.dtype, device=J.device)
    return torch.linalg.solve(JJt + lam2[:, None, None] * eye, J).transpose(-1, -2)  # (B, n_dof, 6)


class _Resolver(nn.Module):
    """Shared resolved-rate law: task velocity -> joint velocity with limits (see module doc)."""

    robot: SerialRobot

    def _joint_velocity(self, q, twist, J) -> torch.Tensor:
        """``q (B, n_dof)``, ``twist (B, 6)``, ``J (B, 6, n_dof)`` -> ``q_dot (B, n_dof)``."""
        r = self.robot
        Jp = _dls(J, self.damping, self.singular_threshold)  # (B, n_dof, 6)
        qdot = (Jp @ twist.unsqueeze(-1)).squeeze(-1)  # (B, n_dof)
        if self.null_gain > 0:
            mid = 0.5 * (r.lower + r.upper)
            half = 0.5 * (r.upper - r.lower)
            finite = torch.isfinite(half)
            push = torch.where(
                finite, -(q - mid) / torch.where(finite, half, 1.0), 0.0
            )  # (B, n_dof)
            eye = torch.eye(r.n_dof, dtype=q.dtype, device=q.device)
            N = eye - Jp @ J  # (B, n_dof, n_dof)
            qdot = qdot + self.null_gain * (N @ push.unsqueeze(-1)).squeeze(-1)
        # joint speed limits: one factor for all joints keeps the task direction
        vmax = self.velocity_scale * r.velocity_limit
        factor = (qdot.abs() / vmax).amax(dim=-1, keepdim=True).clamp(min=1.0)  # (B, 1)
        qdot = qdot / factor
        # position limits: brake velocities toward a limit inside the margin, 0 at the limit
        m = self.limit_margin
        to_upper = ((r.upper - q) / m).clamp(0.0, 1.0)
        to_lower = ((q - r.lower) / m).clamp(0.0, 1.0)
        return torch.where(qdot > 0, qdot * to_upper, qdot * to_lower)


def _check_gains(**kwargs) -> None:
    for name, value in kwargs.items():
        check_positive(value, name, allow_zero=name in ("null_gain", "gain_hold"))


class JointSpacePolicy(_Resolver):
    """Drive a serial arm with a task-space policy: joint positions to joint velocities.

    ``q_dot = J^# [v; w] + (I - J^# J) q_dot_0``, then joint-speed scaling and limit
    braking (the module docstring gives the whole law):

    - ``v`` (linear velocity, base frame): the task policy's output at the end-effector
      coordinates ``position_dims``; a position coordinate outside ``position_dims`` (e.g.
      the height under a planar policy) tracks ``position_model(x, goal)`` if given (a
      dependent dimension, eq. 20), else ``hold_position``, by ``gain_hold (target - p)``;
    - ``w`` (angular velocity): roll and pitch brought to "tool pointing down" with gain
      ``gain_tilt``; yaw brought to ``yaw_model(x, goal)`` (or the constant ``yaw``) with
      gain ``gain_yaw`` (paper eq. 20 with proportional tracking);
    - ``J^#``: damped least squares, ``J^T (J J^T + lambda^2 I)^-1`` with
      ``lambda^2 = damping^2 (1 - (s_min / singular_threshold)^2)`` when the smallest
      singular value ``s_min < singular_threshold``, else 0: exact away from singularities,
      finite at them;
    - joint limits: ``q_dot_0 = -null_gain (q - q_mid) / (half range)`` pushes toward the
      middle of the ranges inside the null space (it does not disturb the task); the result
      is scaled uniformly so that ``|q_dot_i| <= velocity_scale * velocity_limit_i``; and a
      velocity component toward a position limit is multiplied by
      ``distance / limit_margin`` inside ``limit_margin`` of it, so it vanishes at the limit
      (with explicit Euler at ``dt * |q_dot| < limit_margin`` no limit is crossed;
      :meth:`rollout` also clamps ``q``). The brake may slow the task near limits: it
      favours safety over tracking.

    Parameters
    ----------
    task_policy : nn.Module
        Maps end-effector coordinates ``(B, n)`` to velocities ``(B, n)`` and has a settable
        ``goal`` ``(n,)`` (a :class:`~lsdtorch.policy.StablePolicy` does). Units: metres,
        base frame.
    robot : SerialRobot
        The arm (:func:`load_panda`, :func:`load_robot`).
    yaw_model : nn.Module, optional
        ``h(x (B, n), goal (n,)) -> (B, 1)`` desired yaw (radians), or ``(B, 2)`` as
        ``(cos, sin)``; e.g. a :class:`~lsdtorch.dependent.DependentModel`. If None the
        constant ``yaw`` is tracked.
    position_dims : tuple of int, optional
        Which end-effector coordinates (0: x, 1: y, 2: z) the task policy sees, in order;
        ``(0, 1, 2)`` by default, ``(0, 1)`` for a planar policy.
    position_model : nn.Module, optional
        ``h(x (B, n), goal (n,)) -> (B, 3 - n)``: desired values of the coordinates not in
        ``position_dims`` (in increasing index order), e.g. the height for a planar policy.
        If None they are held at ``hold_position``.
    yaw : float, optional
        Desired yaw when there is no ``yaw_model`` (radians, 0 by default).
    hold_position : array-like, shape (3,), optional
        Where the coordinates outside ``position_dims`` are held; by default the
        end effector at :data:`PANDA_HOME` if ``robot`` has 7 joints, else the origin.
    damping : float, optional
        Largest damping ``lambda`` of the pseudo-inverse (0.05).
    singular_threshold : float, optional
        Smallest singular value below which damping starts (0.05).
    gain_yaw, gain_tilt, gain_hold : float, optional
        Proportional gains (1/s) of yaw, roll/pitch and held coordinates (2, 4, 2).
    null_gain : float, optional
        Gain of the null-space push toward mid-range (0.5 rad/s at a limit; 0 disables).
    limit_margin : float, optional
        Width of the braking zone at each position limit (0.1 rad).
    velocity_scale : float, optional
        Fraction of the URDF joint speed limits allowed (1.0).
    workspace : array-like, shape (2, n), optional
        Lower and upper corners of the region where goals make sense; by default
        ``task_policy.workspace`` if it exists. Setting a goal outside it warns.

    Examples
    --------
    >>> import torch
    >>> from torch import nn
    >>> from lsdtorch.robot import PANDA_HOME, JointSpacePolicy, load_panda
    >>> class Attractor(nn.Module):
    ...     def __init__(self, goal):
    ...         super().__init__()
    ...         self.register_buffer("goal", torch.as_tensor(goal, dtype=torch.float64))
    ...     def forward(self, x):
    ...         return -2.0 * (x - self.goal)
    >>> policy = JointSpacePolicy(Attractor([0.5, 0.0, 0.1]), load_panda())
    >>> out = policy.rollout(torch.tensor(PANDA_HOME, dtype=torch.float64), dt=0.02, n_steps=300)
    >>> bool((out.position[-1] - policy.goal).norm() < 1e-3)
    True
    """

    def __init__(
        self,
        task_policy: nn.Module,
        robot: SerialRobot,
        *,
        yaw_model: nn.Module | None = None,
        position_dims: tuple[int, ...] = (0, 1, 2),
        position_model: nn.Module | None = None,
        yaw: float = 0.0,
        hold_position=None,
        damping: float = 0.05,
        singular_threshold: float = 0.05,
        gain_yaw: float = 2.0,
        gain_tilt: float = 4.0,
        gain_hold: float = 2.0,
        null_gain: float = 0.5,
        limit_margin: float = 0.1,
        velocity_scale: float = 1.0,
        workspace=None,
    ):
        super().__init__()
        if not isinstance(task_policy, nn.Module):
            raise ConfigError(
                f"task_policy: expected an nn.Module, got {type(task_policy).__name__}"
            )
        if not hasattr(task_policy, "goal"):
            raise ConfigError(
                "task_policy: expected a module with a settable `goal` (n,) tensor, it has no `goal`"
            )
        if not isinstance(robot, SerialRobot):
            raise ConfigError(
                f"robot: expected a SerialRobot (see load_robot), got {type(robot).__name__}"
            )
        if yaw_model is not None and not callable(yaw_model):
            raise ConfigError(
                f"yaw_model: expected a callable h(x, goal) or None, got {type(yaw_model).__name__}"
            )
        if position_model is not None and not callable(position_model):
            raise ConfigError(
                f"position_model: expected a callable h(x, goal) or None, got {type(position_model).__name__}"
            )
        dims = tuple(position_dims)
        if (
            not 1 <= len(dims) <= 3
            or len(set(dims)) != len(dims)
            or not all(isinstance(d, int) and not isinstance(d, bool) and 0 <= d < 3 for d in dims)
        ):
            raise ConfigError(
                f"position_dims: expected 1 to 3 distinct indices in {{0, 1, 2}}, got {position_dims!r}"
            )
        _check_gains(
            damping=damping,
            singular_threshold=singular_threshold,
            gain_yaw=gain_yaw,
            gain_tilt=gain_tilt,
            gain_hold=gain_hold,
            null_gain=null_gain,
            limit_margin=limit_margin,
            velocity_scale=velocity_scale,
        )
        if isinstance(yaw, bool) or not isinstance(yaw, int | float) or not math.isfinite(yaw):
            raise ConfigError(f"yaw: expected a finite number (radians), got {yaw!r}")
        self.task_policy = task_policy
        self.robot = robot
        self.yaw_model = yaw_model
        self.position_dims = dims
        self.position_model = position_model
        self.damping = float(damping)
        self.singular_threshold = float(singular_threshold)
        self.gain_yaw = float(gain_yaw)
        self.gain_tilt = float(gain_tilt)
        self.gain_hold = float(gain_hold)
        self.null_gain = float(null_gain)
        self.limit_margin = float(limit_margin)
        self.velocity_scale = float(velocity_scale)
        dtype, device = robot.lower.dtype, robot.lower.device
        n = len(dims)
        self.register_buffer("yaw", torch.tensor(float(yaw), dtype=dtype, device=device))
        if hold_position is None:
            if robot.n_dof == len(PANDA_HOME):
                hold = robot.forward_kinematics(
                    torch.tensor(PANDA_HOME, dtype=dtype, device=device)
                )[0]
            else:
                hold = torch.zeros(3, dtype=dtype, device=device)
        else:
            hold = as_tensor(hold_position, "hold_position", dtype=dtype, device=device)
            check_last_dim(hold, "hold_position", 3, ndim=1)
            check_finite(hold, "hold_position")
        self.register_buffer("hold_position", hold.clone())
        if workspace is None:
            workspace = getattr(task_policy, "workspace", None)
        if workspace is not None:
            ws = as_tensor(workspace, "workspace", dtype=dtype, device=device)
            if ws.shape != (2, n):
                raise ShapeError(
                    f"workspace: expected shape (2, {n}) (lower and upper corners), got shape {tuple(ws.shape)}"
                )
            check_finite(ws, "workspace")
            if (ws[0] > ws[1]).any():
                raise ConfigError(
                    "workspace: expected lower corner <= upper corner in every coordinate"
                )
            self.register_buffer("workspace", ws.clone())
        else:
            self.workspace = None
        goal = torch.as_tensor(task_policy.goal)
        if goal.shape != (n,):
            raise ShapeError(
                f"task_policy.goal: expected shape ({n},) to match position_dims={dims}, got shape {tuple(goal.shape)}"
            )

    # -- goal ----------------------------------------------------------------------------
    @property
    def goal(self) -> torch.Tensor:
        """The task policy's goal, shape ``(n,)``; setting it checks the shape and warns
        (``UserWarning``) when the new goal lies outside ``workspace``."""
        return self.task_policy.goal

    @goal.setter
    def goal(self, value) -> None:
        self._set_goal(value, "goal")

    def _set_goal(self, value, name: str) -> None:
        n = len(self.position_dims)
        old = torch.as_tensor(self.task_policy.goal)
        g = as_tensor(value, name, dtype=old.dtype, device=old.device)
        check_last_dim(g, name, n, ndim=1)
        check_finite(g, name)
        ws = self.workspace
        if ws is not None:
            ws = ws.to(g)
            if ((g < ws[0]) | (g > ws[1])).any():
                warnings.warn(
                    f"{name}: {g.tolist()} lies outside the workspace box "
                    f"[{ws[0].tolist()}, {ws[1].tolist()}] the task policy was trained on; "
                    "its behaviour there is not covered by training",
                    UserWarning,
                    stacklevel=3,
                )
        self.task_policy.goal = g

    # -- the law -------------------------------------------------------------------------
    def _desired_yaw(self, x: torch.Tensor) -> torch.Tensor:
        """``x (B, n)`` -> desired yaw ``(B,)``."""
        if self.yaw_model is None:
            return self.yaw.expand(x.shape[0])
        g = torch.as_tensor(self.task_policy.goal).to(x)
        y = self.yaw_model(x, g)
        if y.ndim == 2 and y.shape[-1] == 2:
            return torch.atan2(y[:, 1], y[:, 0])
        if y.ndim == 2 and y.shape[-1] == 1:
            return y[:, 0]
        if y.ndim == 1 and y.shape[0] == x.shape[0]:
            return y
        raise ShapeError(
            f"yaw_model: expected an output of shape (B, 1) or (B, 2) (cos, sin), got shape {tuple(y.shape)}"
        )

    def _task_velocity(self, p: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """End-effector positions ``(B, 3)`` -> linear velocity ``(B, 3)``, task state ``(B, n)``."""
        dims = list(self.position_dims)
        x = p[:, dims]  # (B, n)
        v_task = self.task_policy(x)  # (B, n)
        if v_task.shape != x.shape:
            raise ShapeError(
                f"task_policy: expected an output of shape {tuple(x.shape)}, got shape {tuple(v_task.shape)}"
            )
        target = self.hold_position.expand_as(p).clone()  # (B, 3)
        free = [i for i in range(3) if i not in dims]
        if self.position_model is not None and free:
            g = torch.as_tensor(self.task_policy.goal).to(x)
            y = self.position_model(x, g)
            if y.shape != (p.shape[0], len(free)):
                raise ShapeError(
                    f"position_model: expected an output of shape ({p.shape[0]}, {len(free)}) "
                    f"(coordinates {free}), got shape {tuple(y.shape)}"
                )
            target[:, free] = y.to(p)
        v = self.gain_hold * (target - p)  # (B, 3)
        v[:, dims] = v_task.to(p)
        return v, x

    def forward(self, q) -> torch.Tensor:
        """Joint velocities for joint positions.

        Parameters
        ----------
        q : torch.Tensor, shape (..., n_dof)
            Joint positions.

        Returns
        -------
        q_dot : torch.Tensor, shape (..., n_dof)
            Joint velocities (finite, also at singular configurations).

        Raises
        ------
        ShapeError
            If ``q`` does not end in ``n_dof``.
        """
        q = self.robot.check_joints(q, "q")
        lead = q.shape[:-1]
        qb = q.reshape(-1, self.robot.n_dof)  # (B, n_dof)
        p, R, J = self.robot.kinematics(qb)
        v, x = self._task_velocity(p)
        w = _orientation_velocity(R, self._desired_yaw(x), self.gain_yaw, self.gain_tilt)  # (B, 3)
        qdot = self._joint_velocity(qb, torch.cat([v, w], dim=-1), J)
        return qdot.reshape(*lead, self.robot.n_dof)

    def end_effector(self, q) -> tuple[torch.Tensor, torch.Tensor]:
        """End-effector position and yaw.

        Parameters
        ----------
        q : torch.Tensor, shape (..., n_dof)

        Returns
        -------
        position : torch.Tensor, shape (..., 3)
        yaw : torch.Tensor, shape (...)
        """
        p, R = self.robot.forward_kinematics(q)
        return p, yaw_of(R)

    def rollout(self, q0, dt: float, n_steps: int, goal=None) -> JointRollout:
        """Integrate ``q_dot = self(q)`` with explicit Euler steps, clamping ``q`` to its limits.

        Parameters
        ----------
        q0 : torch.Tensor, shape (..., n_dof)
            Start configurations.
        dt : float
            Time step (s).
        n_steps : int
            Number of steps.
        goal : torch.Tensor, shape (n,) or (n_steps, n), optional
            A fixed goal, or a goal for each step (step ``t`` uses ``goal[t]``), e.g. a goal
            that moves mid-run. The task policy's goal is restored afterwards. The
            convergence guarantee is for a fixed goal; for a moving one the arm converges
            once the goal stops (from inside the certified region) and, while it moves
            slowly, stays where ``||grad V|| <= |goal speed| / sigma`` (``docs/robot.md``).

        Returns
        -------
        JointRollout
            ``q`` ``(..., n_steps + 1, n_dof)``, ``position`` ``(..., n_steps + 1, 3)``,
            ``yaw`` ``(..., n_steps + 1)``, ``goal`` ``(n_steps, n)`` and ``time``
            ``(n_steps + 1,)``; index 0 is the start.
        """
        check_positive(dt, "dt")
        check_positive(n_steps, "n_steps", integer=True)
        q = self.robot.check_joints(q0, "q0")
        n = len(self.position_dims)
        saved = torch.as_tensor(self.task_policy.goal).clone()  # the setter may copy in place
        goal_t = torch.as_tensor(saved).to(q).expand(n_steps, n).clone()
        if goal is not None:
            gt = as_tensor(goal, "goal", dtype=q.dtype, device=q.device)
            if gt.ndim == 1:
                check_last_dim(gt, "goal", n, ndim=1)
                goal_t = gt.expand(n_steps, n).clone()
            elif gt.shape == (n_steps, n):
                goal_t = gt.clone()
            else:
                raise ShapeError(
                    f"goal: expected shape ({n},) or (n_steps, n) = ({n_steps}, {n}), got shape {tuple(gt.shape)}"
                )
        lo, hi = self.robot.lower, self.robot.upper
        qs = [q]
        try:
            last = None
            for t in range(n_steps):
                if last is None or not torch.equal(goal_t[t], last):
                    self._set_goal(goal_t[t], "goal")
                    last = goal_t[t]
                q = torch.minimum(torch.maximum(q + dt * self(q), lo), hi)
                qs.append(q)
        finally:
            self.task_policy.goal = saved
        qtraj = torch.stack(qs, dim=-2)  # (..., n_steps + 1, n_dof)
        pos, yaw = self.end_effector(qtraj)
        time = torch.arange(n_steps + 1, dtype=q.dtype, device=q.device) * dt
        return JointRollout(q=qtraj, position=pos, yaw=yaw, goal=goal_t, time=time)


class JointRollout(NamedTuple):
    """Result of :meth:`JointSpacePolicy.rollout` (index 0 along time is the start)."""

    q: torch.Tensor
    """Joint positions, shape ``(..., n_steps + 1, n_dof)``."""
    position: torch.Tensor
    """End-effector positions, shape ``(..., n_steps + 1, 3)``."""
    yaw: torch.Tensor
    """End-effector yaw, shape ``(..., n_steps + 1)``."""
    goal: torch.Tensor
    """Goal used at each step, shape ``(n_steps, n)``."""
    time: torch.Tensor
    """Time stamps, shape ``(n_steps + 1,)``."""


class IKResult(NamedTuple):
    """Result of :func:`solve_ik`."""

    q: torch.Tensor
    """Joint positions, shape ``(B, n_dof)``."""
    position_error: torch.Tensor
    """Distance to the target positions (m), shape ``(B,)``."""
    yaw_error: torch.Tensor
    """Absolute yaw error (rad), shape ``(B,)``."""
    tilt_error: torch.Tensor
    """Angle between the tool axis and ``-z`` (rad), shape ``(B,)``."""
    converged: torch.Tensor
    """Whether all three errors are within tolerance, shape ``(B,)`` (bool)."""


class _IKLaw(_Resolver):
    def __init__(self, robot, damping, singular_threshold, null_gain, limit_margin):
        super().__init__()
        self.robot = robot
        self.damping = damping
        self.singular_threshold = singular_threshold
        self.null_gain = null_gain
        self.limit_margin = limit_margin
        self.velocity_scale = 1.0


def solve_ik(
    robot: SerialRobot,
    position,
    yaw=None,
    q0=None,
    *,
    n_iters: int = 300,
    step: float = 0.1,
    gain: float = 5.0,
    damping: float = 0.05,
    tol_position: float = 1e-4,
    tol_angle: float = 1e-3,
) -> IKResult:
    """Batched damped-least-squares inverse kinematics for "tool pointing down" poses.

    Integrates the same resolved-rate law as :class:`JointSpacePolicy` (damped
    pseudo-inverse, null-space push toward mid-range, joint-limit brake) toward fixed
    targets from ``q0``, so a converged solution is reachable within the joint limits.

    Parameters
    ----------
    robot : SerialRobot
        The arm.
    position : array-like, shape (B, 3)
        Target end-effector positions.
    yaw : array-like, shape (B,), optional
        Target yaw (radians); 0 if None.
    q0 : array-like, shape (n_dof,) or (B, n_dof), optional
        Start configuration(s); :data:`PANDA_HOME` for a 7-joint arm if None.
    n_iters : int, optional
        Number of iterations.
    step : float, optional
        Integration step of each iteration (s).
    gain : float, optional
        Proportional gain toward the target (1/s).
    damping : float, optional
        Largest damping of the pseudo-inverse.
    tol_position, tol_angle : float, optional
        Tolerances (m, rad) of ``converged``.

    Returns
    -------
    IKResult
    """
    check_positive(n_iters, "n_iters", integer=True)
    for name, v in (("step", step), ("gain", gain), ("damping", damping)):
        check_positive(v, name)
    dtype, device = robot.lower.dtype, robot.lower.device
    pos = as_tensor(position, "position", dtype=dtype, device=device)
    check_last_dim(pos, "position", 3, ndim=2)
    check_finite(pos, "position")
    B = pos.shape[0]
    if yaw is None:
        yaw_t = torch.zeros(B, dtype=dtype, device=device)
    else:
        yaw_t = as_tensor(yaw, "yaw", dtype=dtype, device=device)
        if yaw_t.shape != (B,):
            raise ShapeError(f"yaw: expected shape ({B},), got shape {tuple(yaw_t.shape)}")
    if q0 is None:
        if robot.n_dof != len(PANDA_HOME):
            raise ConfigError(
                f"q0: expected a start configuration for a {robot.n_dof}-joint arm, got None"
            )
        q0 = torch.tensor(PANDA_HOME, dtype=dtype, device=device)
    q = robot.check_joints(q0, "q0").expand(B, robot.n_dof).clone()
    law = _IKLaw(robot, damping, 0.05, 0.5, 0.1)
    for _ in range(n_iters):
        p, R, J = robot.kinematics(q)
        w = _orientation_velocity(R, yaw_t, gain, gain)
        twist = torch.cat([gain * (pos - p), w], dim=-1)
        q = torch.minimum(
            torch.maximum(q + step * law._joint_velocity(q, twist, J), robot.lower), robot.upper
        )
    p, R = robot.forward_kinematics(q)
    perr = (p - pos).norm(dim=-1)
    yerr = _wrap(yaw_t - yaw_of(R)).abs()
    terr = torch.arccos((-R[:, 2, 2]).clamp(-1.0, 1.0))
    ok = (perr <= tol_position) & (yerr <= tol_angle) & (terr <= tol_angle)
    return IKResult(q=q, position_error=perr, yaw_error=yerr, tilt_error=terr, converged=ok)

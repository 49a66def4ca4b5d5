"""Deploy a policy as a ``torch.export`` program: a ``.pt2`` file that needs torch only.

:func:`export_policy` traces a policy (a :class:`~lsdtorch.models.policy.StablePolicy`, a
:func:`~lsdtorch.models.stabilize` result, a Controller -- any module ``(B, n) -> (B, n)``
whose forward is export-safe) with a dynamic batch dimension and writes it with
:func:`torch.export.save`.  On the robot or in the simulator::

    import torch
    policy = torch.export.load("policy.pt2").module()   # no lsdtorch import needed
    xdot = policy(x)                                     # x: (B, n), the exported dtype

The program holds the weights and the ATen graph only (the Lemma 3.2 escape is a
``torch.cond``), so it runs where lsdtorch is not installed.  It takes ``(B, n)``
batches (``B >= 1``) of the dtype and on the device it was exported with; the goal is
baked in (re-export after ``policy.goal = ...``).
"""

from __future__ import annotations

import os

import torch
from torch import nn

from ._validation import as_tensor, check_last_dim
from .exceptions import ConfigError, LSDError

__all__ = ["ExportedPolicy", "export_policy", "load_exported"]


def export_policy(
    policy: nn.Module,
    path: str | os.PathLike,
    example_batch: torch.Tensor | None = None,
    *,
    dynamic_batch: bool = True,
    check: bool = True,
) -> torch.export.ExportedProgram:
    """Export ``policy`` to a ``.pt2`` file that loads and runs without lsdtorch.

    Parameters
    ----------
    policy : nn.Module
        ``(B, n) -> (B, n)``; e.g. a :class:`~lsdtorch.models.policy.StablePolicy`.
    path : str or os.PathLike
        Where to write the program (by convention ``.pt2``).
    example_batch : torch.Tensor, shape (B, n), optional
        States to trace with; their dtype and device are those of the program.  Default:
        8 states spread over ``policy.workspace``, in the policy's dtype.
    dynamic_batch : bool
        Export the batch dimension as dynamic (any ``B >= 1``); else fixed to ``B``.
    check : bool
        Run the exported program on ``example_batch`` and compare with ``policy``.

    Returns
    -------
    torch.export.ExportedProgram
        The program written to ``path``.

    Raises
    ------
    ShapeError
        If ``example_batch`` is not ``(B, n)``.
    LSDError
        If ``check`` finds the exported program disagrees with ``policy``.

    Examples
    --------
    >>> import torch, lsdtorch                                          # doctest: +SKIP
    >>> policy = lsdtorch.fit(lsdtorch.load_lasa("Angle")).policy      # doctest: +SKIP
    >>> lsdtorch.export_policy(policy, "angle.pt2")                    # doctest: +SKIP
    >>> torch.export.load("angle.pt2").module()(torch.zeros(3, 2, dtype=torch.float64))  # doctest: +SKIP
    """
    if not isinstance(policy, nn.Module):
        raise ConfigError(f"policy: expected an nn.Module, got {type(policy).__name__}")
    from .models import PolicyChain

    if isinstance(policy, PolicyChain):
        raise ConfigError(
            f"policy: expected a stateless (B, n) -> (B, n) map, got a {type(policy).__name__}, "
            "which keeps each episode's leg; export its legs one by one "
            "(export_policy(chain.policies[j], ...)) with chain.via_offset, via_gain and "
            "switch_radius"
        )
    n = getattr(policy, "n", None)
    if example_batch is None:
        ws = getattr(policy, "workspace", None)
        if ws is None or n is None:
            raise ConfigError("example_batch: required for a policy without `n` and `workspace`")
        t = torch.linspace(0.05, 0.95, 8, dtype=ws.dtype, device=ws.device)[:, None]  # (8, 1)
        shift = torch.arange(n, device=ws.device)  # spread the coordinates differently
        example_batch = ws[0] + (ws[1] - ws[0]) * ((t * (1 + shift)) % 1.0)  # (8, n)
    x = as_tensor(example_batch, "example_batch")
    check_last_dim(x, "example_batch", x.shape[-1] if n is None else n, ndim=2)
    if dynamic_batch and x.shape[0] < 2:
        x = torch.cat([x, x])  # a traced size of 1 would be specialised
    dynamic = ({0: torch.export.Dim("batch", min=1)},) if dynamic_batch else None
    was_training = policy.training
    policy.eval()
    try:
        with torch.no_grad():
            want = policy(x)  # eager once: also fills lazy caches (older pickles)
        program = torch.export.export(policy, (x,), dynamic_shapes=dynamic)
    finally:
        policy.train(was_training)
    if check:
        with torch.no_grad():
            got = program.module()(x)
        if not torch.allclose(
            got, want, rtol=1e-6, atol=1e-9 if x.dtype == torch.float64 else 1e-5, equal_nan=True
        ):
            raise LSDError(
                f"export_policy: the exported program differs from the policy by up to {float((got - want).abs().max()):.3g}"
            )
    from ._files import atomic_write

    atomic_write(path, lambda tmp: torch.export.save(program, os.fspath(tmp)))
    return program


def load_exported(path: str | os.PathLike, *, trusted: bool = False) -> nn.Module:
    """Load a program written by :func:`export_policy` as a callable module, safely.

    ``torch.export.load(path).module()`` -- all a deployment without lsdtorch needs --
    unpickles some parts of an archive with ``weights_only=False`` when they are not plain
    tensors (pickled weights, custom objects, sample inputs that a weights-only load
    refuses): a crafted ``.pt2`` file can run code through it.  This function first checks
    that every such part loads with ``weights_only=True`` (an archive
    :func:`export_policy` writes has none but the sample inputs, which do) and refuses
    the file otherwise.

    Parameters
    ----------
    path : str or os.PathLike
    trusted : bool
        Skip the check (for archives from a source you trust).

    Returns
    -------
    ExportedPolicy
        ``(..., n) -> (..., n)`` (the program's ``(B, n)`` batches, any leading shape in
        and out; a wrong last axis is a :class:`~lsdtorch.exceptions.ShapeError`).

    Raises
    ------
    CheckpointError
        A part of the archive would need an unsafe unpickling, or the file is not a
        ``torch.export`` archive.
    """
    if not trusted:
        _check_archive(os.fspath(path))
    program = torch.export.load(os.fspath(path))
    return ExportedPolicy(program.module(), *_input_spec(program))


def _input_spec(program: torch.export.ExportedProgram) -> tuple[int | None, torch.dtype | None]:
    """The state dimension and dtype of the program's one input, where it states them."""
    names = set(program.graph_signature.user_inputs)
    for node in program.graph.nodes:
        val = node.meta.get("val") if node.op == "placeholder" and node.name in names else None
        if isinstance(val, torch.Tensor) and val.ndim == 2:
            n = val.shape[-1]
            return (n if isinstance(n, int) else None), val.dtype
    return None, None


class ExportedPolicy(nn.Module):
    """An exported program (:func:`load_exported`) that takes states of any batch shape.

    The program itself takes ``(B, n)`` in its dtype; this wrapper reshapes ``(n,)`` and
    ``(..., n)`` to ``(B, n)`` and back, computes in the program's dtype and returns in
    the input's, and says what it expected where the last axis is not ``n``.
    """

    def __init__(self, program: nn.Module, n: int | None, dtype: torch.dtype | None):
        super().__init__()
        self.program = program
        self.n = n
        self.dtype = dtype

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        from ._validation import check_state

        if self.n is None:  # a program that does not state its input: as it is
            return self.program(x)
        check_state(x, "x", self.n)
        flat = x.reshape(-1, self.n)
        if self.dtype is not None and flat.dtype != self.dtype:
            flat = flat.to(self.dtype)
        if flat.shape[0] == 0:
            return x.new_empty(x.shape)
        return self.program(flat).to(x.dtype).reshape(x.shape)


def _check_archive(path: str) -> None:
    """Raise :class:`CheckpointError` where ``torch.export.load`` would unpickle unsafely."""
    import io
    import json
    import zipfile

    from .exceptions import CheckpointError

    def refuse(why: str):
        raise CheckpointError(
            f"load_exported: {path}: {why}; torch.export.load would unpickle it with "
            "weights_only=False (it could run code).  load_exported(path, trusted=True) "
            "loads it anyway, for archives from a source you trust"
        )

    try:
        archive = zipfile.ZipFile(path)
    except (OSError, zipfile.BadZipFile) as e:
        raise CheckpointError(
            f"load_exported: path: expected a torch.export archive (.pt2), got {path!r}: {e}"
        ) from e
    with archive:
        names = set(archive.namelist())

        def weights_only(member: str) -> None:
            try:
                torch.load(io.BytesIO(archive.read(member)), weights_only=True)
            except Exception as e:
                refuse(f"{member} is a pickle that a weights-only load refuses ({e})")

        for name in sorted(names):
            parts = name.split("/")
            if len(parts) < 3 or parts[-3] != "data":
                continue
            folder, leaf = parts[-2], parts[-1]
            if folder == "sample_inputs":
                weights_only(name)
            elif folder in ("weights", "constants") and leaf.endswith(".pt"):
                refuse(f"{name} is a legacy pickled {folder} file")
            elif folder in ("weights", "constants") and leaf.endswith("_config.json"):
                try:
                    entries = json.loads(archive.read(name))["config"]
                except (ValueError, KeyError, TypeError) as e:
                    refuse(f"{name} is not a valid payload config ({e})")
                base = name.rsplit("/", 1)[0]
                for fqn, meta in entries.items():
                    member = f"{base}/{meta.get('path_name', '')}"
                    if meta.get("path_name", "").startswith(("custom_obj", "opaque_obj")):
                        refuse(f"{fqn} is a custom object ({member})")
                    if meta.get("use_pickle"):
                        if member not in names:
                            refuse(f"{fqn}: {member} is missing")
                        weights_only(member)

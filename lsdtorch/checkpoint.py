"""Safe checkpoints: ``lsdtorch.save`` / ``lsdtorch.load``, and plain ``torch.load`` of lsdtorch modules.

Two ways to store a trained policy, both safe to load from an untrusted source:

1. **The recommended format**, :func:`save` / :func:`load`: a *config* (JSON: format and
   library versions, and for every module of the tree its class name, its plain
   attributes -- the hyperparameters that are not tensors -- and the names, shapes and
   dtypes of its parameters and buffers) plus the *tensors* (the ``state_dict``).  With
   :mod:`safetensors` installed the file is a ``.safetensors`` file whose metadata holds
   the config; otherwise a torch file that holds only a JSON string and tensors (read with
   ``weights_only=True``).  Neither is a pickle of code: loading builds only classes of
   lsdtorch, of ``torch.nn`` (``Linear``, ``Sequential``, ...) and those the caller names
   (``classes=``), sets their recorded attributes and copies the tensors in -- no
   constructor, no ``__reduce__`` and no user code runs.  :func:`build` makes the module
   from the config alone (tensors zero), so that ``load_state_dict`` into it reproduces
   the saved module's outputs exactly.
2. **Whole-module pickles**, ``torch.save(policy, path)`` and plain ``torch.load(path)``:
   importing :mod:`lsdtorch` registers lsdtorch's own module classes
   (:data:`SAFE_CLASSES`) with :func:`torch.serialization.add_safe_globals`, so torch's
   default ``weights_only=True`` loads every module lsdtorch makes.  Without
   ``import lsdtorch`` first, ``torch.load`` raises ``UnpicklingError`` naming an lsdtorch
   class ("Unsupported global: ... lsdtorch.models.policy.StablePolicy"): import it.  A
   policy that wraps a network of your own (:func:`~lsdtorch.stabilize`) needs its classes
   too: ``with torch.serialization.safe_globals([MyNet, nn.Linear, ...]): torch.load(path)``.

:func:`load` reads both, and any file that ``weights_only`` refuses (a pickle that would
import something else -- possibly run code) raises :class:`~lsdtorch.exceptions.CheckpointError`
without running it; ``trusted=True`` unpickles such a file anyway (with a warning), for
old checkpoints from a source you trust.

Examples
--------
>>> import torch, tempfile, os
>>> from lsdtorch.models import Energy, GaussianRBF, stabilize
>>> V = Energy(GaussianRBF(torch.zeros(1, 2, dtype=torch.float64), 1.0))
>>> policy = stabilize(torch.nn.Linear(2, 2).double(), V, sigma=0.1)
>>> path = os.path.join(tempfile.mkdtemp(), "policy.lsd")
>>> save(policy, path)
>>> again = load(path)
>>> x = torch.randn(4, 2, dtype=torch.float64)
>>> torch.equal(again(x), policy(x))
True
"""

from __future__ import annotations

import importlib
import inspect
import json
import math
import os
import pickle
import re
import struct
import sys
import textwrap
import warnings
from collections.abc import Iterable, Mapping
from dataclasses import asdict
from pathlib import Path
from typing import Any, cast

import torch
from torch import nn

from .exceptions import CheckpointError, LSDError
from .models.policy import FitRecord

__all__ = [
    "FORMAT",
    "FORMAT_VERSION",
    "SAFE_CLASSES",
    "build",
    "load",
    "read_config",
    "register_safe_classes",
    "save",
]

#: The ``format`` entry of a checkpoint's config.
FORMAT = "lsdtorch-checkpoint"
#: Bumped when the layout of the config changes incompatibly.
FORMAT_VERSION = 1

#: Where the config lives: the safetensors metadata key, and the torch file's dict key.
_CONFIG_KEY = "lsdtorch_config"
_TENSORS_KEY = "tensors"

#: ``"module:qualname"`` of every lsdtorch class a saved module tree may hold (registered
#: for ``torch.load(weights_only=True)`` at ``import lsdtorch``; built by :func:`load`).
_SAFE_NAMES = (
    "lsdtorch.models.basis:GaussianRBF",
    "lsdtorch.models.controller:Controller",
    "lsdtorch.models.descent:DescentLaw",
    "lsdtorch.models.energy:Energy",
    "lsdtorch.models.frame:Frame",
    "lsdtorch.models.orientation:OrientationPolicy",
    "lsdtorch.models.orientation:PosePolicy",
    "lsdtorch.models.orientation:SpherePolicy",
    "lsdtorch.models.policy:StablePolicy",
    "lsdtorch.models.policy:FitRecord",
    "lsdtorch.models.chain:PolicyChain",
    "lsdtorch.obstacles.barrier:ObstacleBarrier",
    "lsdtorch.obstacles.collection:Obstacles",
    "lsdtorch.robot.dependent:DependentModel",
    "lsdtorch.robot.joint_policy:JointSpacePolicy",
    "lsdtorch.robot.model:SerialRobot",
    "lsdtorch.robot.pose_joint:PoseJointPolicy",
    "lsdtorch.baselines._seds:SEDS",
)

#: Attributes every ``nn.Module`` has (internals, not part of a config).
_MODULE_INTERNALS = frozenset(vars(nn.Module()))

#: Module prefixes whose classes :func:`load` builds without being asked (data only).
_TORCH_NN = "torch.nn.modules."

#: Limits checked before anything is parsed or built: the nesting depth of the config JSON
#: (a policy's is 12), the bytes of the config and of a safetensors header.
MAX_DEPTH = 100
MAX_CONFIG_BYTES = 64 << 20
#: Elements :func:`build` allocates at most (zero tensors from the config alone).
MAX_BUILD_ELEMENTS = 1 << 30


def _resolve(spec: str) -> type:
    module, qualname = spec.split(":")
    obj: object = importlib.import_module(module)
    for part in qualname.split("."):
        obj = getattr(obj, part)
    return obj  # type: ignore[return-value]


def _safe_classes() -> tuple[type, ...]:
    out = []
    for spec in _SAFE_NAMES:
        try:
            out.append(_resolve(spec))
        except (ImportError, AttributeError):  # an optional layer that is not installed
            continue
    return tuple(out)


SAFE_CLASSES: tuple[type, ...] = ()
"""The lsdtorch classes registered for ``torch.load(weights_only=True)`` (filled at import)."""


def register_safe_classes() -> tuple[type, ...]:
    """Register lsdtorch's module classes with :func:`torch.serialization.add_safe_globals`.

    Called by ``import lsdtorch``; only lsdtorch's own classes are added (no ``torch.nn``
    class, no builtin).  Returns them.
    """
    global SAFE_CLASSES
    if not SAFE_CLASSES:
        SAFE_CLASSES = _safe_classes()
        torch.serialization.add_safe_globals(list(SAFE_CLASSES))
    return SAFE_CLASSES


# -- values <-> JSON ----------------------------------------------------------------------
def _encode(value, where: str):
    """A plain attribute as JSON (tuples, dtypes and non-finite floats tagged)."""
    if value is None or isinstance(value, bool | int | str):
        return value
    if isinstance(value, float):
        return value if math.isfinite(value) else {"__float__": repr(value)}
    if isinstance(value, tuple):
        return {"__tuple__": [_encode(v, f"{where}[{i}]") for i, v in enumerate(value)]}
    if isinstance(value, list):
        return [_encode(v, f"{where}[{i}]") for i, v in enumerate(value)]
    if isinstance(value, dict) and all(isinstance(k, str) for k in value):
        return {"__dict__": {k: _encode(v, f"{where}[{k!r}]") for k, v in value.items()}}
    if isinstance(value, torch.dtype):
        return {"__dtype__": str(value).removeprefix("torch.")}
    if isinstance(value, FitRecord):
        return {"__fit_record__": {k: _encode(v, where) for k, v in asdict(value).items()}}
    raise CheckpointError(
        f"save: {where}: expected a plain attribute (None, bool, int, float, str, tuple, list, "
        f"dict of str, torch.dtype, FitRecord), got {type(value).__name__}; keep tensors as buffers and "
        "other state out of the module"
    )


def _decode(value):
    if isinstance(value, list):
        return [_decode(v) for v in value]
    if isinstance(value, dict):
        if len(value) != 1:
            raise CheckpointError(f"load: malformed config value {str(value)[:80]}")
        ((tag, inner),) = value.items()
        if tag == "__tuple__" and isinstance(inner, list):
            return tuple(_decode(v) for v in inner)
        if tag == "__float__" and inner in ("nan", "inf", "-inf"):
            return float(inner)
        if tag == "__dict__" and isinstance(inner, dict):
            return {k: _decode(v) for k, v in inner.items()}
        if tag == "__fit_record__" and isinstance(inner, dict):
            try:
                return FitRecord(**{k: _decode(v) for k, v in inner.items()})
            except (TypeError, LSDError) as e:
                raise CheckpointError(f"load: malformed fit record ({e})") from None
        if tag == "__dtype__" and isinstance(inner, str):
            dtype = getattr(torch, inner, None)
            if not isinstance(dtype, torch.dtype):
                raise CheckpointError(f"load: unknown dtype {inner!r}")
            return dtype
        raise CheckpointError(f"load: malformed config value {str(value)[:80]}")
    return value


def _class_name(cls: type) -> str:
    return f"{cls.__module__}:{cls.__qualname__}"


# -- module tree -> config + tensors --------------------------------------------------------
def _describe(module: nn.Module, path: str, seen: dict[int, str], tensors: dict) -> dict:
    if id(module) in seen:
        return {"ref": seen[id(module)]}
    seen[id(module)] = path
    cls = type(module)
    where = f"{cls.__name__} at {path or '<root>'!r}"
    state = module.__getstate__()  # what pickling would keep (SerialRobot drops its chain)
    if not isinstance(state, dict):
        raise CheckpointError(f"save: {where}: expected __getstate__ to return a dict")
    attrs = {}
    for k, v in state.items():
        if k in _MODULE_INTERNALS or (k.startswith("_") and v is None):
            continue  # a private None is a cache (e.g. SerialRobot's chain), rebuilt on use
        if isinstance(v, nn.Module | torch.Tensor):
            raise CheckpointError(
                f"save: {where}: attribute {k!r} is a {type(v).__name__} outside the module's "
                "parameters, buffers and submodules"
            )
        attrs[k] = _encode(v, f"{where}.{k}")
    prefix = f"{path}." if path else ""
    entries = {}
    for kind, table in (("parameter", module._parameters), ("buffer", module._buffers)):
        for name, t in table.items():
            if t is None:
                entries[name] = {"kind": kind, "none": True}
                continue
            entries[name] = {
                "kind": kind,
                "shape": list(t.shape),
                "dtype": str(t.dtype).removeprefix("torch."),
                "requires_grad": bool(t.requires_grad),
                "persistent": name not in module._non_persistent_buffers_set,
            }
            tensors[prefix + name] = t.detach().to("cpu").contiguous().clone()
    node = {"class": _class_name(cls), "attributes": attrs, "tensors": entries}
    if cls.get_extra_state is not nn.Module.get_extra_state:
        node["extra_state"] = _encode(module.get_extra_state(), f"{where} extra state")
    node["children"] = {
        name: None if child is None else _describe(child, prefix + name, seen, tensors)
        for name, child in module._modules.items()
    }
    return node


def _config_and_tensors(obj) -> tuple[dict, dict[str, torch.Tensor]]:
    tensors: dict[str, torch.Tensor] = {}
    seen: dict[int, str] = {}
    if isinstance(obj, nn.Module):
        root = {"module": _describe(obj, "", seen, tensors)}
    elif (
        isinstance(obj, Mapping)
        and obj
        and all(isinstance(k, str) and isinstance(v, nn.Module) for k, v in obj.items())
    ):
        root = {"modules": {k: _describe(v, k, seen, tensors) for k, v in obj.items()}}
    else:
        raise CheckpointError(
            f"obj: expected an nn.Module or a non-empty dict of str -> nn.Module, got {type(obj).__name__}"
        )
    from . import __version__

    config = {
        "format": FORMAT,
        "format_version": FORMAT_VERSION,
        "lsdtorch": __version__,
        "torch": torch.__version__.split("+")[0],
        **root,
    }
    return config, tensors


def _have_safetensors() -> bool:
    try:
        import safetensors.torch  # noqa: F401
    except ImportError:
        return False
    return True


def save(obj, path: str | os.PathLike, *, format: str = "auto") -> None:
    """Save a module (or a dict of modules) as a config and its tensors: the recommended format.

    Parameters
    ----------
    obj : nn.Module or dict of str -> nn.Module
        A :class:`~lsdtorch.StablePolicy`, a :func:`~lsdtorch.stabilize` policy, a
        :class:`~lsdtorch.robot.JointSpacePolicy`, the pick-and-place ``model.policies``,
        any module whose state is tensors (parameters, buffers) and plain attributes.
        Shared submodules (a controller's energy) are stored once and shared again on load.
    path : str or os.PathLike
        The file (any name; ``.safetensors`` or ``.lsd`` are good ones).
    format : {"auto", "safetensors", "torch"}
        ``"safetensors"``: a safetensors file, the config in its metadata (needs the
        ``safetensors`` package); ``"torch"``: a torch file holding only the config (a JSON
        string) and the tensors; ``"auto"`` (default): safetensors when installed.

    Raises
    ------
    CheckpointError
        ``obj`` holds state that is neither a tensor nor a plain attribute (e.g. a
        function), named with its path.
    ConfigError
        An unknown ``format``.
    OutputError
        The file cannot be written (a full disk, ...); written atomically, so a previous
        file at ``path`` is left as it was.

    Examples
    --------
    See the module docstring.
    """
    from ._validation import check_choice

    check_choice(format, "format", ("auto", "safetensors", "torch"))
    config, tensors = _config_and_tensors(obj)
    from ._files import atomic_write, write_error

    text = json.dumps(config)
    if format == "safetensors" or (format == "auto" and _have_safetensors()):
        try:
            from safetensors.torch import save_file
        except ImportError as e:
            raise CheckpointError(
                "format: 'safetensors' needs the safetensors package (pip install safetensors)"
            ) from e

        def write(tmp: Path) -> None:
            save_file(tensors, str(tmp), metadata={_CONFIG_KEY: text})
    else:

        def write(tmp: Path) -> None:
            torch.save({_CONFIG_KEY: text, _TENSORS_KEY: tensors}, tmp)

    def written(tmp: Path) -> None:
        try:
            write(tmp)
        except OSError:
            raise
        except Exception as e:  # torch's RuntimeError, safetensors' SafetensorError: a failed write
            raise write_error(e, tmp) from e

    atomic_write(path, written)


# -- reading ---------------------------------------------------------------------------------
def _kind(path: Path) -> str:
    with open(path, "rb") as f:
        head = f.read(10)
    if head[:2] == b"PK":
        return "zip"  # torch's zip format
    if len(head) >= 9 and head[8:9] == b"{":
        return "safetensors"  # 8-byte header length, then the JSON header
    return "pickle"  # torch's legacy format or a bare pickle


def _open(path: str | os.PathLike) -> Path:
    p = Path(path)
    if not p.is_file():
        raise CheckpointError(f"path: expected an existing checkpoint file, got {str(p)!r}")
    return p


def _read(path: Path):
    """``(config, tensors)`` of a file in the recommended format, else ``(None, object)`` of
    a whole-module file loaded with ``weights_only=True``."""
    if _kind(path) == "safetensors":
        try:
            from safetensors import safe_open
        except ImportError as e:
            raise CheckpointError(
                f"{path}: a safetensors checkpoint; reading it needs the safetensors package "
                "(pip install safetensors)"
            ) from e
        with open(path, "rb") as fh:
            (header,) = struct.unpack("<Q", fh.read(8))
        size = path.stat().st_size
        if header > min(size - 8, MAX_CONFIG_BYTES + (1 << 20)):
            raise CheckpointError(
                f"{path}: a safetensors file whose header claims {header} bytes, expected at most "
                f"{min(size - 8, MAX_CONFIG_BYTES + (1 << 20))} (the file is truncated or not one)"
            )
        try:
            with safe_open(str(path), framework="pt") as f:
                meta = f.metadata() or {}
                if _CONFIG_KEY not in meta:
                    raise CheckpointError(
                        f"{path}: a safetensors file without an lsdtorch config (not written by "
                        "lsdtorch.save); load its tensors with safetensors.torch.load_file"
                    )
                tensors = {k: f.get_tensor(k) for k in f.keys()}  # noqa: SIM118
        except CheckpointError:
            raise
        except Exception as e:  # SafetensorError: truncated, overlapping or bad offsets
            raise CheckpointError(
                f"{path}: a malformed safetensors file ({type(e).__name__}: {e})"
            ) from e
        return _parse(meta[_CONFIG_KEY], path), tensors
    if _kind(path) == "pickle":
        with open(path, "rb") as fh:
            head = fh.read(16)
        if head[:1] != b"\x80":  # every pickle torch writes opens with the PROTO opcode
            raise CheckpointError(
                f"{path}: not a checkpoint (neither lsdtorch.save's safetensors or torch file "
                f"nor a torch.save file; it begins {head!r})"
            )
    register_safe_classes()
    try:
        obj = torch.load(path, map_location="cpu", weights_only=True)
    except Exception as e:  # UnpicklingError, or what torch raises for a refused global
        if not isinstance(e, pickle.UnpicklingError):  # a corrupt zip, a truncated pickle
            raise _unreadable(path, e) from e
        raise CheckpointError(
            f"{path}: refused to unpickle it -- it needs {_refused(e, path)}, which a safe load does "
            "not import (it could run code).  If the file comes from a source you trust "
            "(e.g. an old whole-module torch.save), lsdtorch.load(path, trusted=True) "
            "unpickles it; for a policy round a network of your own, torch.load it inside "
            "torch.serialization.safe_globals([...your classes...])"
        ) from e
    if isinstance(obj, dict) and _CONFIG_KEY in obj:
        tensors = obj.get(_TENSORS_KEY, {})
        if not isinstance(obj[_CONFIG_KEY], str) or not (
            isinstance(tensors, dict) and all(isinstance(t, torch.Tensor) for t in tensors.values())
        ):
            raise CheckpointError(
                f"{path}: expected an lsdtorch config (a JSON string) and a dict of tensors"
            )
        return _parse(obj[_CONFIG_KEY], path), tensors
    return None, obj


def _refused(e: Exception, path: Path) -> str:
    """What a refused file needs, named without unpickling it."""
    names: list[str] = []
    try:
        if _kind(path) == "zip":
            names = torch.serialization.get_unsafe_globals_in_checkpoint(path)
        else:
            names = _pickle_globals(path.read_bytes())
    except Exception:  # a malformed file: say what torch said
        names = []
    allowed = {f"{c.__module__}.{c.__qualname__}" for c in SAFE_CLASSES}
    names = [n for n in dict.fromkeys(names) if n not in allowed]
    if names:
        shown = ", ".join(names[:5]) + (", ..." if len(names) > 5 else "")
        return f"the global{'s' if len(names) > 1 else ''} {shown}"
    first = str(e).strip().splitlines()[-1] if str(e).strip() else type(e).__name__
    return f"something torch's weights_only unpickler refuses ({textwrap.shorten(first, 300)})"


def _pickle_globals(data: bytes) -> list[str]:
    """``module.name`` of every GLOBAL / STACK_GLOBAL of a bare pickle (read, not run)."""
    import pickletools

    out: list[str] = []
    strings: list[str] = []
    for op, arg, _ in pickletools.genops(data):
        if op.name == "GLOBAL":
            out.append(str(arg).replace(" ", "."))
        elif op.name == "STACK_GLOBAL" and len(strings) >= 2:
            out.append(f"{strings[-2]}.{strings[-1]}")
        elif isinstance(arg, str):
            strings.append(arg)
    return out


def _check_depth(text: str, path) -> None:
    """Refuse a config nested deeper than :data:`MAX_DEPTH` before parsing it."""
    depth = deepest = 0
    for ch in re.findall(r"[\[\]{}]", re.sub(r'"(?:[^"\\]|\\.)*"', "", text)):
        depth += 1 if ch in "[{" else -1
        deepest = max(deepest, depth)
        if deepest > MAX_DEPTH:
            raise CheckpointError(
                f"{path}: the lsdtorch config nests deeper than {MAX_DEPTH} levels; not a "
                "checkpoint lsdtorch.save writes"
            )


def _parse(text: str, path) -> dict:
    if len(text) > MAX_CONFIG_BYTES:
        raise CheckpointError(
            f"{path}: the lsdtorch config has {len(text)} characters, expected at most "
            f"{MAX_CONFIG_BYTES}"
        )
    _check_depth(text, path)
    try:
        config = json.loads(text)
    except (json.JSONDecodeError, RecursionError) as e:
        raise CheckpointError(f"{path}: the lsdtorch config is not valid JSON: {e}") from e
    if not isinstance(config, dict) or config.get("format") != FORMAT:
        raise CheckpointError(f"{path}: expected an {FORMAT!r} config, got {str(text)[:80]!r}")
    version = config.get("format_version")
    if not isinstance(version, int) or version > FORMAT_VERSION:
        raise CheckpointError(
            f"{path}: format_version {version!r} is newer than this lsdtorch reads "
            f"({FORMAT_VERSION}); upgrade lsdtorch"
        )
    return config


def read_config(path: str | os.PathLike) -> dict:
    """The config of a checkpoint written by :func:`save` (nothing is built).

    Raises
    ------
    CheckpointError
        A missing, malformed or hostile file (too deep, truncated, not a checkpoint).
    """
    p = _open(path)
    try:
        config, _ = _read(p)
    except LSDError:
        raise
    except Exception as e:  # noqa: BLE001 - whatever a malformed file triggers
        raise _unreadable(p, e) from e
    if config is None:
        raise CheckpointError(f"{path}: a whole-module file, not an lsdtorch.save checkpoint")
    return config


# -- config -> modules -----------------------------------------------------------------------
def _allowed(extra: Iterable[type]) -> dict[str, type]:
    register_safe_classes()
    allowed = {_class_name(c): c for c in SAFE_CLASSES}
    for c in extra:
        if not (isinstance(c, type) and issubclass(c, nn.Module)):
            raise CheckpointError(f"classes: expected nn.Module subclasses, got {c!r}")
        allowed[_class_name(c)] = c
    return allowed


def _lookup(name: str, allowed: dict[str, type]) -> type:
    if name in allowed:
        return allowed[name]
    module, _, qualname = name.partition(":")
    if module.startswith(_TORCH_NN) and "." not in qualname:
        try:
            cls = getattr(importlib.import_module(module), qualname, None)
        except ImportError:  # a module path torch does not have
            cls = None
        if isinstance(cls, type) and issubclass(cls, nn.Module):
            return cls
    raise CheckpointError(
        f"load: the checkpoint holds a module of class {name.replace(':', '.')}, which is "
        f"neither lsdtorch's nor torch.nn's; pass it if you trust it: "
        f"lsdtorch.load(path, classes=[{qualname or name}])"
    )


def _slots() -> dict[type, dict[str, tuple]]:
    """The classes lsdtorch's modules need in their child slots (``None``: may be empty)."""
    from .models import Controller, DescentLaw, Energy, Frame, GaussianRBF, StablePolicy
    from .models.orientation import OrientationPolicy, PosePolicy, SpherePolicy

    slots: dict[type, dict[str, tuple]] = {
        StablePolicy: {"energy_model": (Energy,), "frame": (Frame,), "law": (DescentLaw,)},
        OrientationPolicy: {"tangent": (StablePolicy,)},
        SpherePolicy: {"tangent": (StablePolicy,)},
        PosePolicy: {"position": (StablePolicy,), "orientation": (OrientationPolicy,)},
        Controller: {"rbf": (GaussianRBF,), "energy": (Energy, None)},
        Energy: {"rbf": (GaussianRBF,)},
    }
    try:
        from .obstacles import ObstacleBarrier
    except ImportError:  # pragma: no cover - the obstacle layer is part of the core
        return slots
    slots[StablePolicy]["barrier"] = (ObstacleBarrier, None)
    return slots


def _where(path: str, cls_name: object = None) -> str:
    name = f" ({cls_name})" if isinstance(cls_name, str) else ""
    return f"module {path or '<root>'!r}{name}"


def _expect_dict(value, what: str, where: str) -> dict:
    if not isinstance(value, dict):
        raise CheckpointError(
            f"load: {where}: expected {what} to be a JSON object, got {type(value).__name__}"
        )
    return value


def _check_slot(child: object, expected: tuple | None, where: str, name: str) -> None:
    if expected is None or (child is None and None in expected):
        return
    if not any(t is not None and isinstance(child, t) for t in expected):
        raise CheckpointError(
            f"load: {where}: expected the child {name!r} to be {_want(expected)}, the "
            f"checkpoint has a {type(child).__name__}"
        )


def _want(expected: tuple) -> str:
    def article(name: str) -> str:
        return f"{'an' if name[0] in 'AEIOU' else 'a'} {name}"

    return " or ".join("nothing" if t is None else article(t.__name__) for t in expected)


def _shadows(cls: type, name: str) -> bool:
    """``name`` is a method, property or other descriptor of ``cls`` (``forward``, ``n``)."""
    attr = inspect.getattr_static(cls, name, None)
    return callable(attr) or hasattr(attr, "__get__")


def _build(
    node, tensors, allowed, made: dict[str, nn.Module], path: str, expected: tuple | None = None
) -> nn.Module:
    where = _where(path)
    node = _expect_dict(node, "the node", where)
    if "ref" in node:
        ref = node["ref"]
        if not isinstance(ref, str) or ref not in made:
            raise CheckpointError(f"load: {where}: dangling module reference {str(ref)[:80]!r}")
        return made[ref]  # its class is checked by the parent (_check_slot)
    name = node.get("class")
    if not isinstance(name, str):
        raise CheckpointError(f"load: {where}: expected a 'class' name, got {str(name)[:80]!r}")
    where = _where(path, name)
    cls: Any = _lookup(name, allowed)  # an nn.Module subclass
    if expected is not None and not any(t is not None and issubclass(cls, t) for t in expected):
        parent, _, slot = path.rpartition(".")
        raise CheckpointError(
            f"load: {_where(parent)}: expected the child {slot!r} to be {_want(expected)}, the "
            f"checkpoint has a {name.replace(':', '.')}"
        )
    try:
        return _build_node(node, cls, tensors, allowed, made, path, where)
    except CheckpointError:
        raise
    except Exception as e:  # noqa: BLE001 - a malformed or hostile node: say which
        raise CheckpointError(
            f"load: {where}: cannot be built from the checkpoint ({type(e).__name__}: {e})"
        ) from e


def _build_node(node: dict, cls, tensors, allowed, made, path: str, where: str) -> nn.Module:
    module = cls.__new__(cls)
    nn.Module.__init__(module)
    made[path] = module
    for k, v in _expect_dict(node.get("attributes", {}), "'attributes'", where).items():
        if not k.isidentifier() or k.startswith("__") or k in _MODULE_INTERNALS or _shadows(cls, k):
            raise CheckpointError(f"load: {where}: refused attribute name {k!r}")
        try:
            value = _decode(v)
        except CheckpointError as e:
            raise CheckpointError(f"{e} (attribute {k!r} of {where})") from None
        object.__setattr__(module, k, value)
    prefix = f"{path}." if path else ""
    for name, spec in _expect_dict(node.get("tensors", {}), "'tensors'", where).items():
        spec = _expect_dict(spec, f"tensor {name!r}", where)
        if spec.get("kind") not in ("parameter", "buffer"):
            raise CheckpointError(
                f"load: {where}: tensor {name!r}: expected kind 'parameter' or 'buffer', got "
                f"{str(spec.get('kind'))[:40]!r}"
            )
        if spec.get("none"):
            t = None
        else:
            shape, dtype = spec.get("shape"), spec.get("dtype")
            if not (
                isinstance(shape, list)
                and all(isinstance(d, int) and not isinstance(d, bool) and d >= 0 for d in shape)
                and isinstance(dtype, str)
            ):
                raise CheckpointError(
                    f"load: {where}: tensor {name!r}: expected a shape (non-negative integers) "
                    f"and a dtype name, got {str(shape)[:40]} and {str(dtype)[:40]!r}"
                )
            t = tensors(prefix + name, shape, _decode({"__dtype__": dtype}))
        if spec["kind"] == "parameter":
            module._parameters[name] = (
                None
                if t is None
                else nn.Parameter(t, requires_grad=bool(spec.get("requires_grad", False)))
            )
        else:
            module._buffers[name] = t
            if not spec.get("persistent", True):
                module._non_persistent_buffers_set.add(name)
    slots = next((v for c, v in _slots().items() if issubclass(cls, c)), {})
    for name, child in _expect_dict(node.get("children", {}), "'children'", where).items():
        module._modules[name] = (
            None
            if child is None
            else _build(child, tensors, allowed, made, prefix + name, slots.get(name))
        )
        _check_slot(module._modules[name], slots.get(name), where, name)
    for name, expected in slots.items():
        if None not in expected and name not in module._modules:
            raise CheckpointError(f"load: {where}: the child {name!r} is missing")
    if "extra_state" in node:
        module.set_extra_state(_decode(node["extra_state"]))
    if cls.__setstate__ is not nn.Module.__setstate__:  # e.g. SerialRobot: reset its caches
        module.__setstate__(dict(module.__dict__))
    return module


def _check_values(obj, p) -> None:
    """The hyperparameters lsdtorch's constructors validate, checked on a loaded tree, and
    every :class:`~lsdtorch.StablePolicy` called once on its goal and workspace corners."""
    from .models import Energy, GaussianRBF, StablePolicy

    roots = list(obj.items()) if isinstance(obj, dict) else [("", obj)]
    for root, top in roots:
        for sub, m in top.named_modules(prefix=root):
            where = _where(sub, _class_name(type(m)))

            def bad(what: str, got) -> CheckpointError:
                return CheckpointError(f"{p}: {where}: expected {what}, got {got}")  # noqa: B023

            if isinstance(m, StablePolicy):
                c = m.chunk_size
                if c is not None and (isinstance(c, bool) or not isinstance(c, int) or c < 1):
                    raise bad("chunk_size a positive integer or None", repr(c))
            if isinstance(m, GaussianRBF):
                for name in ("centers", "inv_var"):
                    if not torch.isfinite(getattr(m, name)).all():
                        raise bad(f"finite {name}", "non-finite values")
                if not (m.inv_var > 0).all():
                    raise bad("inv_var > 0 (1 / width^2)", f"min {float(m.inv_var.min()):.3g}")
            if isinstance(m, Energy) and not torch.isfinite(m.weights).all():
                raise bad("finite weights", "non-finite values")
            _check_manifold(m, bad)
    for root, top in roots:  # then the calls, once every part's values are known good
        for sub, m in top.named_modules(prefix=root):
            where = _where(sub, _class_name(type(m)))
            if isinstance(m, StablePolicy):
                try:
                    with torch.no_grad():
                        m(torch.cat([m.goal[None], m.workspace]))
                except Exception as e:  # noqa: BLE001 - builds, but is not a working policy
                    raise CheckpointError(
                        f"{p}: {where}: loads, but a call on its goal and workspace corners "
                        f"fails ({type(e).__name__}: {str(e)[:200]})"
                    ) from e
            robot = getattr(sys.modules.get("lsdtorch.robot.model"), "SerialRobot", None)
            if robot is not None and isinstance(m, robot):
                try:
                    m.chain  # noqa: B018 - built from the stored URDF text
                except Exception as e:  # noqa: BLE001 - e.g. XMLSyntaxError of a bad URDF
                    raise CheckpointError(
                        f"{p}: {where}: its URDF does not build a chain "
                        f"({type(e).__name__}: {str(e)[:200]})"
                    ) from e


def _check_manifold(m, bad) -> None:
    """An orientation, sphere or pose policy's own values (its tangent policies are
    checked as StablePolicies): a unit goal, an orthonormal tangent basis, a positive
    certified angle and time scaling."""
    from .models.orientation import OrientationPolicy, PosePolicy, SpherePolicy

    if isinstance(m, OrientationPolicy | SpherePolicy):
        g = m._buffers.get("_goal")
        dim = 4 if isinstance(m, OrientationPolicy) else m.tangent.n + 1
        if g is None or tuple(g.shape) != (dim,) or not torch.isfinite(g).all():
            raise bad(f"a finite goal of shape ({dim},)", "none" if g is None else tuple(g.shape))
        if abs(float(g.norm()) - 1) > 1e-9:
            raise bad("a unit goal", f"norm {float(g.norm()):.6g}")
        angle = getattr(m, "certified_angle", None)
        if angle is not None and (
            isinstance(angle, bool)
            or not isinstance(angle, int | float)
            or not 0 <= angle <= math.pi
        ):
            raise bad("certified_angle None or an angle in [0, π]", repr(angle))
        horizon = getattr(m, "horizon", None)
        if horizon is not None and (
            isinstance(horizon, bool)
            or not isinstance(horizon, int | float)
            or not (0 < horizon < math.inf)
        ):
            raise bad("horizon None or a positive duration", repr(horizon))
        if getattr(m.tangent, "n", None) != dim - 1:
            raise bad(f"a tangent policy of dimension {dim - 1}", getattr(m.tangent, "n", None))
        if float(m.tangent.goal.abs().max()) != 0:
            raise bad("the tangent policy's goal at the origin", m.tangent.goal.tolist())
    if isinstance(m, SpherePolicy):
        E, g = m._buffers.get("_basis"), cast(torch.Tensor, m._buffers["_goal"])
        n = m.tangent.n
        if E is None or tuple(E.shape) != (n + 1, n) or not torch.isfinite(E).all():
            raise bad(
                f"a finite tangent basis of shape ({n + 1}, {n})",
                "none" if E is None else tuple(E.shape),
            )
        err = float((E.T @ E - torch.eye(n, dtype=E.dtype)).abs().max()) + float(
            (E.T @ g).abs().max()
        )
        if err > 1e-9:
            raise bad("an orthonormal basis of the tangent plane at the goal", f"off by {err:.3g}")
    if isinstance(m, PosePolicy):
        s = m._buffers.get("_scale")
        if s is None or s.numel() != 1 or not (float(s) > 0 and math.isfinite(float(s))):
            raise bad(
                "a positive, finite orientation_scale",
                None if s is None else float(s.reshape(-1)[0]),
            )


def _from_config(config: dict, tensors, classes: Iterable[type]):
    allowed = _allowed(classes)
    made: dict[str, nn.Module] = {}
    if "module" in config:
        return _build(config["module"], tensors, allowed, made, "")
    if "modules" in config:
        modules = _expect_dict(config["modules"], "'modules'", "the config")
        return {k: _build(v, tensors, allowed, made, k) for k, v in modules.items()}
    raise CheckpointError("load: the config holds neither 'module' nor 'modules'")


def build(config: dict, *, classes: Iterable[type] = ()):
    """The module (or dict of modules) a config describes, its tensors zero.

    ``module.load_state_dict(saved.state_dict())`` then reproduces the saved module's
    outputs exactly: every hyperparameter is a tensor of the ``state_dict`` or a plain
    attribute of the config.

    Parameters
    ----------
    config : dict
        From :func:`read_config`.
    classes : iterable of type
        Module classes outside lsdtorch and ``torch.nn`` that the config may name.
    """

    def zeros(key, shape, dtype):
        if math.prod(shape) > MAX_BUILD_ELEMENTS:
            raise CheckpointError(
                f"build: tensor {key!r} of shape {tuple(shape)}: more than "
                f"{MAX_BUILD_ELEMENTS} elements"
            )
        return torch.zeros(shape, dtype=dtype)

    return _from_config(config, zeros, classes)


def load(
    path: str | os.PathLike,
    *,
    classes: Iterable[type] = (),
    trusted: bool = False,
    map_location=None,
):
    """Load a checkpoint safely: an :func:`save` file, or a whole-module ``torch.save`` of lsdtorch modules.

    Parameters
    ----------
    path : str or os.PathLike
    classes : iterable of type
        Module classes of your own (e.g. the network inside a :func:`~lsdtorch.stabilize`
        policy) that the checkpoint may hold; lsdtorch's and ``torch.nn``'s need no naming.
        They are built from their recorded attributes and tensors (``__init__`` is not called).
    trusted : bool
        Unpickle a file that a safe load refuses (with ``weights_only=False``: it *can run
        code*), with a warning.  Only for files from a source you trust.
    map_location : optional
        As for :func:`torch.load` (default: the CPU).

    Returns
    -------
    nn.Module or dict of str -> nn.Module
        What was saved.

    Raises
    ------
    CheckpointError
        A missing or malformed file; a pickle that needs a global torch's ``weights_only``
        unpickler refuses (nothing of it runs); a module class outside lsdtorch,
        ``torch.nn`` and ``classes``.

    Examples
    --------
    See the module docstring.
    """
    p = _open(path)
    try:
        return _load(p, classes, trusted, map_location)
    except LSDError:
        raise
    except Exception as e:  # noqa: BLE001 - whatever a malformed or hostile file triggers
        raise _unreadable(p, e) from e


def _unreadable(p: Path, e: Exception) -> CheckpointError:
    return CheckpointError(
        f"{p}: cannot be loaded ({type(e).__name__}: {textwrap.shorten(str(e), 300)})"
    )


def _load(p: Path, classes: Iterable[type], trusted: bool, map_location):
    try:
        config, data = _read(p)
    except CheckpointError:
        if not trusted or _kind(p) == "safetensors":
            raise
        warnings.warn(
            f"lsdtorch.load: unpickling {p} with weights_only=False (trusted=True): this runs "
            "whatever code the file holds; re-save it with lsdtorch.save",
            UserWarning,
            stacklevel=4,
        )
        obj = torch.load(p, map_location=map_location or "cpu", weights_only=False)
        return obj
    if config is None:
        if isinstance(data, nn.Module) or isinstance(data, dict):
            warnings.warn(
                f"lsdtorch.load: {p} is a whole-module torch.save file (loaded with "
                "weights_only=True); lsdtorch.save (config + tensors) is the recommended format",
                UserWarning,
                stacklevel=4,
            )
        if isinstance(data, nn.Module) or (
            isinstance(data, dict) and data and all(isinstance(v, nn.Module) for v in data.values())
        ):
            _check_values(data, p)
        return data if map_location is None else _moved(data, map_location)

    def stored(key, shape, dtype):
        if key not in data:
            raise CheckpointError(f"{p}: tensor {key!r} is missing")
        t = data[key]
        if list(t.shape) != list(shape) or t.dtype != dtype:
            raise CheckpointError(
                f"{p}: tensor {key!r}: expected shape {tuple(shape)} and {dtype}, got "
                f"{tuple(t.shape)} and {t.dtype}"
            )
        return t.clone()

    obj = _from_config(config, stored, classes)
    _check_values(obj, p)
    return obj if map_location is None else _moved(obj, map_location)


def _moved(obj, map_location):
    if isinstance(obj, nn.Module):
        return obj.to(map_location)
    if isinstance(obj, dict):
        return {k: _moved(v, map_location) for k, v in obj.items()}
    return obj

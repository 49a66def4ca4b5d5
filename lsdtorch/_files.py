"""Output files that never lose what a user gave: checked up front, written atomically.

:func:`check_outputs` is called *before* any work (training, benchmarking): an output
that exists (without ``overwrite``), that is one of the inputs or another output of the
same command, that is a directory or a device, or whose directory cannot be written is
refused with an :class:`~lsdtorch.exceptions.OutputError`.  :func:`atomic_write` then
writes through a temporary file in the target's own directory and :func:`os.replace`
renames it onto the target, so a failed write leaves any previous file intact.

Examples
--------
>>> import tempfile, pathlib
>>> d = pathlib.Path(tempfile.mkdtemp())
>>> out = check_outputs({"--json": d / "r.json"}, {"demos": None})["--json"]
>>> write_text(out, "{}")
>>> out.read_text()
'{}'
"""

from __future__ import annotations

import contextlib
import os
import tempfile
from collections.abc import Callable, Mapping
from pathlib import Path

from .exceptions import OutputError

__all__ = ["atomic_write", "check_outputs", "save_torch", "write_text"]


def _nearest_existing(path: Path) -> Path:
    p = path.parent
    while not p.exists() and p != p.parent:
        p = p.parent
    return p


def _same(a: Path, b: Path) -> bool:
    if a.exists() and b.exists():
        try:
            return os.path.samefile(a, b)
        except OSError:
            pass
    return os.path.realpath(a) == os.path.realpath(b)


def check_writable(path: str | os.PathLike, name: str, *, overwrite: bool = False) -> Path:
    """Raise :class:`OutputError` unless ``path`` can be (re)placed by :func:`atomic_write`."""
    path = Path(path)
    if path.is_dir():
        raise OutputError(f"{name}: expected a file path, got the directory {str(path)!r}")
    if path.exists() or path.is_symlink():
        if not overwrite:
            raise OutputError(
                f"{name}: {str(path)!r} exists; pass --overwrite (overwrite=True) to replace it"
            )
        if not path.is_file():
            raise OutputError(
                f"{name}: expected a regular file to replace, {str(path)!r} is not one"
            )
    parent = _nearest_existing(path)
    if not parent.is_dir():
        raise OutputError(
            f"{name}: expected a path under a directory, {str(parent)!r} is not a directory"
        )
    if not path.parent.exists():  # created at write time; the nearest existing one must allow it
        if not os.access(parent, os.W_OK | os.X_OK):
            raise OutputError(
                f"{name}: cannot create the directory {str(path.parent)!r}: "
                f"{str(parent)!r} is not writable"
            )
        return path
    try:  # the only reliable test (read-only mounts, /proc, ACLs): create a file there
        fd, probe = tempfile.mkstemp(prefix=f".{path.name}.", suffix=".probe", dir=path.parent)
        os.close(fd)
        os.unlink(probe)
    except OSError as e:
        raise OutputError(
            f"{name}: cannot write into {str(path.parent)!r}: {e.strerror or e}"
        ) from e
    return path


def check_outputs(
    outputs: Mapping[str, str | os.PathLike | None],
    inputs: Mapping[str, str | os.PathLike | None],
    *,
    overwrite: bool = False,
) -> dict[str, Path]:
    """Check every output of one command before it starts; returns them as paths.

    Parameters
    ----------
    outputs : mapping
        Option name (e.g. ``"--json"``) -> path, ``None`` for an output not asked for.
    inputs : mapping
        Option name -> path of a file the command reads (``None``: not a file).
    overwrite : bool
        Existing outputs may be replaced (never an input, never twice).

    Raises
    ------
    OutputError
        Naming the option, the path and why it cannot be written.
    """
    given = {k: Path(v) for k, v in outputs.items() if v is not None}
    sources = {k: Path(v) for k, v in inputs.items() if v is not None}
    seen: dict[str, Path] = {}
    for name, path in given.items():
        for src_name, src in sources.items():
            if _same(path, src):
                raise OutputError(
                    f"{name}: {str(path)!r} is the input {src_name}; writing it would destroy "
                    f"the input, choose another path"
                )
        for other, p in seen.items():
            if _same(path, p):
                raise OutputError(
                    f"{name}: {str(path)!r} is also the output of {other}; choose distinct paths"
                )
        check_writable(path, name, overwrite=overwrite)
        seen[name] = path
    return given


def atomic_write(path: str | os.PathLike, write: Callable[[Path], object]) -> Path:
    """Write ``path`` atomically: ``write(tmp)`` fills a temporary file, then it is renamed.

    The temporary file lives in ``path``'s directory (created if missing) and keeps its
    suffix, so the rename is atomic and writers that infer a format from it work.  On any
    failure the temporary file is removed, ``path`` is left as it was, and an
    :class:`OutputError` says why.
    """
    path = Path(path)
    try:
        path.parent.mkdir(parents=True, exist_ok=True)
        fd, tmp_name = tempfile.mkstemp(
            prefix=f".{path.name}.", suffix=path.suffix, dir=path.parent
        )
        os.close(fd)
    except OSError as e:
        raise OutputError(f"{path}: cannot write: {e.strerror or e}") from e
    tmp = Path(tmp_name)
    try:
        write(tmp)
        with open(tmp, "rb+") as fh:
            os.fsync(fh.fileno())
        os.replace(tmp, path)
    except OSError as e:
        raise OutputError(f"{path}: cannot write: {e.strerror or e}") from e
    finally:
        with contextlib.suppress(OSError):
            tmp.unlink()
    return path


def write_text(path: str | os.PathLike, text: str) -> Path:
    """:func:`atomic_write` of a UTF-8 text."""
    return atomic_write(path, lambda tmp: tmp.write_text(text, encoding="utf-8"))


def save_torch(obj, path: str | os.PathLike) -> Path:
    """:func:`atomic_write` of ``torch.save(obj)``."""
    import torch

    return atomic_write(path, lambda tmp: torch.save(obj, tmp))

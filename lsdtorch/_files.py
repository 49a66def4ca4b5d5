"""Output files that never lose what a user gave: checked up front, written atomically.

:func:`check_outputs` is called *before* any work (training, benchmarking): an output
that exists (without ``overwrite``), that is one of the inputs or another output of the
same command, that is a directory or a device, whose directory cannot be written, or
whose file system has less than :data:`MIN_FREE` bytes free is refused with an
:class:`~lsdtorch.exceptions.OutputError`.  :func:`atomic_write` then writes through a
temporary file in the target's own directory and moves it onto the target in one step, so
a failed write (a full disk, a crash) leaves any previous file intact:

- without ``overwrite``, *create-or-fail*: the temporary file is hard-linked to the target
  name (:func:`os.link` fails if the name exists) and then unlinked, so of two commands
  racing for one new path, one writes it and the other gets an :class:`OutputError` -- the
  check made before the work cannot be outrun;
- with ``overwrite``, :func:`os.replace`.

Every write error -- an ``OSError`` (``ENOSPC``, ``EDQUOT``, ...) or the ``RuntimeError`` that
``torch.save`` raises for one -- is an :class:`OutputError` (``lsdtorch`` exit status 2).
Files get the mode ``open()`` would give them (``0o666`` less the umask, as ``torch.save``
does), or the mode of the file they replace.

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
import errno
import os
import secrets
import shutil
import stat
import tempfile
from collections.abc import Callable, Mapping
from pathlib import Path

from .exceptions import OutputError

__all__ = ["MIN_FREE", "atomic_write", "check_outputs", "save_torch", "write_text"]

#: Bytes that must be free where an output goes, checked before any work: more than any
#: lsdtorch output of a 2-D LASA motion (a policy is ~100 KB, a figure ~200 KB).
MIN_FREE = 1 << 20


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


def _check_free(path: Path, name: str, need: int) -> None:
    try:
        free = shutil.disk_usage(path).free
    except OSError:  # no statvfs there (a pseudo file system): the write itself will tell
        return
    if free < need:
        raise OutputError(
            f"{name}: expected at least {need / 2**20:.1f} MiB free for it, the file system of "
            f"{str(path)!r} has {free / 2**10:.0f} KiB; free some space or choose another path"
        )


def check_writable(
    path: str | os.PathLike, name: str, *, overwrite: bool = False, need: int = MIN_FREE
) -> Path:
    """Raise :class:`OutputError` unless ``path`` can be (re)placed by :func:`atomic_write`.

    ``need``: bytes that must be free on its file system (estimated size of the output).
    """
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
        _check_free(parent, name, need)
        return path
    try:  # the only reliable test (read-only mounts, /proc, ACLs): create a file there
        fd, probe = tempfile.mkstemp(prefix=f".{path.name}.", suffix=".probe", dir=path.parent)
        os.close(fd)
        os.unlink(probe)
    except OSError as e:
        raise OutputError(
            f"{name}: cannot write into {str(path.parent)!r}: {e.strerror or e}"
        ) from e
    _check_free(path.parent, name, need)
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


def _create_temp(path: Path) -> Path:
    """An empty new file beside ``path``, mode ``0o666`` less the umask (like ``open``)."""
    for _ in range(100):
        tmp = path.parent / f".{path.name}.{secrets.token_hex(4)}.tmp{path.suffix}"
        try:
            os.close(os.open(tmp, os.O_WRONLY | os.O_CREAT | os.O_EXCL, 0o666))
        except FileExistsError:
            continue
        return tmp
    raise FileExistsError(errno.EEXIST, "no free temporary name", str(path.parent))


def _exists_error(path: Path) -> OutputError:
    return OutputError(
        f"{path}: exists (written while this command ran?); pass --overwrite "
        "(overwrite=True) to replace it"
    )


def _place(tmp: Path, path: Path, overwrite: bool) -> None:
    """Move the written ``tmp`` onto ``path``: replace, or create-or-fail."""
    if overwrite:
        os.replace(tmp, path)
        return
    try:
        os.link(tmp, path)  # atomic, and fails if the name exists (also a dangling link)
    except FileExistsError:
        raise _exists_error(path) from None
    except OSError as e:  # no hard links here (some FUSE, SMB, FAT): reserve the name first
        if e.errno not in (
            errno.EPERM,
            errno.ENOTSUP,
            errno.EOPNOTSUPP,
            errno.EMLINK,
            errno.ENOSYS,
        ):
            raise
        try:
            os.close(os.open(path, os.O_WRONLY | os.O_CREAT | os.O_EXCL, 0o666))
        except FileExistsError:
            raise _exists_error(path) from None
        os.replace(tmp, path)  # onto the empty name this call reserved
        return
    tmp.unlink()


def atomic_write(
    path: str | os.PathLike, write: Callable[[Path], object], *, overwrite: bool = True
) -> Path:
    """Write ``path`` atomically: ``write(tmp)`` fills a temporary file, then it is moved there.

    The temporary file lives in ``path``'s directory (created if missing) and keeps its
    suffix, so the move is atomic and writers that infer a format from it work.  With
    ``overwrite=False`` an existing ``path`` is never replaced, also when another process
    creates it while ``write`` runs (create-or-fail, see the module docstring).  On any
    failure the temporary file is removed, ``path`` is left as it was, and an
    :class:`OutputError` says why.
    """
    path = Path(path)
    try:
        path.parent.mkdir(parents=True, exist_ok=True)
        tmp = _create_temp(path)
    except OSError as e:
        raise OutputError(f"{path}: cannot write: {e.strerror or e}") from e
    try:
        mode = stat.S_IMODE(os.stat(tmp).st_mode)  # 0o666 less the umask
        with contextlib.suppress(OSError):  # replacing a file: keep its mode
            mode = stat.S_IMODE(os.stat(path).st_mode)
        write(tmp)
        os.chmod(tmp, mode)  # also when ``write`` made a file of its own (safetensors: 0o600)
        with open(tmp, "rb+") as fh:
            os.fsync(fh.fileno())
        _place(tmp, path, overwrite)
    except OutputError:
        raise
    except OSError as e:
        raise OutputError(f"{path}: cannot write: {e.strerror or e}") from e
    finally:
        with contextlib.suppress(OSError):
            tmp.unlink()
    return path


def write_text(path: str | os.PathLike, text: str, *, overwrite: bool = True) -> Path:
    """:func:`atomic_write` of a UTF-8 text."""
    return atomic_write(
        path, lambda tmp: tmp.write_text(text, encoding="utf-8"), overwrite=overwrite
    )


def write_error(e: BaseException, path: Path) -> OSError:
    """A library's write failure that is not an ``OSError`` (``torch.save``'s
    ``RuntimeError``) as one, saying how much space is left where ``path`` goes."""
    first = (str(e).strip().splitlines() or [type(e).__name__])[0][:200]
    try:
        free = f"; {shutil.disk_usage(path.parent).free / 2**10:.0f} KiB free there"
    except OSError:
        free = ""
    return OSError(errno.EIO, f"{first}{free}")


def save_torch(obj, path: str | os.PathLike, *, overwrite: bool = True) -> Path:
    """:func:`atomic_write` of ``torch.save(obj)``."""
    import torch

    def write(tmp: Path) -> None:
        try:
            torch.save(obj, tmp)
        except RuntimeError as e:  # torch's stream writer: "file write failed" (ENOSPC, ...)
            raise write_error(e, tmp) from e

    return atomic_write(path, write, overwrite=overwrite)

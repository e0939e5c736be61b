"""Atomic file writes: a file on disk is either its old version or its complete new version.

Every writer in ``creste_lab`` goes through :func:`atomic_write`. The new content goes to a hidden
temporary file in the *same directory* as the destination (so the final rename never crosses a
file system), is flushed and ``fsync``-ed, and only then renamed over the destination with
:func:`os.replace`, which POSIX and Windows both guarantee to be atomic. On any exception —
including ``KeyboardInterrupt`` — the temporary file is deleted and the destination is untouched.

:func:`created_dir_cleanup` is the folder-level counterpart for commands: a command that fails
removes the output folder it created, so a failed run leaves nothing behind.

A process that is killed outright (``SIGKILL``, power loss) between the write and the rename runs
no clean-up code, so its temporary file stays behind. Such files are hidden (leading dot) and end
in ``.tmp``, no reader in ``creste_lab`` matches them, and :func:`remove_stale_temps` deletes them.

Example:
    >>> import tempfile, pathlib
    >>> d = pathlib.Path(tempfile.mkdtemp())
    >>> with atomic_write(d / "hello.txt", "w") as f:
    ...     _ = f.write("hi")
    >>> (d / "hello.txt").read_text()
    'hi'
"""

from __future__ import annotations

import hashlib
import json
import logging
import os
import re
import shutil
import stat
import tempfile
import time
from collections.abc import Iterator, Mapping, Sequence
from contextlib import contextmanager
from pathlib import Path
from typing import IO, Any

import numpy as np

__all__ = [
    "atomic_write",
    "atomic_write_bytes",
    "atomic_write_text",
    "atomic_save_image",
    "atomic_save_npy",
    "atomic_save_npz",
    "atomic_save_json",
    "created_dir_cleanup",
    "is_temp_file",
    "remove_stale_temps",
    "file_sha256",
]

logger = logging.getLogger(__name__)

_TEMP_SUFFIX = ".tmp"
# ".<destination name>.<random from mkstemp>.tmp"
_TEMP_RE = re.compile(r"^\..+\.[A-Za-z0-9_]{6,}\.tmp$")
_MODES = {"wb": "wb", "w": "w", "wt": "w"}


def _default_file_mode() -> int:
    """Permission bits a plain ``open(path, "w")`` would give a new file (0o666 minus the umask)."""
    try:  # Linux exposes the umask without changing it.
        with open("/proc/self/status", encoding="ascii") as f:
            for line in f:
                if line.startswith("Umask:"):
                    return 0o666 & ~int(line.split()[1], 8)
    except (OSError, ValueError, IndexError):
        pass
    mask = os.umask(0o022)
    os.umask(mask)
    return 0o666 & ~mask


def _fsync_directory(directory: Path) -> None:
    """Make the rename itself durable (POSIX). Silently skipped where directories can't be opened."""
    try:
        fd = os.open(directory, os.O_RDONLY)
    except OSError:
        return
    try:
        os.fsync(fd)
    except OSError:
        pass
    finally:
        os.close(fd)


@contextmanager
def atomic_write(
    path: str | os.PathLike[str],
    mode: str = "wb",
    *,
    encoding: str | None = None,
    newline: str | None = None,
) -> Iterator[IO[Any]]:
    """Open a temporary file that replaces ``path`` atomically when the ``with`` block succeeds.

    Missing parent directories are created. A new file gets the permissions ``open`` would give it
    (0o666 minus the umask); an existing destination keeps its permission bits. If ``path`` is a
    symbolic link, the link itself is replaced, not its target.

    Args:
        path: destination file.
        mode: ``"wb"`` (binary, default), ``"w"`` or ``"wt"`` (text).
        encoding: text encoding for text modes (default UTF-8); must be ``None`` for ``"wb"``.
        newline: passed to :func:`open` for text modes.

    Yields:
        The open temporary file. Do not close it inside the block.

    Raises:
        ValueError: for an unsupported mode, or an encoding with a binary mode.
        Whatever the ``with`` block raises: the temporary file is removed first and the
        destination is left exactly as it was.
    """
    if mode not in _MODES:
        raise ValueError(f"atomic_write: mode must be one of {sorted(_MODES)}, got {mode!r}")
    binary = mode == "wb"
    if binary and (encoding is not None or newline is not None):
        raise ValueError("atomic_write: encoding/newline only apply to text modes")
    dest = Path(path)
    dest.parent.mkdir(parents=True, exist_ok=True)
    try:
        perms = stat.S_IMODE(os.stat(dest).st_mode)
    except FileNotFoundError:
        perms = _default_file_mode()
    fd, tmp_name = tempfile.mkstemp(prefix=f".{dest.name}.", suffix=_TEMP_SUFFIX, dir=dest.parent)
    tmp = Path(tmp_name)
    try:
        kwargs: dict[str, Any] = {} if binary else {"encoding": encoding or "utf-8", "newline": newline}
        with os.fdopen(fd, _MODES[mode], **kwargs) as f:
            yield f
            f.flush()
            os.fsync(f.fileno())
        os.chmod(tmp, perms)
        os.replace(tmp, dest)
    except BaseException:
        # Covers errors in the block, in fsync and in the rename itself; KeyboardInterrupt too.
        try:
            tmp.unlink()
        except FileNotFoundError:
            pass
        raise
    _fsync_directory(dest.parent)


def atomic_write_bytes(path: str | os.PathLike[str], data: bytes | bytearray | memoryview) -> Path:
    """Atomically write ``data`` to ``path``; return the path."""
    with atomic_write(path, "wb") as f:
        f.write(data)
    return Path(path)


def atomic_write_text(path: str | os.PathLike[str], text: str, *, encoding: str = "utf-8") -> Path:
    """Atomically write ``text`` to ``path`` (no newline translation); return the path."""
    with atomic_write(path, "w", encoding=encoding, newline="") as f:
        f.write(text)
    return Path(path)


def atomic_save_image(
    path: str | os.PathLike[str],
    image: np.ndarray,
    *,
    rgb: bool = True,
    jpeg_quality: int = 92,
    png_compression: int = 3,
) -> Path:
    """Encode an image with OpenCV and write it atomically. The format follows the extension.

    Args:
        path: destination ending in ``.png``, ``.jpg`` or ``.jpeg``.
        image: (H, W) grey, (H, W, 3) colour or (H, W, 4) colour + alpha; uint8, or uint16 for
            PNG (e.g. depth in millimetres).
        rgb: colour images are RGB(A) in memory and are stored BGR(A) as OpenCV expects; pass
            ``False`` if ``image`` is already BGR.
        jpeg_quality: 0–100, JPEG only.
        png_compression: zlib level 0–9, PNG only (lossless either way).

    Returns:
        The path written.

    Raises:
        ValueError: for an unknown extension, a bad shape/dtype or a failed encode (nothing is written).
    """
    import cv2  # local: the rest of this module does not need OpenCV

    dest = Path(path)
    ext = dest.suffix.lower()
    if ext not in (".png", ".jpg", ".jpeg"):
        raise ValueError(f"atomic_save_image: {dest}: extension must be .png, .jpg or .jpeg")
    img = np.asarray(image)
    if img.ndim not in (2, 3) or (img.ndim == 3 and img.shape[2] not in (1, 3, 4)):
        raise ValueError(f"atomic_save_image: {dest}: expected (H, W), (H, W, 3) or (H, W, 4), got {img.shape}")
    allowed = (np.uint8, np.uint16) if ext == ".png" else (np.uint8,)
    if img.dtype not in allowed:
        raise ValueError(f"atomic_save_image: {dest}: dtype {img.dtype} not storable as {ext} (use {[np.dtype(a).name for a in allowed]})")
    if rgb and img.ndim == 3 and img.shape[2] == 3:
        img = cv2.cvtColor(img, cv2.COLOR_RGB2BGR)
    elif rgb and img.ndim == 3 and img.shape[2] == 4:
        img = cv2.cvtColor(img, cv2.COLOR_RGBA2BGRA)
    if ext == ".png":
        params = [cv2.IMWRITE_PNG_COMPRESSION, int(png_compression)]
    else:
        if not 0 <= jpeg_quality <= 100:
            raise ValueError(f"atomic_save_image: jpeg_quality must be in 0..100, got {jpeg_quality}")
        params = [cv2.IMWRITE_JPEG_QUALITY, int(jpeg_quality)]
    ok, buf = cv2.imencode(ext, np.ascontiguousarray(img), params)
    if not ok:
        raise ValueError(f"atomic_save_image: OpenCV could not encode {dest} ({img.shape}, {img.dtype})")
    return atomic_write_bytes(dest, buf.tobytes())


def atomic_save_npy(path: str | os.PathLike[str], array: np.ndarray) -> Path:
    """Atomically save one array in ``.npy`` format (no pickles); the name is used as given."""
    arr = np.asanyarray(array)
    with atomic_write(path, "wb") as f:
        np.save(f, arr, allow_pickle=False)
    return Path(path)


def atomic_save_npz(path: str | os.PathLike[str], *, compressed: bool = False, **arrays: np.ndarray) -> Path:
    """Atomically save named arrays in ``.npz`` format; the name is used as given (no suffix added)."""
    if not arrays:
        raise ValueError("atomic_save_npz: give at least one array as a keyword argument")
    save = np.savez_compressed if compressed else np.savez
    with atomic_write(path, "wb") as f:
        save(f, **{k: np.asanyarray(v) for k, v in arrays.items()})  # type: ignore[arg-type]  # names, not flags
    return Path(path)


def _json_default(obj: Any) -> Any:
    if isinstance(obj, np.generic):
        return obj.item()
    if isinstance(obj, np.ndarray):
        return obj.tolist()
    if isinstance(obj, Path):
        return str(obj)
    if type(obj).__module__ == "torch" and hasattr(obj, "tolist"):  # a tensor, without importing torch here
        return obj.tolist()
    raise TypeError(f"{type(obj).__name__} is not JSON serialisable")


def atomic_save_json(path: str | os.PathLike[str], obj: Mapping[str, Any] | list[Any] | Any, *, indent: int = 2,
                     sort_keys: bool = True) -> Path:  # fmt: skip
    """Atomically write ``obj`` as UTF-8 JSON (numpy and torch scalars, arrays and paths converted): the project's one
    JSON writer.

    The object is serialised before anything touches the disk, so an unserialisable object leaves
    no file at all. NaN and infinity are rejected because they are not JSON. ``sort_keys=False`` keeps the
    insertion order (a file people read, such as a provenance record).

    Raises:
        TypeError: an object JSON can't represent.
        ValueError: NaN or infinity.
    """
    text = json.dumps(obj, indent=indent, sort_keys=sort_keys, allow_nan=False, default=_json_default, ensure_ascii=False)
    return atomic_write_text(path, text + "\n")


def _failed(exc: BaseException) -> bool:
    """Whether an exception leaving a command means the command failed (``SystemExit(0)`` is a success)."""
    if isinstance(exc, SystemExit):
        return exc.code not in (None, 0)
    return True


@contextmanager
def created_dir_cleanup(path: str | os.PathLike[str], *, keep_if_any: Sequence[str] = ()) -> Iterator[Path]:
    """Remove the folder ``path`` again if the ``with`` block fails and the folder did not exist before it.

    On entry the context records whether ``path`` exists and which of its parents are missing. If the
    block raises (any exception, ``KeyboardInterrupt``, or ``SystemExit`` with a non-zero code) and
    ``path`` did not exist on entry, everything under it was written by the block: ``path`` is
    removed, then the parents the block created, each only if it is empty. A folder (or file) that
    existed on entry is never touched, whatever the block wrote into it.

    Resumable commands pass ``keep_if_any``: if a file under ``path`` matches one of these glob
    patterns (relative to ``path``, e.g. ``"checkpoints/*.json"``), the folder is kept so that a rerun
    resumes from it.

    Args:
        path: the output folder a command is about to create (it may not exist yet).
        keep_if_any: glob patterns of finished, resumable work that must survive a failure.

    Yields:
        ``path`` as a :class:`~pathlib.Path`.

    Raises:
        Whatever the ``with`` block raises, unchanged, after the clean-up.

    Example:
        >>> import tempfile, pathlib
        >>> out = pathlib.Path(tempfile.mkdtemp()) / "run"
        >>> try:
        ...     with created_dir_cleanup(out):
        ...         out.mkdir()
        ...         raise ValueError("bad option")
        ... except ValueError:
        ...     pass
        >>> out.exists()
        False
    """
    dest = Path(path)
    existed = os.path.lexists(dest)
    missing_parents: list[Path] = []
    parent = dest.absolute().parent
    while not os.path.lexists(parent) and parent != parent.parent:
        missing_parents.append(parent)  # deepest first
        parent = parent.parent
    try:
        yield dest
    except BaseException as exc:
        if not existed and _failed(exc):
            _remove_created(dest, missing_parents, keep_if_any)
        raise


def _remove_created(dest: Path, missing_parents: list[Path], keep_if_any: Sequence[str]) -> None:
    """The clean-up of :func:`created_dir_cleanup`; never raises (the block's own error matters more)."""
    try:
        if dest.is_dir() and not dest.is_symlink():
            kept = next((p for pattern in keep_if_any for p in dest.glob(pattern) if p.is_file()), None)
            if kept is not None:
                logger.info("kept %s after the failure: it holds resumable work (%s); rerun to continue", dest, kept)
                return
            shutil.rmtree(dest)
            logger.debug("removed %s, created by the run that failed", dest)
        elif os.path.lexists(dest):
            dest.unlink()
        for p in missing_parents:
            p.rmdir()  # only empty folders; stops at the first that holds something else
    except OSError:
        pass


def is_temp_file(path: str | os.PathLike[str]) -> bool:
    """Whether ``path`` is named like a temporary file of :func:`atomic_write`."""
    return bool(_TEMP_RE.match(Path(path).name))


def remove_stale_temps(root: str | os.PathLike[str], *, min_age_s: float = 60.0) -> list[Path]:
    """Delete temporary files left by killed writers under ``root`` (recursively).

    Only files at least ``min_age_s`` old are removed, so a writer that is still running keeps its
    temporary file. Returns the removed paths.
    """
    removed: list[Path] = []
    now = time.time()
    for dirpath, _dirs, files in os.walk(root):
        for name in files:
            if not _TEMP_RE.match(name):
                continue
            p = Path(dirpath) / name
            try:
                if now - p.stat().st_mtime >= min_age_s:
                    p.unlink()
                    removed.append(p)
            except FileNotFoundError:
                continue
    if removed:
        logger.info("removed %d stale temporary file(s) under %s", len(removed), root)
    return removed


def file_sha256(path: str | os.PathLike[str]) -> str:
    """Hex sha256 of a file's bytes (read in 1 MiB chunks), e.g. to check a written or shipped file."""
    h = hashlib.sha256()
    with open(path, "rb") as f:
        for chunk in iter(lambda: f.read(1 << 20), b""):
            h.update(chunk)
    return h.hexdigest()

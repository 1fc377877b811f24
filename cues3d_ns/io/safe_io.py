"""Every file this project writes that a user keeps goes through here: complete or not there, never half-written.

A run is an hour of GPU; the files that hold it (checkpoints, label PNGs, npz/json summaries, PLY exports, the
converters' transforms.json) must survive a kill, a crash or a full disk at any instant. The recipe is the usual
one: write into a temporary file *in the same folder* (same filesystem, so the rename is atomic), flush and
``fsync`` it, ``os.replace`` it over the destination, ``fsync`` the folder. A writer that reports failure by its
return value (``cv2.imwrite`` returns False on a full disk or an unknown extension) raises instead of passing
silently. Readers either see the old file or the new one.

``os.replace`` replaces a symlink at the destination by the new file; it never writes *through* it, so a linked
source (e.g. masks symlinked into a scene) is never overwritten.

Checkpoints: nerfstudio keeps only the latest, so a half-written one is the whole run lost. ``save_torch`` writes
them atomically; ``latest_loadable_checkpoint`` skips one that does not load (truncated by an older,
non-atomic writer), warning with its name, and falls back to the previous one; ``edit_checkpoint`` is the one way
our commands (vote, query) change a checkpoint. torch is imported lazily (the rest of this module is stdlib +
numpy, usable from pure code).
"""

from __future__ import annotations

import contextlib
import errno
import json
import logging
import os
import re
import shutil
import tempfile
from pathlib import Path
from typing import Any, Callable, Dict, Iterator, List, Optional, Sequence, Tuple, Union

import numpy as np

from cues3d_ns.io import layout
from cues3d_ns.io.label_io import LabelDataError

LOGGER = logging.getLogger(__name__)

TMP_MARK = ".tmp-"
"""Part of every temporary file name (``.<name>.tmp-XXXX<suffix>``), so a leftover one is recognisable."""
BACKUP_SUFFIX = ".bak"
"""A replaced user file (transforms.json) is first copied to ``<name>.bak`` (once: it keeps the original)."""
CHECKPOINT_RE = re.compile(r"^step-(\d+)\.ckpt$")
"""nerfstudio's checkpoint file names (``step-000030000.ckpt``)."""

PathLike = Union[str, os.PathLike]


class WriteError(OSError):
    """A file could not be written (the writer failed or reported failure); the destination is unchanged."""


class OutputRefused(LabelDataError):
    """An output would overwrite the user's input (reported in one line, without a traceback)."""


# ---------------------------------------------------------------------------------------------------- core
def _fsync_dir(folder: Path) -> None:
    # The rename itself is only durable once the folder's entry is on disk (POSIX); not possible everywhere.
    try:
        fd = os.open(str(folder), os.O_RDONLY)
    except OSError:
        return
    try:
        os.fsync(fd)
    except OSError:
        pass
    finally:
        os.close(fd)


def _fsync_file(path: Path) -> None:
    with open(path, "rb") as f:
        os.fsync(f.fileno())


def _umask() -> int:
    mask = os.umask(0)
    os.umask(mask)
    return mask


_UMASK = _umask()


def _temp_path(path: Path, tmp_dir: Optional[Path]) -> Path:
    # The temporary name keeps the destination's suffix: cv2.imwrite picks the format from it, np.savez appends
    # ".npz" to names without it. A leading dot keeps it out of globs like "*.png".
    folder = tmp_dir if tmp_dir is not None else path.parent
    fd, name = tempfile.mkstemp(prefix=f".{path.stem}{TMP_MARK}", suffix=path.suffix or ".tmp", dir=str(folder))
    # mkstemp creates 0600; the result should have the permissions a plain open() would give (or the old file's).
    try:
        mode = path.stat().st_mode & 0o777 if path.is_file() and not path.is_symlink() else 0o666 & ~_UMASK
        os.fchmod(fd, mode)
    finally:
        os.close(fd)
    return Path(name)


def atomic_write(path: PathLike, write: Callable[[Path], Any], what: str = "file",
                 tmp_dir: Optional[PathLike] = None) -> Path:
    """Write ``path`` atomically: ``write(tmp)`` fills a temporary file, which then replaces ``path``.

    Args:
        path: the destination; its folder is created if missing.
        write: called with the temporary file's path; may return False (``cv2.imwrite``'s way of failing).
        what: what is written, for error messages (e.g. "checkpoint").
        tmp_dir: puts the temporary file elsewhere on the same filesystem (default: ``path``'s folder; see
            ``save_torch`` for why checkpoints need another one); on another filesystem the write is retried
            beside ``path``.

    Returns:
        ``path``.

    Raises:
        WriteError: naming ``path``, when ``path`` is a folder, ``write`` raises or returns False, or nothing was
            written; the temporary file is removed and ``path`` is then unchanged.
    """
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    if path.is_dir() and not path.is_symlink():
        raise WriteError(errno.EISDIR, f"{path}: is a folder, cannot write the {what} there")
    tmp_folder = Path(tmp_dir) if tmp_dir is not None else None
    if tmp_folder is not None:
        tmp_folder.mkdir(parents=True, exist_ok=True)
    tmp = _temp_path(path, tmp_folder)
    try:
        try:
            ok = write(tmp)
        except WriteError:
            raise
        except Exception as err:
            reason = " ".join(str(err).split())  # one line (OpenCV's messages span several)
            raise WriteError(getattr(err, "errno", None) or errno.EIO,
                             f"{path}: could not write the {what} ({type(err).__name__}: {reason})") from err
        if ok is False:
            raise WriteError(errno.EIO, f"{path}: could not write the {what} (the writer reported failure: "
                                        "full disk, no permission, or an unsupported file extension)")
        if not tmp.is_file():
            raise WriteError(errno.EIO, f"{path}: could not write the {what} (nothing was written)")
        _fsync_file(tmp)
        try:
            os.replace(tmp, path)
        except OSError as err:
            if err.errno != errno.EXDEV:  # tmp_dir on another filesystem: retry beside the destination
                raise
            if tmp_folder is None:
                raise
            return atomic_write(path, write, what)
        _fsync_dir(path.parent)
    finally:
        with contextlib.suppress(FileNotFoundError):
            tmp.unlink()
    return path


@contextlib.contextmanager
def atomic_open(path: PathLike, mode: str = "wb", what: str = "file", **kwargs) -> Iterator[Any]:
    """``with atomic_open(p, "w") as f: ...`` — a file object whose content replaces ``p`` only on success."""
    if "w" not in mode and "x" not in mode:
        raise ValueError("atomic_open is for writing")
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = _temp_path(path, None)
    try:
        with open(tmp, mode.replace("x", "w"), **kwargs) as f:
            yield f
            f.flush()
            os.fsync(f.fileno())
        os.replace(tmp, path)
        _fsync_dir(path.parent)
    except OSError as err:
        if isinstance(err, WriteError):
            raise
        raise WriteError(err.errno or errno.EIO, f"{path}: could not write the {what} ({err})") from err
    finally:
        with contextlib.suppress(FileNotFoundError):
            tmp.unlink()


# ---------------------------------------------------------------------------------------------------- writers
def write_bytes(path: PathLike, data: bytes, what: str = "file") -> Path:
    with atomic_open(path, "wb", what) as f:
        f.write(data)
    return Path(path)


def write_text(path: PathLike, text: str, what: str = "file") -> Path:
    with atomic_open(path, "w", what, encoding="utf-8") as f:
        f.write(text)
    return Path(path)


def write_json(path: PathLike, obj: Any, what: str = "JSON file", indent: Optional[int] = 2, **kwargs) -> Path:
    # Serialise first: an unserialisable object must not leave anything behind.
    return write_text(path, json.dumps(obj, indent=indent, **kwargs), what)


def write_image(path: PathLike, image: np.ndarray, params: Optional[Sequence[int]] = None,
                what: str = "image") -> Path:
    """``cv2.imwrite`` atomically, raising on its False return (full disk, bad extension, bad dtype)."""
    import cv2

    image = np.ascontiguousarray(image)
    return atomic_write(path, lambda tmp: bool(cv2.imwrite(str(tmp), image, list(params or []))), what)


def save_npz(path: PathLike, compressed: bool = True, what: str = "npz file", **arrays: Any) -> Path:
    path = Path(path)
    if path.suffix != ".npz":
        raise ValueError(f"{path}: an npz file name must end in .npz")
    save = np.savez_compressed if compressed else np.savez

    def write(tmp: Path) -> None:
        with open(tmp, "wb") as f:  # a file object: numpy must not append another ".npz"
            save(f, **arrays)

    return atomic_write(path, write, what)


def save_text_array(path: PathLike, array: np.ndarray, fmt: str = "%d", what: str = "text file") -> Path:
    with atomic_open(path, "w", what) as f:
        np.savetxt(f, array, fmt=fmt)
    return Path(path)


def backup_once(path: PathLike) -> Optional[Path]:
    """Copy ``path`` to ``path.bak`` before it is replaced, unless a ``.bak`` exists (it holds the original).

    Args:
        path: the file about to be replaced.

    Returns:
        The backup's path (None when ``path`` does not exist).
    """
    path = Path(path)
    if not path.exists():
        return None
    backup = path.with_name(path.name + BACKUP_SUFFIX)
    if not backup.exists():
        atomic_write(backup, lambda tmp: shutil.copy2(path, tmp), "backup")
    return backup


def replace_user_file(path: PathLike, text: str, what: str = "file") -> Optional[Path]:
    """Rewrite a file the user gave (e.g. transforms.json): ``.bak`` of the original first, then atomically.

    Args:
        path: the file to rewrite.
        text: its new content (written as UTF-8).
        what: what the file is, for error messages.

    Returns:
        The backup's path (None when there was nothing to back up).
    """
    path = Path(path)
    backup = backup_once(path)
    write_text(path, text, what)
    return backup


# ---------------------------------------------------------------------------------------------------- outputs vs inputs
def is_within(path: PathLike, folder: PathLike) -> bool:
    """True when ``path`` is ``folder`` or inside it (after resolving symlinks and ``..``)."""
    p, f = Path(path).resolve(), Path(folder).resolve()
    return p == f or f in p.parents


def check_output_not_input(output: PathLike, inputs: Sequence[Tuple[PathLike, str]]) -> None:
    """Refuse an output folder that is, or lies inside, one of the ``(folder, description)`` inputs."""
    for folder, description in inputs:
        if folder is not None and Path(folder).exists() and is_within(output, folder):
            raise OutputRefused(f"{output}: is inside {description} {folder}; outputs never overwrite inputs, "
                                "choose another folder")


# ---------------------------------------------------------------------------------------------------- checkpoints
def save_torch(path: PathLike, obj: Any, what: str = "checkpoint") -> Path:
    """``torch.save`` atomically.

    The temporary file goes into the *parent* of the checkpoint folder: nerfstudio lists ``nerfstudio_models/``
    and parses every name in it as ``step-N.ckpt`` (``eval_setup``, ``Trainer._load_checkpoint``), so a temporary
    file left there by a kill would break ns-viewer / ns-render / resume. Same filesystem, so still atomic.
    Temporaries of this checkpoint left there by a killed earlier write are removed.

    Args:
        path: the checkpoint file, e.g. ``.../nerfstudio_models/step-000029999.ckpt``.
        obj: what ``torch.save`` writes.
        what: what is written, for error messages.

    Returns:
        ``path``.
    """
    import torch

    path = Path(path)
    atomic_write(path, lambda tmp: torch.save(obj, tmp), what, tmp_dir=path.parent.parent)
    # A killed earlier write of this checkpoint left its (checkpoint-sized) temporary: it is garbage now.
    for stale in leftover_temporaries(path.parent.parent):
        if stale.name.startswith(f".{path.stem}{TMP_MARK}") and stale.suffix == path.suffix:
            stale.unlink(missing_ok=True)
    return path


def checkpoint_paths(folder: PathLike) -> List[Path]:
    """The ``step-N.ckpt`` files of a checkpoint folder, oldest step first (anything else is ignored)."""
    folder = Path(folder)
    if not folder.is_dir():
        return []
    found = [(int(m.group(1)), folder / name) for name in os.listdir(folder)
             if (m := CHECKPOINT_RE.match(name)) and (folder / name).is_file()]
    return [p for _, p in sorted(found)]


def checkpoint_step(path: PathLike) -> int:
    m = CHECKPOINT_RE.match(Path(path).name)
    if m is None:
        raise ValueError(f"{path}: not a step-N.ckpt checkpoint name")
    return int(m.group(1))


def load_torch(path: PathLike, map_location: str = "cpu") -> Dict[str, Any]:
    import torch

    return torch.load(Path(path), map_location=map_location)


def latest_loadable_checkpoint(folder: PathLike, warn: Optional[Callable[[str], None]] = None,
                               map_location: str = "cpu") -> Tuple[Path, Dict[str, Any]]:
    """The newest checkpoint of ``folder`` that loads, and its state.

    A checkpoint that does not load (truncated: a kill or a full disk during a non-atomic save), or has no
    ``pipeline`` entry, is skipped with ``warn("... <file> ...")`` and the previous one is tried.

    Args:
        folder: the checkpoint folder (``nerfstudio_models/``) with ``step-N.ckpt`` files.
        warn: called with a message for every skipped checkpoint (default: the module logger's warning).
        map_location: ``torch.load``'s device mapping.

    Returns:
        (path, state) of the newest loadable checkpoint.

    Raises:
        FileNotFoundError: naming the folder, when it has no checkpoint or none of them loads.
    """
    warn = warn or LOGGER.warning
    paths = checkpoint_paths(folder)
    if not paths:
        raise FileNotFoundError(errno.ENOENT, f"{folder}: no step-N.ckpt checkpoint in this folder")
    for path in reversed(paths):
        try:
            state = load_torch(path, map_location)
        except Exception as err:  # truncated zip, unpickling error, ...: all mean "not usable"
            reason = str(err).splitlines()[0] if str(err) else type(err).__name__
            warn(f"{path}: checkpoint does not load ({reason[:160]}); skipping it and using the previous one")
            continue
        if not isinstance(state, dict) or "pipeline" not in state:
            warn(f"{path}: not a nerfstudio checkpoint (no 'pipeline'); skipping it and using the previous one")
            continue
        return path, state
    raise FileNotFoundError(errno.ENOENT, f"{folder}: none of its {len(paths)} checkpoints loads "
                                          f"({', '.join(p.name for p in paths)})")


def edit_checkpoint(path: PathLike, pipeline_entries: Dict[str, Any]) -> Path:
    """Set ``state["pipeline"][key] = value`` in the checkpoint ``path``, atomically.

    The one way our commands change a trained run's checkpoint (``cues3d vote`` stores its classes, ``cues3d
    query`` its instance features): a kill or a full disk at any moment leaves the previous content intact.

    Args:
        path: the checkpoint file.
        pipeline_entries: key → value pairs to set in its ``pipeline`` state.

    Returns:
        ``path``.

    Raises:
        WriteError: naming the file, when it does not load.
    """
    path = Path(path)
    try:
        state = load_torch(path)
    except Exception as err:
        reason = (str(err).splitlines() or [type(err).__name__])[0]
        raise WriteError(errno.EIO, f"{path}: checkpoint does not load ({reason[:160]}); not edited") from None
    state["pipeline"].update(pipeline_entries)
    return save_torch(path, state)


def leftover_temporaries(folder: PathLike) -> List[Path]:
    """Temporary files a killed writer left behind in ``folder`` (safe to delete: never a finished file)."""
    folder = Path(folder)
    if not folder.is_dir():
        return []
    return sorted(p for p in folder.iterdir() if p.name.startswith(".") and TMP_MARK in p.name and p.is_file())


def checkpoint_is_complete(path: PathLike) -> bool:
    """Cheap test that a checkpoint was written to the end: torch.save writes a zip whose central directory comes
    last, so a truncated file has none (reading it takes milliseconds, not a full load).

    Args:
        path: the checkpoint file; a missing or unreadable file is not complete.
    """
    import zipfile

    try:
        with zipfile.ZipFile(Path(path)) as z:
            return any(name.endswith("data.pkl") for name in z.namelist())
    except (OSError, zipfile.BadZipFile, ValueError):
        return False


def latest_complete_checkpoint(folder: PathLike, warn: Optional[Callable[[str], None]] = None) -> Optional[Path]:
    """The newest ``step-N.ckpt`` of ``folder`` that :func:`checkpoint_is_complete`, warning for each skipped one."""
    warn = warn or LOGGER.warning
    for path in reversed(checkpoint_paths(folder)):
        if checkpoint_is_complete(path):
            return path
        warn(f"{path}: checkpoint is truncated (not a complete torch zip); skipping it and using the previous one")
    return None


SCENE_INPUT_FOLDERS = layout.SCENE_INPUT_FOLDERS
"""Folders of a scene (next to its transforms.json) that hold user input or ground truth: never written into
by our outputs unless asked (``--into-scene``)."""


def scene_input_folder(path: PathLike) -> Optional[Path]:
    """The scene input folder (``SCENE/gt``, ``SCENE/instances``, ...) that ``path`` is or lies in, else None."""
    p = Path(path).resolve()
    for folder in (p, *p.parents):
        if folder.name in SCENE_INPUT_FOLDERS and (folder.parent / layout.TRANSFORMS_FILE).is_file():
            return folder
    return None


def refuse_scene_inputs(output: PathLike, flag: str) -> None:
    """Refuse an output inside a scene's gt/, instances/, semantics/ or images/ (``flag`` allows it)."""
    folder = scene_input_folder(output)
    if folder is not None:
        raise OutputRefused(f"{output}: is inside the scene's {folder.name}/ ({folder}), which holds your input or "
                            f"ground truth; choose another output folder (or pass {flag})")

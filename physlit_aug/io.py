"""Writing files atomically, with the mode a plain ``open`` gives, and naming why a file failed:
the helpers every part of the package that writes files shares (relighting files, relit test
sets, exported scenes, direction banks), kept at the bottom layer so that each can use them.
"""

from __future__ import annotations

import os
import tempfile
from collections.abc import Callable
from pathlib import Path
from typing import IO

import numpy as np
from PIL import Image

from physlit_aug.image_types import UnreadableImageError


def current_umask() -> int:
    """This process's umask (read from ``/proc`` where it can be, so no other thread ever sees a
    changed umask; otherwise set and restored)."""
    try:
        with open("/proc/self/status", encoding="ascii") as status:
            for line in status:
                if line.startswith("Umask:"):
                    return int(line.split()[1], 8)
    except (OSError, ValueError):
        pass
    mask = os.umask(0o022)
    os.umask(mask)
    return mask


def atomic_write(path: str | Path, write: Callable[[IO[bytes]], object]) -> Path:
    """Write a file through ``write(handle)`` atomically, with the mode a plain ``open`` gives.

    The bytes go to a temporary file in the same folder (created if missing), are flushed and
    fsynced, the file gets mode ``0o666 & ~umask`` (``mkstemp`` creates it 0600, which other
    users of a shared folder cannot read) and is renamed onto ``path`` with ``os.replace``: a
    reader sees the old file or the complete new one, never a part. On any error the temporary
    file is removed and ``path`` is untouched.

    Returns:
        ``path``.
    """
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    handle, temporary = tempfile.mkstemp(dir=path.parent, prefix=f".{path.name}.", suffix=".tmp")
    try:
        with os.fdopen(handle, "wb") as stream:
            write(stream)
            stream.flush()
            os.fsync(stream.fileno())
        os.chmod(temporary, 0o666 & ~current_umask())
        os.replace(temporary, path)
    finally:
        if os.path.exists(temporary):
            os.unlink(temporary)
    return path


def atomic_write_bytes(path: str | Path, data: bytes) -> Path:
    """:func:`atomic_write` of ``data``."""
    return atomic_write(path, lambda stream: stream.write(data))


def save_png_atomic(image: np.ndarray, path: str | Path) -> Path:
    """Write an ``(H,W)``, ``(H,W,1)``, ``(H,W,2)``, ``(H,W,3)`` or ``(H,W,4)`` uint8 or uint16
    array as an 8- or 16-bit PNG (grey, grey + alpha, RGB, RGBA) with :func:`atomic_write`.

    16-bit grey goes through PIL (mode ``I;16``); 16-bit colour through OpenCV, which PIL cannot
    write (16-bit grey + alpha is written as RGBA with three equal channels).
    """
    if image.ndim == 3 and image.shape[2] == 1:
        image = image[:, :, 0]
    if image.dtype == np.uint16 and image.ndim == 3:
        import cv2

        order = [2, 1, 0, 3][:image.shape[2]] if image.shape[2] != 2 else [0, 0, 0, 1]
        ok, encoded = cv2.imencode(".png", np.ascontiguousarray(image[:, :, order]))
        if not ok:
            raise OSError(f"cannot encode a {image.shape} uint16 array as PNG")
        return atomic_write_bytes(path, encoded.tobytes())
    if image.dtype not in (np.uint8, np.uint16):
        raise TypeError(f"save_png_atomic takes uint8 or uint16 pixels, got {image.dtype}")
    picture = Image.fromarray(image)
    return atomic_write(path, lambda stream: picture.save(stream, format="PNG"))


def describe_error(error: BaseException) -> str:
    """One line saying why a file failed (the exception's message, or its type)."""
    if isinstance(error, UnreadableImageError):
        return f"unreadable: {' '.join(error.reason.split())}"
    text = " ".join(str(error).split())
    return text if text else type(error).__name__

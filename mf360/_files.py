"""Reading a dataset's input files (images, scans, labels): regular files of bounded size only.

An image that is a symlink to ``/dev/zero`` would be read without end, a scan that is a FIFO
would block forever, and a 40 GB "scan" would be read into memory. `open_regular` opens the
file without blocking (``O_NONBLOCK``: opening a FIFO with no writer returns at once), checks
the opened file itself (``fstat``, so the check and the read see the same file) is a regular
file no larger than the cap, and only then hands it over.
"""

from __future__ import annotations

import os
import stat
from typing import BinaryIO

MAX_IMAGE_BYTES = 256 << 20  # a 1400 x 1400 fish-eye PNG is ~3 MB; a raw 8K x 8K RGB is 192 MB
MAX_SCAN_BYTES = 1 << 30  # 64M points of 16 bytes; an HDL-64E scan holds ~120k (2 MB)


def _kind(mode: int) -> str:
    if stat.S_ISDIR(mode):
        return "a directory"
    if stat.S_ISFIFO(mode):
        return "a FIFO (named pipe)"
    if stat.S_ISCHR(mode):
        return "a character device"
    if stat.S_ISBLK(mode):
        return "a block device"
    if stat.S_ISSOCK(mode):
        return "a socket"
    return "not a regular file"


def open_regular(
    path: str | os.PathLike[str], max_bytes: int, what: str, error: type[Exception]
) -> tuple[BinaryIO, int]:
    """Open `path` for reading once it is known to be a regular file of at most `max_bytes`.

    Args:
        path: the file (a symlink is followed; its target must be a regular file).
        max_bytes: the largest size accepted.
        what: what the file is, for the message ("image", "scan").
        error: the exception type raised (the caller's, e.g. ImageError).
    Returns:
        (the open binary file, its size in bytes); the caller closes it.
    Raises:
        error: missing, unreadable, not a regular file, or larger than `max_bytes`.
    """
    try:
        fd = os.open(path, os.O_RDONLY | os.O_NONBLOCK | getattr(os, "O_CLOEXEC", 0))
    except OSError as err:
        raise error(f"{os.fspath(path)}: cannot read the {what}: {err.strerror or err}") from None
    try:
        info = os.fstat(fd)
        if not stat.S_ISREG(info.st_mode):
            raise error(
                f"{os.fspath(path)}: the {what} is {_kind(info.st_mode)}, not a regular file"
            )
        if info.st_size > max_bytes:
            raise error(
                f"{os.fspath(path)}: the {what} is {info.st_size:,} bytes, over the limit of "
                f"{max_bytes:,} bytes"
            )
    except BaseException:
        os.close(fd)
        raise
    return os.fdopen(fd, "rb"), info.st_size


def read_regular(
    path: str | os.PathLike[str], max_bytes: int, what: str, error: type[Exception]
) -> bytes:
    """The bytes of `path` (`open_regular`'s checks first); a file that grows past its size
    while read is refused too."""
    fh, size = open_regular(path, max_bytes, what, error)
    with fh:
        data = fh.read(size + 1)
    if len(data) > size:
        raise error(f"{os.fspath(path)}: the {what} grew while it was read")
    return data

"""Reading a file a user names (a config, a show, a BVH take, a map), whole but bounded.

``Path.read_bytes`` on ``/dev/zero`` reads until memory runs out (a ``MemoryError`` traceback after seconds
of swapping), and on a FIFO it waits for a writer forever. A file this program reads whole is a regular
file of at most a stated size, so :func:`read_regular` opens without blocking (``O_NONBLOCK``: opening a
FIFO does not wait), checks what it opened (``fstat``: no race with a file swapped in between), and reads
at most one byte past the limit (a file growing as it is read is caught too).
"""

from __future__ import annotations

import os
import stat

__all__ = ["NotRegularFile", "read_regular", "MAX_CONFIG_BYTES"]
#: the largest config or show file read (a config is a few kB; a show with many performers tens of kB)
MAX_CONFIG_BYTES = 16 << 20


class NotRegularFile(ValueError):
    """The file is not a regular file (a device, a FIFO, a socket, a folder), or is larger than allowed.
    The message says which, without the path (the caller names the file as its own message needs)."""


def read_regular(path: str | os.PathLike[str], limit: int) -> bytes:
    """The bytes of ``path``, a regular file of at most ``limit`` bytes. Raises :class:`OSError` for what the
    file system refuses (no such file, no permission) and :class:`NotRegularFile` otherwise."""
    fd = os.open(path, os.O_RDONLY | os.O_NONBLOCK | os.O_CLOEXEC)
    try:
        st = os.fstat(fd)
        if stat.S_ISDIR(st.st_mode):
            raise IsADirectoryError(21, "Is a directory", os.fspath(path))
        if not stat.S_ISREG(st.st_mode):
            raise NotRegularFile("it is not a regular file (a device, a pipe or a socket)")
        if st.st_size > limit:
            raise NotRegularFile(f"it is {st.st_size} bytes, more than the {limit} it may be")
        with os.fdopen(os.dup(fd), "rb") as f:
            data = f.read(limit + 1)
    finally:
        os.close(fd)
    if len(data) > limit:
        raise NotRegularFile(f"it is more than the {limit} bytes it may be")
    return data


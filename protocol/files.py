"""Reading the small text files a user names (keys, credentials, users, scenarios,
configs, study and channel files) without trusting what the path is.

``Path.read_text`` blocks for ever on a FIFO with no writer and reads a device such as
/dev/zero until memory runs out. :func:`read_text_file` opens without blocking, takes
only a regular file, and reads at most ``limit`` bytes; what it refuses is an
``OSError`` whose ``strerror`` says why, so a caller's ``cannot read it (...)`` message
covers it as it covers a missing file.
"""

from __future__ import annotations

import errno
import os
import stat
from pathlib import Path

__all__ = ["MAX_INPUT_BYTES", "read_text_file"]

#: The largest input file read (64 MiB): far above any scenario, config.json or key
#: file of a 5000-robot swarm (a keys file for all 5000 robots is ~0.4 MB).
MAX_INPUT_BYTES = 64 << 20


def read_text_file(
    path: str | os.PathLike[str],
    *,
    limit: int = MAX_INPUT_BYTES,
    encoding: str = "utf-8",
    errors: str = "strict",
) -> str:
    """The text of the regular file ``path``, at most ``limit`` bytes.

    OSError (``strerror`` "not a regular file" or "larger than N bytes") for anything
    else, as for a file that cannot be opened; UnicodeDecodeError for bytes that are not
    ``encoding`` (with ``errors="strict"``).
    """
    fd = os.open(Path(path), os.O_RDONLY | os.O_NONBLOCK | getattr(os, "O_CLOEXEC", 0))
    with os.fdopen(fd, "rb") as fh:
        kind = os.fstat(fd).st_mode
        if not stat.S_ISREG(kind):
            raise OSError(errno.EINVAL, "not a regular file", str(path))
        data = fh.read(limit + 1)
    if len(data) > limit:
        raise OSError(errno.EFBIG, f"larger than {limit} bytes", str(path))
    return data.decode(encoding, errors)

"""Opening ROS 1 / ROS 2 bags with rosbags, with every failure on a user's file in one error.

rosbags reports a bad file in many ways (its own reader errors, a UnicodeDecodeError from a
garbage metadata file, struct and EOF errors from a truncated one); `open_bag` turns all of
them into `BagError` naming the bag, so the console prints one line instead of a traceback.
"""

from __future__ import annotations

import struct
from collections.abc import Iterator
from contextlib import contextmanager
from pathlib import Path
from typing import Any


class BagError(ValueError):
    """A bag that cannot be read; the message names it."""


# What rosbags lets through on corrupt input besides its own exception classes.
_DECODE_ERRORS = (UnicodeDecodeError, struct.error, EOFError, KeyError, IndexError)


def _is_bag_failure(e: BaseException) -> bool:
    return type(e).__module__.startswith("rosbags") or isinstance(e, _DECODE_ERRORS)


@contextmanager
def open_bag(path: str | Path) -> Iterator[Any]:
    """An open rosbags `AnyReader` on `path` (a ROS 1 .bag file or a ROS 2 bag folder).
    Failures of rosbags while opening or reading it raise BagError with the path."""
    from rosbags.highlevel import AnyReader
    from rosbags.typesys import Stores, get_typestore

    path = Path(path)
    if not path.exists():
        raise FileNotFoundError(f"bag {path} does not exist")
    try:
        # ROS 1 bags carry their message definitions; older ROS 2 bags need a default store.
        reader = AnyReader([path], default_typestore=get_typestore(Stores.ROS2_HUMBLE))
        reader.open()
    except Exception as e:
        if not _is_bag_failure(e) and not isinstance(e, OSError):
            raise
        raise BagError(f"bag {path} cannot be read: {_cause(e)}") from e
    try:
        yield reader
    except Exception as e:
        if not _is_bag_failure(e):
            raise
        raise BagError(f"bag {path} is corrupt: {_cause(e)}") from e
    finally:
        reader.close()


def _cause(e: BaseException) -> str:
    text = str(e).splitlines()[0] if str(e) else ""
    return f"{type(e).__name__}: {text}" if text else type(e).__name__

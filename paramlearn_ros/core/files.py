"""Files written so that a crash at any moment leaves the old one or the new one, whole."""

import os
import tempfile
from pathlib import Path


def replace_atomically(path, write, suffix=''):
    """Make ``path`` the file that ``write(temporary)`` writes at a temporary path beside it
    (ending in ``suffix``): written, fsynced, then renamed over ``path`` (os.replace); on
    any failure the temporary file is removed and ``path`` is as it was."""
    target = Path(path)
    target.parent.mkdir(parents=True, exist_ok=True)
    handle, temporary = tempfile.mkstemp(dir=target.parent, prefix='.' + target.name,
                                         suffix=suffix)
    os.close(handle)
    try:
        write(temporary)
        with open(temporary, 'rb') as stream:
            os.fsync(stream.fileno())
        os.replace(temporary, target)
    finally:
        if os.path.exists(temporary):
            os.remove(temporary)

"""Process helpers shared by the tests of child processes (the front-end's, the log writer's)."""

from __future__ import annotations

import os


def gone(pid: int) -> bool:
    """No such process (exited and reaped: not even a zombie)."""
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return True
    return False

"""What every command module shares: the help of ``--json`` / ``--quiet`` and the one JSON document on stdout.

Module-level names, so that the commands' annotations (strings, ``from __future__ import annotations``) resolve.
"""

from __future__ import annotations

import json
import sys
from typing import Any

QUIET_HELP = "Print nothing but errors (with --json: only the JSON document)."
JSON_HELP = "Print the result as one JSON document on stdout (progress and warnings go to stderr)."


def echo_json(obj: Any) -> None:
    """The one JSON document of a ``--json`` command, on stdout (values JSON does not know as strings)."""
    sys.stdout.write(json.dumps(obj, indent=2, default=str) + "\n")
    sys.stdout.flush()


__all__ = ["JSON_HELP", "QUIET_HELP", "echo_json"]

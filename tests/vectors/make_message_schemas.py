"""Regenerate tests/vectors/message_schemas.json from services/common/messages.py.

A change to a bus message changes what every other client on the robot's network reads:
the test pins the schemas, and regenerating this file is the deliberate act of changing
one (``python tests/vectors/make_message_schemas.py``).
"""

from __future__ import annotations

import json
import sys
from pathlib import Path
from typing import Any

sys.path.insert(0, str(Path(__file__).resolve().parents[2]))

import msgspec

from services.common import messages

OUT = Path(__file__).with_name("message_schemas.json")


def message_types() -> list[type[messages.Message]]:
    """Every concrete bus message (the bases Message and Traced excluded)."""
    found = [
        v
        for v in vars(messages).values()
        if isinstance(v, type)
        and issubclass(v, messages.Message)
        and v not in (messages.Message, messages.Traced)
    ]
    return sorted(found, key=lambda t: t.__name__)


def schemas() -> dict[str, Any]:
    return {t.__name__: msgspec.json.schema(t) for t in message_types()}


if __name__ == "__main__":
    OUT.write_text(json.dumps(schemas(), indent=1, sort_keys=True) + "\n")
    print(f"wrote {OUT}")

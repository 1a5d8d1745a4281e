"""Settings dataclasses read from a parameter dict: one rule for every ``from_dict``.

A node's parameters (or one ``config/params.yaml`` section) hold more names than any one
settings class takes; each class keeps the entries that name one of its fields.
"""

from __future__ import annotations

import dataclasses
from typing import Mapping


def known_fields(cls, values: Mapping) -> dict:
    """The entries of ``values`` that name a field of dataclass ``cls``; the rest ignored."""
    names = {f.name for f in dataclasses.fields(cls)}
    return {k: v for k, v in values.items() if k in names}

"""Field-by-field comparison of two config dicts (a ``TrainConfig.to_dict()``, a ``config.json``,
the config a checkpoint was saved with). JAX-free."""

from __future__ import annotations

import json
from collections.abc import Collection, Mapping
from typing import Any


def field_diff(
    old: Mapping[str, Any], new: Mapping[str, Any], ignore: Collection[str] = (), prefix: str = ""
) -> list[str]:
    """The fields (dotted, sorted) in which two config dicts differ, as ``key: old -> new``;
    top-level fields named in ``ignore`` are left out. A field one side lacks reads ``<absent>``."""
    out = []
    for key in sorted(set(old) | set(new)):
        if key in ignore and not prefix:
            continue
        a, b = old.get(key, "<absent>"), new.get(key, "<absent>")
        if isinstance(a, Mapping) and isinstance(b, Mapping):
            out += field_diff(a, b, (), f"{prefix}{key}.")
        elif json.dumps(a, sort_keys=True) != json.dumps(b, sort_keys=True):
            out.append(f"{prefix}{key}: {json.dumps(a)} -> {json.dumps(b)}")
    return out

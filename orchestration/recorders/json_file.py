"""JSON documents of a run (``metrics.json``), written atomically: a reader never sees half a document."""

from __future__ import annotations

import json
import math
import os
from pathlib import Path
from typing import Any

__all__ = ["write_json_atomic", "json_text"]


def write_json_atomic(path: str | Path, document: Any) -> None:
    """Write JSON to ``path`` via a temporary file and a rename (never a partial document)."""
    path = Path(path)
    tmp = path.with_name(f".{path.name}.tmp")
    with open(tmp, "w", encoding="utf-8") as f:
        f.write(json_text(document, indent=2))
        f.write("\n")
        f.flush()
        os.fsync(f.fileno())
    os.replace(tmp, path)


def json_text(document: Any, **dumps: Any) -> str:
    """Strict JSON of ``document``: NaN and infinities as null, NumPy scalars as numbers, paths as text."""
    return json.dumps(_finite(document), allow_nan=False, default=_jsonable, **dumps)


def _finite(value: Any) -> Any:
    """JSON has no NaN or infinity: write them as null (a diverged run's sums, say)."""
    if isinstance(value, float):
        return value if math.isfinite(value) else None
    if isinstance(value, dict):
        return {k: _finite(v) for k, v in value.items()}
    if isinstance(value, (list, tuple)):
        return [_finite(v) for v in value]
    return value


def _jsonable(value: Any) -> Any:
    if hasattr(value, "item"):
        return value.item()
    if isinstance(value, Path):
        return str(value)
    raise TypeError(f"{type(value).__name__} is not JSON serializable")

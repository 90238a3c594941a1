"""The benchmarks' summary of a sample of durations, on the project's one percentile."""

from __future__ import annotations

import json
import math
import statistics
from collections.abc import Sequence
from pathlib import Path
from typing import Any

from services.stats import percentile


def summary_ms(values: Sequence[float]) -> dict[str, float]:
    """Count, p50, p99, mean and max of durations given in seconds, in milliseconds (NaN for none)."""
    if not values:
        return {"n": 0, "p50_ms": math.nan, "p99_ms": math.nan, "mean_ms": math.nan, "max_ms": math.nan}
    ms = [v * 1000 for v in values]

    def at(q: float) -> float:
        value = percentile(ms, q)
        assert value is not None
        return round(value, 3)

    return {
        "n": len(ms),
        "p50_ms": at(50),
        "p99_ms": at(99),
        "mean_ms": round(statistics.fmean(ms), 3),
        "max_ms": round(max(ms), 3),
    }


def write_json(path: Path, results: dict[str, Any]) -> None:
    """A bench's results as indented JSON at ``path`` (its folder made), and a line saying where."""
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text(json.dumps(results, indent=2))
    print(f"wrote {path}")

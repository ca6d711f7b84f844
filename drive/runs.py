"""Run directories and files: atomic JSON writes, and the provenance every run keeps (versions, git commit)."""

from __future__ import annotations

import csv
import dataclasses
import json
import math
import platform
import subprocess
from importlib import metadata
from pathlib import Path
from typing import Any

import numpy as np

_PACKAGES = ("drive", "highway-env", "gymnasium", "stable-baselines3", "torch", "lerobot", "numpy")


def finite(value: Any) -> Any:
    """JSON has no NaN or infinity: null instead, recursively."""
    if isinstance(value, float) and not math.isfinite(value):
        return None
    if isinstance(value, (list, tuple)):
        return [finite(v) for v in value]
    if isinstance(value, dict):
        return {k: finite(v) for k, v in value.items()}
    return value


def _json_default(value: Any) -> Any:
    if isinstance(value, np.generic):
        return value.item()
    if isinstance(value, Path):
        return str(value)
    raise TypeError(f"cannot write {type(value).__name__} to JSON")


def identity(config: Any, leave_out: tuple[str, ...]) -> dict[str, Any]:
    """A dataclass config as plain JSON data, without the fields that do not change results (workers,
    progress bars...): what a resumed run must share with the run it continues."""
    data = dataclasses.asdict(config)
    for key in leave_out:
        data.pop(key)
    return json.loads(json.dumps(data, default=str))


def differences(saved: dict[str, Any], current: dict[str, Any], prefix: str = "") -> str:
    """The settings in which a saved run and the current config differ (nested ones dotted), for one line
    of an error message."""
    missing = object()
    parts = []
    for key in sorted(set(saved) | set(current)):
        old, new = saved.get(key, missing), current.get(key, missing)
        if old == new:
            continue
        if isinstance(old, dict) and isinstance(new, dict):
            parts.append(differences(old, new, f"{prefix}{key}."))
            continue
        old_text = "unset" if old is missing else json.dumps(old)
        new_text = "unset" if new is missing else json.dumps(new)
        parts.append(f"{prefix}{key} {old_text} there, {new_text} here")
    return "; ".join(parts)


def write_json(path: Path, data: Any) -> None:
    """Write JSON so that a reader sees the old file or the new one, never half of one."""
    partial = path.with_name(path.name + ".partial")
    partial.write_text(json.dumps(finite(data), indent=2, default=_json_default, allow_nan=False) + "\n")
    partial.replace(path)


def write_text(path: Path, text: str) -> None:
    """Write a text file atomically like `write_json`."""
    partial = path.with_name(path.name + ".partial")
    partial.write_text(text)
    partial.replace(path)


def write_csv(path: Path, rows: list[dict[str, Any]]) -> None:
    """Write rows (dicts with the same keys) as CSV, atomically like `write_json`."""
    partial = path.with_name(path.name + ".partial")
    with partial.open("w", newline="") as f:
        writer = csv.DictWriter(f, fieldnames=list(rows[0]))
        writer.writeheader()
        writer.writerows(rows)
    partial.replace(path)


def provenance() -> dict[str, Any]:
    """Package versions, Python, platform and the git commit of the working tree (None outside git)."""
    versions = {}
    for name in _PACKAGES:
        try:
            versions[name] = metadata.version(name)
        except metadata.PackageNotFoundError:
            versions[name] = None
    try:
        commit = subprocess.run(
            ["git", "rev-parse", "HEAD"], capture_output=True, text=True, timeout=10, cwd=Path(__file__).parent
        ).stdout.strip() or None
    except (OSError, subprocess.SubprocessError):
        commit = None
    return {"versions": versions, "python": platform.python_version(), "platform": platform.platform(), "git_commit": commit}

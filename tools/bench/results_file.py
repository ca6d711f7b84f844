"""Where every benchmark writes: a dated section appended to docs/RESULTS.md."""

from __future__ import annotations

import datetime
import os
import platform
from pathlib import Path

RESULTS = Path(__file__).resolve().parents[2] / "docs" / "RESULTS.md"


def heading(title: str) -> str:
    """A section heading naming the date and the machine, which every figure needs beside it."""
    return f"## {title} ({datetime.date.today()}, {platform.node()}, {os.cpu_count()} CPUs)"


def append(lines: list[str]) -> None:
    with RESULTS.open("a") as f:
        f.write("\n" + "\n".join(lines) + "\n")

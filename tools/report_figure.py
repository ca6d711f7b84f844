"""Save one figure of a `drive eval` or `drive pipeline` report.html as a PNG, for README and docs.

    python tools/report_figure.py runs/full/report/report.html --figure "bar charts" --out docs/report-bars.png

Figures are named by their alt text: "bar charts", "distributions", or "LABEL-SEED time series".
"""

from __future__ import annotations

import argparse
import base64
import re
import sys
from pathlib import Path


def main() -> int:
    parser = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    parser.add_argument("report", type=Path, help="report.html")
    parser.add_argument("--figure", default="bar charts", help="the figure's alt text (default: %(default)s)")
    parser.add_argument("--out", type=Path, required=True)
    args = parser.parse_args()
    if not args.report.is_file():
        print(f"error: {args.report} is not a file: pass a report.html", file=sys.stderr)
        return 2
    images = dict(
        re.findall(
            r"<img alt=[\"']([^\"']+)[\"'] src=[\"']data:image/png;base64,([^\"']+)[\"']",
            args.report.read_text(),
        )
    )
    if args.figure not in images:
        print(
            f"error: {args.report} has no figure {args.figure!r}: it has {', '.join(map(repr, images))}",
            file=sys.stderr,
        )
        return 2
    args.out.write_bytes(base64.b64decode(images[args.figure]))
    return 0


if __name__ == "__main__":
    sys.exit(main())

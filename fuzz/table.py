"""Print the fuzzing results table (Markdown) from fuzz/findings/*/stats.json."""

from __future__ import annotations

import json
import sys
from pathlib import Path

FINDINGS = Path(__file__).resolve().parent / "findings"


def table(root: Path = FINDINGS) -> str:
    rows = ["| reader | inputs | refused (our errors) | read | crashes found | kinds |",
            "| --- | ---: | ---: | ---: | ---: | --- |"]
    for stats in sorted(root.glob("*/stats.json")):
        s = json.loads(stats.read_text())
        kinds = "; ".join(f"{k} ({v['count']})" for k, v in s["findings"].items()) or "-"
        rows.append(f"| {s['reader']} | {s['inputs']:,} | {s['refused']:,} | {s['read']:,} | "
                    f"{len(s['findings'])} | {kinds} |")
    return "\n".join(rows) + "\n"


if __name__ == "__main__":
    sys.stdout.write(table(Path(sys.argv[1]) if len(sys.argv) > 1 else FINDINGS))

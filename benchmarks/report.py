"""What every benchmark writes: NAME.json (the rows) and NAME.md (the table), also printed."""

import json
from pathlib import Path


def write_report(out: Path, name: str, rows: list[dict], lines: list[str]) -> None:
    out.mkdir(parents=True, exist_ok=True)
    (out / f"{name}.json").write_text(json.dumps(rows, indent=2))
    (out / f"{name}.md").write_text("\n".join(lines) + "\n")
    print("\n".join(lines))
    print(f"\nwrote {out / f'{name}.md'} and {out / f'{name}.json'}")

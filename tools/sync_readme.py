"""README.md's generated parts, copied from the reports they quote so that they cannot drift.

    python tools/sync_readme.py           # rewrite every block from its report (make readme)
    python tools/sync_readme.py --check   # exit 1 naming the blocks that differ (make test runs it)

A block is the text between

    <!-- include docs/results/bench-latency.md -->
    <!-- /include -->

which becomes the report's text (without its "# " title line), or with PATH#HEADING the
text of that section (its heading line left out, up to the next heading of the same or a
higher level).
"""

from __future__ import annotations

import argparse
import re
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
BLOCK = re.compile(r"(<!-- include (?P<source>[^ ]+) -->\n)(?P<body>.*?)(<!-- /include -->)", re.S)


def section(source: str, root: Path = ROOT) -> str:
    """The text a block quotes: the file `source` (PATH or PATH#HEADING), stripped at both ends."""
    path, _, heading = source.partition("#")
    lines = (root / path).read_text().splitlines()
    if not heading:
        return "\n".join(lines[1:] if lines and lines[0].startswith("# ") else lines).strip()
    for start, line in enumerate(lines):
        match = re.match(r"(#+) (.*)", line)
        if match and match.group(2).strip() == heading:
            level = len(match.group(1))
            end = next((k for k in range(start + 1, len(lines)) if re.match(rf"#{{1,{level}}} ", lines[k])), len(lines))
            return "\n".join(lines[start + 1 : end]).strip()
    raise KeyError(f"{path} has no section {heading!r}")


def synced(text: str, root: Path = ROOT) -> tuple[str, list[str]]:
    """`text` with every block replaced by its source's current text, and the sources that changed."""
    stale = []

    def fill(match: re.Match) -> str:
        body = "\n" + section(match["source"], root) + "\n\n"  # blank lines: the quote is its own markdown block
        if match["body"] != body:
            stale.append(match["source"])
        return match.group(1) + body + match.group(4)

    return BLOCK.sub(fill, text), stale


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument(
        "--check", action="store_true", help="change nothing: exit 1 if a block differs from its report"
    )
    parser.add_argument(
        "--readme", default=str(ROOT / "README.md"), help="the file with the blocks (default: README.md)"
    )
    args = parser.parse_args(argv)
    readme = Path(args.readme)
    try:
        text, stale = synced(readme.read_text())
    except (OSError, KeyError) as error:
        print(f"sync_readme: {error}", file=sys.stderr)
        return 2
    if args.check:
        for source in stale:
            print(
                f"{readme}: the block quoting {source} differs from it (run python tools/sync_readme.py)",
                file=sys.stderr,
            )
        return 1 if stale else 0
    readme.write_text(text)
    print(f"{readme}: {len(stale)} block(s) updated" + (f" ({', '.join(stale)})" if stale else ""))
    return 0


if __name__ == "__main__":
    sys.exit(main())

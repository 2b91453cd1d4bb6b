"""Run every benchmark in bench/ (each writes bench/results/<name>.json and .md).

Usage: python bench/run_all.py [--quick] [--only NAME ...]
Each benchmark is a script with a ``main(argv)``; they run one after another in this process's
interpreter as subprocesses so one failing benchmark does not stop the others.
"""

from __future__ import annotations

import argparse
import subprocess
import sys
from pathlib import Path

HERE = Path(__file__).resolve().parent


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--quick", action="store_true", help="small sizes (smoke run)")
    ap.add_argument("--only", nargs="*", default=None, help="benchmark names to run")
    args = ap.parse_args(argv)
    scripts = sorted(p for p in HERE.glob("*.py") if p.name != Path(__file__).name)
    if args.only:
        scripts = [p for p in scripts if p.stem in set(args.only)]
    failed = []
    for p in scripts:
        cmd = [sys.executable, str(p)] + (["--quick"] if args.quick else [])
        print(f"== {p.stem}: {' '.join(cmd)}", flush=True)
        if subprocess.run(cmd).returncode != 0:
            failed.append(p.stem)
    for md in sorted((HERE / "results").glob("*.md")):
        print(f"\n--- {md.relative_to(HERE.parent)}\n{md.read_text()}")
    if failed:
        print(f"failed: {', '.join(failed)}", file=sys.stderr)
    return 1 if failed else 0


if __name__ == "__main__":
    sys.exit(main())

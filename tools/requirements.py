"""Print the dependencies declared in setup.cfg, one requirement per line.

Usage: ``python tools/requirements.py [--unbounded]``.  ``make test-latest``
installs from this: with the declared ranges (what a user's ``pip install``
resolves today) or, with ``--unbounded``, with every upper bound dropped
(whether the next releases would break us).
"""

from __future__ import annotations

import argparse
import configparser
import re
from pathlib import Path

SETUP_CFG = Path(__file__).resolve().parents[1] / "setup.cfg"
EXTRAS = ("ros", "test", "crosscheck")


def declared() -> list[str]:
    cfg = configparser.ConfigParser()
    cfg.read(SETUP_CFG)
    lines = cfg["options"]["install_requires"].split("\n")
    for extra in EXTRAS:
        lines += cfg["options.extras_require"][extra].split("\n")
    return [line.strip() for line in lines if line.strip()]


def without_upper_bound(requirement: str) -> str:
    return re.sub(r",\s*<[^,]*", "", requirement)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--unbounded", action="store_true", help="drop every upper bound")
    args = parser.parse_args()
    for requirement in declared():
        print(without_upper_bound(requirement) if args.unbounded else requirement)


if __name__ == "__main__":
    main()

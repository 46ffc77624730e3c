"""Give an editable install what ``ros2 run`` looks for: the ament index entry and lib/quad2d.

``pip install -e .`` installs no ``data_files``, so ``ros2 run quad2d <exe>``
would not find the package.  This copies setup.cfg's ``[options.data_files]``
under ``--prefix`` (the venv), as a regular install does, and points each
``lib/quad2d/<exe>`` wrapper at that prefix's Python, so ``ros2 run`` starts
it with the venv's packages whatever ``python3`` is first on PATH.  Then
``AMENT_PREFIX_PATH=<prefix>:$AMENT_PREFIX_PATH ros2 run quad2d mpc`` works.

Usage: ``python tools/install_ros_layout.py --prefix .venv``
"""

from __future__ import annotations

import argparse
import configparser
import os
import shutil
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]


def data_files() -> dict[str, list[str]]:
    """setup.cfg's ``[options.data_files]``: install folder -> source files."""
    cfg = configparser.ConfigParser()
    cfg.read(ROOT / "setup.cfg")
    section = cfg["options.data_files"]
    return {dest: [f.strip() for f in section[dest].split("\n") if f.strip()] for dest in section}


def install(prefix: Path, python: str) -> list[Path]:
    """Copy the data files under ``prefix``; returns the installed paths."""
    written = []
    for dest, sources in data_files().items():
        folder = prefix / dest
        folder.mkdir(parents=True, exist_ok=True)
        for source in sources:
            target = folder / Path(source).name
            text = (ROOT / source).read_bytes()
            if dest.startswith("lib/") and text.startswith(b"#!"):
                # the wrapper runs with this prefix's interpreter, not PATH's python3
                text = f"#!{python}".encode() + text[text.index(b"\n") :]
            target.write_bytes(text)
            shutil.copymode(ROOT / source, target)
            if dest.startswith("lib/"):
                target.chmod(target.stat().st_mode | 0o111)
            written.append(target)
    return written


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--prefix", type=Path, default=Path(sys.prefix))
    parser.add_argument(
        "--python", default=None, help="interpreter of the wrappers (default: <prefix>/bin/python)"
    )
    args = parser.parse_args()
    prefix = args.prefix.absolute()
    python = args.python or os.fspath(prefix / "bin" / "python")
    for path in install(prefix, python):
        print(path)
    return 0


if __name__ == "__main__":
    sys.exit(main())

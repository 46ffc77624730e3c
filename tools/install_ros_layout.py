"""Give an editable install what ``ros2 run`` looks for: the ament index entry and lib/quad2d.

``pip install -e .`` installs no ``data_files``, so ``ros2 run quad2d <exe>``
would not find the package.  This copies setup.cfg's ``[options.data_files]``
under ``--prefix`` (the venv), as a regular install does.  Each
``lib/quad2d/<exe>`` wrapper runs ``<prefix>/bin/quad2d-<exe>``, the console
script pip wrote with the venv's Python, so ``ros2 run`` starts it with the
venv's packages whatever ``python3`` is first on PATH.  Then
``AMENT_PREFIX_PATH=<prefix>:$AMENT_PREFIX_PATH ros2 run quad2d mpc`` works.

Usage: ``python tools/install_ros_layout.py --prefix .venv``
"""

from __future__ import annotations

import argparse
import configparser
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


def install(prefix: Path) -> list[Path]:
    """Copy the data files under ``prefix``; returns the installed paths."""
    written = []
    for dest, sources in data_files().items():
        folder = prefix / dest
        folder.mkdir(parents=True, exist_ok=True)
        for source in sources:
            target = folder / Path(source).name
            target.write_bytes((ROOT / source).read_bytes())
            shutil.copymode(ROOT / source, target)
            if dest.startswith("lib/"):
                target.chmod(target.stat().st_mode | 0o111)
            written.append(target)
    return written


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--prefix", type=Path, default=Path(sys.prefix))
    args = parser.parse_args()
    for path in install(args.prefix.absolute()):
        print(path)
    return 0


if __name__ == "__main__":
    sys.exit(main())

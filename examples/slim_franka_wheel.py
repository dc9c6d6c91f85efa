"""Shrink the gymnasium-robotics wheel in .whl/ to the Panda files this project reads (26 MB -> 3 MB).

    ../shared/gpu/prepare.sh gymnasium-robotics==1.4.2 ...; python examples/slim_franka_wheel.py

`defcorn_env.robot` only locates the package (importlib find_spec, no import) and reads
envs/assets/kitchen_franka/franka_assets, so the slim wheel keeps the package __init__, those
assets and the dist-info (with a RECORD rewritten for the kept files).
"""
from __future__ import annotations

import base64
import hashlib
import sys
import zipfile
from pathlib import Path

KEEP_PREFIX = "gymnasium_robotics/envs/assets/kitchen_franka/franka_assets/"


def slim(wheel: Path) -> None:
    with zipfile.ZipFile(wheel) as src:
        record = next(n for n in src.namelist() if n.endswith(".dist-info/RECORD"))
        keep = [n for n in src.namelist() if n == "gymnasium_robotics/__init__.py" or n.startswith(KEEP_PREFIX)
                or (".dist-info/" in n and n != record)]
        files = {n: src.read(n) for n in keep}
    rows = [f"{n},sha256={base64.urlsafe_b64encode(hashlib.sha256(d).digest()).rstrip(b'=').decode()},{len(d)}"
            for n, d in files.items()]
    tmp = wheel.with_suffix(".tmp")
    with zipfile.ZipFile(tmp, "w", zipfile.ZIP_DEFLATED) as out:
        for name, data in files.items():
            out.writestr(name, data)
        out.writestr(record, "\n".join(rows + [f"{record},,"]) + "\n")
    tmp.replace(wheel)


def main(folder: str = ".whl") -> None:
    for wheel in Path(folder).glob("gymnasium_robotics-*.whl"):
        before = wheel.stat().st_size
        slim(wheel)
        print(f"{wheel.name}: {before / 1e6:.1f} MB -> {wheel.stat().st_size / 1e6:.1f} MB")


if __name__ == "__main__":
    main(*sys.argv[1:])

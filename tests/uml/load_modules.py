"""Load kernel modules in a guest without kmod: finit_module(2) on each .ko, in the order given.

    python load_modules.py MODULE_DIR NAME...   (names as in modprobe: can-raw -> can-raw.ko)
"""

from __future__ import annotations

import ctypes
import os
import sys
from pathlib import Path

SYS_FINIT_MODULE = 313  # x86_64; a user-mode Linux guest uses its host's system call numbers
EEXIST = 17


def load(path: Path) -> None:
    libc = ctypes.CDLL(None, use_errno=True)
    fd = os.open(path, os.O_RDONLY)
    try:
        if libc.syscall(SYS_FINIT_MODULE, fd, b"", 0) != 0 and ctypes.get_errno() != EEXIST:
            raise OSError(ctypes.get_errno(), f"finit_module({path}): {os.strerror(ctypes.get_errno())}")
    finally:
        os.close(fd)


def main(argv: list[str]) -> int:
    root = Path(argv[1])
    for name in argv[2:]:
        matches = sorted(root.rglob(f"{name}.ko"))
        if not matches:
            print(f"module {name} not found under {root}", file=sys.stderr)
            return 1
        load(matches[0])
        print(f"loaded {matches[0].name}")
    return 0


if __name__ == "__main__":
    sys.exit(main(sys.argv))

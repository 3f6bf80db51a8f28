"""Our own C helpers outside the FMUs (the compiled pair loop, the CAN frame core), compiled once per
source and compiler flags into the user's cache folder, atomically (concurrent first uses do not
collide)."""

from __future__ import annotations

import hashlib
import os
import subprocess
import tempfile
from pathlib import Path

from plants.models.catalog import cache_root


def compiled_library(source: Path, cflags: tuple[str, ...], inputs: tuple[Path, ...] = ()) -> Path:
    """The shared library of `source`, built when missing; `inputs`: other files it is built from
    (headers), part of its name's hash."""
    digest = hashlib.sha256(source.read_bytes() + repr(cflags).encode()
                            + b"".join(p.read_bytes() for p in inputs)).hexdigest()[:16]
    target = cache_root() / f"{source.stem}-{digest}.so"
    if not target.exists():
        target.parent.mkdir(parents=True, exist_ok=True)
        fd, partial = tempfile.mkstemp(dir=target.parent, suffix=".so")
        os.close(fd)
        try:
            subprocess.run(["gcc", *cflags, "-shared", str(source), "-o", partial], check=True, capture_output=True,
                           text=True)
            os.replace(partial, target)
        except subprocess.CalledProcessError as exc:
            raise RuntimeError(f"cannot compile {source.name}: {exc.stderr.strip()}") from None
        finally:
            Path(partial).unlink(missing_ok=True)
    return target

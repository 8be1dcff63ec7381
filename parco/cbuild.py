"""Small C sources compiled into cached shared libraries (the IK's NLP functions, the sampler's
decode kernels): where the cache lives, which compiler, the cache key, the atomic build.

A library is named by a hash of everything that shapes it (source, flags, compiler, CPU), so a
cached file always matches what would be built now, and a build appears only by an atomic
rename: concurrent processes never load half a file.
"""
from __future__ import annotations

import hashlib
import os
import shutil
import subprocess
import tempfile
from pathlib import Path


def cache_root() -> Path:
    """``$XDG_CACHE_HOME/parco_bridge``, else ``~/.cache/parco_bridge``."""
    base = os.environ.get("XDG_CACHE_HOME") or os.path.join(os.path.expanduser("~"), ".cache")
    return Path(base) / "parco_bridge"


def find_compiler() -> str | None:
    """``$CC`` (default ``gcc``) on PATH, else ``cc``; None without one."""
    return shutil.which(os.environ.get("CC", "gcc")) or shutil.which("cc")


def source_key(*parts: str) -> str:
    """24 hex digits naming a build of ``parts`` (source text, flags, versions)."""
    return hashlib.sha256("\n".join(parts).encode()).hexdigest()[:24]


def compile_library(cc: str, src: str, flags: tuple[str, ...], lib: Path, libs: tuple[str, ...] = ("-lm",),
                    name: str = "module") -> None:
    """Compile ``src`` into ``lib`` (``cc flags name.c -o name.so libs`` in a temporary folder beside
    it, then an atomic rename). Raises ``OSError`` / ``subprocess.SubprocessError`` on failure
    (``CalledProcessError.stderr`` holds the compiler's message); nothing is left behind."""
    lib.parent.mkdir(parents=True, exist_ok=True)
    with tempfile.TemporaryDirectory(dir=lib.parent) as tmp:
        c_file, so_tmp = Path(tmp) / f"{name}.c", Path(tmp) / f"{name}.so"
        c_file.write_text(src)
        subprocess.run([cc, *flags, str(c_file), "-o", str(so_tmp), *libs], check=True,
                       capture_output=True, timeout=600)
        os.replace(so_tmp, lib)         # atomic: concurrent processes never see half a file

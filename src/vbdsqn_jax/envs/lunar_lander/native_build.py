"""How the native LunarLander library is compiled: its sources, flags and command, in one
place for the two builds that make it.

- **The package build** (`pip install`, `python -m build`): `setup.py` loads this file
  by path (it imports neither jax nor the package) and compiles the library into the
  wheel, beside `native.py`, as `LIBRARY_NAME`. An editable install builds it in place.
- **A source checkout's first use** (`native.py`): where the `cpp/` sources sit beside
  the library and the library is missing or was built from other sources, it is
  rebuilt in place, in the package's own directory: never in a shared cache.

Only the standard library is used here.
"""

from __future__ import annotations

import hashlib
import os
import pathlib
import shutil
import subprocess

HERE = pathlib.Path(__file__).resolve().parent
SOURCE_DIR = HERE / "cpp"
# OpenXLA's FFI headers of the oldest supported jaxlib (cpp/third_party/README.md).
INCLUDE_DIR = SOURCE_DIR / "third_party"
LIBRARY_NAME = "_lunar_lander.so"
# -ffp-contract=off: no fused multiply-adds, so every product is rounded as in the JAX
# port and in Box2D. No -march: the library runs on any x86-64 (or aarch64) CPU with the
# same bits. No -Werror: a newer compiler's new warning must not stop a user's install;
# the compiler's output is shown instead, and the tests require it to be empty.
CXXFLAGS = ("-std=c++17", "-O2", "-fPIC", "-shared", "-Wall", "-Wextra", "-ffp-contract=off", "-fno-fast-math")
_HASH_MARK = b"vbdsqn-lunar-lander-sources:"
_HASH_LEN = 64


class BuildError(RuntimeError):
    """The library could not be compiled (the message says why, in one sentence)."""


def sources() -> list[pathlib.Path]:
    """Every file the library is compiled from: cpp/*.h, cpp/ffi.cc and the vendored
    headers, sorted by their path below cpp/."""
    return sorted((p for p in SOURCE_DIR.rglob("*") if p.suffix in (".h", ".cc")),
                  key=lambda p: p.relative_to(SOURCE_DIR).as_posix())


def source_hash() -> str:
    """sha256 (hex) of the sources' paths and bytes and of the flags: what a built
    library records, so that a source checkout can tell a stale one."""
    h = hashlib.sha256()
    for p in sources():
        h.update(p.relative_to(SOURCE_DIR).as_posix().encode() + b"\0" + p.read_bytes() + b"\0")
    h.update(" ".join(CXXFLAGS).encode())
    return h.hexdigest()


def built_hash(library: pathlib.Path) -> str | None:
    """The source hash a built library records, read from its bytes (not by loading it:
    a process cannot load a second library under a path it has loaded one from)."""
    data = library.read_bytes()
    at = data.find(_HASH_MARK)
    if at < 0:
        return None
    return data[at + len(_HASH_MARK) : at + len(_HASH_MARK) + _HASH_LEN].decode("ascii", "replace")


def find_compiler() -> str | None:
    """The C++ compiler to build with: $CXX if set (even when it names nothing, so a user
    can turn the build off), else the first of c++, g++, clang++ on PATH."""
    if "CXX" in os.environ:
        return shutil.which(os.environ["CXX"])
    for name in ("c++", "g++", "clang++"):
        path = shutil.which(name)
        if path:
            return path
    return None


def command(compiler: str, out: pathlib.Path, extra_flags: tuple[str, ...] = ()) -> list[str]:
    """The compile-and-link command of the library at `out`."""
    return [compiler, *CXXFLAGS, *extra_flags, f'-DVBDSQN_SOURCE_HASH="{source_hash()}"',
            "-isystem", str(INCLUDE_DIR), "-o", str(out), str(SOURCE_DIR / "ffi.cc")]


def compile_library(out: pathlib.Path, compiler: str | None = None, extra_flags: tuple[str, ...] = ()) -> str:
    """Compiles the library to `out` (written whole or not at all); returns what the
    compiler printed (its warnings). Raises BuildError."""
    compiler = compiler or find_compiler()
    if compiler is None:
        raise BuildError("no C++ compiler found (install g++ or set CXX)")
    out = pathlib.Path(out)
    tmp = out.with_name(f".{out.name}.{os.getpid()}.tmp")
    try:
        try:
            res = subprocess.run(command(compiler, tmp, extra_flags), capture_output=True, text=True)
        except OSError as err:
            raise BuildError(f"the C++ compiler could not be run ({compiler}: {err.strerror or err})") from None
        if res.returncode != 0:
            tail = (res.stderr.strip().splitlines() or ["(no output)"])[-1]
            raise BuildError(f"the C++ compile failed ({compiler}): {tail}")
        os.replace(tmp, out)  # an OSError here is the directory refusing the write: the caller's to word
    finally:
        try:
            tmp.unlink()
        except OSError:
            pass
    return res.stderr

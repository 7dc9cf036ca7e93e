"""The package as another project depends on it: what an install holds, the shipped
configs by name, the version, the native library's build and where it may be loaded
from, and client code run from an empty directory with no compiler and a home that
cannot be written.

CI runs this module (like every other) against the wheel it built from the sdist and
installed into a fresh environment (`.ci/run` sets VBDSQN_JAX_TEST_INSTALL=wheel);
`make test` runs it against the editable install.
"""

from __future__ import annotations

import importlib.util
import os
import shutil
import subprocess
import sys
from importlib import metadata
from pathlib import Path

import pytest

import vbdsqn_jax
from vbdsqn_jax import shipped
from vbdsqn_jax.envs.lunar_lander import native

from quick_level import pythonpath

ROOT = Path(__file__).resolve().parents[1]
CLIENTS = Path(__file__).resolve().parent / "clients"
CHECKOUT_PACKAGE = ROOT / "src" / "vbdsqn_jax"
NOBODY = 65534
as_root = pytest.mark.skipif(os.geteuid() != 0, reason="planting a file as another user needs root")


def checkout_native_build():
    """The checkout's native_build.py, loaded by path as setup.py loads it (an installed
    copy has no sources to build from)."""
    spec = importlib.util.spec_from_file_location("checkout_native_build",
                                                  CHECKOUT_PACKAGE / "envs" / "lunar_lander" / "native_build.py")
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


def user_env(tmp_path: Path, **extra) -> dict:
    """A user's environment with no C++ compiler reachable and a home below a file, so
    nothing can be written there (not even by root)."""
    blocker = tmp_path / "not-a-directory"
    blocker.write_text("")
    env = {k: v for k, v in os.environ.items() if k not in ("XDG_CACHE_HOME", "VBDSQN_JAX_CACHE")}
    env.update(HOME=str(blocker / "home"), CXX=str(tmp_path / "no-such-compiler"), PYTHONPATH=pythonpath(), **extra)
    return env


def run_client(args, cwd: Path, env: dict, timeout=900) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, *args], cwd=cwd, env=env, capture_output=True, text=True, timeout=timeout)


def files_below(path: Path) -> set[Path]:
    return {p for p in path.rglob("*") if "__pycache__" not in p.parts}


# -- what the install holds ------------------------------------------------------------


def test_version_agrees_with_the_distributions_metadata():
    assert vbdsqn_jax.__version__ == metadata.version("vbdsqn-jax")


def test_the_installed_copy_is_the_one_under_test():
    """Under CI's wheel install the tests import the installed package, which has the
    native library and the configs and no C++ sources; otherwise the checkout's."""
    package = Path(vbdsqn_jax.__file__).resolve().parent
    assert native.LIBRARY.is_file()
    assert set(shipped.configs()) == {p.stem for p in (ROOT / "configs").glob("*.yaml")}
    for name, path in shipped.configs().items():  # copied at build time, never edited apart
        assert path.read_bytes() == (ROOT / "configs" / f"{name}.yaml").read_bytes(), name
    if os.environ.get("VBDSQN_JAX_TEST_INSTALL") == "wheel":
        assert not package.is_relative_to(ROOT / "src"), package
        assert not native.is_source_checkout() and not (package / "envs" / "lunar_lander" / "cpp").exists()
        assert shipped.configs_dir() == package / "configs"
    else:
        assert package == CHECKOUT_PACKAGE and native.is_source_checkout()
        assert shipped.configs_dir() == ROOT / "configs"


def test_the_library_records_the_sources_it_was_built_from():
    nb = checkout_native_build()
    assert native.native_build.built_hash(native.LIBRARY) == nb.source_hash()


# -- the native library's build --------------------------------------------------------


def source_copy(tmp_path: Path, with_library: bool) -> Path:
    """A source checkout of the package (the checkout's src/, optionally with a built
    library); returns the directory to put on PYTHONPATH."""
    src = tmp_path / "src"
    shutil.copytree(CHECKOUT_PACKAGE, src / "vbdsqn_jax", ignore=shutil.ignore_patterns("*.so", "__pycache__", ".*.lock"))
    if with_library:
        shutil.copyfile(native.LIBRARY, src / "vbdsqn_jax" / "envs" / "lunar_lander" / native.LIBRARY.name)
    return src


PROBE = ("from vbdsqn_jax.envs.lunar_lander import native, make_lunar_lander; "
         "print(native.LIBRARY); print(repr(native.unavailable_reason())); print(make_lunar_lander().backend)")


def probe(src: Path, env: dict) -> tuple[str, str, str, str]:
    res = run_client(["-c", PROBE], cwd=src.parent, env={**env, "PYTHONPATH": pythonpath(src)}, timeout=300)
    assert res.returncode == 0, res.stderr
    library, reason, backend = res.stdout.strip().splitlines()
    return library, reason, backend, res.stderr


# The two tests that run a compiler (g++ on the native step's sources, cc on a planted
# library) are in the slow tier, which CI runs on the installed wheel like the rest.
@pytest.mark.slow
def test_a_source_checkout_rebuilds_a_stale_library_in_place_warnings_clean(tmp_path):
    """A library built from other sources is never loaded: without a compiler the JAX
    port runs after one sentence; with one, the library is rebuilt beside its sources,
    against the vendored XLA FFI headers alone, and the compiler (-Wall -Wextra, never
    fast-math) prints no warning."""
    nb = checkout_native_build()
    assert {"-Wall", "-Wextra", "-ffp-contract=off", "-fno-fast-math"} <= set(nb.CXXFLAGS)
    assert not any(("fast-math" in f and not f.startswith("-fno-")) or f.startswith(("-march", "-Ofast")) for f in nb.CXXFLAGS)
    assert "jaxlib" not in " ".join(nb.command("c++", tmp_path / "x.so")) and (nb.INCLUDE_DIR / "xla/ffi/api/ffi.h").is_file()
    src = source_copy(tmp_path, with_library=True)
    lunar = src / "vbdsqn_jax" / "envs" / "lunar_lander"
    with open(lunar / "cpp" / "math2d.h", "a") as f:
        f.write("// an edit\n")
    stale = (lunar / native.LIBRARY.name).read_bytes()
    library, reason, backend, stderr = probe(src, user_env(tmp_path))
    assert Path(library) == lunar / native.LIBRARY.name
    assert reason == repr("no C++ compiler found (install g++ or set CXX)") and backend == "jax"
    assert [ln for ln in stderr.splitlines() if "native" in ln] == [
        "vbdsqn-jax: native LunarLander step unavailable (no C++ compiler found (install g++ or set CXX)); using the JAX port"]
    assert (lunar / native.LIBRARY.name).read_bytes() == stale
    if native.find_compiler() is None:
        pytest.skip("no C++ compiler on this machine")
    env = {k: v for k, v in user_env(tmp_path).items() if k != "CXX"}
    library, reason, backend, stderr = probe(src, env)
    assert (reason, backend) == ("''", "native")
    assert "warning" not in stderr, stderr
    assert nb.built_hash(Path(library)) != nb.built_hash(native.LIBRARY)  # rebuilt from the edited sources
    assert sorted(p.name for p in lunar.iterdir() if p.name.startswith(".") or p.suffix == ".tmp") == [".native-build.lock"]


# -- nothing is loaded from a place another user can write ----------------------------

PLANTED_C = r"""
#include <stdio.h>
#include <stdlib.h>
const char kLunarLanderSourceHash[] = "vbdsqn-lunar-lander-sources:%s";
__attribute__((constructor)) static void planted(void) {
  FILE* f = fopen(getenv("PLANTED_MARKER"), "w");
  if (f) { fputs("the planted library ran\n", f); fclose(f); }
}
"""


def plant(path: Path, source_hash: str, tmp_path: Path) -> None:
    """Compiles, as user `nobody`, a library at `path` whose load-time code writes the
    file named by $PLANTED_MARKER (and which claims the right source hash)."""
    c = tmp_path / "planted.c"
    c.write_text(PLANTED_C % source_hash)
    c.chmod(0o644)
    compiler = shutil.which("cc") or shutil.which("gcc")
    if compiler is None:
        pytest.skip("no C compiler to build the planted library")
    res = subprocess.run([compiler, "-shared", "-fPIC", "-o", str(path), str(c)], user=NOBODY, capture_output=True, text=True)
    assert res.returncode == 0, res.stderr
    assert path.stat().st_uid == NOBODY


@pytest.mark.slow
@as_root
def test_a_library_planted_by_another_user_is_never_loaded(public_tmp):
    """Another user plants a library (i) in a world-writable cache directory, where
    earlier versions built and loaded it, and (ii) in a source checkout whose
    directory everyone can write. Neither is ever loaded: the first is not looked at,
    the second is refused in one sentence and the JAX port runs."""
    nb = checkout_native_build()
    marker = public_tmp / "marker"
    shared = public_tmp / "shared-cache"
    shared.mkdir(mode=0o777)
    shared.chmod(0o1777)  # a group scratch directory, as /tmp is
    (shared / "native").mkdir()
    os.chown(shared / "native", NOBODY, NOBODY)
    key_dir = shared / "native" / "planted"
    subprocess.run(["mkdir", "-p", str(key_dir)], user=NOBODY, check=True)
    plant(key_dir / "liblunar_lander.so", nb.source_hash(), public_tmp)

    # (i) the installed (or editable) package, pointed at the planted cache.
    env = user_env(public_tmp, VBDSQN_JAX_CACHE=str(shared), XDG_CACHE_HOME=str(shared), PLANTED_MARKER=str(marker))
    res = run_client(["-c", PROBE], cwd=public_tmp, env=env, timeout=300)
    assert res.returncode == 0, res.stderr
    assert res.stdout.split()[-1] == "native" and not marker.exists()

    # (ii) a source checkout whose package directory everyone can write.
    src = source_copy(public_tmp, with_library=False)
    lunar = src / "vbdsqn_jax" / "envs" / "lunar_lander"
    lunar.chmod(0o777)
    plant(lunar / native.LIBRARY.name, nb.source_hash(), public_tmp)
    library, reason, backend, stderr = probe(src, env)
    assert not marker.exists(), "the planted library's load-time code ran"
    assert backend == "jax"
    assert reason.startswith(f"'the native library is not loaded from {lunar}: ") and "writable by its owner only" in reason
    assert (lunar / native.LIBRARY.name).stat().st_uid == NOBODY  # left as it was, not rebuilt over

    # (iii) the directory made private again, the planted file still another user's.
    lunar.chmod(0o755)
    _, reason, backend, _ = probe(src, env)
    assert backend == "jax" and f"belongs to another user (uid {NOBODY})" in reason and not marker.exists()


def test_trust_rules(tmp_path):
    from vbdsqn_jax.files import trust_problem

    tmp_path.chmod(0o755)
    lib = tmp_path / "d" / "lib.so"
    lib.parent.mkdir()
    lib.write_bytes(b"")
    lib.parent.chmod(0o755)
    lib.chmod(0o644)
    assert trust_problem(lib) == ""
    lib.chmod(0o664)
    assert trust_problem(lib) == f"{lib} can be written by other users (mode 664)"
    lib.chmod(0o644)
    lib.parent.chmod(0o1777)
    assert trust_problem(lib) == f"{lib.parent} can be written by other users (mode 1777)"
    lib.parent.chmod(0o755)
    tmp_path.chmod(0o777)  # anyone could rename d away and put their own in its place
    assert trust_problem(lib) == f"{tmp_path} can be written by everyone"
    tmp_path.chmod(0o1777)  # the sticky bit: only d's owner may rename it
    assert trust_problem(lib) == ""
    tmp_path.chmod(0o755)


def test_xla_cache_in_a_directory_others_can_write_stays_off(tmp_path, monkeypatch, capsys):
    """Compiled programs are code too: the sweep keeps XLA's cache off where another
    user could write it, and says so in one line."""
    import jax

    from vbdsqn_jax.devices import enable_compilation_cache

    tmp_path.chmod(0o755)
    shared = tmp_path / "cache"
    (shared / "vbdsqn_jax").mkdir(parents=True)
    (shared / "vbdsqn_jax").chmod(0o777)
    monkeypatch.delenv("JAX_COMPILATION_CACHE_DIR")
    monkeypatch.setenv("XDG_CACHE_HOME", str(shared))
    before = jax.config.jax_compilation_cache_dir
    enable_compilation_cache()
    assert jax.config.jax_compilation_cache_dir == before
    assert capsys.readouterr().err.strip().splitlines() == [
        f"note: XLA's compilation cache is off: {shared / 'vbdsqn_jax'} can be written by other users (mode 777)"]


def test_xla_cache_under_a_home_that_cannot_be_written_stays_off_quietly(tmp_path, monkeypatch, capsys):
    import jax

    from vbdsqn_jax.devices import enable_compilation_cache

    env = user_env(tmp_path)
    monkeypatch.delenv("JAX_COMPILATION_CACHE_DIR")
    monkeypatch.delenv("XDG_CACHE_HOME", raising=False)
    monkeypatch.setenv("HOME", env["HOME"])
    before = jax.config.jax_compilation_cache_dir
    enable_compilation_cache()
    assert jax.config.jax_compilation_cache_dir == before and capsys.readouterr().err == ""
    assert not Path(env["HOME"]).exists()


# -- the shipped configs by name -----------------------------------------------------


def test_an_unknown_config_name_lists_the_shipped_ones(tmp_path, monkeypatch, capsys):
    # From an empty directory, in this process: the names come from the installed
    # package (test_sweep.py's end-to-end test runs one in a process of its own).
    from vbdsqn_jax import sweep

    monkeypatch.chdir(tmp_path)
    assert sweep.main(["lunr"]) == 2
    names = ", ".join(sorted(p.stem for p in (ROOT / "configs").glob("*.yaml")))
    assert capsys.readouterr().err.strip().splitlines() == [
        f"error: 'lunr' is neither a config file nor a shipped config; the shipped configs are {names} "
        "(run one by name, e.g. python -m vbdsqn_jax.sweep lunar; --configs describes them)"]
    assert sweep.main(["--configs"]) == 0
    assert "LunarLander-v2, the paper's Section 3.3 / Fig. 7 / Fig. 10 protocol." in capsys.readouterr().out


def test_a_file_wins_over_a_shipped_name(tmp_path):
    (tmp_path / "lunar").write_text("env: CartPole-v1\n")
    os.chdir(tmp_path)
    try:
        assert shipped.resolve("lunar") == Path("lunar")
        assert shipped.resolve("configs/lunar.yaml") is None
        assert shipped.resolve("quickstart") == shipped.configs()["quickstart"]
        assert shipped.resolve("quickstart.yaml") is None  # a name has no suffix: that is a file that is not here
    finally:
        os.chdir(ROOT)


# -- clients, from an empty directory with no compiler and a home that cannot be written --


@pytest.fixture
def empty_dir(tmp_path):
    d = tmp_path / "empty"
    d.mkdir()
    return d


def test_loss_functions_from_a_client_script(empty_dir, tmp_path):
    res = run_client([str(CLIENTS / "losses_client.py")], cwd=empty_dir, env=user_env(tmp_path))
    assert res.returncode == 0, res.stderr
    assert "match the paper's formula" in res.stdout


def test_a_gymnax_client_steps_the_native_lunar_lander(empty_dir, tmp_path):
    before = files_below(Path(vbdsqn_jax.__file__).parent)
    res = run_client([str(CLIENTS / "gymnax_client.py"), "native"], cwd=empty_dir, env=user_env(tmp_path))
    assert res.returncode == 0, res.stderr
    assert "on the native backend" in res.stdout and "native LunarLander step unavailable" not in res.stderr
    assert files_below(Path(vbdsqn_jax.__file__).parent) == before  # nothing built, nothing written
    assert list(empty_dir.iterdir()) == []


# The sweep of a shipped config by name, end to end from an empty directory with this
# module's user environment, is test_sweep.py's test_smoke_end_to_end_through_the_cli.

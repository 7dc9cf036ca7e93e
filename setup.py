"""The package build's two additions to pyproject.toml (setuptools reads both):

- the native LunarLander library, compiled into the wheel beside `native.py` with the
  flags and command of `native_build.py` (one definition, shared with a source
  checkout's first-use build). It is a plain shared library loaded through ctypes and
  registered as XLA FFI targets, not a Python extension, so the wheel is tagged
  `py3-none-<platform>`: one wheel per platform serves every Python 3.11+;
- the shipped configs, copied at build time from the repository's `configs/` (their one
  written place) into the package as `vbdsqn_jax/configs/`.
"""

import importlib.util
import pathlib
import shutil

from setuptools import Extension, setup
from setuptools.command.bdist_wheel import bdist_wheel
from setuptools.command.build_ext import build_ext
from setuptools.command.build_py import build_py

ROOT = pathlib.Path(__file__).resolve().parent
_spec = importlib.util.spec_from_file_location(
    "native_build", ROOT / "src" / "vbdsqn_jax" / "envs" / "lunar_lander" / "native_build.py")
native_build = importlib.util.module_from_spec(_spec)
_spec.loader.exec_module(native_build)

LIBRARY_MODULE = "vbdsqn_jax.envs.lunar_lander." + native_build.LIBRARY_NAME.removesuffix(".so")


class BuildNative(build_ext):
    """Compiles the library with native_build's own command (not distutils' flags)."""

    def get_ext_filename(self, fullname):
        return str(pathlib.Path(*fullname.split("."))) + ".so"

    def build_extension(self, ext):
        out = pathlib.Path(self.get_ext_fullpath(ext.name))
        out.parent.mkdir(parents=True, exist_ok=True)
        try:
            warnings = native_build.compile_library(out)
        except native_build.BuildError as err:
            raise SystemExit(f"vbdsqn-jax: cannot build the native LunarLander library: {err}") from None
        if warnings.strip():
            print(warnings)


class BuildPy(build_py):
    """Copies configs/*.yaml into the built package (an editable install reads them
    from the checkout instead: vbdsqn_jax.shipped)."""

    def run(self):
        super().run()
        if getattr(self, "editable_mode", False):
            return
        dest = pathlib.Path(self.build_lib) / "vbdsqn_jax" / "configs"
        dest.mkdir(parents=True, exist_ok=True)
        for path in sorted((ROOT / "configs").glob("*.yaml")):
            shutil.copyfile(path, dest / path.name)


class Wheel(bdist_wheel):
    def get_tag(self):
        _, _, platform = super().get_tag()
        return "py3", "none", platform


setup(
    ext_modules=[Extension(LIBRARY_MODULE, sources=["src/vbdsqn_jax/envs/lunar_lander/cpp/ffi.cc"])],
    cmdclass={"build_ext": BuildNative, "build_py": BuildPy, "bdist_wheel": Wheel},
)

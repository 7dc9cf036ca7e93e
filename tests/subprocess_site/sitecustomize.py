"""Run at the start of every Python subprocess of the tests (this directory is on their
PYTHONPATH): applies `quick_level` when JAX's compiler module is first imported (a
process that never imports JAX pays nothing), then runs any other `sitecustomize` on
the path, as if this one were not there."""

import importlib.abc
import importlib.util
import os
import sys

import quick_level


class _AfterCompilerImport(importlib.abc.MetaPathFinder):
    def find_spec(self, name, path, target=None):
        if name != "jax._src.compiler":
            return None
        sys.meta_path.remove(self)
        spec = importlib.util.find_spec(name)
        exec_module = spec.loader.exec_module

        def exec_and_install(module):
            exec_module(module)
            quick_level.install(module)

        spec.loader.exec_module = exec_and_install
        return spec


sys.meta_path.insert(0, _AfterCompilerImport())

# Any other sitecustomize (a distribution's) still runs, as site.py would run it.
_this = sys.modules.pop(__name__)
_path, sys.path = sys.path, [p for p in sys.path if os.path.abspath(p or ".") != quick_level.SITE]
try:
    import sitecustomize  # noqa: F401
except ModuleNotFoundError as e:
    if e.name != "sitecustomize":
        raise
    sys.modules[__name__] = _this
finally:
    sys.path = _path

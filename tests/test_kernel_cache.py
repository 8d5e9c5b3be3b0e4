"""ground.kernel_cache: a cached kernel is compiled again when a module it compiles in changes.

numba alone keys a cached function on its own file, so a kernel calling another module's njit function
kept the old machine code after that module changed (the in-process loop compiles in the law and the
physics: an edit of either must reach it). Each run is a fresh process, as a developer's next run is.
"""

from __future__ import annotations

import os
import subprocess
import sys
from pathlib import Path

import pytest

pytestmark = pytest.mark.processes  # each run is a fresh interpreter, as a developer's next run is

ROOT = Path(__file__).resolve().parents[1]
CALLEE = """from numba import njit


@njit(cache=True)
def g(x):
    return x + {add}
"""
CALLER = """from numba import njit

from kcdemo import callee


@njit(cache=True)
def f(x):
    return callee.g(x) * 2.0
"""
RUN = """import sys
from pathlib import Path
import ground.kernel_cache as kc
kc.ROOT, kc.PROJECT_PACKAGES = Path(sys.argv[1]), ("kcdemo",)
import kcdemo.caller as caller
{guard}
print(caller.f(1.0))
"""


def _run(tmp: Path, guard: bool) -> float:
    code = RUN.format(guard="kc.invalidate_on_change('kcdemo.caller')" if guard else "")
    env = {**os.environ, "PYTHONPATH": f"{tmp}{os.pathsep}{ROOT}", "NUMBA_CACHE_DIR": ""}
    out = subprocess.run([sys.executable, "-c", code, str(tmp)], env=env, capture_output=True, text=True, check=True,
                         timeout=300)  # fmt: skip
    return float(out.stdout.split()[-1])


def _package(tmp: Path, add: float) -> None:
    pkg = tmp / "kcdemo"
    pkg.mkdir(exist_ok=True)
    (pkg / "__init__.py").write_text("")
    (pkg / "caller.py").write_text(CALLER)
    path = pkg / "callee.py"
    path.write_text(CALLEE.format(add=add))
    os.utime(path, ns=(path.stat().st_atime_ns, path.stat().st_mtime_ns + int(add) * 10**9))  # a new stamp


def test_a_change_of_a_called_module_reaches_the_cached_caller(tmp_path: Path) -> None:
    _package(tmp_path, 1.0)
    assert _run(tmp_path, guard=True) == 4.0  # compiled and cached
    _package(tmp_path, 100.0)
    assert _run(tmp_path, guard=True) == 202.0  # the cache was flushed: compiled from the new callee
    assert _run(tmp_path, guard=True) == 202.0  # and cached again


def test_without_the_guard_numba_keeps_the_stale_caller(tmp_path: Path) -> None:
    """The reason for the guard (if numba ever tracks dependencies itself, this fails and the guard can go)."""
    _package(tmp_path, 1.0)
    assert _run(tmp_path, guard=False) == 4.0
    _package(tmp_path, 100.0)
    assert _run(tmp_path, guard=False) == 4.0

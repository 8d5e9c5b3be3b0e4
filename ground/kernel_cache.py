"""numba's on-disk cache, made to notice a change in the project modules a cached kernel compiles in.

numba keys a cached function on its own source file only: a kernel that calls njit functions of another
module, or reads its constants, keeps their old machine code after that module changes (numba issue 6845;
e.g. the in-process loop of ycable.harness.sim_loop compiles in the law, the plant's dynamics and the
peer bus). :func:`invalidate_on_change`, called at the end of a module that defines such kernels, flushes
their cache when any project module the module imports (directly or not) has changed since they were
cached, so the next call compiles them again from the sources as they are.
"""

from __future__ import annotations

import ast
import functools
import json
import os
import sys
from pathlib import Path

PROJECT_PACKAGES = ("ground", "flightstack", "mavlink_bridge", "zenoh_link", "sim_plant", "ycable")
ROOT = Path(__file__).resolve().parents[1]  # the folder that holds the project's packages


def _source(module: str) -> Path | None:
    """The source file of a project module (found on disk: nothing is imported), or None."""
    parts = module.split(".")
    if parts[0] not in PROJECT_PACKAGES:
        return None
    base = ROOT.joinpath(*parts)
    for path in (base.with_suffix(".py"), base / "__init__.py"):
        if path.is_file():
            return path
    return None


@functools.cache
def _imports(path: Path, module: str) -> frozenset[str]:
    """The project modules ``module`` (its file ``path``) imports (for ``from m import x``: m, and m.x if it
    is a module)."""
    found: set[str] = set()
    for node in ast.walk(ast.parse(path.read_bytes())):
        if isinstance(node, ast.Import):
            names = [a.name for a in node.names]
        elif isinstance(node, ast.ImportFrom):
            base = node.module or ""
            if node.level:  # relative: from the module's own package
                base = ".".join(module.split(".")[: -node.level] + ([base] if base else []))
            names = [base] + [f"{base}.{a.name}" for a in node.names]
        else:
            continue
        found.update(name for name in names if _source(name) is not None)
    return frozenset(found)


def dependency_files(module: str) -> list[Path]:
    """The source files of ``module`` and of every project module it imports, transitively (sorted)."""
    seen: dict[str, Path] = {}
    todo = [module]
    while todo:
        name = todo.pop()
        path = _source(name)
        if name in seen or path is None:
            continue
        seen[name] = path
        todo.extend(_imports(path, name) - seen.keys())
    return sorted(set(seen.values()))


def _stamps(paths: list[Path]) -> list[list[object]]:
    out: list[list[object]] = []
    for path in paths:
        st = path.stat()
        out.append([str(path), st.st_mtime_ns, st.st_size])
    return out


def invalidate_on_change(module: str) -> None:
    """Flush the on-disk cache of every njit function defined in ``module`` (call it as the module's last
    statement, with ``__name__``) if a source it depends on (:func:`dependency_files`) is not the one its
    cache was built from (modification time and size, as numba checks a function's own file).

    The stamp next to numba's cache files lists those files: an import that finds them unchanged costs a stat
    of each; otherwise the imports are parsed again (a changed file may import others now)."""
    from numba.core.registry import CPUDispatcher

    dispatchers = [
        v for v in vars(sys.modules[module]).values() if isinstance(v, CPUDispatcher) and v.__module__ == module
    ]
    caches = [d._cache for d in dispatchers if d._cache.cache_path is not None]
    if not caches:
        return
    stamp = Path(caches[0].cache_path) / f"{module}.deps.json"
    try:
        recorded = json.loads(stamp.read_text())
        if recorded == _stamps([Path(entry[0]) for entry in recorded]):
            return
    except (OSError, ValueError, TypeError, IndexError):
        pass  # never stamped (cached, if at all, from unknown sources), or a listed file is gone
    for cache in caches:
        cache.flush()
    try:
        stamp.parent.mkdir(parents=True, exist_ok=True)
        tmp = stamp.with_suffix(f".{os.getpid()}.tmp")
        tmp.write_text(json.dumps(_stamps(dependency_files(module))))
        os.replace(tmp, stamp)  # atomic: processes importing at once agree on the file
    except OSError:
        pass  # a read-only cache folder: numba then does not cache either

"""Planners by name: what `--planner` (and `--checkpoint`) accept.

A planner source is one of
- `pretrained` (or nothing): SafePathNet with the checkpoint shipped in the package;
- a `.safetensors` checkpoint path: SafePathNet with those weights;
- the name of an installed planner: an entry point of the group `spn_viz.planners`
  (`idm`, the rule-based baseline, is one this package installs);
- `module:factory` or `path/to/file.py:factory`: a callable that returns a planner
  (`core.planning.MultiPlanPlanner`, most simply a `PlannerBase` subclass). It is called
  with no arguments; the policy is set on what it returns (`with_policy`).
A user's own module is imported and run: that is what naming it asks for (as `pytest -p`
or `python -m` do); a checkpoint is never unpickled (safetensors).
"""

from __future__ import annotations

import functools
import importlib
import importlib.util
import sys
from importlib.metadata import entry_points
from pathlib import Path

from core.errors import PlannerError

ENTRY_POINT_GROUP = "spn_viz.planners"
PRETRAINED_NAMES = ("pretrained", "spn")


def installed_planners() -> dict[str, str]:
    """{name: "module:attr"} of the planners installed under ENTRY_POINT_GROUP."""
    return {ep.name: ep.value for ep in entry_points(group=ENTRY_POINT_GROUP)}


def is_checkpoint(source: str | None) -> bool:
    """Whether `source` names SafePathNet weights (the shipped ones or a file)."""
    if source is None or source in PRETRAINED_NAMES:
        return True
    if source.endswith(".py"):
        return False
    return source.endswith(".safetensors") or (Path(source).is_file() and ":" not in source)


def _factory(source: str):
    """The callable `source` names (an entry point, module:attr or file.py:attr)."""
    installed = installed_planners()
    if source in installed:
        source = installed[source]
    if ":" not in source and source.endswith(".py"):
        raise PlannerError(f"planner {source!r}: name its factory too, e.g. {source}:make")
    if ":" not in source:
        known = ", ".join(sorted(installed)) or "none"
        raise PlannerError(
            f"planner {source!r}: not a checkpoint (.safetensors), an installed planner "
            f"(known: {known}) or module:factory"
        )
    mod_name, _, attr = source.rpartition(":")
    try:
        if mod_name.endswith(".py"):
            path = Path(mod_name)
            if not path.is_file():
                raise PlannerError(f"planner {source!r}: no file {path}")
            module = _file_module(path.resolve())
        else:
            module = importlib.import_module(mod_name)
    except PlannerError:
        raise
    except Exception as e:  # the user's code: any failure, reported in one line
        raise PlannerError(
            f"planner {source!r}: importing {mod_name} failed: {type(e).__name__}: {e}"
        ) from e
    try:
        return getattr(module, attr)
    except AttributeError:
        raise PlannerError(f"planner {source!r}: {mod_name} has no {attr!r}") from None


@functools.cache
def _file_module(path: Path):
    """A plug-in file imported once a process (a command checks, counts and loads its
    planner: the file runs once), as `import` does for a module name."""
    spec = importlib.util.spec_from_file_location(f"spn_viz_plugin_{path.stem}", path)
    module = importlib.util.module_from_spec(spec)
    sys.modules[spec.name] = module  # dataclasses and pickling look it up
    try:
        spec.loader.exec_module(module)
    except BaseException:
        del sys.modules[spec.name]
        raise
    return module


def load_planner(source: str | None, policy: str = "mincost", backend: str | None = None):
    """The planner `source` names (see the module) under `policy`. backend: SafePathNet's
    inference backend (`core.backend`); other planners ignore it."""
    from core.planning import MultiPlanPlanner

    if is_checkpoint(source):
        from core.planner import Planner

        if source is None or source in PRETRAINED_NAMES:
            return Planner.from_pretrained(policy, backend=backend)
        return Planner.from_checkpoint(source, policy, backend=backend)
    factory = _factory(source)
    try:
        planner = factory()
    except Exception as e:
        raise PlannerError(
            f"planner {source!r}: the factory failed: {type(e).__name__}: {e}"
        ) from e
    if not isinstance(planner, MultiPlanPlanner):
        missing = [
            n
            for n in ("name", "num_plans", "sdv_history", "policy", "capabilities", "predict",
                      "decide", "with_policy", "plan", "plan_frames", "predict_frames", "shares_forward")
            if not hasattr(planner, n)
        ]  # fmt: skip
        raise PlannerError(
            f"planner {source!r}: {type(planner).__name__} is not a planner (missing: "
            f"{', '.join(missing)}; subclass core.planning.PlannerBase)"
        )
    return planner.with_policy(policy)


def planner_label(source: str | None) -> str:
    """A short label for tables: `pretrained`, a checkpoint's file stem, the installed
    planner's name or the factory's name."""
    if source is None or source in PRETRAINED_NAMES:
        return "pretrained"
    if is_checkpoint(source):
        return Path(source).stem
    return source.rpartition(":")[2] if ":" in source else source


def provenance(source: str | None, planner=None) -> dict[str, str]:
    """What names a planner in a recording or report: a checkpoint's
    `core.checkpoint.provenance`; another planner's source and name (`sha256` of its module
    file where it has one; `planner` the one already loaded from `source`, else loaded)."""
    if is_checkpoint(source):
        from core.checkpoint import provenance as checkpoint_provenance

        return checkpoint_provenance(source)
    import hashlib
    import inspect

    planner = planner or load_planner(source)
    try:
        digest = hashlib.sha256(Path(inspect.getfile(type(planner))).read_bytes()).hexdigest()
    except (OSError, TypeError):
        digest = "?"
    return {
        "checkpoint": source,
        "planner": planner.name,
        "sha256": digest,
        "config": planner.name,
        "epoch": "-",
        "trained_on": "-",
    }

"""Errors raised by `core`, each with a one-line message that names the input and the problem."""


class SpnVizError(ValueError):
    """Base of every error a user can cause with bad input; the CLI prints it as one line."""


class SceneError(SpnVizError):
    """A scene (or scene file / URI) is missing, malformed or inconsistent."""


class CheckpointError(SpnVizError):
    """A checkpoint file is missing, corrupt, a pickle, or does not match its config."""


class PlannerError(SpnVizError):
    """A planner that cannot be loaded, or whose output breaks the contract of
    `core.planning` (one line: which planner, what is wrong)."""

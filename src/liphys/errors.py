"""Exceptions that carry a message meant for the person running liphys."""


class LiphysError(Exception):
    """Base class: bad input or a failed external step, with what to do about it."""


class ConfigError(LiphysError, ValueError):
    """A parameter is out of range or inconsistent."""


class DatasetError(LiphysError):
    """A dataset file or folder is missing, foreign, truncated or inconsistent."""


class SolverError(LiphysError):
    """A solver failed on a scene: SPlisHSPlasH (crash, non-finite state, timeout) or
    PAC-NeRF's MPM (a collapsed or non-finite state; a point that leaves the MPM's grid
    is a ``ConfigError``, since the step's settings are what let it go that far)."""


class LiphysWarning(UserWarning):
    """Something a result should not be read without (the command line prints it as
    ``liphys: warning: ...``)."""


OUTSIDE_WARN = 0.01
"""Warn when more than this share of a rollout's particles ends outside its container."""


def warn_outside(share: float, what: str) -> None:
    """A ``LiphysWarning`` when ``share`` (0-1) of ``what``'s particles are outside the
    container (beyond a particle radius of its walls) at the last frame."""
    import warnings

    if share > OUTSIDE_WARN:
        warnings.warn(
            f"{what}: {100 * share:.1f} % of the particles end outside the container (the "
            "simulator lets fluid through its walls: a model of another particle radius, "
            "preset or container than the one it was trained for?)",
            LiphysWarning,
            stacklevel=3,
        )

"""Applications of ``lmtcfe explain``: per application, its settings and how to build the
explanation job (surrogate, black box, states, options) from them.

* ``pendulum`` (default, :mod:`lmtcfe_jax.apps.pendulum`): the shipped Pendulum-v1 policy
  and its surrogate in view ``xy`` or ``theta``, on-policy states;
* ``docking`` (:mod:`lmtcfe_jax.apps.docking`): the shipped docking policy (8 observations
  -> 5 thruster commands) and its surrogate, on-policy states, pose consistency;
* ``synthetic`` (:mod:`lmtcfe_jax.apps.synthetic`): a built-in smooth black box and a tree
  fitted to it.

``get(name)`` is the :class:`Application`: its ``defaults`` (every setting) and
``prepare(config, progress=None)``, which checks the settings (:class:`ConfigError` names a
bad one) and returns a :class:`Job`; :func:`lmtcfe_jax.cli.main` runs it. The settings all
applications share are checked by :func:`check_common` (:mod:`lmtcfe_jax.apps.settings`).
"""

from __future__ import annotations

import dataclasses
from typing import Callable

from lmtcfe_jax.apps.docking import (DOCKING_DEFAULTS, DOCKING_FILE_SECTIONS, DOCKING_ROLLOUT_STEPS,
                                     docking_sampler, docking_targets, load_docking, prepare_docking)
from lmtcfe_jax.apps.pendulum import (FEASIBLE_TOLERANCE, MAX_TORQUE, PENDULUM_DEFAULTS,
                                      PENDULUM_FILE_SECTIONS, circle_feasibility, circle_residual,
                                      feasible_share, load_pendulum, on_policy_states, pendulum_sampler,
                                      pendulum_targets, prepare_pendulum)
from lmtcfe_jax.apps.settings import MODES, ConfigError, Job, check_common, view_input_bounds
from lmtcfe_jax.apps.synthetic import SYNTHETIC_DEFAULTS, prepare_synthetic

# The docking geometry of lmtcfe_jax.envs.docking_geometry, also importable from here.
_DOCKING_GEOMETRY = ("DOCKING_POSE_TOLERANCE", "DockingPose", "docking_obstacle_observations",
                     "docking_pose", "docking_pose_feasibility")


@dataclasses.dataclass(frozen=True)
class Application:
    """An application: its name, every setting's default, ``prepare(config, progress=None)
    -> Job``, and for a config file shared with the training scripts its top-level sections
    (the settings are then those of its ``explain:`` section)."""

    name: str
    defaults: dict
    prepare: Callable[..., Job]
    file_sections: tuple[str, ...] | None = None


APPLICATIONS = {
    "pendulum": Application("pendulum", PENDULUM_DEFAULTS, prepare_pendulum, PENDULUM_FILE_SECTIONS),
    "synthetic": Application("synthetic", SYNTHETIC_DEFAULTS, prepare_synthetic),
    "docking": Application("docking", DOCKING_DEFAULTS, prepare_docking, DOCKING_FILE_SECTIONS),
}
DEFAULT_APPLICATION = "pendulum"


def get(name: str) -> Application:
    """The application ``name`` (one of :data:`APPLICATIONS`)."""
    if name not in APPLICATIONS:
        raise ValueError(f"unknown application {name!r}; known: {sorted(APPLICATIONS)}")
    return APPLICATIONS[name]


def __getattr__(name: str):
    """The names of :data:`_DOCKING_GEOMETRY`, imported on first use: the envs import brax
    where it is installed, which the synthetic job does not need."""
    if name not in _DOCKING_GEOMETRY:
        raise AttributeError(f"module {__name__!r} has no attribute {name!r}")
    from lmtcfe_jax.envs import docking_geometry
    return getattr(docking_geometry, name)


__all__ = ["APPLICATIONS", "Application", "ConfigError", "MODES", "DEFAULT_APPLICATION", "DOCKING_DEFAULTS",
           "DOCKING_FILE_SECTIONS", "DOCKING_POSE_TOLERANCE", "DOCKING_ROLLOUT_STEPS", "DockingPose",
           "FEASIBLE_TOLERANCE", "Job", "MAX_TORQUE", "PENDULUM_DEFAULTS", "PENDULUM_FILE_SECTIONS",
           "SYNTHETIC_DEFAULTS", "check_common", "circle_feasibility", "circle_residual",
           "docking_obstacle_observations", "docking_pose", "docking_pose_feasibility", "docking_sampler",
           "docking_targets", "feasible_share", "get", "load_docking", "load_pendulum", "on_policy_states",
           "pendulum_sampler", "pendulum_targets", "prepare_docking", "prepare_pendulum",
           "prepare_synthetic", "view_input_bounds"]

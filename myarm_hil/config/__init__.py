"""Configuration: TOML files (stdlib tomllib) → frozen, validated dataclasses.

Three files: the robot model (:func:`load_robot` → :class:`~myarm_hil.kinematics.ArmModel`), the
scene (:func:`load_scene` → :class:`SceneConfig`) and the supervisor (:func:`load_supervisor` →
:class:`SupervisorConfig`). Files use degrees where a key says ``_deg``; everything loaded is SI
(m, rad, s). Every problem raises :class:`~myarm_hil.errors.ConfigError` naming the file, the key,
the value and what is allowed. Unknown keys are errors too: a typo must not silently fall back
to a default. Each default is the dataclass field's, and each bound is written once, beside the
key it bounds. The shipped files are in ``myarm_hil/data/`` (:data:`DATA_DIR`).
"""

from myarm_hil.config.reader import DATA_DIR, DEFAULT_ROBOT, DEFAULT_SCENE, DEFAULT_SUPERVISOR, shipped_files
from myarm_hil.config.robot import load_robot
from myarm_hil.config.scene import SceneConfig, load_scene, with_poses
from myarm_hil.config.supervisor import SupervisorConfig, load_supervisor

__all__ = [
    "DATA_DIR",
    "DEFAULT_ROBOT",
    "DEFAULT_SCENE",
    "DEFAULT_SUPERVISOR",
    "SceneConfig",
    "SupervisorConfig",
    "load_robot",
    "load_scene",
    "load_supervisor",
    "shipped_files",
    "with_poses",
]

"""The keratome tool agent. Importing this package registers the ``keratome`` agents with ManiSkill."""

from mani_skill_cataract.agents.keratome.assets import (
    JOINT_NAMES,
    TCP_LINK_NAME,
    WORKSPACE_HIGH_M,
    WORKSPACE_LOW_M,
    write_keratome_assets,
)
from mani_skill_cataract.agents.keratome.blade import BLADE_WIDTHS_MM, DEFAULT_BLADE_WIDTH_MM, BladeGeometry, Capsule
from mani_skill_cataract.agents.keratome.controllers import (
    POSE_ROTATION,
    POSE_TRANSLATION,
    install_replay_conversion_fix,
)
from mani_skill_cataract.agents.keratome.keratome import (
    CONTROL_MODES,
    KERATOME_UIDS,
    Keratome,
    Keratome22,
    Keratome24,
    keratome_uid_for_width,
    keratome_width_for_uid,
)

__all__ = [
    "BLADE_WIDTHS_MM", "CONTROL_MODES", "DEFAULT_BLADE_WIDTH_MM", "JOINT_NAMES", "KERATOME_UIDS", "POSE_ROTATION",
    "POSE_TRANSLATION", "TCP_LINK_NAME",
    "WORKSPACE_HIGH_M", "WORKSPACE_LOW_M", "BladeGeometry", "Capsule", "Keratome", "Keratome22", "Keratome24",
    "keratome_uid_for_width", "keratome_width_for_uid", "write_keratome_assets",
]  # fmt: skip

# Replay's pd_joint_pos -> pd_ee_delta_pose conversion would otherwise turn these controllers the wrong way.
install_replay_conversion_fix()

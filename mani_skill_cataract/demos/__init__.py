"""Surgeon demonstrations in ManiSkill's trajectory format: recording, checked reading, and datasets for learning.

``python -m mani_skill_cataract.demos --help`` lists the commands (record, table, ...).
"""

from mani_skill_cataract.demos.files import QUALIFIED_ENV_ID, DemoSetError, open_set, read_meta
from mani_skill_cataract.demos.record import RECORD_CONTROL_MODE, record_set, recording_env, set_name

__all__ = [
    "QUALIFIED_ENV_ID",
    "RECORD_CONTROL_MODE",
    "DemoSetError",
    "open_set",
    "read_meta",
    "record_set",
    "recording_env",
    "set_name",
]

"""RoboUniView robot-manipulation policy on any GPU through wgpu (Rust runtime, Python bindings).

    policy = robouniview.Policy("weights/robouniview.safetensors")
    action = policy.step(rgb_static, rgb_gripper, calib_static, calib_gripper, robot_obs, instruction)
    policy.reset()  # at the start of each subtask

`robouniview.calvin.RoboUniViewModel` is a drop-in model for the CALVIN evaluation harness.
"""

from ._robouniview import (
    ROBOT_OBS_LEN,
    Action,
    Camera,
    DeviceError,
    DeviceLost,
    OutOfMemory,
    Policy,
    __version__,
)
from . import calvin

__all__ = [
    "Action",
    "Camera",
    "DeviceError",
    "DeviceLost",
    "OutOfMemory",
    "Policy",
    "ROBOT_OBS_LEN",
    "calvin",
    "__version__",
]

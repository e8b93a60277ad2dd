"""Choice of the device SAPIEN renders on.

ManiSkill's default ``render_backend="gpu"`` wants CUDA. On a machine without an NVIDIA GPU the task renders
through Mesa's lavapipe (software Vulkan) instead, with no flag from the user; ``render_backend="none"``
turns rendering off for state-only use. The check happens once per process, since SAPIEN binds its renderer
once.
"""

from __future__ import annotations

import functools
import warnings

import torch

GPU_ALIASES = ("gpu", "cuda", "sapien_cuda")
CPU_ALIASES = ("cpu", "sapien_cpu")
NONE_ALIASES = ("none", None)

INSTALL_HINT = (
    "No Vulkan device can render. Without an NVIDIA GPU, SAPIEN renders through Mesa's lavapipe, version "
    "24.3 or newer: on Debian 12 `apt-get install -t bookworm-backports mesa-vulkan-drivers libvulkan1` "
    "(after adding bookworm-backports to the apt sources), on Debian 13 or Ubuntu 24.10+ "
    "`apt-get install mesa-vulkan-drivers libvulkan1`; `bash scripts/bootstrap.sh setup` does this for you. "
    "For state-only use without rendering pass render_backend='none'."
)


class RenderDeviceError(RuntimeError):
    """No Vulkan device can render in this process."""


def select_render_backend(render_backend: str | None) -> str:
    """Map a requested render backend to one that works on this machine.

    ``"gpu"`` (ManiSkill's default) renders on CUDA where a CUDA device exists and through lavapipe
    otherwise; ``"cpu"`` always renders through software Vulkan; ``"none"`` disables rendering.
    Raises :class:`RenderDeviceError` with install instructions if no Vulkan device can render, and
    ``ValueError`` for an unknown backend.
    """
    if render_backend in NONE_ALIASES:
        return "none"
    if not isinstance(render_backend, str):
        raise ValueError(f"render_backend={render_backend!r} is not accepted; use one of 'gpu', 'cpu', 'none'")
    name = render_backend.lower()
    if name in GPU_ALIASES:
        if torch.cuda.is_available():
            try:
                _check_can_render("cuda")
                return "gpu"
            except RenderDeviceError as exc:  # e.g. a container with CUDA but no NVIDIA Vulkan driver
                warnings.warn(f"CUDA is present but cannot render ({exc}); rendering through software Vulkan instead")
        chosen = "cpu"
    elif name in CPU_ALIASES:
        chosen = "cpu"
    elif name.startswith("cuda:") and name[5:].isdigit():
        # ManiSkill 3.0.1 cannot parse "pci:..." ids; "cuda:N" it parses correctly.
        chosen = name
    else:
        raise ValueError(
            f"render_backend={render_backend!r} is not accepted; use one of 'gpu', 'cpu', 'cuda:N', 'none'"
        )
    _check_can_render("cuda" if chosen != "cpu" else "cpu")
    return chosen


@functools.lru_cache(maxsize=None)
def _check_can_render(kind: str) -> None:
    import sapien

    try:
        # Creating a render system binds SAPIEN's renderer; a missing or too old Vulkan driver fails here.
        sapien.render.RenderSystem(sapien.Device(kind))
    except RuntimeError as exc:
        raise RenderDeviceError(f"{INSTALL_HINT} (SAPIEN said: {exc})") from exc

"""physmani-ms: PhysMani for ManiSkill 3 / SAPIEN.

``import physmani_ms`` selects the Vulkan renderer (lavapipe where no NVIDIA driver exists) before
``sapien`` loads, and registers every PhysMani-Bench env id with ManiSkill and gymnasium.
"""

import _physmani_ms_hook

_physmani_ms_hook.configure_vulkan()

from physmani_ms import tasks  # noqa: E402  (registers the env ids)
from physmani_ms.tasks import ALL_ENV_IDS  # noqa: E402

__version__ = "0.1.0"
__all__ = ["ALL_ENV_IDS", "tasks"]

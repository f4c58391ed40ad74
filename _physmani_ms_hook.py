"""Interpreter start-up hook for physmani-ms, run by the installed ``physmani_ms.pth`` line.

It does two cheap things and never raises:

1. Renderer selection. SAPIEN overwrites ``VK_ICD_FILENAMES`` with its own NVIDIA ICD unless the
   variable is set before ``sapien`` is imported. On a machine without an NVIDIA Vulkan driver we
   point it at Mesa's lavapipe ICD; where an NVIDIA driver exists, or the user set the variable,
   we leave it alone.
2. Registration. ManiSkill tools call plain ``gym.make(env_id)`` after ``import mani_skill.envs``
   and gymnasium 1.x loads no plugins, so a meta-path finder wraps the loader of
   ``mani_skill.envs``: right after that module executes, ``physmani_ms`` is imported, which
   registers every PhysMani env id with ManiSkill (and through it with gymnasium).

Only the standard library is imported here, so ``python -c pass`` stays fast.
"""

import os
import sys

NVIDIA_ICD_FILES = (
    "/usr/share/vulkan/icd.d/nvidia_icd.json",
    "/etc/vulkan/icd.d/nvidia_icd.json",
)
LAVAPIPE_ICD_FILES = (
    "/usr/share/vulkan/icd.d/lvp_icd.json",
    "/usr/share/vulkan/icd.d/lvp_icd.x86_64.json",
    "/usr/share/vulkan/icd.d/lvp_icd.aarch64.json",
)
TRIGGER_MODULE = "mani_skill.envs"


def configure_vulkan(environ=os.environ) -> None:
    """Point ``VK_ICD_FILENAMES`` at lavapipe when there is no NVIDIA driver and it is unset."""
    if environ.get("VK_ICD_FILENAMES"):
        return
    if any(os.path.exists(f) for f in NVIDIA_ICD_FILES):
        return
    for icd in LAVAPIPE_ICD_FILES:
        if os.path.exists(icd):
            environ["VK_ICD_FILENAMES"] = icd
            return


class RegisterAfterManiSkillEnvs:
    """One-shot ``sys.meta_path`` finder: imports ``physmani_ms`` once ``mani_skill.envs`` has run."""

    def find_spec(self, name, path=None, target=None):
        if name != TRIGGER_MODULE:
            return None
        if self in sys.meta_path:
            sys.meta_path.remove(self)
        spec = None
        for finder in sys.meta_path:
            find = getattr(finder, "find_spec", None)
            spec = find(name, path, target) if find else None
            if spec is not None:
                break
        if spec is None or spec.loader is None or not hasattr(spec.loader, "exec_module"):
            return spec
        exec_original = spec.loader.exec_module

        def exec_module(module):
            exec_original(module)
            try:
                import physmani_ms  # noqa: F401  (registers the PhysMani env ids)
            except Exception as err:  # a broken install must not break ManiSkill itself
                print(f"physmani_ms: env registration failed: {err!r}", file=sys.stderr)

        spec.loader.exec_module = exec_module
        return spec


def install() -> None:
    try:
        configure_vulkan()
        if TRIGGER_MODULE not in sys.modules and not any(
            isinstance(f, RegisterAfterManiSkillEnvs) for f in sys.meta_path
        ):
            sys.meta_path.insert(0, RegisterAfterManiSkillEnvs())
    except Exception:
        pass


install()

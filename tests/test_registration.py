"""Registration, the start-up hook and renderer selection."""

import os
import subprocess
import sys
from pathlib import Path

import gymnasium as gym
import pytest

import _physmani_ms_hook as hook
from physmani_ms.tasks import ALL_ENV_IDS

GROUPS = ["PickCube", "PushButton", "DropHoop", "DepositRubbish",
          "BeatBuzz", "InsertPeg", "PlaceCup", "RemoveCup"]


def test_all_env_ids_are_the_benchmark_table():
    expected = [f"PhysMani{g}{v}-v1" for g in GROUPS for v in ("", "High")]
    assert ALL_ENV_IDS == expected and len(ALL_ENV_IDS) == 16


@pytest.mark.parametrize("env_id", ALL_ENV_IDS)
def test_registered_with_gymnasium_and_maniskill(env_id):
    from mani_skill.utils.registration import REGISTERED_ENVS

    assert env_id in REGISTERED_ENVS
    assert env_id in gym.registry


def test_module_prefixed_make():
    env = gym.make("physmani_ms:PhysManiPickCube-v1", obs_mode="state", render_backend="none")
    try:
        assert env.unwrapped.spec.id == "PhysManiPickCube-v1"
        obs, _ = env.reset(seed=0)
        assert obs.shape[0] == 1
    finally:
        env.close()


def _python(code: str, env=None, **kwargs):
    return subprocess.run([sys.executable, "-c", code], capture_output=True, text=True,
                          env=env, timeout=300, **kwargs)


def test_startup_hook_is_cheap():
    """At interpreter start the hook imports only the standard library."""
    out = _python("import sys; print(' '.join(sorted(sys.modules)))")
    modules = set(out.stdout.split())
    assert "_physmani_ms_hook" in modules
    heavy = {"torch", "sapien", "mani_skill", "physmani_ms", "gymnasium", "numpy"}
    assert not heavy & modules


def test_bare_id_resolves_after_importing_maniskill_envs():
    """What ManiSkill's tools do: plain gym.make after `import mani_skill.envs`."""
    code = ("import gymnasium as gym, mani_skill.envs; "
            "env = gym.make('PhysManiPushButton-v1', obs_mode='state', render_backend='none'); "
            "env.reset(seed=0); print(type(env.unwrapped).__name__)")
    out = _python(code)
    assert out.returncode == 0, out.stderr
    assert out.stdout.strip().endswith("PushButtonEnv")


def test_maniskill_demo_random_action_runs_unmodified():
    cmd = [sys.executable, "-m", "mani_skill.examples.demo_random_action",
           "-e", "PhysManiPickCube-v1", "--render-mode", "none", "--quiet"]
    out = subprocess.run(cmd, capture_output=True, text=True, timeout=600)
    assert out.returncode == 0, out.stderr[-2000:]


def test_hook_survives_a_broken_package(tmp_path: Path):
    """A failing `physmani_ms` import must not break `import mani_skill.envs`."""
    broken = tmp_path / "physmani_ms"
    broken.mkdir()
    (broken / "__init__.py").write_text("raise RuntimeError('broken on purpose')\n")
    env = dict(os.environ, PYTHONPATH=str(tmp_path))
    out = _python("import mani_skill.envs; print('ok')", env=env, cwd=tmp_path)
    assert out.returncode == 0, out.stderr
    assert out.stdout.strip().endswith("ok")
    assert "env registration failed" in out.stderr and "broken on purpose" in out.stderr


def test_vulkan_icd_is_set_without_nvidia(tmp_path: Path, monkeypatch):
    lvp = tmp_path / "lvp_icd.json"
    lvp.write_text("{}")
    monkeypatch.setattr(hook, "NVIDIA_ICD_FILES", (str(tmp_path / "nvidia_icd.json"),))
    monkeypatch.setattr(hook, "LAVAPIPE_ICD_FILES", (str(lvp),))
    environ = {}
    hook.configure_vulkan(environ)
    assert environ["VK_ICD_FILENAMES"] == str(lvp)


def test_vulkan_icd_left_alone_with_nvidia_or_user_setting(tmp_path: Path, monkeypatch):
    nvidia = tmp_path / "nvidia_icd.json"
    nvidia.write_text("{}")
    lvp = tmp_path / "lvp_icd.json"
    lvp.write_text("{}")
    monkeypatch.setattr(hook, "NVIDIA_ICD_FILES", (str(nvidia),))
    monkeypatch.setattr(hook, "LAVAPIPE_ICD_FILES", (str(lvp),))
    environ = {}
    hook.configure_vulkan(environ)
    assert "VK_ICD_FILENAMES" not in environ
    nvidia.unlink()
    environ = {"VK_ICD_FILENAMES": "/custom/icd.json"}
    hook.configure_vulkan(environ)
    assert environ["VK_ICD_FILENAMES"] == "/custom/icd.json"


def test_interpreter_start_sets_lavapipe_here():
    """On this machine (no NVIDIA driver, Mesa installed by `make setup`) a fresh interpreter
    has VK_ICD_FILENAMES pointing at an existing lavapipe ICD."""
    if any(os.path.exists(f) for f in hook.NVIDIA_ICD_FILES):
        pytest.skip("an NVIDIA Vulkan driver is installed: the hook leaves VK_ICD_FILENAMES alone")
    env = {k: v for k, v in os.environ.items() if k != "VK_ICD_FILENAMES"}
    out = _python("import os; print(os.environ.get('VK_ICD_FILENAMES', ''))", env=env)
    path = out.stdout.strip()
    assert path in hook.LAVAPIPE_ICD_FILES and os.path.exists(path)

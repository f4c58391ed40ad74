"""Shared helpers for the CPU test-suite. Envs run on ManiSkill's CPU sim (num_envs = 1)."""

import shutil

import gymnasium as gym
import pytest
import torch
from mani_skill.utils.structs.pose import Pose

import physmani_ms  # noqa: F401  (registers the env ids)
from physmani_ms.tasks import ALL_ENV_IDS

NORMAL_IDS = [e for e in ALL_ENV_IDS if "High-v1" not in e]
ROTATING_GROUPS = ("BeatBuzz", "InsertPeg", "PlaceCup", "RemoveCup")


def is_rotating(env_id: str) -> bool:
    return any(env_id.startswith(f"PhysMani{g}") for g in ROTATING_GROUPS)


def make_env(env_id: str, **kwargs):
    """A state-mode env without a renderer unless asked for (cheap to build)."""
    kwargs.setdefault("obs_mode", "state")
    if kwargs["obs_mode"] in ("state", "state_dict"):
        kwargs.setdefault("render_backend", "none")
    return gym.make(env_id, **kwargs)


@pytest.fixture(scope="session")
def pickcube_demos(tmp_path_factory):
    """Three Pick Cube demos (``collect``, keypose frames), collected once for the whole suite.
    Read-only: a module that writes beside them (feature caches, fixes) takes :func:`copy_demos`."""
    from physmani_ms.data.collect import collect

    root = tmp_path_factory.mktemp("pickcube_demos")
    collect("PhysManiPickCube-v1", 3, root, observations="keyposes", progress=False)
    return root


def copy_demos(root, tmp_path_factory, name: str):
    """A private copy of the demo root ``root``."""
    copy = tmp_path_factory.mktemp(name) / "demos"
    shutil.copytree(root, copy)
    return copy


@pytest.fixture
def env_factory():
    envs = []

    def factory(env_id, **kwargs):
        env = make_env(env_id, **kwargs)
        envs.append(env)
        return env

    yield factory
    for env in envs:
        env.close()


def hold_action(env) -> torch.Tensor:
    """Zero action: in the default pd_joint_delta_pos mode the arm holds still."""
    return torch.zeros(env.action_space.shape)


def place(actor, p: torch.Tensor, q: torch.Tensor | None = None) -> None:
    """Teleport a dynamic actor to [1, 3] ``p`` (and [1, 4] wxyz ``q``) at rest."""
    actor.set_pose(Pose.create_from_pq(p, q))
    actor.set_linear_velocity(torch.zeros((1, 3)))
    actor.set_angular_velocity(torch.zeros((1, 3)))


def grasp_in_place(env, actor, half_width: float, steps: int = 3) -> None:
    """Put ``actor`` between the Panda's fingers at the TCP, aligned with the TCP frame, set the
    fingers to its faces, and close the gripper for ``steps`` steps (arm held still)."""
    u = env.unwrapped
    qpos = u.agent.robot.get_qpos().clone()
    qpos[:, -2:] = half_width
    u.agent.robot.set_qpos(qpos)
    tcp = u.agent.tcp_pose
    place(actor, tcp.p, tcp.q)
    action = hold_action(env)
    action[-1] = -1.0  # close
    for _ in range(steps):
        env.step(action)


def place_loop_on_wire(env, along: float, radial_offset=(0.0, 0.0)) -> None:
    """Teleport the Beat-the-Buzz wand so that its loop is centred ``along`` metres out on the
    wire (plus ``radial_offset`` (y, z) metres off its axis), its plane across the wire."""
    u = env.unwrapped
    q = torch.tensor([[0.7071068, 0.0, 0.7071068, 0.0]])  # the wand's z (loop normal) onto the wire's x
    local = Pose.create_from_pq(torch.tensor([[along - u.wire_mid, *radial_offset]]), q)
    pose = u.wire.pose * local
    place(u.wand, pose.p, pose.q)


def thread_along_wire(env, alongs) -> dict:
    """Carry the loop along the wire through ``alongs`` (one step each); returns the last info."""
    for along in alongs:
        place_loop_on_wire(env, along)
        *_, info = env.step(hold_action(env))
    return info

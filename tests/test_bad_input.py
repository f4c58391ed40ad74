"""User errors get one clear line naming the bad value and the allowed ones."""

import math
import subprocess
import sys

import pytest

from conftest import NORMAL_IDS, make_env
from physmani_ms.cli import main
from physmani_ms.tasks import check_env_ids


def _one_line(err: BaseException) -> str:
    text = str(err)
    assert "\n" not in text
    return text


def test_unknown_env_id():
    with pytest.raises(ValueError) as err:
        check_env_ids(["PhysManiPickCube-v1", "PhysManiPickBall-v1"])
    text = _one_line(err.value)
    assert "'PhysManiPickBall-v1'" in text and "PhysManiPickCube-v1" in text


def test_unknown_env_id_on_the_cli(capsys):
    assert main(["demo", "--env-ids", "NoSuchTask-v1"]) == 2
    err = capsys.readouterr().err.strip()
    assert err.count("\n") == 0 and "'NoSuchTask-v1'" in err and "PhysManiDropHoop-v1" in err


@pytest.mark.parametrize("robot", ["fetch", "xarm6_robotiq"])
def test_unsupported_robot(robot):
    with pytest.raises(ValueError) as err:
        make_env(NORMAL_IDS[0], robot_uids=robot)
    text = _one_line(err.value)
    assert repr(robot) in text and "'panda'" in text


@pytest.mark.parametrize("speed", [0, -1.0, math.nan, math.inf, "fast"])
def test_invalid_speed_scale(speed):
    with pytest.raises(ValueError) as err:
        make_env(NORMAL_IDS[0], speed_scale=speed)
    text = _one_line(err.value)
    assert repr(speed) in text and "> 0" in text


def test_cli_lists_every_task_once():
    from physmani_ms.tasks import ALL_ENV_IDS

    out = subprocess.run([sys.executable, "-m", "physmani_ms.cli", "tasks"], capture_output=True,
                         text=True, timeout=300)
    assert out.returncode == 0, out.stderr
    lines = out.stdout.strip().splitlines()
    assert [line.split()[0] for line in lines] == ALL_ENV_IDS
    high = [line for line in lines if "High-v1" in line]
    assert all("x2.5" in line for line in high)

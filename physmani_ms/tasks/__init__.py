"""PhysMani-Bench task classes; importing this package registers every env id with ManiSkill."""

from physmani_ms.tasks.base import ALL_ENV_IDS, HIGH_SPEED_SCALE, PhysManiEnv, check_env_ids
# Registration order is the benchmark's table order.
from physmani_ms.tasks.pick_cube import PickCubeEnv  # isort: skip
from physmani_ms.tasks.push_button import PushButtonEnv  # isort: skip
from physmani_ms.tasks.drop_hoop import DropHoopEnv  # isort: skip
from physmani_ms.tasks.deposit_rubbish import DepositRubbishEnv  # isort: skip
from physmani_ms.tasks.beat_buzz import BeatBuzzEnv  # isort: skip
from physmani_ms.tasks.insert_peg import InsertPegEnv  # isort: skip
from physmani_ms.tasks.place_cup import PlaceCupEnv  # isort: skip
from physmani_ms.tasks.remove_cup import RemoveCupEnv  # isort: skip

__all__ = [
    "ALL_ENV_IDS", "HIGH_SPEED_SCALE", "PhysManiEnv", "check_env_ids",
    "PickCubeEnv", "PushButtonEnv", "DropHoopEnv", "DepositRubbishEnv", "BeatBuzzEnv", "InsertPegEnv",
    "PlaceCupEnv", "RemoveCupEnv",
]

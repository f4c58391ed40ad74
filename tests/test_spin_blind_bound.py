"""The spin-blind bound on a real Insert Peg stream: the peg turns with its turntable about its own
(vertical) axis, which no camera sees, so a tracker blind to that turn sees its points carried
by the peg's origin alone. References: the recorded poses, with the closed-form chord
2 r sin(theta / 2) for a centroid r off the axis turned by theta."""

import math

import pytest
import torch
from scipy.spatial.transform import Rotation

from physmani_ms.tasks import InsertPegEnv
from physmani_ms.world_model_eval.evaluation import EpisodeTruth
from physmani_ms.world_model_eval.forecast_bounds import true_target_centroids
from physmani_ms.world_model_eval.streams import record_stream

ENV_ID, SEED, FRAMES = "PhysManiInsertPeg-v1", 0, 16


@pytest.fixture(scope="module")
def stream():
    return record_stream(ENV_ID, SEED, FRAMES)


def test_the_spin_blind_centroid_rides_on_the_pegs_origin_and_misses_its_turn_by_the_chord(stream):
    axis = InsertPegEnv.moving_target_spin_axis
    true = true_target_centroids(stream)
    blind = true_target_centroids(stream, spin_axis=axis)
    ids = torch.tensor([stream.target_id])
    p0, q0 = stream.body_poses(0, ids)[0, :3].double(), stream.body_poses(0, ids)[0, 3:].double()
    points = EpisodeTruth(stream, 64).target_points[0].double()
    c0 = points.mean(0)
    to_scipy = lambda q: Rotation.from_quat([q[1], q[2], q[3], q[0]])  # wxyz -> scipy's xyzw
    off_axis = to_scipy(q0).inv().apply((c0 - p0).numpy())  # the centroid in the peg's frame
    r = math.hypot(off_axis[0], off_axis[1])  # its distance from the peg's z axis
    turned = 0.0
    for k in range(FRAMES):
        pose = stream.body_poses(k, ids)[0].double()
        relative = to_scipy(q0).inv() * to_scipy(pose[3:])  # the peg's turn since frame 0, in its frame
        tilt = math.degrees(math.acos(min(1.0, relative.apply([0.0, 0.0, 1.0])[2])))
        assert tilt < 0.5, f"frame {k}: the peg tilted {tilt:.2f} deg; the turntable turns it about z only"
        theta = relative.magnitude()
        turned = max(turned, theta)
        assert torch.allclose(blind[k], c0 + pose[:3] - p0, atol=1e-5)
        assert float(torch.linalg.norm(true[k] - blind[k])) == pytest.approx(2 * r * math.sin(theta / 2), abs=2e-5)
    assert turned > 0.1 and r > 0.002  # the chord is far from 0, so a spin left in fails

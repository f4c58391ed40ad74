"""The world model and its truth on real SAPIEN frames: Pick Cube's expert stream (seed 0),
rendered as ManiSkill point clouds. The stream's body poses are checked against the expert run
again in a fresh ``state``-mode env, the truth against the pixels, and the model's tracking
against the truth."""

import gymnasium as gym
import pytest
import torch
from scipy.spatial import cKDTree
from scipy.spatial.transform import Rotation

import physmani_ms.tasks  # noqa: F401  (registers the envs)
from physmani_ms.experts import expert_for
from physmani_ms.world_model_eval.forecast_bounds import true_target_centroids
from physmani_ms.world_model_eval.ground_truth import BodyAttachment, traj_err
from physmani_ms.world_model.config import world_model_config
from physmani_ms.world_model.online import WorldModel
from physmani_ms.world_model_eval.streams import record_stream

ENV_ID, SEED, FRAMES = "PhysManiPickCube-v1", 0, 14


@pytest.fixture(scope="module")
def stream():
    return record_stream(ENV_ID, SEED, FRAMES)


class _Enough(Exception):
    pass


class TargetPoses(gym.Wrapper):
    """The moving target's pose after reset and after every step, until ``limit`` of them."""

    def __init__(self, env, limit):
        super().__init__(env)
        self.limit, self.poses = limit, []

    def keep(self):
        self.poses.append(self.env.unwrapped.moving_target.pose.raw_pose[0].clone())
        if len(self.poses) == self.limit:
            raise _Enough

    def step(self, action):
        out = self.env.step(action)
        self.keep()
        return out


def test_the_streams_poses_are_the_experts_episode(stream):
    env = TargetPoses(gym.make(ENV_ID, obs_mode="state", control_mode="pd_joint_pos", render_backend="none"), FRAMES)
    try:
        env.reset(seed=SEED)
        env.keep()
        with pytest.raises(_Enough):
            expert_for(ENV_ID)(env).run()
    finally:
        env.close()
    target = (stream.body_ids == stream.target_id).nonzero()[0, 0]
    torch.testing.assert_close(stream.poses[:, target], torch.stack(env.poses).float(), atol=1e-5, rtol=0)
    assert float((env.poses[-1][:3] - env.poses[0][:3]).norm()) > 0.03  # the cube is on its way


def test_the_truth_lies_on_what_the_cameras_see(stream):
    """Frame 0's target pixels, carried by the simulator's pose to the last frame, cover that
    frame's target pixels (128 px: about 2 mm between neighbouring pixels on the cube)."""
    frame0, last = stream.frames[0], stream.frames[-1]
    points0 = frame0.backproject(frame0.segmentation == stream.target_id)[0]
    seen = last.backproject(last.segmentation == stream.target_id)[0]
    ids = torch.full((len(points0),), stream.target_id)
    carried = BodyAttachment(points0, stream.body_poses(0, ids)).at(stream.body_poses(len(stream.frames) - 1, ids))
    gap, _ = cKDTree(carried.numpy()).query(seen.numpy())
    assert float(torch.tensor(gap).median()) < 0.003
    assert float((seen.mean(0) - points0.mean(0)).norm()) > 0.03


def test_the_bounds_true_centroid_rides_on_the_cube(stream):
    """The forecast bounds' truth: the true centroid at frame k is frame 0's, carried by the
    cube's recorded pose (scipy's rotations, quaternions x, y, z, w): R_k R_0^T (c_0 - p_0) + p_k."""
    centroids = true_target_centroids(stream).numpy()
    poses = stream.poses[:, (stream.body_ids == stream.target_id).nonzero()[0, 0]].double().numpy()
    rotations = Rotation.from_quat(poses[:, [4, 5, 6, 3]])
    local = rotations[0].inv().apply(centroids[0] - poses[0, :3])
    expected = rotations.apply(local) + poses[:, :3]
    assert abs(centroids - expected).max() < 1e-5
    assert float(torch.tensor(centroids[-1] - centroids[0]).norm()) > 0.03  # the cube moved


def test_the_robots_links_move_as_their_recorded_poses_say(stream):
    """The stream's robot link ids (``known_poses``' source): frame 0's pixels of each link,
    carried by that link's recorded pose to the last frame, lie on the link's pixels there, while
    the arm moves several cm; the moving target is not among them. Links come into view and go
    out of it as the arm moves, so the gap is measured from the smaller of the two point sets
    to the larger."""
    assert stream.target_id not in stream.robot_ids.tolist()
    frame0, last = stream.frames[0], stream.frames[-1]
    points0, _, ids0 = frame0.backproject(torch.isin(frame0.segmentation, stream.robot_ids))
    seen, _, seen_ids = last.backproject(torch.isin(last.segmentation, stream.robot_ids))
    carried = BodyAttachment(points0, stream.body_poses(0, ids0)).at(stream.body_poses(len(stream.frames) - 1, ids0))
    gaps, moved = [], []
    for link in seen_ids.unique().tolist():
        if int((ids0 == link).sum()) < 20 or int((seen_ids == link).sum()) < 20:
            continue  # a link barely in view at either end
        smaller, larger = sorted([carried[ids0 == link], seen[seen_ids == link]], key=len)
        gap, _ = cKDTree(larger.numpy()).query(smaller.numpy())
        gaps.append(float(torch.tensor(gap).median()))
        moved.append(float((carried[ids0 == link] - points0[ids0 == link]).norm(dim=-1).mean()))
    assert len(gaps) >= 4 and max(gaps) < 0.006, gaps  # about a pixel at 128 px on the far links
    assert max(moved) > 0.03, moved


@pytest.mark.parametrize("known_poses", [False, True], ids=["f_vel only", "robot links from their poses"])
def test_the_small_world_model_tracks_the_cube(stream, known_poses):
    """After every update the centroid of the cube's Gaussians is within 2 cm of their true
    centroid, while the cube moves about 5 cm, with the arm's Gaussians moved by f_vel or by
    the links' recorded poses. Measured on this stream before the history term (2 CPU threads,
    runs are not bit-reproducible): 0.7-0.8 cm mean and 0.9-1.3 cm worst over two runs; the
    paper's update alone (``--set label_codes=false lambda_points=0 lambda_rigidity=0
    velocity_window=0 relocate_error=0``) 2.4 cm mean and 3.7 cm worst, which this test fails."""
    model = WorldModel(world_model_config("small", {"known_poses": known_poses}))
    known = (lambda k: {"known_poses": stream.robot_poses(k)}) if known_poses else (lambda k: {})  # noqa: E731
    model.fit_canonical(stream.frames[0], **known(0))
    target = model.gaussians.labels == stream.target_id
    ids = model.gaussians.labels[target]
    truth = BodyAttachment(model.gaussians.means[target], stream.body_poses(0, ids))
    errors = []
    for k in range(1, len(stream.frames)):
        assert not model.update(stream.frames[k], k * stream.dt, **known(k)).rolled_back
        errors.append(traj_err(model.gaussians.means[target], truth.at(stream.body_poses(k, ids))))
    assert max(errors) < 0.02, errors

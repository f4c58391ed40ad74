"""The policy's configuration (LeRobot-style: a dataclass the model is built from, saved in
every checkpoint) and its named presets.

``small`` (the default) trains a visibly learning policy on 2 CPU cores in minutes; ``paper``
holds the 3DFA / PhysMani numbers (docs/background.md section 3): 120 channels, 8 heads, 3DFA's layer
counts, 110k iterations of backbone training, batch 64.
"""

from __future__ import annotations

import logging
from dataclasses import dataclass, field, replace

from physmani_ms.actions import ACTIONS, DEFAULT_HORIZON
from physmani_ms.config_overrides import config_from_dict, config_to_dict
from physmani_ms.world_model.config import WorldModelConfig, world_model_config

log = logging.getLogger(__name__)

HEADS = ("flow", "ddpm")
OFFSET_SCALE = 50.0
"""Steps: the keypose protocol's step offset is predicted divided by this."""
DYNAMICS = ("none", "oracle", "world_model")
TOKEN_STRIDES = (4, 8)
PROBE_STRIDES = (2, 4)
"""``probe_stride``s finer than the scene tokens: the ResNet encoder's stages at strides 2 and 4."""


@dataclass(frozen=True)
class PolicyConfig:
    # trunk
    dim: int = 60
    """D, channels of every token (3DFA: 120)."""
    heads: int = 4
    encoder_widths: tuple[int, ...] = (16, 32, 64)
    """Channels of the 2D encoder's three stages (strides 2, 4, 8); an FPN maps them to D at ``token_stride``."""
    token_stride: int = 8
    """Pixels per scene token along each image axis: 8 (3DFA) or 4 (4x the tokens; the trained
    ResNet only, CLIP's FPN is at 8). At 128 px and 8, a token spans 6-8 cm of the scene."""
    sample_fraction: float = 0.25
    """Share of the valid scene tokens kept by density sampling (3DFA: 1/4)."""
    density_neighbours: int = 8
    scene_language_layers: int = 1
    proprio_layers: int = 1
    trajectory_language_layers: int = 1
    trajectory_scene_layers: int = 1
    self_attention_layers: int = 2
    branch_layers: int = 1
    position_features: bool = False
    """Each scene token's xyz (normalised to the workspace) through an MLP, added to its features
    after the 2D encoder, so that attention's values carry where a token is (3DFA: RoPE alone)."""
    proprio_features: bool = False
    """The proprioception rows' poses (normalised xyz, 6D rotation) and finger openings through an
    MLP, added to the AdaLN condition, so that the trunk reads where the TCP is (3DFA: the
    history's xyz enters only as the RoPE positions of its slots)."""
    max_instruction_words: int = 16
    """Words of the learned instruction embedding (CLIP text: its 77 tokens)."""
    clip_weights: str | None = None
    """A local OpenAI-format CLIP RN50 checkpoint (clip.py): the 2D encoder is its frozen trunk
    with a trained FPN; None: a small ResNet trained from scratch. The file is read whenever the
    model is built, and its frozen weights are saved in the policy's checkpoints too."""
    clip_vocab: str | None = None
    """CLIP's BPE vocabulary file (bpe_simple_vocab_16e6.txt.gz): with ``clip_weights``, the
    instruction goes through the checkpoint's frozen text transformer; None: a learned embedding
    over the instructions' vocabulary."""
    # action (``physmani_ms/actions.py``)
    action: str = "chunk"
    """chunk: the J commanded TCP targets of steps t + 1 ... t + J, one trajectory token each
    (3DFA's trajectory mode); keypose: the next keypose and its step offset (one token)."""
    horizon: int = DEFAULT_HORIZON
    """chunk: J, the waypoints predicted per query (16 = 800 ms)."""
    query_every: int = 10
    """Steps between the proprioception rows (t - 2q, t - q, t): the closed loop's query spacing,
    which it must run with."""
    relative_actions: bool = False
    """The head's actions as offsets from the current TCP pose (position / ``relative_scale``,
    world frame; rotation q_tcp^-1 q in 6D), not world poses normalised to the workspace (3DFA)."""
    relative_scale: float = 0.2
    """m per unit of a relative action's position."""
    head: str = "flow"
    """flow: 3DFA's rectified flow; ddpm: 3D Diffuser Actor's denoising diffusion (heads.py)."""
    flow_steps: int = 10
    """flow: Euler steps at inference (PhysMani: 10)."""
    diffusion_steps: int = 100
    """ddpm: training steps, all run at inference (3DDA: 100)."""
    time_logit_std: float = 1.5
    """Training flow times t ~ sigmoid(N(0, std))."""
    position_weight: float = 30.0
    rotation_weight: float = 10.0
    offset_weight: float = 10.0
    """keypose: weight of the L1 loss on the step offset (in units of :data:`OFFSET_SCALE` steps)."""
    workspace: tuple[tuple[float, float], ...] = ((-0.45, 0.45), (-0.5, 0.5), (-0.05, 0.6))
    """m, world x, y, z bounds that positions are normalised to [-1, 1] in (fixed, as PhysMani)."""
    # dynamics (the future-aware module, future_aware.py)
    dynamics: str = "none"
    """none: the 3DFA backbone alone; through the future-aware module, world_model: PhysMani's
    online world model's Gaussians; oracle: the simulator's velocities (policy/dynamics.py)."""
    dynamics_points: int = 2048
    """oracle: points per observation (world_model: the world-model config's Gaussian count;
    PhysMani: 30000)."""
    world_model: WorldModelConfig = field(default_factory=WorldModelConfig)
    """world_model: the world model's config (world_model/config.py), saved with the policy and
    used as saved, in training features and in the closed loop."""
    future_neighbours: int = 8
    """K nearest Gaussians per scene token (PhysMani: 16; the small preset halves the module's cost)."""
    future_radius: float = 0.1
    """m; neighbours farther than this are masked (PhysMani: 0.2 in its normalised coordinates)."""
    future_blocks: int = 3
    future_velocity: bool = True
    """Table 4 ablation: False keeps the offsets only."""
    future_query: bool = True
    """Table 4 ablation: False replaces the learnable query by self-attention in the neighbourhood."""
    target_weight: float = 0.0
    """Weight of an auxiliary L1 loss (m) on the moving target's position at the observed step,
    located as the attention-weighted mean of the scene tokens' positions under one learned
    query (``ActionPolicy.locate_target``), so that the scene features learn to find it. Its
    labels are the simulator's (the samples' ``target_pose``), read in training only; 0: off."""
    target_condition: bool = False
    """With ``target_weight``: the located target's offset from the current TCP (world frame, /
    ``relative_scale``) through an MLP, added to the head's AdaLN condition, so that the actions
    can read where the target is (3DFA: the head finds it only through attention)."""
    target_actions: bool = False
    """With ``target_weight`` and ``relative_actions``: the waypoints' positions as offsets from the
    located target (``ActionPolicy.locate_target``; world frame, / ``relative_scale``) instead of
    from the current TCP, so that a chunk is anchored where the scene puts the target, not where
    the arm is; rotations stay turns from the TCP's. The head reads the located target without
    gradient (as origin, and in ``target_condition``'s condition): only the probe's loss trains it."""
    phase_origin: bool = False
    """With ``target_actions``: the origin is the located body the phase acts on
    (:data:`~physmani_ms.data.bodies.BODIES`): the body to grasp until a close command has been
    sent, then the moving target. A second probe (its own query and keys, the same
    ``target_weight`` on the samples' ``grasp_pose``) locates the body to grasp, and a phase logit
    (BCE on the samples' ``grasp_sent``) from the proprioception condition and the finger
    opening picks one: the true phase in training, the logit's (> 0: after the grasp) at inference."""
    grasp_probe_before: bool = False
    """With ``phase_origin``: the grasp probe's loss on the samples before the grasp only, where it
    is the origin (after it the body is in the hand, so a probe trained there too may learn to look
    at the gripper); the moving target's probe keeps every sample."""
    probe_stride: int = 0
    """With ``target_weight``: pixels per cell of the grid the probes locate on, 2 or 4 (the
    ResNet encoder at ``token_stride`` 8 only), or 0: the scene tokens themselves. A cell's
    features are its scene token's (after language and dynamics) plus a zero-initialised 1x1
    conv of the encoder's stage at that stride, and its position the mean of its valid pixels'
    points; a stride-8 token is about 7 cm wide at the table, a ball or a piece of rubbish 4-5 cm."""
    velocity_dropout: float = 0.15
    """Share of training samples whose velocities are zeroed (PhysMani's whole-sample dropout)."""
    inherited_lr_scale: float = 0.1
    """Stage 2: the learning rate of the parameters inherited from the stage-1 backbone, x lr."""
    # training
    augment_yaw: float = 0.0
    """rad: training samples turned by a yaw uniform in +-this about the vertical axis through the
    workspace's centre, scene and label together (``augmentation.py``; 0: off)."""
    augment_shift: float = 0.0
    """m: and shifted by up to this along world x and y."""
    lr: float = 1e-4
    warmup_steps: int = 0
    """Steps of linear learning-rate warmup from 0 to ``lr`` (3DFA: none, a constant rate)."""
    batch_size: int = 8
    steps: int = 2400
    val_every: int = 200
    val_samples: int = 256
    """Validation samples, drawn once (fixed seed) uniformly among the val split's frames."""
    checkpoint_every: int = 200
    grad_clip: float = 10.0

    def check(self) -> None:
        for name, allowed in (("head", HEADS), ("dynamics", DYNAMICS), ("action", ACTIONS)):
            if getattr(self, name) not in allowed:
                raise ValueError(f"invalid {name} {getattr(self, name)!r}; allowed: {', '.join(allowed)}")
        for name in ("horizon", "query_every", "val_samples"):
            if getattr(self, name) < 1:
                raise ValueError(f"invalid {name} {getattr(self, name)}; allowed: an int >= 1")
        if self.token_stride not in TOKEN_STRIDES or (self.clip_weights is not None and self.token_stride != 8):
            allowed = "8 (with clip_weights)" if self.clip_weights is not None else ", ".join(map(str, TOKEN_STRIDES))
            raise ValueError(f"invalid token_stride {self.token_stride}; allowed: {allowed}")
        self.world_model.check()
        if self.target_condition and self.target_weight <= 0:
            raise ValueError(f"target_condition needs the target probe; invalid target_weight {self.target_weight}; "
                             "allowed: > 0 with target_condition")
        if self.target_actions and (self.target_weight <= 0 or not self.relative_actions):
            raise ValueError(f"target_actions needs the target probe and relative actions; invalid target_weight "
                             f"{self.target_weight} / relative_actions {self.relative_actions}; allowed: "
                             "target_weight > 0 and relative_actions=true")
        if self.grasp_probe_before and not self.phase_origin:
            raise ValueError("grasp_probe_before needs phase_origin; invalid phase_origin False; "
                             "allowed: phase_origin=true with grasp_probe_before")
        if self.phase_origin and not self.target_actions:
            raise ValueError(f"phase_origin needs target_actions; invalid target_actions {self.target_actions}; "
                             "allowed: target_actions=true with phase_origin")
        if self.probe_stride and (self.probe_stride not in PROBE_STRIDES or self.token_stride != 8
                                  or self.clip_weights is not None or self.target_weight <= 0):
            raise ValueError(f"invalid probe_stride {self.probe_stride} (token_stride {self.token_stride}, target_weight "
                             f"{self.target_weight}, clip_weights {self.clip_weights!r}); allowed: 0, or "
                             f"{' or '.join(map(str, PROBE_STRIDES))} with token_stride 8, target_weight > 0 and no clip_weights")
        if self.clip_vocab is not None and self.clip_weights is None:
            raise ValueError(f"clip_vocab {self.clip_vocab!r} needs clip_weights, the checkpoint with the text weights")
        if self.dim % self.heads or self.dim % 6 or (self.dim // 6) % 2:
            raise ValueError(f"invalid dim {self.dim}; allowed: a multiple of heads ({self.heads}) and of 12 (3D RoPE)")

    def to_dict(self) -> dict:
        return config_to_dict(self)

    @classmethod
    def from_dict(cls, values: dict) -> PolicyConfig:
        """The config of :meth:`to_dict`. A checkpoint from before world-model configs were saved
        holds a preset name (``world_model_preset``): it loads with that preset's config as it is
        now, and says so in one line."""
        values = dict(values)
        if "world_model_preset" in values:
            name = values.pop("world_model_preset")
            if values.get("dynamics") == "world_model":
                log.warning("the checkpoint names world-model preset %r but not its config; using %r as defined now",
                            name, name)
            values["world_model"] = config_to_dict(world_model_config(name))
        return config_from_dict(cls, values)


THREE_DFA_TRAINING = {name: PolicyConfig.__dataclass_fields__[name].default
                      for name in ("relative_actions", "lr", "warmup_steps")}
"""3DFA's action frame and rate: the fields' defaults, and ``paper``'s (``small`` departs from them)."""

PRESETS = {
    # small: actions relative to the TCP and a 5x rate after a warmup, measured to learn at CPU
    # scale (docs/policy.md, "Timed chunks at small scale"); the architecture is 3DFA's
    "small": PolicyConfig(relative_actions=True, lr=5e-4, warmup_steps=100),
    "paper": PolicyConfig(dim=120, heads=8, encoder_widths=(64, 128, 256), scene_language_layers=2,
                          proprio_layers=3, trajectory_language_layers=1, trajectory_scene_layers=2,
                          self_attention_layers=4, branch_layers=2, max_instruction_words=53,
                          dynamics_points=30_000, future_neighbours=16,
                          batch_size=64, steps=110_000, val_every=4000, checkpoint_every=4000),
}


def policy_config(name: str, **overrides) -> PolicyConfig:
    if name not in PRESETS:
        raise ValueError(f"invalid preset {name!r}; allowed: {', '.join(PRESETS)}")
    config = replace(PRESETS[name], **overrides)
    config.check()
    return config

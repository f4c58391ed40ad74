"""The policy: a 3D FlowMatch Actor (3DFA) trunk with a rectified-flow or DDPM head, predicting
the timed action of ``physmani_ms/actions.py``.

Inputs: a :class:`~physmani_ms.policy.observation.PolicyObservation` and instructions (words of
``data/instructions.py``'s vocabulary). Output, by ``config.action``: ``waypoints`` [B, J, 8], each
a TCP position (world m), quaternion (wxyz) and gripper openness (1 open, 0 closed), with their
step ``offsets`` [B, J] from the query: for ``chunk`` the J commanded targets of steps t + 1 ...
t + J (offsets 1 ... J), for ``keypose`` the next keypose (J = 1) and its predicted offset.

1. A 2D encoder per camera: a small ResNet trained from scratch (strides 2..16), or CLIP RN50's
   frozen trunk from a local checkpoint (``clip.py``); an FPN to D channels at stride 8 (the
   ResNet: at ``token_stride`` 4 or 8). Each token is lifted to 3D at the mean of its valid
   pixels' points (with
   ``position_features``, that point through an MLP is added to its features).
2. Language tokens: a learned word embedding, or CLIP's frozen text transformer (``clip.py``)
   through a linear map. Scene tokens attend to them; with ``dynamics`` other than ``none``, the
   future-aware module's dynamics tokens are added to them (``future_aware.py``).
3. Density sampling keeps the ``sample_fraction`` of valid tokens sparsest in feature space,
   for the self-attention; cross-attention sees all valid tokens.
4. The proprioception history (TCP xyz) attends to the scene (RoPE); flattened through an MLP
   and added to the flow-time embedding, it is the AdaLN condition (with ``proprio_features``,
   the three rows' poses and finger openings, normalised, through an MLP are added too; with
   ``target_condition``, the offset from the TCP of the target that ``locate_target`` finds).
5. Each noisy waypoint (normalised xyz, 6D rotation; with ``relative_actions``, its offset and
   turn from the current TCP pose, or with ``target_actions`` its offset from the located
   target (with ``phase_origin``, the located body the phase acts on) and turn from the TCP's
   rotation) is one trajectory token at its (noisy) world position, plus a learned embedding of its index (3DFA's trajectory mode); the J tokens attend
   to language, then to the scene (RoPE + AdaLN), then self-attention over [trajectory; sampled
   scene] (RoPE + AdaLN); position and rotation branches read each out, and the openness logit
   (and, for ``keypose``, the step offset) is read from the position branch.

The head (``heads.py``) makes the noisy waypoints and their target: 3DFA's rectified flow
(``head="flow"``, the trunk predicts a velocity) or 3DDA's DDPM (``head="ddpm"``, it predicts the
noise), over all J waypoints at once. Loss, as both: 30 L1 on position + 10 L1 on rotation of the
prediction against the target, + BCE on openness, over every waypoint; ``keypose`` adds
``offset_weight`` L1 on the offset / :data:`~physmani_ms.policy.config.OFFSET_SCALE`.
"""

from __future__ import annotations

import torch
from torch import nn

from physmani_ms.data.instructions import PARAPHRASES
from physmani_ms.policy import clip
from physmani_ms.policy.config import OFFSET_SCALE, PROBE_STRIDES, PolicyConfig
from physmani_ms.policy.future_aware import FutureAwareModule
from physmani_ms.policy.heads import Generators, make_head
from physmani_ms.policy.layers import AttentionLayer, density_sample, sinusoids
from physmani_ms.policy.observation import PolicyObservation, from_pointcloud_obs
from physmani_ms.rotations import quat_conjugate, quat_multiply, quat_to_6d, sixd_to_quat

ACTION_DIM = 9  # normalised xyz + 6D rotation
FINGER_OPENING = 0.08  # m, the Panda's fingers fully open (the proprioception's last value)

VOCABULARY = ("<pad>", "<unk>", *sorted({w for options in PARAPHRASES.values() for p in options for w in p.split()}))


def tokenize(instructions: list[str], length: int) -> tuple[torch.Tensor, torch.Tensor]:
    """Word ids [B, length] (lower-cased, split on spaces; unknown words -> <unk>) and mask."""
    index = {w: i for i, w in enumerate(VOCABULARY)}
    ids = torch.zeros((len(instructions), length), dtype=torch.long)
    for row, text in enumerate(instructions):
        words = [index.get(w, 1) for w in text.lower().split()][:length]
        ids[row, :len(words)] = torch.tensor(words, dtype=torch.long)
    return ids, ids > 0


class _Block(nn.Module):
    def __init__(self, cin: int, cout: int, stride: int):
        super().__init__()
        self.body = nn.Sequential(nn.Conv2d(cin, cout, 3, stride, 1, bias=False), nn.GroupNorm(8, cout), nn.ReLU(),
                                  nn.Conv2d(cout, cout, 3, 1, 1, bias=False), nn.GroupNorm(8, cout))
        self.skip = nn.Sequential(nn.Conv2d(cin, cout, 1, stride, bias=False), nn.GroupNorm(8, cout))

    def forward(self, x):
        return torch.relu(self.body(x) + self.skip(x))


class ImageEncoder(nn.Module):
    """A small ResNet trained from scratch: stages at strides 2, 4, 8, 16; an FPN returns D
    channels at ``stride`` 8 (lateral stride 8 + upsampled lateral stride 16, then a 3x3 conv)
    or 4 (that sum upsampled and added to a lateral stride 4 before the conv)."""

    def __init__(self, widths: tuple[int, ...], dim: int, stride: int = 8):
        super().__init__()
        chans = (3, *widths, 2 * widths[-1])
        self.stages = nn.ModuleList(_Block(chans[i], chans[i + 1], 2) for i in range(4))
        self.lateral8, self.lateral16 = nn.Conv2d(chans[3], dim, 1), nn.Conv2d(chans[4], dim, 1)
        self.lateral4 = nn.Conv2d(chans[2], dim, 1) if stride == 4 else None
        self.smooth = nn.Conv2d(dim, dim, 3, 1, 1)

    def forward(self, rgb: torch.Tensor) -> torch.Tensor:
        """[N, 3, H, W] in [0, 1] -> [N, D, H/s, W/s] at the stride s."""
        return self.features_and_stages(rgb)[0]

    def features_and_stages(self, rgb: torch.Tensor) -> tuple[torch.Tensor, list[torch.Tensor]]:
        """:meth:`forward`'s features, and the four stages' outputs (strides 2, 4, 8, 16)."""
        x = (rgb - 0.5) / 0.5
        outs = []
        for stage in self.stages:
            x = stage(x)
            outs.append(x)
        up = lambda t, like: nn.functional.interpolate(t, size=like.shape[-2:], mode="nearest")  # noqa: E731
        features = self.lateral8(outs[2]) + up(self.lateral16(outs[3]), outs[2])
        if self.lateral4 is not None:
            features = self.lateral4(outs[1]) + up(features, outs[1])
        return self.smooth(features), outs


def _cell_positions(xyz: torch.Tensor, valid: torch.Tensor, stride: int, b: int) -> tuple[torch.Tensor, torch.Tensor]:
    """Per ``stride`` x ``stride`` pixel cell of each camera: the mean of its valid pixels'
    points [B, C*h*w, 3] (world m) and whether it has any [B, C*h*w], from ``xyz`` [B*C, 3, H, W]
    (zero where invalid) and ``valid`` [B*C, 1, H, W]."""
    count = nn.functional.avg_pool2d(valid, stride)  # share of valid pixels per cell
    pos = nn.functional.avg_pool2d(xyz, stride) / count.clamp_min(1e-6)
    pos = pos.reshape(b, -1, 3, pos.shape[-2] * pos.shape[-1]).permute(0, 1, 3, 2).reshape(b, -1, 3)
    return pos, count.reshape(b, -1) > 0


def _mlp(cin: int, dim: int, cout: int) -> nn.Sequential:
    return nn.Sequential(nn.Linear(cin, dim), nn.GELU(), nn.Linear(dim, cout))


class ActionPolicy(nn.Module):
    def __init__(self, config: PolicyConfig):
        super().__init__()
        config.check()
        self.config = config
        d, h = config.dim, config.heads
        clip_state = clip.load_state_dict(config.clip_weights) if config.clip_weights else None
        self.encoder = (ImageEncoder(config.encoder_widths, d, config.token_stride) if clip_state is None
                        else clip.ClipImageEncoder(clip_state, config.clip_weights, d))
        self.clip_text = None
        if config.clip_vocab:
            self.clip_text = clip.ClipTextEncoder(clip_state, config.clip_weights, config.clip_vocab)
            self.text_in = nn.Linear(clip.TEXT_WIDTH, d)
        else:
            self.words = nn.Embedding(len(VOCABULARY), d)
            self.word_positions = nn.Parameter(torch.zeros(config.max_instruction_words, d))
        self.position_in = _mlp(3, d, d) if config.position_features else None
        layers = lambda n, adaln=False: nn.ModuleList(AttentionLayer(d, h, adaln) for _ in range(n))  # noqa: E731
        self.scene_language = layers(config.scene_language_layers)
        self.future = None if config.dynamics == "none" else FutureAwareModule(
            d, h, config.future_neighbours, config.future_radius, config.future_blocks,
            config.future_velocity, config.future_query)
        self.proprio_slots = nn.Parameter(torch.randn(3, d) * 0.02)
        self.proprio_scene = layers(config.proprio_layers)
        self.proprio_out = _mlp(3 * d, d, d)
        self.proprio_in = _mlp(3 * 10, d, d) if config.proprio_features else None
        self.time_mlp = _mlp(d, d, d)
        self.waypoints = config.horizon if config.action == "chunk" else 1
        self.trajectory_in = nn.Linear(ACTION_DIM, d)
        self.waypoint_index = nn.Parameter(torch.randn(self.waypoints, d) * 0.02)
        self.trajectory_language = layers(config.trajectory_language_layers)
        self.trajectory_scene = layers(config.trajectory_scene_layers, adaln=True)
        self.self_attention = layers(config.self_attention_layers, adaln=True)
        self.position_branch = layers(config.branch_layers, adaln=True)
        self.rotation_branch = layers(config.branch_layers, adaln=True)
        self.position_out, self.rotation_out, self.open_out = _mlp(d, d, 3), _mlp(d, d, 6), _mlp(d, d, 1)
        self.offset_out = _mlp(d, d, 1) if config.action == "keypose" else None
        self.target_query = nn.Parameter(torch.randn(d) * 0.02) if config.target_weight > 0 else None
        self.target_key = nn.Linear(d, d) if config.target_weight > 0 else None
        self.target_in = _mlp(3, d, d) if config.target_condition else None
        self.grasp_query = nn.Parameter(torch.randn(d) * 0.02) if config.phase_origin else None
        self.grasp_key = nn.Linear(d, d) if config.phase_origin else None
        self.phase_out = _mlp(d + 1, d, 1) if config.phase_origin else None
        self.probe_lateral = None
        if config.probe_stride:
            stage_channels = config.encoder_widths[PROBE_STRIDES.index(config.probe_stride)]
            self.probe_lateral = nn.Conv2d(stage_channels, d, 1)
            nn.init.zeros_(self.probe_lateral.weight)  # the probes start on their scene tokens' features
            nn.init.zeros_(self.probe_lateral.bias)
        self.head = make_head(config)
        lo, hi = torch.tensor(config.workspace, dtype=torch.float32).unbind(-1)
        self.register_buffer("workspace_lo", lo, persistent=False)
        self.register_buffer("workspace_hi", hi, persistent=False)

    # ---------------------------------------------------------------- normalisation
    def normalize_position(self, p: torch.Tensor) -> torch.Tensor:
        return 2 * (p - self.workspace_lo) / (self.workspace_hi - self.workspace_lo) - 1

    def denormalize_position(self, p: torch.Tensor) -> torch.Tensor:
        return (p + 1) / 2 * (self.workspace_hi - self.workspace_lo) + self.workspace_lo

    def encode_action(self, waypoints: torch.Tensor, tcp: torch.Tensor, origin: torch.Tensor | None = None) -> torch.Tensor:
        """[B, J, 8] waypoints (xyz, wxyz, open) -> [B, J, 9] head target: normalised xyz and 6D
        rotation, or with ``relative_actions`` the offset from ``origin`` [B, 3] (world m; the
        current TCP pose ``tcp`` [B, 7]'s position by default, :meth:`context`'s ``origin``) / ``relative_scale``
        and the turn from the TCP's rotation (``q_tcp^-1 q``)."""
        if not self.config.relative_actions:
            return torch.cat([self.normalize_position(waypoints[..., :3]), quat_to_6d(waypoints[..., 3:7])], dim=-1)
        origin = tcp[:, :3] if origin is None else origin
        turn = quat_multiply(quat_conjugate(tcp[:, None, 3:7]).expand_as(waypoints[..., 3:7]), waypoints[..., 3:7])
        return torch.cat([(waypoints[..., :3] - origin[:, None]) / self.config.relative_scale, quat_to_6d(turn)], dim=-1)

    def action_positions(self, x: torch.Tensor, origin: torch.Tensor) -> torch.Tensor:
        """World positions [B, J, 3] of actions ``x`` [B, J, >= 3] (:meth:`encode_action`'s form)
        relative to ``origin`` [B, 3] (unused without ``relative_actions``)."""
        if not self.config.relative_actions:
            return self.denormalize_position(x[..., :3])
        return origin[:, None] + x[..., :3] * self.config.relative_scale

    def decode_action(self, x: torch.Tensor, tcp: torch.Tensor, origin: torch.Tensor | None = None) -> torch.Tensor:
        """Actions ``x`` [B, J, 9] -> world poses [B, J, 7] (xyz, wxyz); ``origin`` as :meth:`encode_action`'s."""
        q = sixd_to_quat(x[..., 3:])
        if self.config.relative_actions:
            q = quat_multiply(tcp[:, None, 3:7].expand_as(q), q)
        return torch.cat([self.action_positions(x, tcp[:, :3] if origin is None else origin), q], dim=-1)

    # ---------------------------------------------------------------- trunk
    def encode_scene(self, obs: PolicyObservation, instructions: list[str]):
        """Scene tokens [B, N, D] with positions [B, N, 3] and mask; language tokens and mask; and
        the probes' grid (``probe_stride``): its features [B, M, D], positions and mask, or the
        scene tokens' own where ``probe_stride`` is 0."""
        b, c, hh, ww, _ = obs.rgb.shape
        # contiguous: this CPU torch build aborts in the conv backward on a channels-last input
        rgb = obs.rgb.reshape(b * c, hh, ww, 3).permute(0, 3, 1, 2).contiguous().float() / 255
        if self.probe_lateral is None:
            feats = self.encoder(rgb)  # [B*C, D, h, w]
        else:
            feats, stages = self.encoder.features_and_stages(rgb)
        d, h, w = feats.shape[1:]
        tokens = feats.reshape(b, c, d, h * w).permute(0, 1, 3, 2).reshape(b, c * h * w, d)
        valid = obs.valid.reshape(b * c, 1, hh, ww).float()
        xyz = obs.xyz.reshape(b * c, hh, ww, 3).permute(0, 3, 1, 2) * valid
        pos, mask = _cell_positions(xyz, valid, self.config.token_stride, b)
        if self.position_in is not None:
            tokens = tokens + self.position_in(self.normalize_position(pos)) * mask[..., None]
        language, lang_mask = self.encode_language(instructions, tokens.device)
        for layer in self.scene_language:
            tokens = layer(tokens, language, context_mask=lang_mask)
        if self.future is not None:
            if obs.gaussians is None:
                raise ValueError(f"this policy (dynamics={self.config.dynamics!r}) needs the observation's "
                                 "gaussians and components; none were given")
            tokens = tokens + self.future(pos, obs.gaussians, obs.components) * mask[..., None]
        probe = (tokens, pos, mask)
        if self.probe_lateral is not None:
            fine = stages[PROBE_STRIDES.index(self.config.probe_stride)]
            grid = tokens.reshape(b * c, h, w, d).permute(0, 3, 1, 2)
            grid = nn.functional.interpolate(grid, size=fine.shape[-2:], mode="nearest") + self.probe_lateral(fine)
            probe_pos, probe_mask = _cell_positions(xyz, valid, self.config.probe_stride, b)
            probe = (grid.reshape(b, c, d, -1).permute(0, 1, 3, 2).reshape(b, -1, d), probe_pos, probe_mask)
        return tokens, pos, mask, language, lang_mask, probe

    def encode_language(self, instructions: list[str], device) -> tuple[torch.Tensor, torch.Tensor]:
        """Language tokens [B, L, D] and mask [B, L]: CLIP text through a linear map, or the
        learned word embedding (+ positions)."""
        if self.clip_text is not None:
            hidden, mask = self.clip_text(instructions)
            return self.text_in(hidden.to(device)), mask.to(device)
        ids, mask = tokenize(instructions, self.config.max_instruction_words)
        ids, mask = ids.to(device), mask.to(device)
        mask[:, 0] = True  # an empty instruction still attends to its <pad> slot
        return self.words(ids) + self.word_positions, mask

    def context(self, obs: PolicyObservation, instructions: list[str], after_grasp: torch.Tensor | None = None) -> dict:
        """Everything the head's prediction needs that does not depend on its time: the scene
        and language tokens, the density-sampled scene tokens, and ``condition``, the AdaLN
        condition's time-free part: the proprioception embedding (with ``target_condition``, plus
        that of the located ``target``'s offset from the TCP), and ``origin`` [B, 3], where relative
        actions start: the TCP, or with ``target_actions`` the located target. With
        ``target_actions`` the head reads the located target detached, in the condition too.
        With ``phase_origin`` it also holds ``grasp`` [B, 3], the located body to grasp, and
        ``phase_logit`` [B] (> 0: after the grasp), and the origin is ``grasp`` or ``target`` by
        ``after_grasp`` [B] bool where given (training: the true phase), else by the logit."""
        tokens, pos, mask, language, lang_mask, probe = self.encode_scene(obs, instructions)
        b = tokens.shape[0]
        proprio = obs.proprio
        rows = proprio[:, -3:] if proprio.shape[1] >= 3 else proprio[:, :1].expand(b, 3, -1)
        history = rows[..., :3]
        slots = self.proprio_slots.expand(b, -1, -1)
        for layer in self.proprio_scene:
            slots = layer(slots, tokens, history, pos, mask)
        embedding = self.proprio_out(slots.reshape(b, -1))
        if self.proprio_in is not None:
            pose = torch.cat([self.normalize_position(history), quat_to_6d(rows[..., 3:7]),
                              rows[..., 7:8] / FINGER_OPENING], dim=-1)
            embedding = embedding + self.proprio_in(pose.reshape(b, -1))
        count = max(1, round(self.config.sample_fraction * tokens.shape[1]))
        keep = density_sample(tokens, mask, count, self.config.density_neighbours)
        gather = lambda t_: torch.gather(t_, 1, keep[..., None].expand(-1, -1, t_.shape[-1]))  # noqa: E731
        ctx = dict(tokens=tokens, pos=pos, mask=mask, language=language, lang_mask=lang_mask,
                   condition=embedding, tcp=proprio[:, -1, :7], sampled=gather(tokens), sampled_pos=gather(pos),
                   sampled_mask=torch.gather(mask, 1, keep), probe=probe)
        ctx["origin"] = ctx["tcp"][:, :3]
        if self.target_in is not None or self.config.target_actions:
            ctx["target"] = self.locate_target(ctx)
            located = ctx["target"]
            if self.config.phase_origin:
                ctx["grasp"] = self._locate(ctx, self.grasp_key, self.grasp_query)
                opening = proprio[:, -1, 7:8] / FINGER_OPENING
                ctx["phase_logit"] = self.phase_out(torch.cat([ctx["condition"], opening], dim=-1))[:, 0]
                after = ctx["phase_logit"] > 0 if after_grasp is None else after_grasp.to(torch.bool)
                located = torch.where(after[:, None], ctx["target"], ctx["grasp"])
            # with target_actions the head reads the located target but does not train it: only
            # the probe's loss does (the action loss, through the condition, pulled it off the cube)
            read = located.detach() if self.config.target_actions else located
            if self.target_in is not None:
                ctx["condition"] = ctx["condition"] + self.target_in((read - ctx["tcp"][:, :3]) / self.config.relative_scale)
            if self.config.target_actions:
                ctx["origin"] = read
        return ctx

    def predict(self, ctx: dict, x_t: torch.Tensor, t: torch.Tensor):
        """The head's prediction [B, J, 9] (flow: velocity; ddpm: noise), the openness logits
        [B, J] and the offset [B] (``keypose``, in :data:`OFFSET_SCALE` steps; else None) for noisy
        actions ``x_t`` [B, J, 9] at head times ``t`` [B], given :meth:`context`."""
        tokens, pos, mask, language, lang_mask = (ctx[k] for k in ("tokens", "pos", "mask", "language", "lang_mask"))
        sampled, sampled_pos, sampled_mask = ctx["sampled"], ctx["sampled_pos"], ctx["sampled_mask"]
        cond = self.time_mlp(sinusoids(t, self.config.dim)) + ctx["condition"]
        j = x_t.shape[1]
        traj = self.trajectory_in(x_t) + self.waypoint_index
        traj_pos = self.action_positions(x_t.clamp(-1.5, 1.5), ctx["origin"])
        for layer in self.trajectory_language:
            traj = layer(traj, language, context_mask=lang_mask)
        for layer in self.trajectory_scene:
            traj = layer(traj, tokens, traj_pos, pos, mask, cond)
        joint = torch.cat([traj, sampled], dim=1)
        joint_pos = torch.cat([traj_pos, sampled_pos], dim=1)
        joint_mask = torch.cat([torch.ones_like(sampled_mask[:, :1]).expand(-1, j), sampled_mask], dim=1)
        for layer in self.self_attention:
            joint = layer(joint, joint, joint_pos, joint_pos, joint_mask, cond)
        position, rotation = joint, joint
        for layer in self.position_branch:
            position = layer(position, position, joint_pos, joint_pos, joint_mask, cond)
        for layer in self.rotation_branch:
            rotation = layer(rotation, rotation, joint_pos, joint_pos, joint_mask, cond)
        prediction = torch.cat([self.position_out(position[:, :j]), self.rotation_out(rotation[:, :j])], dim=-1)
        offset = None if self.offset_out is None else self.offset_out(position[:, 0])[:, 0]
        return prediction, self.open_out(position[:, :j])[..., 0], offset

    # ---------------------------------------------------------------- training and inference
    def draw_noise(self, b: int, generator: torch.Generator | None = None) -> dict[str, torch.Tensor]:
        """The training noise of ``b`` samples, drawn on the (CPU) ``generator``: which samples keep
        their velocities (whole-sample dropout) and the head's noise; rows can be sliced."""
        return dict(keep=torch.rand(b, generator=generator) >= self.config.velocity_dropout,
                    **self.head.draw((b, self.waypoints, ACTION_DIM), generator))

    def locate_target(self, ctx: dict) -> torch.Tensor:
        """The moving target's position [B, 3] (world m) as the scene tokens' positions weighted
        by the softmax, over valid tokens, of their keys against one learned query, given
        :meth:`context` (``config.target_weight > 0``)."""
        return self._locate(ctx, self.target_key, self.target_query)

    def _locate(self, ctx: dict, key: nn.Linear, query: torch.Tensor) -> torch.Tensor:
        """Position [B, 3] (world m): the valid cells' positions of the probes' grid (``ctx["probe"]``:
        the scene tokens, or the ``probe_stride`` grid) weighted by the softmax of their ``key``s
        against ``query``."""
        tokens, pos, mask = ctx["probe"]
        scores = key(tokens) @ query / self.config.dim ** 0.5
        weights = scores.masked_fill(~mask, float("-inf")).softmax(dim=1)
        return (weights[..., None] * pos).sum(dim=1)

    def forward(self, obs: PolicyObservation, instructions: list[str], waypoints: torch.Tensor,
                noise: dict[str, torch.Tensor], offsets: torch.Tensor | None = None,
                target_position: torch.Tensor | None = None, grasp_position: torch.Tensor | None = None,
                grasp_sent: torch.Tensor | None = None) -> tuple[torch.Tensor, dict]:
        """The head's loss for target ``waypoints`` [B, J, 8] (``keypose``: J = 1, with its step
        ``offsets`` [B]) under :meth:`draw_noise`'s ``noise`` (B rows, its ``keep`` applied to the
        velocity components); with ``config.target_weight`` and ``target_position`` [B, 3] (world
        m), the auxiliary target loss too (``target``, m); with ``phase_origin``, the body to
        grasp's ``grasp_position`` [B, 3] (world m; its probe's loss, ``grasp``, m, weighted as
        ``target``; with ``grasp_probe_before``, over the samples before the grasp) and
        ``grasp_sent`` [B] bool (the phase: the origin's choice and the ``phase`` BCE). Returns (loss, its parts). The forward pass, so that DDP syncs its gradients."""
        if obs.components is not None:
            keep = noise["keep"].float().to(obs.components.device)
            obs = PolicyObservation(**{**obs.__dict__, "components": obs.components * keep[:, None, None]})
        ctx = self.context(obs, instructions, grasp_sent)
        x0 = self.encode_action(waypoints, ctx["tcp"], ctx["origin"])
        x_t, t, target = self.head.noisy(x0, noise)
        prediction, open_logit, offset = self.predict(ctx, x_t, t)
        parts = dict(position=(prediction[..., :3] - target[..., :3]).abs().mean(),
                     rotation=(prediction[..., 3:] - target[..., 3:]).abs().mean(),
                     openness=nn.functional.binary_cross_entropy_with_logits(open_logit, waypoints[..., 7]))
        total = (self.config.position_weight * parts["position"] + self.config.rotation_weight * parts["rotation"]
                 + parts["openness"])
        if offset is not None:
            parts["offset"] = (offset - offsets.float() / OFFSET_SCALE).abs().mean()
            total = total + self.config.offset_weight * parts["offset"]
        if self.target_query is not None and target_position is not None:
            located = ctx["target"] if "target" in ctx else self.locate_target(ctx)
            parts["target"] = (located - target_position).abs().mean()
            total = total + self.config.target_weight * parts["target"]
        if self.config.phase_origin and grasp_position is not None:
            error = (ctx["grasp"] - grasp_position).abs().mean(dim=-1)
            if self.config.grasp_probe_before and grasp_sent is not None:
                before = (~grasp_sent.to(torch.bool)).float()
                parts["grasp"] = (error * before).sum() / before.sum().clamp_min(1)  # 0 in a batch after the grasp
            else:
                parts["grasp"] = error.mean()
            total = total + self.config.target_weight * parts["grasp"]
        if self.config.phase_origin and grasp_sent is not None:
            parts["phase"] = nn.functional.binary_cross_entropy_with_logits(ctx["phase_logit"], grasp_sent.float())
            total = total + parts["phase"]
        return total, {k: float(v.detach()) for k, v in parts.items()}

    @torch.no_grad()
    def select_action(self, obs: PolicyObservation | dict, instructions: list[str],
                      generator: Generators = None) -> tuple[torch.Tensor, torch.Tensor]:
        """``(waypoints [B, J, 8], offsets [B, J])``: world xyz, wxyz and openness in {0, 1}, and
        each waypoint's step offset from the query (``chunk``: 1 ... J; ``keypose``: the predicted
        one, >= 1). The head's noise comes from ``generator`` (one, or one per sample): re-seeded
        the same way, a query is deterministic. ``obs``: a :class:`PolicyObservation`, or the dict of
        ``gym.make(id, obs_mode="pointcloud")`` as it is (its proprioception history is then the
        current TCP alone; a dynamics source's features need a ``PolicyObservation``, as the eval
        harness builds)."""
        waypoints, offsets, _ = self.select_action_with_context(obs, instructions, generator)
        return waypoints, offsets

    @torch.no_grad()
    def select_action_with_context(self, obs: PolicyObservation | dict, instructions: list[str],
                                   generator: Generators = None) -> tuple[torch.Tensor, torch.Tensor, dict]:
        """:meth:`select_action`'s waypoints and offsets, and the :meth:`context` they were read
        from (its located bodies, origin and phase logit), computed once."""
        if isinstance(obs, dict):
            obs = from_pointcloud_obs(obs).to(next(self.parameters()).device)
        ctx = self.context(obs, instructions)
        last = {}

        def predict(x_t, t):
            prediction, last["open"], last["offset"] = self.predict(ctx, x_t, t)
            return prediction

        b = obs.rgb.shape[0]
        x = self.head.sample(predict, (b, self.waypoints, ACTION_DIM), obs.xyz.device, generator)
        waypoints = torch.cat([self.decode_action(x, ctx["tcp"], ctx["origin"]), (last["open"] > 0).float()[..., None]], dim=-1)
        if last["offset"] is None:
            offsets = torch.arange(1, self.waypoints + 1, device=x.device).expand(b, -1)
        else:
            offsets = (last["offset"] * OFFSET_SCALE).round().clamp_min(1).long()[:, None]
        return waypoints, offsets, ctx

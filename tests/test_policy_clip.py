"""CLIP RN50 from a local OpenAI-format checkpoint: a randomly initialised state dict with
OpenAI's RN50 keys and shapes (written out here from the published architecture, layer4 and
attnpool included) loads into the policy's frozen encoders and stays frozen through training;
the BPE tokenizer against ids worked out by hand on a small vocabulary file; the text encoder is
causal; bad files are one line."""

import gzip
import warnings

import pytest
import torch
from torch import nn

from physmani_ms.policy.clip import Tokenizer, load_state_dict
from physmani_ms.policy.config import policy_config
from physmani_ms.policy.model import ActionPolicy
from physmani_ms.policy.observation import PolicyObservation

TINY = dict(dim=12, heads=2, batch_size=2)


def _bn(state, key, channels, generator):
    state[f"{key}.weight"] = 1 + 0.1 * torch.randn(channels, generator=generator)
    state[f"{key}.bias"] = 0.1 * torch.randn(channels, generator=generator)
    state[f"{key}.running_mean"] = 0.1 * torch.randn(channels, generator=generator)
    state[f"{key}.running_var"] = 0.5 + torch.rand(channels, generator=generator)
    state[f"{key}.num_batches_tracked"] = torch.tensor(0)


def _openai_rn50_state_dict() -> dict:
    g = torch.Generator().manual_seed(0)
    w = lambda *shape: 0.05 * torch.randn(shape, generator=g)  # noqa: E731
    state = {}
    for i, (cin, cout) in enumerate([(3, 32), (32, 32), (32, 64)], start=1):
        state[f"visual.conv{i}.weight"] = w(cout, cin, 3, 3)
        _bn(state, f"visual.bn{i}", cout, g)
    inplanes = 64
    for layer, blocks in enumerate([3, 4, 6, 3], start=1):
        planes = 64 * 2 ** (layer - 1)
        for block in range(blocks):
            key = f"visual.layer{layer}.{block}"
            state[f"{key}.conv1.weight"] = w(planes, inplanes, 1, 1)
            state[f"{key}.conv2.weight"] = w(planes, planes, 3, 3)
            state[f"{key}.conv3.weight"] = w(4 * planes, planes, 1, 1)
            for bn, channels in (("bn1", planes), ("bn2", planes), ("bn3", 4 * planes)):
                _bn(state, f"{key}.{bn}", channels, g)
            if block == 0:
                state[f"{key}.downsample.0.weight"] = w(4 * planes, inplanes, 1, 1)
                _bn(state, f"{key}.downsample.1", 4 * planes, g)
            inplanes = 4 * planes
    state["visual.attnpool.positional_embedding"] = w(50, 2048)
    for proj, (cout, cin) in dict(k_proj=(2048, 2048), q_proj=(2048, 2048), v_proj=(2048, 2048),
                                  c_proj=(1024, 2048)).items():
        state[f"visual.attnpool.{proj}.weight"], state[f"visual.attnpool.{proj}.bias"] = w(cout, cin), w(cout)
    state["token_embedding.weight"] = w(49408, 512)
    state["positional_embedding"] = w(77, 512)
    for block in range(12):
        key = f"transformer.resblocks.{block}"
        state.update({f"{key}.attn.in_proj_weight": w(1536, 512), f"{key}.attn.in_proj_bias": w(1536),
                      f"{key}.attn.out_proj.weight": w(512, 512), f"{key}.attn.out_proj.bias": w(512),
                      f"{key}.mlp.c_fc.weight": w(2048, 512), f"{key}.mlp.c_fc.bias": w(2048),
                      f"{key}.mlp.c_proj.weight": w(512, 2048), f"{key}.mlp.c_proj.bias": w(512)})
        for ln in ("ln_1", "ln_2"):
            state[f"{key}.{ln}.weight"], state[f"{key}.{ln}.bias"] = 1 + w(512), w(512)
    state["ln_final.weight"], state["ln_final.bias"] = 1 + w(512), w(512)
    state["text_projection"] = w(512, 1024)
    state["logit_scale"] = torch.tensor(4.6052)
    state.update(input_resolution=torch.tensor(224), context_length=torch.tensor(77), vocab_size=torch.tensor(49408))
    return state


VOCAB_LINES = ["#version: 0.2", "p i", "c k</w>", "pi ck</w>", "u p</w>"]
# ids: 256 byte symbols, their 256 "</w>" forms, then one per merge, then start and end
PI, PICK, UP, SOT, EOT = 512, 514, 515, 516, 517  # 513: "ck</w>"


@pytest.fixture(scope="module")
def clip_files(tmp_path_factory):
    root = tmp_path_factory.mktemp("clip")
    state = _openai_rn50_state_dict()
    torch.save(state, root / "RN50.pt")
    with gzip.open(root / "vocab.txt.gz", "wt", encoding="utf-8") as f:
        f.write("\n".join(VOCAB_LINES) + "\n")
    return root / "RN50.pt", root / "vocab.txt.gz", state


def test_the_tokenizer_gives_the_hand_worked_ids(clip_files):
    tokenizer = Tokenizer(clip_files[1])
    ids = tokenizer.tokenize("Pick   UP a").tolist()
    # "a" has no merge: its byte symbol (the 65th printable, after "!".."`") with "</w>": 256 + 64
    assert ids[:5] == [SOT, PICK, UP, 256 + 64, EOT] and ids[5:] == [0] * 72
    # "pic": "p i" merges, then no merge joins "pi" and "c</w>"
    assert tokenizer.tokenize("pic").tolist()[:4] == [SOT, PI, 256 + ord("c") - ord("!"), EOT]


def _observation(b=2, side=32):
    g = torch.Generator().manual_seed(1)
    return PolicyObservation(rgb=torch.randint(0, 255, (b, 4, side, side, 3), generator=g, dtype=torch.uint8),
                             xyz=torch.rand((b, 4, side, side, 3), generator=g) * 0.4,
                             valid=torch.ones((b, 4, side, side), dtype=torch.bool),
                             segmentation=torch.zeros((b, 4, side, side), dtype=torch.int16),
                             proprio=torch.rand((b, 3, 8), generator=g))


def test_a_clip_checkpoint_loads_frozen_and_stays_frozen(clip_files):
    path, vocab, state = clip_files
    model = ActionPolicy(policy_config("small", clip_weights=str(path), clip_vocab=str(vocab), **TINY))
    trunk, text = model.encoder.trunk, model.clip_text
    assert torch.equal(trunk.layer3[5].conv3.weight, state["visual.layer3.5.conv3.weight"])
    assert torch.equal(getattr(trunk.layer1[0].downsample, "1").running_var, state["visual.layer1.0.downsample.1.running_var"])
    assert torch.equal(text.transformer.resblocks[11].attn.in_proj_weight,
                       state["transformer.resblocks.11.attn.in_proj_weight"])
    assert not any(p.requires_grad for p in [*trunk.parameters(), *text.parameters()])
    frozen = {k: v.clone() for k, v in [*trunk.state_dict().items(), *text.state_dict().items()]}
    fpn = model.encoder.lateral8.weight.clone()
    optimizer = torch.optim.AdamW([p for p in model.parameters() if p.requires_grad], lr=1e-3)
    model.train()
    waypoints = torch.tensor([[0.1, 0.0, 0.1, 1.0, 0.0, 0.0, 0.0, 1.0]]).expand(2, model.waypoints, 8)
    loss, _ = model(_observation(), ["pick up the cube", "insert the peg"], waypoints,
                    model.draw_noise(2, torch.Generator().manual_seed(0)))
    loss.backward()
    optimizer.step()
    after = {**trunk.state_dict(), **text.state_dict()}
    assert all(torch.equal(frozen[k], after[k]) for k in frozen)  # BatchNorm statistics included
    assert not torch.equal(fpn, model.encoder.lateral8.weight)
    assert model.encoder(torch.rand(3, 3, 64, 64)).shape == (3, 12, 8, 8)


def test_the_text_encoder_is_causal(clip_files):
    path, vocab, state = clip_files
    model = ActionPolicy(policy_config("small", clip_weights=str(path), clip_vocab=str(vocab), **TINY))
    hidden, mask = model.clip_text(["pick up", "pick a"])
    assert mask.sum(1).tolist() == [4, 4]  # start, two tokens, end
    torch.testing.assert_close(hidden[0, :2], hidden[1, :2])  # the shared prefix: start, "pick"
    assert not torch.allclose(hidden[0, 2], hidden[1, 2])


class _Node(nn.Module):
    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return x


def _torchscript_archive(state: dict, path) -> None:
    """``state`` as OpenAI ships it: a TorchScript archive whose state dict has these keys."""
    root = _Node()
    for key, value in state.items():
        *parents, leaf = key.split(".")
        node = root
        for name in parents:
            if name not in node._modules:
                node.add_module(name, _Node())
            node = node._modules[name]
        node.register_buffer(leaf, value)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", DeprecationWarning)
        torch.jit.script(root).save(str(path))


def test_a_torchscript_checkpoint_reads_as_its_state_dict(clip_files, tmp_path):
    _, _, state = clip_files
    _torchscript_archive(state, tmp_path / "RN50_jit.pt")
    loaded = load_state_dict(tmp_path / "RN50_jit.pt")
    assert loaded.keys() == state.keys() and all(torch.equal(loaded[k], state[k]) for k in state)


def test_bad_clip_files_are_one_line(clip_files, tmp_path):
    path, vocab, _ = clip_files
    not_clip = tmp_path / "other.pt"
    torch.save({"weight": torch.zeros(2)}, not_clip)
    cases = [(dict(clip_weights=str(tmp_path / "none.pt")), "CLIP checkpoint .* does not exist"),
             (dict(clip_weights=str(not_clip)), "not an OpenAI-format CLIP RN50 checkpoint"),
             (dict(clip_weights=str(path), clip_vocab=str(tmp_path / "none.gz")), "CLIP vocabulary .* does not exist")]
    for overrides, needle in cases:
        with pytest.raises(ValueError, match=needle) as err:
            ActionPolicy(policy_config("small", **overrides, **TINY))
        assert "\n" not in str(err.value)
    with pytest.raises(ValueError, match="clip_vocab .* needs clip_weights"):
        policy_config("small", clip_vocab=str(vocab))

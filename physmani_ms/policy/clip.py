"""CLIP RN50 from a local OpenAI-format checkpoint: the policy's frozen 2D encoder and text
encoder when the user has the weights (3DFA uses CLIP RN50 for vision and CLIP text for the
instruction; docs/background.md section 3). Nothing is downloaded.

The checkpoint is OpenAI's ``RN50.pt``: a TorchScript archive of the whole model, or the same
state dict saved with ``torch.save``. Its keys: ``visual.*`` (the ModifiedResNet: a 3-conv stem,
then Bottleneck stages ``layer1..4`` of 3/4/6/3 blocks at width 64, anti-aliased by average
pooling, and ``attnpool``), and the text transformer (``token_embedding`` [49408, 512],
``positional_embedding`` [77, 512], ``transformer.resblocks.{0..11}``, ``ln_final``,
``text_projection``). Only the stages the policy reads are built and loaded: the stem and
``layer1..3`` (strides 4, 4, 8, 16; 64, 256, 512, 1024 channels), and the text transformer up to
``ln_final`` (its last hidden state, 512-d per token). Images are normalised with CLIP's mean
and std; every loaded module stays frozen and in eval mode (BatchNorm statistics included).

The tokenizer is CLIP's byte-level BPE, read from its vocabulary file
(``bpe_simple_vocab_16e6.txt.gz``, which the CLIP package ships, not the checkpoint): the text is
lower-cased and whitespace-collapsed, split by CLIP's pattern (words, single digits, other
symbol runs; letters and digits as Python's ``re`` defines them, which equals CLIP's ``regex``
classes on ASCII text; ``ftfy``'s repairs are not applied), then merged by rank. A token sequence
is ``<|startoftext|>`` + tokens + ``<|endoftext|>``, zero-padded to 77.
"""

from __future__ import annotations

import gzip
import re
import warnings
from collections import OrderedDict
from functools import lru_cache
from pathlib import Path

import torch
from torch import nn

CONTEXT = 77
MEAN = (0.48145466, 0.4578275, 0.40821073)
STD = (0.26862954, 0.26130258, 0.27577711)
TEXT_WIDTH, TEXT_LAYERS, TEXT_HEADS = 512, 12, 8
VOCAB_SIZE = 49408


def load_state_dict(path: str | Path) -> dict[str, torch.Tensor]:
    """The state dict of an OpenAI-format checkpoint (TorchScript archive or ``torch.save``d
    state dict); a one-line error if the file is missing or neither."""
    path = Path(path)
    if not path.is_file():
        raise ValueError(f"CLIP checkpoint {str(path)!r} does not exist")
    try:
        with warnings.catch_warnings():  # torch.jit is deprecated, and OpenAI's files are TorchScript
            warnings.simplefilter("ignore", DeprecationWarning)
            return dict(torch.jit.load(str(path), map_location="cpu").state_dict())
    except RuntimeError:
        pass
    try:
        state = torch.load(path, map_location="cpu", weights_only=True)
    except Exception as err:  # noqa: BLE001  (any unreadable file gets the same one line)
        raise ValueError(f"{str(path)!r} is not a CLIP checkpoint ({type(err).__name__})") from None
    if not isinstance(state, dict) or "visual.conv1.weight" not in state:
        raise ValueError(f"{str(path)!r} is not an OpenAI-format CLIP RN50 checkpoint (no visual.conv1.weight)")
    return state


def _load_part(module: nn.Module, state: dict[str, torch.Tensor], prefix: str, path: str | Path) -> None:
    """Load ``module`` from the keys under ``prefix``; every key it has must be there, shapes equal."""
    own = module.state_dict()
    part = {k[len(prefix):]: v for k, v in state.items() if k.startswith(prefix) and k[len(prefix):] in own}
    missing = sorted(set(own) - set(part))
    if missing:
        raise ValueError(f"{str(path)!r} is not a CLIP RN50 checkpoint: no {prefix}{missing[0]}")
    wrong = next((k for k in own if own[k].shape != part[k].shape), None)
    if wrong is not None:
        raise ValueError(f"{str(path)!r}: {prefix}{wrong} is {tuple(part[wrong].shape)}, RN50 has {tuple(own[wrong].shape)}")
    module.load_state_dict(part)
    module.requires_grad_(False)


class _Frozen(nn.Module):
    def train(self, mode: bool = True):
        return super().train(False)  # frozen weights and BatchNorm statistics


# ------------------------------------------------------------------------------------ vision
class Bottleneck(nn.Module):
    def __init__(self, inplanes: int, planes: int, stride: int = 1):
        super().__init__()
        self.conv1, self.bn1 = nn.Conv2d(inplanes, planes, 1, bias=False), nn.BatchNorm2d(planes)
        self.conv2, self.bn2 = nn.Conv2d(planes, planes, 3, padding=1, bias=False), nn.BatchNorm2d(planes)
        self.avgpool = nn.AvgPool2d(stride) if stride > 1 else nn.Identity()
        self.conv3, self.bn3 = nn.Conv2d(planes, 4 * planes, 1, bias=False), nn.BatchNorm2d(4 * planes)
        self.downsample = None
        if stride > 1 or inplanes != 4 * planes:
            self.downsample = nn.Sequential(OrderedDict([
                ("-1", nn.AvgPool2d(stride)), ("0", nn.Conv2d(inplanes, 4 * planes, 1, bias=False)),
                ("1", nn.BatchNorm2d(4 * planes))]))

    def forward(self, x):
        out = torch.relu(self.bn1(self.conv1(x)))
        out = self.avgpool(torch.relu(self.bn2(self.conv2(out))))
        out = self.bn3(self.conv3(out))
        return torch.relu(out + (x if self.downsample is None else self.downsample(x)))


class ResNetTrunk(_Frozen):
    """CLIP's ModifiedResNet up to ``layer3`` (RN50: 3/4/6 blocks, width 64)."""

    def __init__(self, layers: tuple[int, ...] = (3, 4, 6), width: int = 64):
        super().__init__()
        self.conv1, self.bn1 = nn.Conv2d(3, width // 2, 3, stride=2, padding=1, bias=False), nn.BatchNorm2d(width // 2)
        self.conv2, self.bn2 = nn.Conv2d(width // 2, width // 2, 3, padding=1, bias=False), nn.BatchNorm2d(width // 2)
        self.conv3, self.bn3 = nn.Conv2d(width // 2, width, 3, padding=1, bias=False), nn.BatchNorm2d(width)
        self.avgpool = nn.AvgPool2d(2)
        inplanes, stages = width, []
        for i, blocks in enumerate(layers):
            planes = width * 2 ** i
            stage = [Bottleneck(inplanes, planes, 1 if i == 0 else 2)]
            inplanes = 4 * planes
            stage += [Bottleneck(inplanes, planes) for _ in range(1, blocks)]
            stages.append(nn.Sequential(*stage))
        self.layer1, self.layer2, self.layer3 = stages
        self.register_buffer("mean", torch.tensor(MEAN).view(1, 3, 1, 1), persistent=False)
        self.register_buffer("std", torch.tensor(STD).view(1, 3, 1, 1), persistent=False)

    def forward(self, rgb: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """[N, 3, H, W] in [0, 1] -> features at strides 8 (layer2, 512 ch) and 16 (layer3, 1024)."""
        x = (rgb - self.mean) / self.std
        for conv, bn in ((self.conv1, self.bn1), (self.conv2, self.bn2), (self.conv3, self.bn3)):
            x = torch.relu(bn(conv(x)))
        x = self.layer1(self.avgpool(x))
        x8 = self.layer2(x)
        return x8, self.layer3(x8)


class ClipImageEncoder(nn.Module):
    """The frozen RN50 trunk of a checkpoint's state dict (:func:`load_state_dict` of ``path``),
    then a trained FPN to D channels at stride 8 (lateral stride 8 + upsampled lateral stride 16,
    then a 3x3 conv), as ``ImageEncoder``."""

    def __init__(self, state: dict, path: str | Path, dim: int):
        super().__init__()
        self.trunk = ResNetTrunk()
        _load_part(self.trunk, state, "visual.", path)
        self.lateral8, self.lateral16 = nn.Conv2d(512, dim, 1), nn.Conv2d(1024, dim, 1)
        self.smooth = nn.Conv2d(dim, dim, 3, 1, 1)

    def forward(self, rgb: torch.Tensor) -> torch.Tensor:
        """[N, 3, H, W] in [0, 1] -> [N, D, H/8, W/8]."""
        with torch.no_grad():
            x8, x16 = self.trunk(rgb)
        top = nn.functional.interpolate(self.lateral16(x16), size=x8.shape[-2:], mode="nearest")
        return self.smooth(self.lateral8(x8) + top)


# ------------------------------------------------------------------------------------ text
class _QuickGELU(nn.Module):
    def forward(self, x):
        return x * torch.sigmoid(1.702 * x)


class _TextBlock(nn.Module):
    def __init__(self, width: int, heads: int):
        super().__init__()
        self.attn = nn.MultiheadAttention(width, heads)
        self.ln_1, self.ln_2 = nn.LayerNorm(width), nn.LayerNorm(width)
        self.mlp = nn.Sequential(OrderedDict([("c_fc", nn.Linear(width, 4 * width)), ("gelu", _QuickGELU()),
                                              ("c_proj", nn.Linear(4 * width, width))]))

    def forward(self, x, mask):  # x [L, B, W], sequence first as CLIP's
        y = self.ln_1(x)
        x = x + self.attn(y, y, y, need_weights=False, attn_mask=mask)[0]
        return x + self.mlp(self.ln_2(x))


class _Transformer(nn.Module):
    def __init__(self, width: int, layers: int, heads: int):
        super().__init__()
        self.resblocks = nn.ModuleList(_TextBlock(width, heads) for _ in range(layers))


class ClipTextEncoder(_Frozen):
    """CLIP's text transformer (causal) of a checkpoint's state dict (:func:`load_state_dict` of
    ``path``), and its tokenizer; the last hidden state after ``ln_final``, [B, 77, 512], with the
    mask of the tokens up to ``<|endoftext|>``."""

    def __init__(self, state: dict, path: str | Path, vocab_path: str | Path):
        super().__init__()
        self.tokenizer = Tokenizer(vocab_path)
        self.token_embedding = nn.Embedding(VOCAB_SIZE, TEXT_WIDTH)
        self.positional_embedding = nn.Parameter(torch.empty(CONTEXT, TEXT_WIDTH))
        self.transformer = _Transformer(TEXT_WIDTH, TEXT_LAYERS, TEXT_HEADS)
        self.ln_final = nn.LayerNorm(TEXT_WIDTH)
        _load_part(self, state, "", path)
        self.register_buffer("causal", torch.full((CONTEXT, CONTEXT), float("-inf")).triu(1), persistent=False)

    def forward(self, instructions: list[str]) -> tuple[torch.Tensor, torch.Tensor]:
        ids = torch.stack([self.tokenizer.tokenize(text) for text in instructions]).to(self.causal.device)
        with torch.no_grad():
            x = (self.token_embedding(ids) + self.positional_embedding).permute(1, 0, 2)
            for block in self.transformer.resblocks:
                x = block(x, self.causal)
            hidden = self.ln_final(x.permute(1, 0, 2))
        end = (ids == self.tokenizer.eot).int().argmax(-1)
        return hidden, torch.arange(CONTEXT, device=ids.device)[None] <= end[:, None]


@lru_cache(maxsize=1)
def _bytes_to_unicode() -> dict[int, str]:
    """CLIP's (GPT-2's) reversible map of the 256 bytes to printable unicode characters."""
    printable = [*range(ord("!"), ord("~") + 1), *range(ord("¡"), ord("¬") + 1), *range(ord("®"), ord("ÿ") + 1)]
    codes, extra = list(printable), 0
    for b in range(256):
        if b not in printable:
            printable.append(b)
            codes.append(256 + extra)
            extra += 1
    return dict(zip(printable, map(chr, codes)))


class Tokenizer:
    """CLIP's BPE tokenizer over a vocabulary file (see the module docstring)."""

    PATTERN = re.compile(r"<\|startoftext\|>|<\|endoftext\|>|'s|'t|'re|'ve|'m|'ll|'d|[^\W\d_]+|\d|[^\s\w]+|_+")

    def __init__(self, vocab_path: str | Path):
        path = Path(vocab_path)
        if not path.is_file():
            raise ValueError(f"CLIP vocabulary {str(path)!r} does not exist (bpe_simple_vocab_16e6.txt.gz)")
        lines = gzip.open(path, "rt", encoding="utf-8").read().split("\n")[1:VOCAB_SIZE - 256 - 2 + 1]
        merges = [tuple(line.split()) for line in lines if line.strip()]
        vocab = list(_bytes_to_unicode().values())
        vocab += [v + "</w>" for v in vocab] + ["".join(m) for m in merges] + ["<|startoftext|>", "<|endoftext|>"]
        self.encoder = {token: i for i, token in enumerate(vocab)}
        self.ranks = {merge: i for i, merge in enumerate(merges)}
        self.sot, self.eot = self.encoder["<|startoftext|>"], self.encoder["<|endoftext|>"]

    def bpe(self, token: str) -> list[str]:
        word = [*token[:-1], token[-1] + "</w>"]
        while len(word) > 1:
            pairs = set(zip(word, word[1:]))
            best = min(pairs, key=lambda pair: self.ranks.get(pair, float("inf")))
            if best not in self.ranks:
                break
            merged, i = [], 0
            while i < len(word):
                if i + 1 < len(word) and (word[i], word[i + 1]) == best:
                    merged.append(word[i] + word[i + 1])
                    i += 2
                else:
                    merged.append(word[i])
                    i += 1
            word = merged
        return word

    def encode(self, text: str) -> list[int]:
        byte_map = _bytes_to_unicode()
        ids = []
        for token in self.PATTERN.findall(" ".join(text.split()).lower()):
            ids += [self.encoder[piece] for piece in self.bpe("".join(byte_map[b] for b in token.encode("utf-8")))]
        return ids

    def tokenize(self, text: str) -> torch.Tensor:
        """[77] token ids: start, the text's tokens (truncated), end, zeros."""
        ids = [self.sot, *self.encode(text)][:CONTEXT - 1] + [self.eot]
        return torch.tensor(ids + [0] * (CONTEXT - len(ids)), dtype=torch.long)

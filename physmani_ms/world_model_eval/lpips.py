"""LPIPS (Zhang et al. 2018, AlexNet variant) in plain torch, from a local weights file.

No weights ship with physmani-ms and none can be downloaded here (docs/background.md Sec. 2), so LPIPS is
computed only when a user passes a file. The file is a torch state dict with the key layout of
``lpips.LPIPS(net="alex").state_dict()`` (lpips 0.1), which holds the AlexNet backbone and the
linear heads together; on a machine with ``lpips`` and internet::

    torch.save(lpips.LPIPS(net="alex").state_dict(), "lpips_alex.pth")

Keys: ``scaling_layer.{shift,scale}``, ``net.slice{1..5}.<i>.{weight,bias}`` (torchvision's
``alexnet().features`` indices 0, 3, 6, 8, 10) and ``lin{0..4}.model.1.weight``.

Images are [B, H, W, 3] RGB in [0, 1]; the distance is per image [B]: the sum over the five
layers of the spatial mean of the linear head applied to the squared difference of the
channel-normalised features.
"""

from __future__ import annotations

import pickle
from collections import OrderedDict
from pathlib import Path

import torch
from torch import nn

# (first index in alexnet.features, in channels, out channels, kernel, stride, padding), and
# whether a 3x3/2 max-pool precedes the conv.
ALEXNET = ((0, 3, 64, 11, 4, 2, False), (3, 64, 192, 5, 1, 2, True), (6, 192, 384, 3, 1, 1, True),
           (8, 384, 256, 3, 1, 1, False), (10, 256, 256, 3, 1, 1, False))


class _Head(nn.Module):
    def __init__(self, channels: int):
        super().__init__()
        self.model = nn.Sequential(nn.Dropout(), nn.Conv2d(channels, 1, 1, bias=False))


class _Backbone(nn.Module):
    def __init__(self):
        super().__init__()
        for n, (index, cin, cout, k, s, p, pool) in enumerate(ALEXNET, start=1):
            # Named by their index in alexnet.features, as lpips' state dict has them.
            layers = [(str(index - 1), nn.MaxPool2d(3, 2))] if pool else []
            layers += [(str(index), nn.Conv2d(cin, cout, k, s, p)), (str(index + 1), nn.ReLU())]
            self.add_module(f"slice{n}", nn.Sequential(OrderedDict(layers)))

    def forward(self, x: torch.Tensor) -> list[torch.Tensor]:
        feats = []
        for n in range(1, 6):
            x = getattr(self, f"slice{n}")(x)
            feats.append(x)
        return feats


class LPIPS(nn.Module):
    def __init__(self):
        super().__init__()
        self.register_buffer("shift", torch.tensor([-0.030, -0.088, -0.188])[None, :, None, None])
        self.register_buffer("scale", torch.tensor([0.458, 0.448, 0.450])[None, :, None, None])
        self.net = _Backbone()
        for n, spec in enumerate(ALEXNET):
            self.add_module(f"lin{n}", _Head(spec[2]))

    def _load_from_state_dict(self, state_dict, prefix, *args, **kwargs):
        # lpips keeps the input scaling in a sub-module; here it is two buffers.
        for name in ("shift", "scale"):
            key = f"{prefix}scaling_layer.{name}"
            if key in state_dict:
                state_dict[f"{prefix}{name}"] = state_dict.pop(key)
        super()._load_from_state_dict(state_dict, prefix, *args, **kwargs)

    @classmethod
    def from_file(cls, path: str | Path) -> "LPIPS":
        model = cls()
        try:
            state = torch.load(path, map_location="cpu", weights_only=True)
            model.load_state_dict(dict(state))
        except (OSError, RuntimeError, TypeError, ValueError, pickle.UnpicklingError) as err:
            first = str(err).strip().splitlines()[0] if str(err).strip() else type(err).__name__
            raise ValueError(f"LPIPS weights file {str(path)!r} is not an lpips.LPIPS(net='alex') state dict: {first}") from None
        return model.eval().requires_grad_(False)

    @torch.no_grad()
    def forward(self, a: torch.Tensor, b: torch.Tensor) -> torch.Tensor:
        """Distances [B] between image batches [B, H, W, 3] in [0, 1]."""
        fa, fb = (self.net((2 * x.permute(0, 3, 1, 2) - 1 - self.shift) / self.scale) for x in (a, b))
        total = 0.0
        for n, (xa, xb) in enumerate(zip(fa, fb)):
            xa = xa / (xa.pow(2).sum(1, keepdim=True).sqrt() + 1e-10)
            xb = xb / (xb.pow(2).sum(1, keepdim=True).sqrt() + 1e-10)
            total = total + getattr(self, f"lin{n}").model((xa - xb) ** 2).mean((2, 3))[:, 0]
        return total

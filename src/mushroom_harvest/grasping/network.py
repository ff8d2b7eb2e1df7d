"""VGN's network (Breyer et al. 2020, ethz-asl/vgn ``networks.py``) and its checkpoint file.

A fully convolutional 3D encoder-decoder on the 40^3 TSDF grid: three stride-2 convolutions
(40 -> 20 -> 10 -> 5 voxels) and three convolutions each followed by nearest-neighbour upsampling
back to 40^3, then three heads per voxel: grasp quality (sigmoid), the hand's orientation as a
unit quaternion [x, y, z, w] (normalised), and the opening width in voxels. VGN's filters are
``encoder (16, 32, 64)``, ``decoder (64, 32, 16)`` with kernels ``(5, 3, 3)`` / ``(3, 3, 5)`` and
5^3 heads: 313k parameters. ``width_scale`` scales every filter count (1.0 is VGN's network).

The checkpoint is a ``torch.save`` dictionary of tensors and plain values only (read with
``weights_only=True``: loading never runs code from the file):
``{"format": CHECKPOINT_FORMAT, "net": {...NetConfig...}, "train": {...training settings and
results...}, "state_dict": {...}}``.
"""

from __future__ import annotations

from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Any, cast

import torch
import torch.nn.functional as fn
from torch import nn

from ..config import ConfigError

CHECKPOINT_FORMAT = "mushroom-harvest vgn v1"


#: Filters of the encoder's or decoder's three stages.
Filters = tuple[int, int, int]


@dataclass(frozen=True)
class NetConfig:
    """The network's shape (stored in the checkpoint)."""

    resolution: int = 40
    encoder: tuple[int, int, int] = (16, 32, 64)
    decoder: tuple[int, int, int] = (64, 32, 16)

    @staticmethod
    def scaled(width_scale: float, resolution: int = 40) -> NetConfig:
        """VGN's filters times ``width_scale`` (at least 2 each)."""
        base = NetConfig(resolution)
        enc = cast(Filters, tuple(max(2, round(c * width_scale)) for c in base.encoder))
        dec = cast(Filters, tuple(max(2, round(c * width_scale)) for c in base.decoder))
        return NetConfig(resolution, enc, dec)

    def to_dict(self) -> dict[str, Any]:
        return {"resolution": self.resolution, "encoder": list(self.encoder), "decoder": list(self.decoder)}

    @staticmethod
    def from_dict(d: dict[str, Any]) -> NetConfig:
        enc, dec = tuple(int(c) for c in d["encoder"]), tuple(int(c) for c in d["decoder"])
        if len(enc) != 3 or len(dec) != 3 or min(enc + dec) < 1:
            raise ValueError(f"bad filters {enc} {dec}")
        res = int(d["resolution"])
        if res % 8:
            raise ValueError(f"resolution {res} is not a multiple of 8")
        return NetConfig(res, cast(Filters, enc), cast(Filters, dec))


def _conv(cin: int, cout: int, k: int, stride: int = 1) -> nn.Conv3d:
    return nn.Conv3d(cin, cout, k, stride=stride, padding=k // 2)


class VgnNet(nn.Module):
    """VGN's ConvNet; ``forward(x)`` with ``x`` (B, 1, R, R, R) gives quality (B, R, R, R) in
    (0, 1), quaternions (B, 4, R, R, R) of unit norm and widths (B, R, R, R) in voxels."""

    def __init__(self, cfg: NetConfig | None = None) -> None:
        super().__init__()
        self.cfg = cfg or NetConfig()
        e, d = self.cfg.encoder, self.cfg.decoder
        self.enc1, self.enc2, self.enc3 = _conv(1, e[0], 5, 2), _conv(e[0], e[1], 3, 2), _conv(e[1], e[2], 3, 2)
        self.dec1, self.dec2, self.dec3 = _conv(e[2], d[0], 3), _conv(d[0], d[1], 3), _conv(d[1], d[2], 5)
        self.qual, self.rot, self.width = _conv(d[2], 1, 5), _conv(d[2], 4, 5), _conv(d[2], 1, 5)

    def features(self, x: torch.Tensor) -> torch.Tensor:
        """The decoder's output (B, C, R, R, R), what the three heads convolve."""
        r = self.cfg.resolution
        x = fn.relu(self.enc1(x))
        x = fn.relu(self.enc2(x))
        x = fn.relu(self.enc3(x))
        x = fn.interpolate(fn.relu(self.dec1(x)), size=r // 4)
        x = fn.interpolate(fn.relu(self.dec2(x)), size=r // 2)
        return fn.interpolate(fn.relu(self.dec3(x)), size=r)

    def forward(self, x: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        x = self.features(x)
        return (torch.sigmoid(self.qual(x))[:, 0], fn.normalize(self.rot(x), dim=1), self.width(x)[:, 0])

    def heads_at(self, feat: torch.Tensor, b: torch.Tensor, i: torch.Tensor, j: torch.Tensor,
                 k: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        """The heads evaluated only at voxels (b, i, j, k): quality (N,), quaternion (N, 4), width
        (N,), equal to ``forward``'s values there. Training needs the heads only where there are
        labels; the three 5^3 heads over all 40^3 voxels are over half of a forward pass."""
        kh = self.qual.kernel_size[0]
        h = kh // 2
        padded = fn.pad(feat, (h, h, h, h, h, h))
        o = torch.arange(kh, device=feat.device)
        di, dj, dk = torch.meshgrid(o, o, o, indexing="ij")
        ii = i[:, None] + di.reshape(1, -1)
        jj = j[:, None] + dj.reshape(1, -1)
        kk = k[:, None] + dk.reshape(1, -1)
        patch = padded[b[:, None], :, ii, jj, kk]            # (N, kh^3, C)
        patch = patch.permute(0, 2, 1).reshape(len(b), -1)    # (N, C * kh^3), the conv weight's order
        weight = torch.cat([self.qual.weight, self.rot.weight, self.width.weight]).reshape(6, -1)
        bias = torch.cat([self.qual.bias, self.rot.bias, self.width.bias])
        out = patch @ weight.T + bias
        return torch.sigmoid(out[:, 0]), fn.normalize(out[:, 1:5], dim=1), out[:, 5]


def parameter_count(net: nn.Module) -> int:
    return sum(p.numel() for p in net.parameters())


def save_checkpoint(path: str | Path, net: VgnNet, train: dict[str, Any]) -> None:
    """Write the weights with the network's shape and the training settings and results."""
    Path(path).parent.mkdir(parents=True, exist_ok=True)
    state = {k: v.detach().cpu().clone() for k, v in net.state_dict().items()}
    torch.save({"format": CHECKPOINT_FORMAT, "net": net.cfg.to_dict(), "train": train, "state_dict": state}, path)


def load_checkpoint(path: str | Path, device: str = "cpu") -> tuple[VgnNet, dict[str, Any]]:
    """The network of a checkpoint (in eval mode) and its training record. Any wrong, truncated
    or mismatched file is one ConfigError line; nothing in the file is executed."""
    p = Path(path)
    if not p.is_file():
        raise ConfigError(f"{p}: no such VGN checkpoint")
    try:
        data = torch.load(p, map_location=device, weights_only=True)
    except Exception as exc:  # the weights-only unpickler raises many kinds of error on a bad file
        text = str(exc).strip()
        if "Weights only load failed" in text:
            why = next((ln.strip() for ln in text.splitlines() if "Unsupported" in ln or "global" in ln.lower()),
                       "it holds objects other than tensors and plain values")
            reason = f"refused by the weights-only loader: {why}"
        else:
            reason = text.splitlines()[0] if text else type(exc).__name__
        raise ConfigError(f"{p}: not a readable VGN checkpoint ({reason[:200]})") from None
    if not isinstance(data, dict) or data.get("format") != CHECKPOINT_FORMAT:
        raise ConfigError(f"{p}: not a mushroom-harvest VGN checkpoint (expected format {CHECKPOINT_FORMAT!r})")
    try:
        cfg = NetConfig.from_dict(data["net"])
    except (KeyError, TypeError, ValueError) as exc:
        raise ConfigError(f"{p}: bad network configuration in the checkpoint ({exc})") from None
    net = VgnNet(cfg)
    try:
        net.load_state_dict(data["state_dict"], strict=True)
    except (KeyError, RuntimeError, TypeError) as exc:
        first = str(exc).strip().splitlines()
        raise ConfigError(f"{p}: weights do not match the network {asdict(cfg)} "
                          f"({' '.join(first[:2])[:200]})") from None
    net.to(device).eval()
    return net, dict(data.get("train", {}))

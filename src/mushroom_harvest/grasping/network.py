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

VGN's own weights (ethz-asl/vgn, e.g. its released ``vgn_conv.pth``) are a bare state dict in VGN's
layout: ``encoder.conv1..3``, ``decoder.conv1..3``, ``conv_qual``, ``conv_rot``, ``conv_width``
(each ``.weight`` and ``.bias``), the same tensors as ``VgnNet``'s ``enc1..3``, ``dec1..3``,
``qual``, ``rot``, ``width`` (``VGN_KEY_MAP``; VGN's decoder upsamples to 10, 20 and 40 voxels after
its three convolutions, as ``VgnNet.features`` does at resolution 40). ``load_weights`` reads
either layout, or a bare state dict in this project's layout, and says which it found: the layout
decides the grasp conventions the network was trained with (``vgn.GraspConvention``).
"""

from __future__ import annotations

from collections.abc import Mapping
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Any, cast

import torch
import torch.nn.functional as fn
from torch import nn

from ..config import ConfigError

CHECKPOINT_FORMAT = "mushroom-harvest vgn v1"

#: VGN's module names (ethz-asl/vgn ``networks.py``, ``ConvNet``) -> ``VgnNet``'s.
VGN_KEY_MAP: dict[str, str] = {
    "encoder.conv1": "enc1", "encoder.conv2": "enc2", "encoder.conv3": "enc3",
    "decoder.conv1": "dec1", "decoder.conv2": "dec2", "decoder.conv3": "dec3",
    "conv_qual": "qual", "conv_rot": "rot", "conv_width": "width",
}

#: What ``load_weights`` found in a file.
LAYOUT_PROJECT = "mushroom-harvest"   # this project's checkpoint, or a bare state dict of ``VgnNet``
LAYOUT_VGN = "ethz-asl/vgn"           # a bare state dict in VGN's layout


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

    def head_weights(self) -> tuple[torch.Tensor, torch.Tensor]:
        """The three heads as one convolution of 6 output channels (quality, quaternion, width):
        the same numbers as the three, one pass over the features (on a CPU, three 5^3
        convolutions over 40^3 voxels cost ~3x one: each re-reads the 16 x 5^3 neighbourhoods)."""
        weight = torch.cat([self.qual.weight, self.rot.weight, self.width.weight])
        return weight, torch.cat([self.qual.bias, self.rot.bias, self.width.bias])

    def forward(self, x: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        weight, bias = self.head_weights()
        out = fn.conv3d(self.features(x), weight, bias, padding=self.qual.kernel_size[0] // 2)
        return torch.sigmoid(out[:, 0]), fn.normalize(out[:, 1:5], dim=1), out[:, 5]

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
        weight, bias = self.head_weights()
        out = patch @ weight.reshape(len(weight), -1).T + bias
        return torch.sigmoid(out[:, 0]), fn.normalize(out[:, 1:5], dim=1), out[:, 5]


def parameter_count(net: nn.Module) -> int:
    return sum(p.numel() for p in net.parameters())


def save_checkpoint(path: str | Path, net: VgnNet, train: dict[str, Any]) -> None:
    """Write the weights with the network's shape and the training settings and results."""
    Path(path).parent.mkdir(parents=True, exist_ok=True)
    state = {k: v.detach().cpu().clone() for k, v in net.state_dict().items()}
    torch.save({"format": CHECKPOINT_FORMAT, "net": net.cfg.to_dict(), "train": train, "state_dict": state}, path)


def _read(path: str | Path, device: str, what: str) -> Any:
    """``torch.load(weights_only=True)`` of a file; a missing or unreadable one is one ConfigError
    line. Storages saved on a GPU are mapped to ``device`` (VGN's release was saved from CUDA)."""
    p = Path(path)
    if not p.is_file():
        raise ConfigError(f"{p}: no such {what}")
    try:
        return torch.load(p, map_location=device, weights_only=True)
    except Exception as exc:  # the weights-only unpickler raises many kinds of error on a bad file
        text = str(exc).strip()
        if "Weights only load failed" in text:
            why = next((ln.strip() for ln in text.splitlines() if "Unsupported" in ln or "global" in ln.lower()),
                       "it holds objects other than tensors and plain values")
            reason = f"refused by the weights-only loader: {why}"
        else:
            reason = text.splitlines()[0] if text else type(exc).__name__
        raise ConfigError(f"{p}: not a readable {what} ({reason[:200]})") from None


def _load_into(p: Path, cfg: NetConfig, state: Mapping[str, Any], device: str) -> VgnNet:
    net = VgnNet(cfg)
    try:
        net.load_state_dict(dict(state), strict=True)
    except (KeyError, RuntimeError, TypeError) as exc:
        first = str(exc).strip().splitlines()
        raise ConfigError(f"{p}: weights do not match the network {asdict(cfg)} "
                          f"({' '.join(first[:2])[:200]})") from None
    return net.to(device).eval()


def _project_checkpoint(p: Path, data: dict[str, Any], device: str) -> tuple[VgnNet, dict[str, Any]]:
    try:
        cfg = NetConfig.from_dict(data["net"])
    except (KeyError, TypeError, ValueError) as exc:
        raise ConfigError(f"{p}: bad network configuration in the checkpoint ({exc})") from None
    return _load_into(p, cfg, data.get("state_dict", {}), device), dict(data.get("train", {}))


def load_checkpoint(path: str | Path, device: str = "cpu") -> tuple[VgnNet, dict[str, Any]]:
    """The network of a checkpoint (in eval mode) and its training record. Any wrong, truncated
    or mismatched file is one ConfigError line; nothing in the file is executed."""
    p = Path(path)
    data = _read(p, device, "VGN checkpoint")
    if not isinstance(data, dict) or data.get("format") != CHECKPOINT_FORMAT:
        raise ConfigError(f"{p}: not a mushroom-harvest VGN checkpoint (expected format {CHECKPOINT_FORMAT!r})")
    return _project_checkpoint(p, data, device)


def from_vgn_layout(state: Mapping[str, Any]) -> dict[str, Any]:
    """A state dict in VGN's layout renamed to ``VgnNet``'s (``VGN_KEY_MAP``); KeyError on a key
    outside it."""
    out = {}
    for key, value in state.items():
        module, _, leaf = key.rpartition(".")
        out[f"{VGN_KEY_MAP[module]}.{leaf}"] = value
    return out


def to_vgn_layout(state: Mapping[str, Any]) -> dict[str, Any]:
    """``VgnNet``'s state dict in VGN's layout (the inverse of ``from_vgn_layout``)."""
    back = {v: k for k, v in VGN_KEY_MAP.items()}
    out = {}
    for key, value in state.items():
        module, _, leaf = key.rpartition(".")
        out[f"{back[module]}.{leaf}"] = value
    return out


def _keys(cfg: NetConfig | None = None) -> set[str]:
    return set(VgnNet(cfg or NetConfig.scaled(0.1)).state_dict())


def layout_of(state: Mapping[str, Any]) -> str | None:
    """``LAYOUT_VGN``, ``LAYOUT_PROJECT`` or None: which network's parameter names ``state`` has
    (exactly those, every one a tensor)."""
    if not state or not all(isinstance(k, str) and isinstance(v, torch.Tensor) for k, v in state.items()):
        return None
    own = _keys()
    if set(state) == own:
        return LAYOUT_PROJECT
    if set(state) == {f"{k}.{leaf}" for k in VGN_KEY_MAP for leaf in ("weight", "bias")}:
        return LAYOUT_VGN
    return None


def _shape_of(state: Mapping[str, torch.Tensor]) -> NetConfig:
    """The filters of a ``VgnNet`` state dict, read from its weights' shapes."""
    enc = cast(Filters, tuple(int(state[f"enc{i}.weight"].shape[0]) for i in (1, 2, 3)))
    dec = cast(Filters, tuple(int(state[f"dec{i}.weight"].shape[0]) for i in (1, 2, 3)))
    return NetConfig(40, enc, dec)


def load_weights(path: str | Path, device: str = "cpu") -> tuple[VgnNet, dict[str, Any], str]:
    """The network in any of the layouts this project reads, its record and the layout found:

    - this project's checkpoint (``save_checkpoint``): its training record, ``LAYOUT_PROJECT``;
    - a bare state dict of ``VgnNet``: ``LAYOUT_PROJECT``;
    - a bare state dict in VGN's layout (ethz-asl/vgn's ``vgn_conv.pth``): renamed by
      ``VGN_KEY_MAP``, ``LAYOUT_VGN``.

    A missing file, one that is not a state dict, a layout that matches neither network or
    weights of the wrong shape are one ConfigError line; nothing in the file is executed."""
    p = Path(path)
    data = _read(p, device, "VGN checkpoint or weights file")
    if isinstance(data, dict) and "format" in data:
        if data.get("format") != CHECKPOINT_FORMAT:
            raise ConfigError(f"{p}: not a mushroom-harvest VGN checkpoint (expected format {CHECKPOINT_FORMAT!r})")
        net, record = _project_checkpoint(p, data, device)
        return net, record, LAYOUT_PROJECT
    if not isinstance(data, Mapping) or not data:
        raise ConfigError(f"{p}: not a state dict (a mapping of parameter names to tensors) or a "
                          f"mushroom-harvest VGN checkpoint: found {type(data).__name__}")
    layout = layout_of(data)
    if layout is None:
        keys = sorted(str(k) for k in data)
        raise ConfigError(f"{p}: the state dict's {len(keys)} keys match neither VGN's layout (encoder.conv1.weight, "
                          f"..., conv_width.bias) nor this project's (enc1.weight, ..., width.bias); "
                          f"found {', '.join(keys[:3])}{', ...' if len(keys) > 3 else ''}")
    state = from_vgn_layout(data) if layout == LAYOUT_VGN else dict(data)
    try:
        cfg = _shape_of(state)
    except (KeyError, IndexError) as exc:
        raise ConfigError(f"{p}: cannot read the network's shape from the state dict ({exc})") from None
    net = _load_into(p, cfg, state, device)
    record = {"source": layout, "file": p.name, "parameters": parameter_count(net), "net": cfg.to_dict()}
    return net, record, layout

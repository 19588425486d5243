"""The neural basis networks (Xu et al. 2022, supplement section 2), in torch.

- Representation network P: an encoder/decoder without skip connections, octahedral map (1 x N x N)
  <-> latent (3 x 8 x 8). Convolutions pad across the octahedral seams (OctPad), never with zeros.
- DPI: two latents -> the double product integral; TPI: three latents -> the triple product
  integral. Convolutions, then fully connected layers with sine activations, SIREN-initialised.
- R: a latent and a rotation in the continuous 6D form of Zhou et al. 2019 -> the rotated latent.

Maps enter normalised: f / s with s = mean |f| kept outside the latent (see `normalise`), so the
networks see values near 1 whatever the HDR range, and the integral is rescaled by the product of
the scales afterwards.

Import this module only where work runs: registering the extension never imports torch.
"""
from __future__ import annotations

import functools
import math

import numpy as np
import torch
from torch import nn

from . import sphere

LATENT_SHAPE = (3, 8, 8)
LATENT_SIZE = 3 * 8 * 8


@functools.lru_cache(maxsize=32)
def _pad_index(n: int, p: int) -> torch.Tensor:
    """Flat source index of every texel of the (n+2p)^2 padded grid, by the octahedral wrap rule."""
    rows, cols = np.meshgrid(np.arange(-p, n + p), np.arange(-p, n + p), indexing="ij")
    c, r = sphere.wrap_equal_area_square(cols.ravel(), rows.ravel(), n)
    return torch.from_numpy((r * n + c).astype(np.int64))


def oct_pad(x: torch.Tensor, p: int) -> torch.Tensor:
    """Pad (B, C, n, n) octahedral maps by p texels with the neighbours across the seams."""
    b, c, n, _ = x.shape
    idx = _pad_index(n, p).to(x.device)
    return x.reshape(b, c, n * n)[:, :, idx].reshape(b, c, n + 2 * p, n + 2 * p)


class OctConv(nn.Module):
    """3x3 convolution on an octahedral map, seam-aware padding."""

    def __init__(self, cin, cout, stride=1):
        super().__init__()
        self.conv = nn.Conv2d(cin, cout, 3, stride=stride, padding=0)

    def forward(self, x):
        return self.conv(oct_pad(x, 1))


def _levels(n: int) -> int:
    levels = int(round(math.log2(n / 8)))
    if n < 8 or 8 * 2 ** levels != n:
        raise ValueError(f"map size {n} must be 8 times a power of two (16, 32, 64, 128)")
    return levels


class Encoder(nn.Module):
    def __init__(self, n: int, width: int = 32):
        super().__init__()
        layers = [OctConv(1, width), nn.LeakyReLU(0.1)]
        for _ in range(_levels(n)):
            layers += [OctConv(width, width, stride=2), nn.LeakyReLU(0.1), OctConv(width, width), nn.LeakyReLU(0.1)]
        layers += [OctConv(width, LATENT_SHAPE[0])]
        self.net = nn.Sequential(*layers)

    def forward(self, f):  # (B, n*n) normalised maps -> (B, 3, 8, 8)
        n = int(round(math.sqrt(f.shape[-1])))
        return self.net(f.reshape(-1, 1, n, n))


class Decoder(nn.Module):
    def __init__(self, n: int, width: int = 32):
        super().__init__()
        layers = [OctConv(LATENT_SHAPE[0], width), nn.LeakyReLU(0.1)]
        for _ in range(_levels(n)):
            layers += [nn.Upsample(scale_factor=2, mode="nearest"), OctConv(width, width), nn.LeakyReLU(0.1),
                       OctConv(width, width), nn.LeakyReLU(0.1)]
        layers += [OctConv(width, 1)]
        self.net = nn.Sequential(*layers)

    def forward(self, z):  # (B, 3, 8, 8) -> (B, n*n)
        return self.net(z).flatten(1)


class Sine(nn.Module):
    def __init__(self, w0: float = 1.0):
        super().__init__()
        self.w0 = w0

    def forward(self, x):
        return torch.sin(self.w0 * x)


def siren_linear(cin, cout, first=False, w0=30.0):
    """SIREN initialisation (Sitzmann et al. 2020): U(-1/in, 1/in) first, U(-sqrt(6/in)/w0, ...) after."""
    layer = nn.Linear(cin, cout)
    bound = 1.0 / cin if first else math.sqrt(6.0 / cin) / w0
    nn.init.uniform_(layer.weight, -bound, bound)
    nn.init.uniform_(layer.bias, -bound, bound)
    return layer


class ProductIntegral(nn.Module):
    """k latents -> their product integral (k = 2: DPI, k = 3: TPI), in normalised units.

    Three seam-aware convolutions over the stacked latents, then six fully connected layers with
    sine activations (supplement Fig. 2, 3).
    """

    def __init__(self, k: int, width: int = 32, hidden: int = 128, w0: float = 3.0):
        super().__init__()
        self.k = k
        self.convs = nn.Sequential(OctConv(3 * k, width), nn.LeakyReLU(0.1), OctConv(width, width),
                                   nn.LeakyReLU(0.1), OctConv(width, width // 2), nn.LeakyReLU(0.1))
        fc = [siren_linear(width // 2 * 64, hidden, first=True), Sine(w0)]
        for _ in range(4):
            fc += [siren_linear(hidden, hidden, w0=w0), Sine(w0)]
        fc += [nn.Linear(hidden, 1)]
        self.fc = nn.Sequential(*fc)

    def forward(self, *latents):
        # maps have mean 1, so independent maps integrate to 4 pi: the network predicts the
        # relative departure from that, which keeps its output near unit scale
        x = torch.cat(latents, dim=1)
        return (4.0 * math.pi) * (1.0 + self.fc(self.convs(x).flatten(1)).squeeze(1))


def rotation_6d(matrices) -> torch.Tensor:
    """Zhou et al. 2019: the first two columns of R, a continuous representation of SO(3)."""
    m = torch.as_tensor(np.asarray(matrices), dtype=torch.float32)
    return torch.cat([m[..., :, 0], m[..., :, 1]], dim=-1)


class Rotation(nn.Module):
    """R: (latent, 6D rotation) -> rotated latent; seven fully connected layers, residual output."""

    def __init__(self, hidden: int = 512):
        super().__init__()
        layers = [nn.Linear(LATENT_SIZE + 6, hidden), nn.SiLU()]
        for _ in range(5):
            layers += [nn.Linear(hidden, hidden), nn.SiLU()]
        layers += [nn.Linear(hidden, LATENT_SIZE)]
        self.net = nn.Sequential(*layers)
        nn.init.zeros_(self.net[-1].weight)
        nn.init.zeros_(self.net[-1].bias)

    def forward(self, latent, rot6d):
        flat = latent.flatten(1)
        return (flat + self.net(torch.cat([flat, rot6d], dim=1))).reshape(-1, *LATENT_SHAPE)


class NeuralBasis(nn.Module):
    """P (encoder, decoder), DPI, TPI and R for N x N maps, as one state dict."""

    def __init__(self, n: int, width: int = 32, hidden: int = 128):
        super().__init__()
        self.n = n
        self.encoder = Encoder(n, width)
        self.decoder = Decoder(n, width)
        self.dpi = ProductIntegral(2, width, hidden)
        self.tpi = ProductIntegral(3, width, hidden)
        self.rotation = Rotation()

    def config(self) -> dict:
        return {"n": self.n, "width": self.encoder.net[0].conv.out_channels,
                "hidden": self.dpi.fc[0].out_features}


def normalise(f: torch.Tensor, eps: float = 1e-12):
    """(B, n*n) maps -> (maps / s, s) with s = mean |f| per map (0 maps keep s = 0 and stay 0)."""
    s = f.abs().mean(dim=1)
    safe = torch.where(s > eps, s, torch.ones_like(s))
    return f / safe[:, None], torch.where(s > eps, s, torch.zeros_like(s))


def exact_integral(*maps: torch.Tensor) -> torch.Tensor:
    """sum over texels of the product of the maps, times 4 pi / N^2."""
    prod = maps[0]
    for m in maps[1:]:
        prod = prod * m
    return prod.sum(dim=1) * (4.0 * math.pi / maps[0].shape[1])

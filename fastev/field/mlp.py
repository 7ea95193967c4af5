"""EventNeRF's field, the baseline: positional encoding + 8 x 256 MLPs, coarse and fine networks.

As in EventNeRF's released network (nerf_network.py and its configs, e.g. configs/nerf/lego.txt):
12 position / 4 direction frequencies (2^0 .. 2^11), tanh hidden layers (``activation = tanh``), the
encoded position concatenated again after layer ``skip`` (4), density = |softplus(linear)| with the
density head initialised Xavier-uniform at gain 5 and its bias from N(0, 5^2), colour from a linear
remap of the trunk + encoded view direction through one 128-wide layer and a sigmoid; coarse 64 + fine
128 samples (the renderer does the hierarchical sampling).

The density head's init matters: with PyTorch's default init and a ReLU the first Adam steps push
every density below zero, the field renders only the background and, with no gradient through the
ReLU, never recovers.
"""

from __future__ import annotations

import torch
from torch import nn

from ..settings.train import MLPSettings
from .base import Field

__all__ = ["NeRFMLP", "MLPField", "positional_encoding", "DEAD_OPTICAL_DEPTH", "empty_networks"]

DEAD_OPTICAL_DEPTH = 0.01  # below this a ray across the box keeps 99 % of the background: no density to train


def empty_networks(depth: dict[str, float] | None) -> dict[str, float]:
    """The entries of ``MLPField.initial_optical_depth()`` below ``DEAD_OPTICAL_DEPTH`` (none: {})."""
    return {name: tau for name, tau in (depth or {}).items() if tau < DEAD_OPTICAL_DEPTH}


def positional_encoding(
    x: torch.Tensor,  # [N, D]
    n_freqs: int,
) -> torch.Tensor:  # [N, D * (1 + 2 n_freqs)]
    freqs = 2.0 ** torch.arange(n_freqs, device=x.device, dtype=x.dtype)
    xb = x[:, None, :] * freqs[None, :, None]
    return torch.cat([x, torch.sin(xb).flatten(1), torch.cos(xb).flatten(1)], dim=-1)


ACTIVATIONS = {"tanh": torch.tanh, "relu": torch.relu}


class NeRFMLP(nn.Module):
    def __init__(self, channels: int, cfg: MLPSettings):
        super().__init__()
        self.pos_freqs, self.dir_freqs = cfg.pos_freqs, cfg.dir_freqs
        self.use_viewdirs = cfg.use_viewdirs
        gain = cfg.sigma_init_gain
        self.act = ACTIVATIONS[cfg.activation]
        d_pos = 3 * (1 + 2 * self.pos_freqs)
        d_dir = 3 * (1 + 2 * self.dir_freqs)
        w, self.skip = cfg.width, cfg.skip
        self.trunk = nn.ModuleList()
        for i in range(cfg.depth):  # the encoded position joins again after layer `skip`
            d_in = d_pos if i == 0 else (w + d_pos if i == self.skip + 1 else w)
            self.trunk.append(nn.Linear(d_in, w))
        self.sigma = nn.Linear(w, 1)
        if gain > 0:  # EventNeRF's weights_init on the density head
            nn.init.xavier_uniform_(self.sigma.weight, gain=gain)
            nn.init.normal_(self.sigma.bias, mean=0.0, std=gain)
        self.feature = nn.Linear(w, w)
        self.view = nn.Linear(w + (d_dir if self.use_viewdirs else 0), w // 2)
        self.rgb = nn.Linear(w // 2, channels)

    def forward(
        self,
        positions: torch.Tensor,  # [N, 3] world positions, metres
        directions: torch.Tensor,
    ):  # [N, 3] unit view directions
        """Returns density [N] (1/metre) and colour [N, channels] in [0, 1]."""
        xe = positional_encoding(positions, self.pos_freqs)
        h = xe
        for i, layer in enumerate(self.trunk):
            if i == self.skip + 1:
                h = torch.cat([xe, h], dim=-1)
            h = self.act(layer(h))
        sigma = torch.nn.functional.softplus(self.sigma(h)[:, 0]).abs()
        feat = self.feature(h)
        if self.use_viewdirs:
            feat = torch.cat([feat, positional_encoding(directions, self.dir_freqs)], dim=-1)
        return sigma, torch.sigmoid(self.rgb(self.act(self.view(feat))))


class MLPField(Field):
    """Coarse and fine NeRF MLPs (separate networks and optimisers, as EventNeRF).

    The networks see positions in the field's frame: world metres, or (``use_frame``) the frame of a
    sphere, its centre at the origin and its radius 1, the normalised frame EventNeRF's scenes come
    in (``fastev.sphere``); densities are returned per metre either way.
    """

    arch = "mlp"

    def __init__(self, aabb, channels: int, cfg: MLPSettings):
        super().__init__()
        self.channels = channels
        self.register_buffer("aabb", torch.tensor(aabb, dtype=torch.float32))
        # the frame comes from the scene (its sphere), not from training: not saved with the weights
        self.register_buffer("frame_centre", torch.zeros(3), persistent=False)
        self.length_unit = 1.0  # metres per unit of the networks' frame
        self.framed = False  # whether positions are moved into a sphere's frame (a flag: no device sync)
        self.coarse = NeRFMLP(channels, cfg)
        self.fine = NeRFMLP(channels, cfg)

    def use_frame(self, centre, radius: float) -> None:
        """Let the networks see positions in the frame of the sphere ``centre`` (3 metres), ``radius`` (metres)."""
        self.frame_centre.copy_(torch.as_tensor(centre, dtype=torch.float32))
        self.length_unit = float(radius)
        self.framed = True

    def query(
        self,
        net: NeRFMLP,
        positions: torch.Tensor,  # [N, 3] world positions, metres
        directions: torch.Tensor,
    ):  # [N, 3] unit view directions
        """``net``'s density [N] (1/metre) and colour [N, channels] at world positions."""
        if not self.framed:
            return net(positions, directions)
        sigma, rgb = net((positions - self.frame_centre) / self.length_unit, directions)
        return sigma / self.length_unit, rgb

    def density(self, positions: torch.Tensor) -> torch.Tensor:
        dummy = torch.zeros_like(positions)
        dummy[:, 2] = 1
        return self.query(self.fine, positions, dummy)[0]

    def forward(self, positions: torch.Tensor, directions: torch.Tensor):
        return self.query(self.fine, positions, directions)

    @torch.no_grad()
    def initial_optical_depth(self, n_points: int = 4096) -> dict[str, float]:
        """Per network, the optical depth across the scene box at its median density (unitless).

        median density (1/m) at ``n_points`` uniform points of the box times the box diagonal
        (metres), from a generator of its own so the training's random stream is untouched.
        EventNeRF's init draws the density head's bias from N(0, 25): at some seeds a network starts
        with no density anywhere (optical depth ~1e-6), and its softplus passes a gradient of the
        same order, so it renders only the background for thousands of steps.
        """
        lo, hi = self.aabb.reshape(2, 3)  # [3] min and max corners, metres
        gen = torch.Generator(device="cpu").manual_seed(0)
        unit = torch.rand(n_points, 3, generator=gen).to(self.aabb.device)
        pts = lo + unit * (hi - lo)
        dirs = torch.zeros_like(pts)
        dirs[:, 2] = 1
        diag = float(torch.linalg.norm(hi - lo))
        return {
            name: float(self.query(net, pts, dirs)[0].median()) * diag
            for name, net in (("coarse", self.coarse), ("fine", self.fine))
        }

    def param_groups(self, cfg: MLPSettings) -> list[list[nn.Parameter]]:
        """Two optimisers' parameter lists: coarse, fine."""
        return [list(self.coarse.parameters()), list(self.fine.parameters())]

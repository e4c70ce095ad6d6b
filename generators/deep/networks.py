"""The StarGAN v2 networks on meshes, with SpiralNet++ convolutions.

Shapes: meshes are (batch, vertices, 3) tensors of normalised coordinates;
features are (batch, vertices, channels).  Domains are integers
(:data:`DOMAINS`: 0 = face, 1 = caricature).

- :class:`SpiralConv`: gather each vertex's spiral of neighbours, one linear layer.
- :class:`Generator`: spiral encoder down to a coarse content code, decoder back
  up with AdaIN style injection at every level; predicts a displacement added
  to the input, so that an untrained generator is close to the identity.
- :class:`MappingNetwork`: latent code -> style code, one head per domain.
- :class:`StyleEncoder`: mesh -> style code, one head per domain.
- :class:`Discriminator`: mesh -> one real/fake logit per domain.
"""
from __future__ import annotations

from dataclasses import asdict, dataclass

import torch
from torch import nn
from torch.nn import functional as F

DOMAINS = ("face", "caricature")
LEAK = 0.2
OUT_INIT_GAIN = 0.1   # initial displacement scale of the generator's last layer


@dataclass(frozen=True)
class NetConfig:
    """Sizes of the networks (saved with the weights)."""

    channels: tuple = (16, 32, 64, 64)       # features at each hierarchy level, finest first
    content_level: int = 2                   # generator bottleneck level (~126 vertices)
    style_dim: int = 16
    latent_dim: int = 8
    mapping_hidden: int = 64
    n_domains: int = len(DOMAINS)
    # exaggeration path: displacement += gain(style, content) * x, where x is the input's
    # (normalised) deviation from the mean mesh; without it the instance-normalised content
    # code cannot tell how far a face lies from the mean, so it cannot scale its change with it
    input_gain: bool = True

    def as_dict(self) -> dict:
        d = asdict(self)
        d["channels"] = list(self.channels)
        return d

    @classmethod
    def from_dict(cls, d: dict) -> "NetConfig":
        d = dict(d)
        d["channels"] = tuple(d["channels"])
        d.setdefault("input_gain", False)  # models saved before the gain path existed
        return cls(**d)


class MeshOps(nn.Module):
    """The hierarchy's spirals and samplings as buffers (saved with the model)."""

    def __init__(self, hierarchy):
        super().__init__()
        self.levels = hierarchy.levels
        for l in range(hierarchy.levels):
            self.register_buffer(f"spiral{l}", torch.as_tensor(hierarchy.spirals[l], dtype=torch.long))
        for l in range(hierarchy.levels - 1):
            self.register_buffer(f"down{l}", torch.as_tensor(hierarchy.down[l], dtype=torch.long))
            self.register_buffer(f"up_index{l}", torch.as_tensor(hierarchy.up_index[l], dtype=torch.long))
            self.register_buffer(f"up_weight{l}", torch.as_tensor(hierarchy.up_weight[l], dtype=torch.float32))

    def spiral(self, level: int) -> torch.Tensor:
        return getattr(self, f"spiral{level}")

    def down(self, x: torch.Tensor, level: int) -> torch.Tensor:
        """Level ``level`` -> ``level + 1`` (keep the decimation's vertices)."""
        return x.index_select(1, getattr(self, f"down{level}"))

    def up(self, x: torch.Tensor, level: int) -> torch.Tensor:
        """Level ``level + 1`` -> ``level`` (barycentric interpolation)."""
        idx = getattr(self, f"up_index{level}")
        w = getattr(self, f"up_weight{level}")
        g = x.index_select(1, idx.reshape(-1)).reshape(x.shape[0], idx.shape[0], idx.shape[1], x.shape[2])
        return (g * w[None, :, :, None]).sum(dim=2)


class SpiralConv(nn.Module):
    """SpiralNet++ convolution: concatenate the spiral's features, one linear layer."""

    def __init__(self, c_in: int, c_out: int, spiral_length: int):
        super().__init__()
        self.linear = nn.Linear(c_in * spiral_length, c_out)
        nn.init.xavier_uniform_(self.linear.weight)
        nn.init.zeros_(self.linear.bias)

    def forward(self, x: torch.Tensor, spiral: torch.Tensor) -> torch.Tensor:
        b, n, c = x.shape
        g = x.index_select(1, spiral.reshape(-1)).reshape(b, spiral.shape[0], spiral.shape[1] * c)
        return self.linear(g)


def instance_norm(h: torch.Tensor, eps: float = 1e-5) -> torch.Tensor:
    """Normalise each channel over the vertices of each mesh."""
    mu = h.mean(dim=1, keepdim=True)
    var = h.var(dim=1, keepdim=True, unbiased=False)
    return (h - mu) / torch.sqrt(var + eps)


class AdaIN(nn.Module):
    """Adaptive instance normalisation: style -> per-channel scale and shift."""

    def __init__(self, style_dim: int, channels: int):
        super().__init__()
        self.fc = nn.Linear(style_dim, 2 * channels)

    def forward(self, h: torch.Tensor, s: torch.Tensor) -> torch.Tensor:
        gamma, beta = self.fc(s).unsqueeze(1).chunk(2, dim=2)
        return (1 + gamma) * instance_norm(h) + beta


class Encoder(nn.Module):
    """Spiral convolutions and down-sampling from the finest level to ``depth``."""

    def __init__(self, ops: MeshOps, channels: tuple, depth: int, spiral_length: int, norm: bool):
        super().__init__()
        object.__setattr__(self, "ops", ops)  # shared, registered once in Networks
        self.depth, self.norm = depth, norm
        c = (3,) + tuple(channels)
        self.convs = nn.ModuleList([SpiralConv(c[l], c[l + 1], spiral_length) for l in range(depth + 1)])

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        h = x
        for l, conv in enumerate(self.convs):
            h = conv(h, self.ops.spiral(l))
            if self.norm:
                h = instance_norm(h)
            h = F.leaky_relu(h, LEAK)
            if l < self.depth:
                h = self.ops.down(h, l)
        return h


class Generator(nn.Module):
    """Encoder to a coarse content code, AdaIN decoder, displacement output."""

    def __init__(self, ops: MeshOps, cfg: NetConfig, spiral_length: int):
        super().__init__()
        object.__setattr__(self, "ops", ops)  # shared, registered once in Networks
        self.cfg = cfg
        depth = cfg.content_level
        ch = cfg.channels
        self.encoder = Encoder(ops, ch, depth, spiral_length, norm=True)
        self.bottleneck = SpiralConv(ch[depth], ch[depth], spiral_length)
        self.bottleneck_norm = AdaIN(cfg.style_dim, ch[depth])
        # decoder level l (from depth - 1 down to 0): conv ch[l+1] -> ch[l], AdaIN
        self.dec_convs = nn.ModuleList([SpiralConv(ch[l + 1], ch[l], spiral_length) for l in range(depth)])
        self.dec_norms = nn.ModuleList([AdaIN(cfg.style_dim, ch[l]) for l in range(depth)])
        self.out = SpiralConv(ch[0], 3, spiral_length)
        with torch.no_grad():  # start close to the identity map (small displacements)
            self.out.linear.weight.mul_(OUT_INIT_GAIN)
        if cfg.input_gain:
            self.gain = SpiralConv(ch[0], 1, spiral_length)
            with torch.no_grad():  # gain 0 at the start: the identity map, as before
                self.gain.linear.weight.zero_()

    def forward(self, x: torch.Tensor, s: torch.Tensor) -> torch.Tensor:
        depth = self.cfg.content_level
        h = self.encoder(x)
        h = h + F.leaky_relu(self.bottleneck_norm(self.bottleneck(h, self.ops.spiral(depth)), s), LEAK)
        for l in reversed(range(depth)):
            h = self.ops.up(h, l)
            h = F.leaky_relu(self.dec_norms[l](self.dec_convs[l](h, self.ops.spiral(l)), s), LEAK)
        out = x + self.out(h, self.ops.spiral(0))
        if self.cfg.input_gain:
            out = out + self.gain(h, self.ops.spiral(0)) * x
        return out


class _Trunk(nn.Module):
    """Encoder to the coarsest level, flattened, then one hidden layer."""

    def __init__(self, ops: MeshOps, cfg: NetConfig, spiral_length: int, hidden: int):
        super().__init__()
        depth = ops.levels - 1
        self.encoder = Encoder(ops, cfg.channels, depth, spiral_length, norm=False)
        n_coarse = ops.spiral(depth).shape[0]
        self.fc = nn.Linear(n_coarse * cfg.channels[depth], hidden)

    def forward(self, x):
        return F.leaky_relu(self.fc(self.encoder(x).flatten(1)), LEAK)


class StyleEncoder(nn.Module):
    """Mesh -> style code of the requested domain (one head per domain)."""

    def __init__(self, ops: MeshOps, cfg: NetConfig, spiral_length: int):
        super().__init__()
        self.trunk = _Trunk(ops, cfg, spiral_length, 4 * cfg.style_dim)
        self.heads = nn.ModuleList([nn.Linear(4 * cfg.style_dim, cfg.style_dim) for _ in range(cfg.n_domains)])

    def forward(self, x: torch.Tensor, domain: torch.Tensor) -> torch.Tensor:
        h = self.trunk(x)
        out = torch.stack([head(h) for head in self.heads], dim=1)
        return out[torch.arange(len(domain)), domain]


class Discriminator(nn.Module):
    """Mesh -> real/fake logit of the requested domain (one output per domain)."""

    def __init__(self, ops: MeshOps, cfg: NetConfig, spiral_length: int):
        super().__init__()
        self.trunk = _Trunk(ops, cfg, spiral_length, 4 * cfg.style_dim)
        self.head = nn.Linear(4 * cfg.style_dim, cfg.n_domains)

    def forward(self, x: torch.Tensor, domain: torch.Tensor) -> torch.Tensor:
        return self.head(self.trunk(x))[torch.arange(len(domain)), domain]


class MappingNetwork(nn.Module):
    """Latent code -> style code of the requested domain."""

    def __init__(self, cfg: NetConfig):
        super().__init__()
        hid = cfg.mapping_hidden
        self.shared = nn.Sequential(nn.Linear(cfg.latent_dim, hid), nn.ReLU(), nn.Linear(hid, hid), nn.ReLU())
        self.heads = nn.ModuleList([nn.Sequential(nn.Linear(hid, hid), nn.ReLU(), nn.Linear(hid, cfg.style_dim))
                                    for _ in range(cfg.n_domains)])

    def forward(self, z: torch.Tensor, domain: torch.Tensor) -> torch.Tensor:
        h = self.shared(z)
        out = torch.stack([head(h) for head in self.heads], dim=1)
        return out[torch.arange(len(domain)), domain]


class Networks(nn.Module):
    """All four networks over one shared set of mesh operators."""

    def __init__(self, hierarchy, cfg: NetConfig):
        super().__init__()
        length = hierarchy.spirals[0].shape[1]
        if len(cfg.channels) != hierarchy.levels:
            raise ValueError(f"{len(cfg.channels)} channel widths for a {hierarchy.levels}-level hierarchy")
        self.cfg = cfg
        self.ops = MeshOps(hierarchy)
        self.generator = Generator(self.ops, cfg, length)
        self.mapping = MappingNetwork(cfg)
        self.style_encoder = StyleEncoder(self.ops, cfg, length)
        self.discriminator = Discriminator(self.ops, cfg, length)

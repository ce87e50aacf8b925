"""VQ-VAE BEV tokenizer (paper §3.1a): encoder E, codebook of K codes (EMA updates),
decoder. BEV tokens are the flattened nearest-code indices over the latent grid (Eq. 1)."""
from __future__ import annotations

import torch
import torch.nn as nn
import torch.nn.functional as F

from dap_train.config import ModelConfig


def _kernel(stride: tuple[int, int]) -> tuple[int, int]:
    return tuple(4 if s == 2 else 3 for s in stride)


class Encoder(nn.Module):
    def __init__(self, cfg: ModelConfig):
        super().__init__()
        layers: list[nn.Module] = []
        c_in = cfg.raster.num_channels
        for c, st in zip(cfg.vq_channels, cfg.stage_strides()):
            # Kernel 4 where the stage halves the axis, 3 where it keeps it (padding 1 either way).
            layers += [nn.Conv2d(c_in, c, _kernel(st), stride=st, padding=1), nn.GELU(),
                       nn.Conv2d(c, c, 3, padding=1), nn.GELU()]
            c_in = c
        layers.append(nn.Conv2d(c_in, cfg.code_dim, 1))
        self.net = nn.Sequential(*layers)

    def forward(self, bev: torch.Tensor) -> torch.Tensor:
        return self.net(bev)


class Decoder(nn.Module):
    def __init__(self, cfg: ModelConfig):
        super().__init__()
        chans = list(reversed(cfg.vq_channels))
        strides = list(reversed(cfg.stage_strides()))
        layers: list[nn.Module] = [nn.Conv2d(cfg.code_dim, chans[0], 3, padding=1), nn.GELU()]
        for i, c in enumerate(chans):
            c_out = chans[i + 1] if i + 1 < len(chans) else chans[-1]
            layers += [nn.ConvTranspose2d(c, c_out, _kernel(strides[i]), stride=strides[i], padding=1), nn.GELU(),
                       nn.Conv2d(c_out, c_out, 3, padding=1), nn.GELU()]
        layers.append(nn.Conv2d(chans[-1], cfg.raster.num_channels, 1))
        self.net = nn.Sequential(*layers)

    def forward(self, z: torch.Tensor) -> torch.Tensor:
        return self.net(z)  # logits per channel


class Codebook(nn.Module):
    """K codes of dimension d, updated by exponential moving averages of their assignments."""

    def __init__(self, k: int, d: int, decay: float):
        super().__init__()
        self.decay = decay
        # EMA assignment count under which a code counts as dead; restarted codes get a grace
        # count so they are not restarted again before they can win assignments.
        self.dead_threshold = 0.5
        self.restart_count = 2.0
        embed = torch.randn(k, d)
        self.register_buffer("embed", embed)
        self.register_buffer("cluster_size", torch.ones(k))
        self.register_buffer("embed_sum", embed.clone())

    def nearest(self, z: torch.Tensor) -> torch.Tensor:
        """Eq. 1: k* = argmin_k ||z - e_k||²; z is [..., d]."""
        d2 = (z * z).sum(-1, keepdim=True) - 2.0 * z @ self.embed.t() + (self.embed * self.embed).sum(-1)
        return d2.argmin(-1)

    def lookup(self, idx: torch.Tensor) -> torch.Tensor:
        return F.embedding(idx, self.embed)

    @torch.no_grad()
    def ema_update(self, z: torch.Tensor, idx: torch.Tensor) -> None:
        onehot = F.one_hot(idx, self.embed.shape[0]).type(z.dtype)
        self.cluster_size.mul_(self.decay).add_(onehot.sum(0), alpha=1 - self.decay)
        self.embed_sum.mul_(self.decay).add_(onehot.t() @ z, alpha=1 - self.decay)
        n = self.cluster_size.sum()
        size = (self.cluster_size + 1e-5) / (n + self.embed.shape[0] * 1e-5) * n
        self.embed.copy_(self.embed_sum / size.unsqueeze(1))
        # Restart dead codes on random encoder outputs of this batch, so the codebook is used.
        dead = self.cluster_size < self.dead_threshold
        n_dead = int(dead.sum())
        if n_dead:
            pick = z[torch.randint(0, z.shape[0], (n_dead,))]
            self.embed[dead] = pick
            self.embed_sum[dead] = pick * self.restart_count
            self.cluster_size[dead] = self.restart_count


class VQVAE(nn.Module):
    def __init__(self, cfg: ModelConfig):
        super().__init__()
        self.cfg = cfg
        self.encoder = Encoder(cfg)
        self.decoder = Decoder(cfg)
        self.codebook = Codebook(cfg.codebook_size, cfg.code_dim, cfg.vq_ema_decay)

    def encode(self, bev: torch.Tensor) -> torch.Tensor:
        """bev f32[B,C,H,W] in 0..1 → tokens i64[B,M], row-major over the latent grid."""
        z = self.encoder(bev).permute(0, 2, 3, 1)  # B,h,w,d
        return self.codebook.nearest(z).flatten(1)

    def decode(self, tokens: torch.Tensor) -> torch.Tensor:
        """tokens i64[B,M] → per-channel probabilities f32[B,C,H,W]."""
        h, w = self.cfg.latent_hw
        z = self.codebook.lookup(tokens).reshape(tokens.shape[0], h, w, -1).permute(0, 3, 1, 2)
        return torch.sigmoid(self.decoder(z))

    def forward(self, bev: torch.Tensor):
        """Training pass: reconstruction logits, commitment loss and code indices."""
        z = self.encoder(bev).permute(0, 2, 3, 1)
        flat = z.reshape(-1, z.shape[-1])
        idx = self.codebook.nearest(flat)
        q = self.codebook.lookup(idx).reshape(z.shape)
        if self.training:
            self.codebook.ema_update(flat.detach(), idx)
        commit = F.mse_loss(z, q.detach())
        q_st = z + (q - z).detach()  # straight-through estimator
        logits = self.decoder(q_st.permute(0, 3, 1, 2))
        return logits, self.cfg.vq_commitment * commit, idx.reshape(z.shape[:3])


class BevEncoderGraph(nn.Module):
    """Export wrapper: bev → tokens, argmin inside the graph."""

    def __init__(self, vq: VQVAE):
        super().__init__()
        self.vq = vq

    def forward(self, bev: torch.Tensor) -> torch.Tensor:
        return self.vq.encode(bev)


class BevDecoderGraph(nn.Module):
    def __init__(self, vq: VQVAE):
        super().__init__()
        self.vq = vq

    def forward(self, tokens: torch.Tensor) -> torch.Tensor:
        return self.vq.decode(tokens)

"""One configuration of the model and its data layout; the manifest is written from it."""
from __future__ import annotations

import math
from dataclasses import asdict, dataclass, field


ACTION_DECODE_RULES = ("expected", "argmax")


def other_action_rule(rule: str) -> str:
    """The action rule that is not `rule` (of ACTION_DECODE_RULES)."""
    return next(r for r in ACTION_DECODE_RULES if r != rule)


def manifest_action_rule(manifest: dict) -> str:
    """A manifest's `decoding.action`; manifests written before it existed mean argmax."""
    return manifest.get("decoding", {}).get("action", "argmax")


@dataclass(frozen=True)
class RasterSpec:
    """The semantic BEV raster, in the ego frame at t = 0.

    Pixel (r, c) has its centre at x = (ego_row - r) * mpp, y = (ego_col - c) * mpp:
    row 0 is the far front, column 0 the far left.
    """

    channels: tuple[str, ...] = ("drivable", "lane_centerline", "lane_divider", "vehicles", "ego")
    height: int = 64
    width: int = 32
    meters_per_pixel: float = 2.0
    ego_row: int = 56
    ego_col: int = 16
    orientation: str = "row0_front_col0_left"

    @property
    def num_channels(self) -> int:
        return len(self.channels)

    def to_json(self) -> dict:
        """The raster spec as manifest.json and the scene shards carry it."""
        return {"channels": list(self.channels), "height": self.height, "width": self.width,
                "meters_per_pixel": self.meters_per_pixel, "ego_row": self.ego_row, "ego_col": self.ego_col,
                "orientation": self.orientation, "lane_centre_channel": "lane_centerline"}

    @classmethod
    def from_json(cls, d: dict) -> "RasterSpec":
        return cls(channels=tuple(d["channels"]), height=int(d["height"]), width=int(d["width"]),
                   meters_per_pixel=float(d["meters_per_pixel"]), ego_row=int(d["ego_row"]),
                   ego_col=int(d["ego_col"]), orientation=d["orientation"])


@dataclass(frozen=True)
class ActionSpec:
    """κ–a discretisation (paper Eq. 2–3): piecewise curvature grid, uniform acceleration grid.

    With `centred` (the default) every grid has a bin centred on zero: the curvature centres are
    0, ±fine_step … ±fine_limit, then ±(fine_limit + coarse_step) … ±coarse_limit, with the edges
    halfway between them, and the acceleration range is a whole number of steps around 0
    (−6.25 … 4.25 gives the centres −6.0 … 4.0), so that driving straight at constant speed is
    one token. `centred=False` is the earlier grid, whose edges (not centres) sit on zero; the
    models exported with it (dap-fixture) keep it through their saved configuration."""

    # Curvature (1/m): fine steps around zero, coarse outside.
    kappa_fine_limit: float = 0.02
    kappa_fine_step: float = 0.0025
    kappa_coarse_limit: float = 0.2
    kappa_coarse_step: float = 0.02
    # Acceleration (m/s²): uniform bins of width accel_step on [accel_min, accel_max].
    accel_min: float = -6.25
    accel_max: float = 4.25
    accel_step: float = 0.5
    # ε of Eq. 3 (m/s): the speed floor under which curvature is not amplified.
    eps_speed: float = 0.5
    centred: bool = True

    @classmethod
    def legacy(cls) -> "ActionSpec":
        """The grid without zero-centred bins (edges on zero), as dap-fixture was exported."""
        return cls(accel_min=-6.0, accel_max=4.0, centred=False)

    @classmethod
    def from_manifest(cls, a: dict) -> "ActionSpec":
        """The spec whose grid a manifest's `actions` section describes (default or legacy)."""
        for spec in (cls(), cls.legacy()):
            if (len(spec.kappa_edges()) == len(a["kappa_edges"])
                    and all(math.isclose(x, y, abs_tol=1e-12) for x, y in zip(spec.kappa_edges(), a["kappa_edges"]))
                    and math.isclose(spec.accel_min, a["accel_min"]) and math.isclose(spec.accel_step, a["accel_step"])
                    and len(spec.accel_centers()) == len(a["accel_centers"])):
                return spec
        raise ValueError("manifest actions: the grid is neither the default nor the legacy κ–a grid")

    def kappa_edges(self) -> list[float]:
        n_fine = round(self.kappa_fine_limit / self.kappa_fine_step)
        n_coarse = round((self.kappa_coarse_limit - self.kappa_fine_limit) / self.kappa_coarse_step)
        pos = [i * self.kappa_fine_step for i in range(n_fine + 1)]
        pos += [self.kappa_fine_limit + (i + 1) * self.kappa_coarse_step for i in range(n_coarse)]
        if self.centred:
            # `pos` are the non-negative centres; the edges lie halfway between neighbours.
            pos = [0.5 * (pos[i] + pos[i + 1]) for i in range(len(pos) - 1)] + [pos[-1] + 0.5 * self.kappa_coarse_step]
            return [-p for p in reversed(pos)] + pos
        return [-p for p in reversed(pos[1:])] + pos

    def kappa_centers(self) -> list[float]:
        e = self.kappa_edges()
        c = [0.5 * (e[i] + e[i + 1]) for i in range(len(e) - 1)]
        if self.centred:
            c[len(c) // 2] = 0.0  # exactly zero, not a rounding residue
        return c

    @property
    def accel_bins(self) -> int:
        return round((self.accel_max - self.accel_min) / self.accel_step)

    def accel_centers(self) -> list[float]:
        return [self.accel_min + (i + 0.5) * self.accel_step for i in range(self.accel_bins)]

    @property
    def kappa_bins(self) -> int:
        return len(self.kappa_edges()) - 1

    @property
    def num_actions(self) -> int:
        return self.kappa_bins * self.accel_bins


@dataclass(frozen=True)
class ModelConfig:
    name: str = "dap-small"
    version: str = "0.1.0"
    history_steps: int = 4  # H
    horizon_steps: int = 8  # T
    dt_s: float = 0.5
    raster: RasterSpec = field(default_factory=RasterSpec)
    actions: ActionSpec = field(default_factory=ActionSpec)
    # VQ-VAE
    codebook_size: int = 256  # K
    code_dim: int = 32
    vq_channels: tuple[int, ...] = (32, 64, 64)  # one stride-2 stage each
    vq_commitment: float = 0.25
    vq_ema_decay: float = 0.99
    # Planner transformer
    n_layers: int = 2
    n_heads: int = 4
    d_model: int = 128
    n_experts: int = 4
    expert_top_k: int = 2
    d_expert: int = 256
    n_commands: int = 4
    # How a greedy plan picks each action token (the manifest's `decoding.action`, which the Rust
    # server follows): "expected", the token of the mean (κ, a) under the step's distribution,
    # or "argmax", its most likely token. The mean is the L2-optimal point estimate of the step;
    # the most likely token of a spread-out distribution is often far from it.
    action_decode: str = "expected"

    @property
    def latent_hw(self) -> tuple[int, int]:
        f = 2 ** len(self.vq_channels)
        return self.raster.height // f, self.raster.width // f

    @property
    def bev_tokens(self) -> int:  # M
        h, w = self.latent_hw
        return h * w

    @property
    def head_dim(self) -> int:
        return self.d_model // self.n_heads

    def validate(self) -> None:
        f = 2 ** len(self.vq_channels)
        if self.raster.height % f or self.raster.width % f:
            raise ValueError(f"raster {self.raster.height}x{self.raster.width} not divisible by {f}")
        if self.d_model % self.n_heads:
            raise ValueError("d_model must divide by n_heads")
        if not 1 <= self.expert_top_k <= self.n_experts:
            raise ValueError("expert_top_k must be in 1..n_experts")
        if self.action_decode not in ACTION_DECODE_RULES:
            raise ValueError(f"action_decode must be one of {ACTION_DECODE_RULES}, got {self.action_decode!r}")
        if not math.isclose(self.actions.accel_bins * self.actions.accel_step,
                            self.actions.accel_max - self.actions.accel_min):
            raise ValueError("acceleration range must be a whole number of steps")

    def to_dict(self) -> dict:
        return asdict(self)


def paper_scale() -> ModelConfig:
    """The paper's model size (~120M parameters, §1 and §4): a 12-layer, 768-wide planner with
    8 experts (top-2) per layer over a 1024-code BEV codebook (the best ablation setting, C = 1024),
    on the same raster, horizon and action grid as the default configuration."""
    return ModelConfig(name="dap-paper", codebook_size=1024, code_dim=64, vq_channels=(64, 128, 128),
                       n_layers=12, n_heads=12, d_model=768, n_experts=8, expert_top_k=2, d_expert=608)


def planner_parameter_count(cfg: ModelConfig) -> int:
    """Parameters of planner.Planner for `cfg`, counted from the shapes alone (no allocation)."""
    d, L, E, dh = cfg.d_model, cfg.n_layers, cfg.n_experts, cfg.d_expert
    vocab = cfg.n_commands + cfg.codebook_size + cfg.actions.num_actions + 2
    emb = (vocab + cfg.history_steps + cfg.horizon_steps + cfg.bev_tokens + 4) * d  # token, step, slot, type
    attn = (3 * d * d + 3 * d) + (d * d + d)
    moe = d * E + E * ((d * dh + dh) + (dh * d + d))
    block = 2 * (2 * d) + attn + moe  # two LayerNorms
    return emb + L * block + 2 * d + vocab * d  # final LayerNorm, bias-free shared head



def config_from_manifest(m: dict) -> ModelConfig:
    """The configuration a model directory's manifest.json describes, as far as the planner and
    the decode layout need it (the VQ-VAE's channel widths are not in the manifest: its stage
    count is, through M, and the widths are left 0)."""
    r, d = m["raster"], m["model"]
    h, w, n_tok = r["height"], r["width"], m["bev_tokens_per_step"]
    stages = next((n for n in range(8) if (h >> n) * (w >> n) == n_tok and h % (1 << n) == 0 and w % (1 << n) == 0), None)
    if stages is None:
        raise ValueError(f"manifest: no encoder depth gives {n_tok} tokens for a {h}x{w} raster")
    rule = manifest_action_rule(m)
    return ModelConfig(name=m["name"], version=m["version"], history_steps=m["history_steps"],
                       horizon_steps=m["horizon_steps"], dt_s=m["dt_s"],
                       raster=RasterSpec(channels=tuple(r["channels"]), height=h, width=w,
                                         meters_per_pixel=r["meters_per_pixel"], ego_row=r["ego_row"],
                                         ego_col=r["ego_col"], orientation=r.get("orientation", "row0_front_col0_left")),
                       actions=ActionSpec.from_manifest(m["actions"]), codebook_size=m["codebook_size"],
                       n_layers=d["n_layers"], n_heads=d["n_heads"], d_model=d["d_model"], n_experts=d["n_experts"],
                       expert_top_k=d["expert_top_k"], d_expert=d["d_expert"], n_commands=m["vocab"]["command"][1],
                       action_decode=rule, vq_channels=(0,) * stages)

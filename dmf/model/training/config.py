"""Training configuration: TrainConfig and the named presets."""
from __future__ import annotations

import dataclasses
from typing import Any

from dmf.errors import DmfInputError, reject_unknown_keys
from dmf.model.losses import LossWeights
from dmf.model.network import NetworkConfig


@dataclasses.dataclass(frozen=True)
class TrainConfig:
    network: NetworkConfig
    weights: LossWeights
    steps: int = 1000  # main-phase steps
    lbfgs_steps: int = 0  # final jaxopt.LBFGS iterations on one fixed batch
    solver: str = "armijo"  # armijo | polyak | gd
    learning_rate: float = 1e-2  # max_stepsize (armijo, polyak) or stepsize (gd)
    momentum: float = 0.9
    surface_batch: int = 2048
    volume_batch: int = 2048
    medial_batch: int = 1024
    curvature_batch: int = 0  # 0: the curvature term is skipped
    lbfgs_batch_scale: int = 4  # the LBFGS batch is this many times the step batch
    lbfgs_rotate: int = 100  # LBFGS iterations per fixed batch; then a new batch and a fresh LBFGS state
    lbfgs_linesearch: str = "zoom"  # jaxopt.LBFGS linesearch: zoom | backtracking | hager-zhang
    lbfgs_linesearch_init: str = "increase"  # its first trial step: increase (the last ×1.5) | max (1) | current
    pool_surface: int = 200_000
    pool_volume: int = 200_000
    pool_medial: int = 50_000
    noise_sigmas: tuple[float, ...] = (0.5,)  # volume samples: surface + N(0, σ²), σ cycling over these
    uniform_fraction: float = 0.0  # share of the volume pool drawn uniformly in the padded box
    medial_sigmas: tuple[float, ...] = (0.02, 0.1)
    medial_uniform_fraction: float = 0.2
    box_pad: float = 0.1
    # Exterior M targets above this are trained as this value (None: the network's exterior cap). The
    # unbounded spokes sit at the cap, and a smaller jump between finite and capped targets costs the
    # network less smoothing error on the finite side (bunny_20k measurements in BUILD_NOTES).
    outer_target_clip: float | None = None
    checkpoint_every: int = 200
    log_every: int = 10
    time_budget_s: float | None = None  # wall seconds for the loop (pools and compile included); None: no limit

    def as_dict(self) -> dict[str, Any]:
        d = dataclasses.asdict(self)
        d["network"] = self.network.as_dict()
        d["weights"] = self.weights.as_dict()
        return d

    @classmethod
    def from_dict(cls, d: dict[str, Any]) -> "TrainConfig":
        """The inverse of as_dict (JSON lists back to tuples); missing keys take their defaults, unknown keys
        (here or in the network and weights) are a DmfInputError."""
        reject_unknown_keys("train config", d, [f.name for f in dataclasses.fields(cls)])
        d = dict(d)
        d["network"] = NetworkConfig.from_dict(d["network"])
        d["weights"] = LossWeights.from_dict(d["weights"])
        for k in ("noise_sigmas", "medial_sigmas"):
            if k in d:
                d[k] = tuple(d[k])
        return cls(**d)


# The loss weights of the exact-supervision recipe (`default` and `quick`): Φ near and off the surface and M
# on both sides against the exact fields; no self-supervised medial term.
EXACT_SUPERVISION_WEIGHTS = dict(zero_set_sdf=10000.0, zero_set_gradient=10.0, volume_sdf=3000.0, eikonal=1.0,
                                 gradient_head=1.0, surface_regulariser=0.0, curvature=0.0, maximality=100.0,
                                 inscription=0.0, orthogonality=0.0, medial_inner=1000.0, medial_outer=100.0,
                                 outer_relative_scale=0.3)

# The named presets: each is the network's and the loss weights' values, then the TrainConfig fields that
# differ from its defaults; `preset` adds the source's dimension, the only thing that varies with it.
PRESET_VALUES: dict[str, dict[str, Any]] = {
    # The default preset's recipe at a fifth of its size (19,190 params in 3D): exact supervision of Φ and M,
    # then 600 jaxopt.LBFGS iterations on fixed batches that rotate every 50, and no SGD. `dmf demo` trains it
    # on its torus in 43 s, and there it met the four field targets with medial tracing at 0.66 of sphere
    # tracing's iterations, depth agreement 0.9998 and nothing lost (README, "What `make demo` does").
    # The ArmijoSGD preset of before (3934 params, 200 steps then 400 LBFGS on self-supervised M terms) met
    # one of the four there (M⁺ median error 0.33) and its medial tracer lost 27 % of the rays from a sphere.
    # A fixed iteration count rather than a wall budget: the demo's model is the same on any machine.
    "quick": dict(
        network=dict(fourier_features=16, fourier_sigma=2.0, fourier_amplitude=1.0, width=64, depth=3, head_width=32,
                     head_depth=1),
        weights=dict(EXACT_SUPERVISION_WEIGHTS),
        steps=0, lbfgs_steps=600, lbfgs_batch_scale=2, lbfgs_rotate=50,
        surface_batch=512, volume_batch=512, medial_batch=1024,
        pool_surface=16384, pool_volume=16384, pool_medial=4096,
        noise_sigmas=(0.005, 0.02, 0.08), uniform_fraction=0.2, outer_target_clip=1.0,
        lbfgs_linesearch_init="max", checkpoint_every=50,
    ),
    # The CPU quality preset: exact-geometry supervision (volume SDF from the exact SDF, M from the exact
    # medial field), pools precomputed once, and jaxopt.LBFGS on fixed batches that rotate every 50
    # iterations: per iteration and per second it beat ArmijoSGD by ~3x in volume-SDF error on bunny_20k
    # (BUILD_NOTES). M⁺ is supervised in log space with its targets clipped at 1, and the SDF batches are half
    # the medial one: of the variants measured on bunny_20k in 240 s (BUILD_NOTES), this gave the lowest SDF
    # and exterior errors. The wall-time budget (300 s: issue 13's budget; 560 s before) keeps the command
    # near 5 minutes; lbfgs_steps is only a ceiling. Each line search starts from a unit step ("max"): at 500
    # iterations on bunny_20k it was better on all four errors than "increase" and ran fewer evaluations per
    # iteration (BUILD_NOTES, issue 13).
    "default": dict(
        network=dict(fourier_features=32, fourier_sigma=2.0, fourier_amplitude=1.0, width=128, depth=4, head_width=64,
                     head_depth=1),
        weights=dict(EXACT_SUPERVISION_WEIGHTS),
        steps=0, lbfgs_steps=8000, lbfgs_batch_scale=2, lbfgs_rotate=50,
        surface_batch=1024, volume_batch=1024, medial_batch=2048,
        pool_surface=200_000, pool_volume=200_000, pool_medial=40_000,
        noise_sigmas=(0.005, 0.02, 0.08), uniform_fraction=0.2, outer_target_clip=1.0,
        lbfgs_linesearch_init="max",
        checkpoint_every=100, time_budget_s=300.0,
    ),
    # The release's architecture and loss weights (self-supervised medial terms, no M supervision).
    "paper": dict(
        network=dict(),
        weights=dict(),
        steps=2000, solver="armijo", learning_rate=1e-2, momentum=0.9,
        surface_batch=8192, volume_batch=8192, medial_batch=8192, curvature_batch=2048,
        pool_surface=1_000_000, pool_volume=1, pool_medial=1,
        noise_sigmas=(0.5,), uniform_fraction=0.0, checkpoint_every=250,
    ),
}
PRESETS = tuple(PRESET_VALUES)


def preset(name: str, dim: int = 3) -> TrainConfig:
    """The named preset (PRESET_VALUES) for a d-dimensional source."""
    if name not in PRESET_VALUES:
        raise DmfInputError(f"unknown preset {name!r} (expected quick, default or paper)")
    values = dict(PRESET_VALUES[name])
    return TrainConfig(network=NetworkConfig(dim=dim, **values.pop("network")),
                       weights=LossWeights(**values.pop("weights")), **values)


# The backface head's loss weight under `dmf train --bdf` (the quick preset supervises M⁺ with 10).
DEFAULT_BACKFACE_WEIGHT = 10.0


def with_backface_head(config: TrainConfig, geometries, weight: float = DEFAULT_BACKFACE_WEIGHT) -> TrainConfig:
    """The config with the backface head, supervised with `weight`, and its training cube: the half-width of
    the smallest centred cube that holds every shape's sample box (`bounds(box_pad)`), where its ratio is
    learned (`dmf.model.network`'s docstring). A group shares one config, so one cube holds all its shapes."""
    import numpy as np

    extent = max(float(np.max(np.abs(np.concatenate(g.bounds(config.box_pad))))) for g in geometries)
    return dataclasses.replace(config, network=dataclasses.replace(config.network, backface_head=True,
                                                                   backface_extent=extent),
                               weights=dataclasses.replace(config.weights, backface=float(weight)))

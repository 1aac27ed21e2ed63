"""The paper's baselines for learning a fluid from its video, through the same renderer.

Both start where Stage B starts (the estimated first frame, the renderer warmed up on
it, frozen) and fit to the same photometric error over the observed frames:

- **NeuroFluid** (Guan et al. 2022, as the paper runs it): every weight of the
  transition ``T_θ`` is fine-tuned through the renderer; the result is a new simulator
  of the same kind.
- **Sys-ID**: a Sys-ID CConv (trained in particle space given the true viscosity and
  density) keeps its weights; the fluid's viscosity ν and density ρ are fitted (in log
  space, inside the ranges the model was trained on). The result is the model and the
  two numbers, which ``liphys simulate`` passes to it in a new scene.
"""

from __future__ import annotations

import math
from dataclasses import replace

import torch
from torch import nn

from liphys.stages.stage_b import VisualFit, rollout_with_prior


class _Rollout:
    """A differentiable rollout of a simulator from the first frame (no latent draws:
    a probabilistic model runs on its prior's means)."""

    def rollout_states(self, batch, sample: bool = False) -> list[torch.Tensor]:
        steps = max(self.frames)
        return rollout_with_prior(self.sim, batch, self.x0, self.v0, steps, self.gen, sample)[0]


class NeuroFluidFit(_Rollout, VisualFit):
    """Fine-tune all of ``T_θ`` through the frozen renderer."""

    KIND = "neurofluid_finetune"
    LOG_FIELDS = ("step", "photometric", "lr", "seconds")
    DESC = "NeuroFluid"

    def __init__(self, sim, renderer, video, x0, config, frames=None, run=None):
        self._setup(sim, renderer, video, x0, config, frames, run, "neurofluid")
        self.trained = self.sim.transition
        for p in self.trained.parameters():
            p.requires_grad_(True)
        self._optimiser(self.trained.parameters())

    def rollout(self, sample: bool = False) -> list[torch.Tensor]:
        return self.rollout_states(self.batch)


class Properties(nn.Module):
    """ν and ρ of one fluid, as log-parameters started at the middle of their ranges."""

    def __init__(self, viscosity_range, density_range):
        super().__init__()
        self.nu_range, self.rho_range = viscosity_range, density_range
        mid = [math.sqrt(lo * hi) for lo, hi in (viscosity_range, density_range)]
        self.log_nu = nn.Parameter(torch.tensor(math.log(mid[0])))
        self.log_rho = nn.Parameter(torch.tensor(math.log(mid[1])))

    def values(self) -> tuple[torch.Tensor, torch.Tensor]:
        """ν, ρ clamped to the ranges the model was trained on (no extrapolation)."""
        nu = self.log_nu.clamp(math.log(self.nu_range[0]), math.log(self.nu_range[1])).exp()
        rho = self.log_rho.clamp(math.log(self.rho_range[0]), math.log(self.rho_range[1])).exp()
        return nu, rho


class SysIDFit(_Rollout, VisualFit):
    """Fit the viscosity and density a frozen Sys-ID CConv is given."""

    KIND = "sysid_fit"
    LOG_FIELDS = ("step", "photometric", "viscosity", "density", "lr", "seconds")
    DESC = "Sys-ID"

    def __init__(self, sim, renderer, video, x0, config, frames=None, run=None):
        self._setup(sim, renderer, video, x0, config, frames, run, "sysid")
        self.trained = Properties(sim.config.viscosity_range, sim.config.density_range)
        self._optimiser(self.trained.parameters())

    def rollout(self, sample: bool = False) -> list[torch.Tensor]:
        nu, rho = self.trained.values()
        n = len(self.x0)
        batch = replace(self.batch, viscosity=nu.expand(n), density=rho.expand(n))
        return self.rollout_states(batch)

    def train_step(self) -> dict:
        return {**super().train_step(), **self.extra_metrics()}

    @torch.no_grad()
    def extra_metrics(self) -> dict:
        nu, rho = self.trained.values()
        return {"viscosity": float(nu), "density": float(rho)}


SYSID_FITS = ("search", "gradient")
"""How ``learn --method sysid`` fits ν: ``search`` (a bracketing search over the model's
range, ``stages.identify.identify_viscosity``, on the observation loss) or ``gradient``
(Adam on log ν and log ρ through the rollout, ``SysIDFit``)."""


def sysid_search(sim, renderer, video, x0, config, frames=None, run=None):
    """The viscosity a frozen Sys-ID model needs for its rollout from the first frame to
    match the video best by the observation loss of ``config`` (``config.loss``; the
    photometric one on fixed rays): the search of ``identify_viscosity`` (13 log-spaced
    values over the model's range, 7 around the best, a parabola through the best three),
    rollouts without gradients, density at the middle of its range; a photometric loss
    on ``stage_b.SEARCH_RAYS`` fixed rays a frame. Returns the metrics
    (``<loss>_before`` at the range's middle, ``<loss>_after`` at the fit, ``viscosity``,
    ``density``, ``fit: "search"``), written as ``run/metrics.json`` when ``run`` is given."""
    import json
    from pathlib import Path

    from liphys.data.files import write_json_atomic
    from liphys.stages.identify import identify_viscosity

    if run is not None and (Path(run) / "metrics.json").is_file():
        return json.loads((Path(run) / "metrics.json").read_text())
    fit = SysIDFit(sim, renderer, video, x0, config, frames, run=None)
    obs = fit.photometric
    from liphys.stages.stage_b import SEARCH_RAYS

    # fixed rays: the search's fewer, the reported losses' as evaluate()'s
    flats, report = fit.fixed_rays(SEARCH_RAYS), fit.fixed_rays()
    n, steps = len(fit.x0), max(fit.frames)
    item = {
        "pos": fit.x0[None].expand(steps + 1, n, 3),
        "vel": fit.v0.detach()[None].expand(steps + 1, n, 3),
        "box": fit.batch.box, "box_normals": fit.batch.box_normals,
        "viscosity": torch.zeros(n), "density": torch.zeros(n),
        "particle_radius": sim.config.particle_radius,
        "body_index": torch.zeros(n, dtype=torch.long), "scene": "video",
    }  # fmt: skip

    def error(pred, i):
        with torch.no_grad():
            return float(obs([pred[t] for t in range(1, steps + 1)], flats))

    mid = math.sqrt(sim.config.viscosity_range[0] * sim.config.viscosity_range[1])
    rho = math.sqrt(sim.config.density_range[0] * sim.config.density_range[1])
    (nu,) = identify_viscosity(sim, [item], n_given=1, error=error, density=rho)
    losses = {}
    for key, value in (("before", mid), ("after", nu)):
        with torch.no_grad():
            batch = replace(fit.batch, viscosity=torch.full((n,), value),
                            density=torch.full((n,), rho))  # fmt: skip
            losses[f"{fit.loss_name}_{key}"] = float(obs(fit.rollout_states(batch), report))
    metrics = {**losses, "viscosity": nu, "density": rho, "fit": "search"}
    if run is not None:
        Path(run).mkdir(parents=True, exist_ok=True)
        write_json_atomic(Path(run) / "metrics.json", metrics)
    return metrics

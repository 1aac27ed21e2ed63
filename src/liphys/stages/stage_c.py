"""Stage C: adapt the prior learner to the visual posterior (Section 4.3, Eq. 3).

Only the prior learner ``p_ψ`` (the latent encoder and the prior GRU) is trained; the
transition ``T_θ``, the particle-space posterior and the renderer stay frozen. From the
estimated first frame, the simulator rolls out as it will in a new scene, drawing
``z̃_t ~ p_ψ(z̃_t | x̂_{1:t-1}, z̃_{t-1})`` at every step, and the loss is

    L_ψ = photometric error of the rendered rollout
          + β · mean_t KL( q(ẑ) ‖ p_ψ(z̃_t | x̂_{1:t-1}, z̃_{t-1}) ),

with ``q(ẑ) = N(μ̂_i, σ̂_i)`` the per-particle visual posterior Stage B converged to.
Gradients reach ψ through the drawn latents (the rollout's positions, the renderer)
and through the KL. The adapted model is the Stage A model with ψ replaced: it runs in
any scene (``liphys simulate``), since the prior learner reads particle states, not
particle identities.
"""

from __future__ import annotations

import torch
from torch import nn

from liphys.errors import ConfigError
from liphys.models.simulator import kl_diag_gaussians
from liphys.stages.configs import StageCConfig  # noqa: F401 - re-exported
from liphys.stages.stage_b import VisualFit, body_index, rollout_with_prior


class PriorLearner(nn.Module):
    """ψ: the parts of a probabilistic simulator that Stage C trains."""

    def __init__(self, sim):
        super().__init__()
        self.encoder, self.prior = sim.encoder, sim.prior
        self.body_learners = sim.body_learners  # bodies 1, 2, ... (Section 5.3)


class StageC(VisualFit):
    """Fine-tune the prior learner of ``sim`` towards a Stage B posterior ``(μ̂, σ̂)``."""

    KIND = "prior_adaptation"
    LOG_FIELDS = ("step", "total", "photometric", "kl", "lr", "seconds")
    DESC = "stage C"

    def __init__(self, sim, renderer, video, x0, target, config: StageCConfig, frames=None,
                 run=None, v0=None, bodies=None):  # fmt: skip
        """``v0``: the first frame's velocity (Stage B's fitted one; default at rest).
        ``bodies``: each first-frame particle's fluid body ``[N]`` (0, 1, ...); ``sim`` is
        given a prior learner per body (``add_prior_learners``), each adapted to its own."""
        body = None
        if bodies is not None:
            body = body_index(bodies, len(x0))
            k = int(body.max()) + 1
            if k > sim.config.prior_learners:
                sim.add_prior_learners(k)
        self._setup(sim, renderer, video, x0, config, frames, run, "C", v0=v0)
        if body is not None:
            self.batch.body = body.to(self.batch.scene_index.device)
        mu, std = (torch.as_tensor(t, dtype=torch.float32) for t in target)
        if mu.shape != (len(self.x0), sim.config.latent_dim) or std.shape != mu.shape:
            raise ConfigError(
                f"the visual posterior has shape {tuple(mu.shape)}, but the first frame has "
                f"{len(self.x0)} particles of {sim.config.latent_dim} latents; run Stage B "
                "on the same first frame"
            )
        self.target_mu, self.target_std = mu, std
        self.trained = PriorLearner(self.sim)
        for p in self.trained.parameters():
            p.requires_grad_(True)
        self._optimiser(self.trained.parameters())

    def rollout(self, sample: bool = True):
        return rollout_with_prior(
            self.sim, self.batch, self.x0, self.v0, max(self.frames), self.gen, sample
        )

    def kl(self, priors) -> torch.Tensor:
        terms = [
            kl_diag_gaussians(self.target_mu, self.target_std, mu, std).mean()
            for mu, std in (priors[t - 1] for t in self.frames)
        ]
        return torch.stack(terms).mean()

    def train_step(self) -> dict:
        self.sim.train(False)
        flats = self.photometric.sample(self.config.rays_per_frame, self.gen)
        pos, priors = self.rollout()
        photo, kl = self.photometric(pos, flats), self.kl(priors)
        loss = photo + self.config.beta * kl
        self.opt.zero_grad(set_to_none=True)
        loss.backward()
        self.opt.step()
        return {"total": loss.item(), self.loss_name: photo.item(), "kl": kl.item()}

    @torch.no_grad()
    def evaluate(self, rays_per_frame: int | None = None, seed: int = 1) -> dict:
        """Photometric error of the rollout on the prior's means, and its KL to q(ẑ)."""
        flats = self.fixed_rays(rays_per_frame, seed)
        pos, priors = self.rollout(sample=False)
        return {self.loss_name: float(self.photometric(pos, flats)), "kl": float(self.kl(priors))}

    def extra_metrics(self) -> dict:
        with torch.no_grad():
            _, priors = self.rollout(sample=False)
        mu = torch.stack([m for m, _ in priors]).mean((0, 1))
        return {"prior_latent_mean": mu.tolist()}

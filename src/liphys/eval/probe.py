"""Does the latent carry the hidden physics? A linear probe of viscosity.

For a latent model, each scene's posterior is run over its first ``frames`` frames (the
posterior GRU reads the true states, as in training); each fluid body's feature is the
mean, over its particles and those frames, of the posterior latent means, and its
target that body's viscosity. With one fluid a scene (the paper's dataset) a body is a
scene; in a two-fluid scene each fluid is probed on its own. ``chain="prior"``
reads the prior's means instead (the latents a rollout samples from, here after the
same true frames). A least-squares fit
(with intercept) of the true viscosity on the features of training scenes is scored on
the test scenes: R^2 and Spearman's rank correlation. A latent that ignores viscosity
scores R^2 near 0 or below; one that encodes it linearly scores near 1.
"""

from __future__ import annotations

import numpy as np
import torch
from scipy.stats import spearmanr

from liphys.data import ParticleSequences
from liphys.data.files import split_path
from liphys.data.h5 import split_frames
from liphys.errors import ConfigError
from liphys.models import SceneBatch
from liphys.progress import tqdm


@torch.no_grad()
def scene_latents(
    model,
    data,
    split: str,
    scenes: int | None,
    frames: int,
    batch: int = 8,
    progress: bool = True,
    chain: str = "posterior",
) -> tuple[np.ndarray, np.ndarray, int]:
    """``(features [F, latent_dim], viscosity [F], scenes read)`` of the fluid bodies of
    the first ``scenes`` scenes (F = the scenes when each holds one fluid)."""
    if not getattr(model, "probabilistic", False):
        raise ConfigError("the probe needs a latent model (probabilistic or global_latent)")
    if chain not in ("posterior", "prior"):
        raise ConfigError(f"the probe reads the posterior or the prior chain, not {chain!r}")
    net = getattr(model, chain)
    seqs = ParticleSequences(split_path(data, split))
    n = len(seqs) if scenes is None else min(scenes, len(seqs))
    feats, visc = [], []
    bar = tqdm(total=n, desc=f"probe {split}", disable=not progress, unit="scene")
    for a in range(0, n, batch):
        items = [seqs[i] for i in range(a, min(n, a + batch))]
        b = SceneBatch.from_samples(items, model.config.radius, model.device)
        pos = torch.cat([s["pos"][:frames] for s in items], 1).float().to(model.device)
        vel = torch.cat([s["vel"][:frames] for s in items], 1).float().to(model.device)
        cfg = model.config
        mem = {"chain": (model._zeros(b, cfg.gru_hidden), model._zeros(b, cfg.latent_dim))}
        acc = 0
        for t in range(pos.shape[0]):
            mu, _ = model._chain_step(net, mem, "chain", pos[t], vel[t], b)
            acc = acc + model._latent_per_particle(mu, b)
        acc = acc / pos.shape[0]
        for s, z in zip(items, b.split(acc), strict=True):
            body = s["body_index"].to(z.device)
            for k in torch.unique(body).tolist():
                sel = body == k
                feats.append(z[sel].mean(0).cpu().numpy())
                visc.append(float(s["viscosity"][sel.cpu()].float().mean()))
        bar.update(len(items))
    bar.close()
    return np.stack(feats), np.asarray(visc), n


def fit_probe(x_train, y_train, x_test, y_test) -> dict:
    """Least squares with intercept on train; R^2 and Spearman's rho on test."""
    a = np.c_[x_train, np.ones(len(x_train))]
    coef, *_ = np.linalg.lstsq(a, y_train, rcond=None)
    pred = np.c_[x_test, np.ones(len(x_test))] @ coef
    ss_res = float(((y_test - pred) ** 2).sum())
    ss_tot = float(((y_test - y_test.mean()) ** 2).sum())
    rho = spearmanr(pred, y_test).statistic if len(y_test) > 2 else float("nan")
    return {
        "r2": 1.0 - ss_res / ss_tot if ss_tot > 0 else float("nan"),
        "spearman": float(rho),
        "train_fluids": len(y_train),
        "test_fluids": len(y_test),
        "coef": coef.tolist(),
    }


def predict(coef, latent_mean) -> float:
    """The probe's viscosity for one feature vector (a mean latent)."""
    return float(np.dot(np.r_[np.asarray(latent_mean, float), 1.0], np.asarray(coef)))


def fluid_viscosities(coef, fluids) -> list[dict]:
    """What the probe reads from learned fluids: from Stage B's mean posterior latent and
    from the adapted prior's mean latent over the observed rollout (``fluid.json``)."""
    import json
    from pathlib import Path

    rows = []
    for f in fluids:
        d = json.loads((Path(f) / "fluid.json").read_text())
        row = {"fluid": str(f)}
        if "stage_b" in d and "latent_mean" in d["stage_b"]:
            row["stage_b"] = predict(coef, d["stage_b"]["latent_mean"])
        if "stage_c" in d and "prior_latent_mean" in d["stage_c"]:
            row["stage_c"] = predict(coef, d["stage_c"]["prior_latent_mean"])
        rows.append(row)
    return rows


def viscosity_probe(
    model,
    data,
    train_scenes: int = 200,
    test_scenes: int | None = None,
    frames: int = 50,
    progress: bool = True,
    chain: str = "posterior",
) -> dict:
    """The probe of the module docstring on a dataset folder (``train.h5``, ``test.h5``)."""
    kw = {"progress": progress, "chain": chain}
    xtr, ytr, n_train = scene_latents(model, data, "train", train_scenes, frames, **kw)
    xte, yte, n_test = scene_latents(model, data, "test", test_scenes, frames, **kw)
    if len(yte) < 3 or np.ptp(yte) == 0 or np.ptp(ytr) == 0:
        raise ConfigError(
            f"{data}: the probe is fitted on {len(ytr)} training fluids of "
            f"{len(set(ytr.tolist()))} viscosities and scored on {len(yte)} test fluids of "
            f"{len(set(yte.tolist()))}; R^2 and Spearman need at least 3 test fluids and "
            "more than one viscosity in each split: give a larger dataset (liphys generate "
            "particles --preset small) or more --train-scenes / --test-scenes"
        )
    out = fit_probe(xtr, ytr, xte, yte)
    out["train_scenes"], out["test_scenes"] = n_train, n_test
    out["frames"] = min(frames, split_frames(split_path(data, "test")))
    out["chain"] = chain
    out["latent_spread"] = float(xte.std(0).mean())
    if getattr(model, "reads_viscosity", False):
        out["dimension_0"] = dimension_0_reading(model, xte[:, 0], yte)
    return out


def dimension_0_reading(model, z0, nu) -> dict:
    """What latent dimension 0 reads as ν with no probe fitted, for a model whose
    transition applies it as ν (``sph_viscosity``): each fluid's mean ``z0`` decoded as
    the transition decodes it, against the true ``nu``: Spearman, the median
    |Δlog10 ν| and the share within a factor 1.3."""
    read = model.transition.viscosity(torch.as_tensor(z0, dtype=torch.float64)[:, None])
    read = read.numpy()
    err = np.abs(np.log10(read) - np.log10(np.asarray(nu, float)))
    # a reading alike for every fluid has no order (NaN, as Spearman's is undefined)
    ranked = len(nu) > 2 and np.ptp(read) > 0
    rho = spearmanr(read, nu).statistic if ranked else float("nan")
    return {
        "spearman": float(rho),
        "median_abs_dlog10": float(np.median(err)),
        "within_1.3x": float((err <= np.log10(1.3)).mean()),
        "read_range": [float(read.min()), float(read.max())],
    }

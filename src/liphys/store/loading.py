"""Loading trained models by any name a user gives: a run folder (its newest
checkpoint), a checkpoint file, a learned fluid's folder or a shipped model's name. One
room below the stages, which train, transfer and evaluate all call; it reads files
through ``store.checkpoint`` (the safe unpickler and its checks) and names through
``store.registry``."""

from __future__ import annotations

from pathlib import Path

from liphys.errors import ConfigError, DatasetError
from liphys.models import Simulator, SimulatorConfig, build_simulator
from liphys.models.physnerf import PhysNeRF, PhysNeRFConfig
from liphys.store import registry
from liphys.store.checkpoint import build_checked, load_checkpoint, resolve_checkpoint
from liphys.store.registry import DLF_CHANNELS, dlf_state_dict, get_shipped, verified_path


def load_shipped(name: str, device="cpu"):
    """``(model, metadata)`` of a shipped model, like ``load_simulator`` gives."""
    entry = get_shipped(name)
    if entry.kind == "renderer":
        raise ConfigError(
            f"{name} is a shipped renderer, not a simulator; give it as --renderer {name}"
        )
    path = verified_path(entry)
    if entry.format == "dlf":
        cfg = SimulatorConfig(
            kind="cconv", particle_radius=entry.particle_radius, channels=DLF_CHANNELS
        )
        model = build_simulator(cfg)
        model.transition.net.load_state_dict(dlf_state_dict(path))
        meta = {"step": 50_000, "model_kind": "cconv", "train_config": {}}
    elif entry.format == "liphys":
        model, meta = load_simulator(path)  # an existing file: never a name again
    else:
        raise DatasetError(f"shipped model {name}: unknown format {entry.format!r}")
    meta["shipped"] = name
    model.to(device).eval()
    return model, meta


def load_simulator(path, device="cpu") -> tuple[Simulator, dict]:
    """A trained simulator from a run folder (its newest checkpoint), a checkpoint file, a
    fluid learned from a video (``liphys learn``'s folder) or the name of a shipped model
    (``liphys models``), with the checkpoint's metadata."""
    if not Path(path).exists():
        if registry.is_shipped_name(str(path)):
            return load_shipped(str(path), device)
        if not Path(path).suffix and len(Path(path).parts) == 1:
            registry.get_shipped(str(path))  # raises: names the shipped models
    if (Path(path) / "fluid.json").is_file():  # a fluid learned from a video (liphys learn)
        path = Path(path) / "simulator.pt"
        if not path.is_file():
            raise DatasetError(
                f"{path.parent}: the learning run has not finished (no simulator.pt); run "
                "the same liphys learn command again to finish it"
            )
    file = resolve_checkpoint(path)
    ck = load_checkpoint(file, kind="simulator")

    def build(ck):
        model = build_simulator(SimulatorConfig.from_dict(ck["model_config"]))
        model.load_state_dict(ck["model"])
        return model

    model = build_checked(file, ck, build, SimulatorConfig().to_dict())
    model.to(device).eval()
    return model, {k: ck[k] for k in ("step", "model_kind", "train_config") if k in ck}


def renderer_file(run) -> Path:
    """A renderer run folder's newest checkpoint, the checkpoint file given, or the file
    of a shipped renderer named (``liphys models``)."""
    if not Path(run).exists() and registry.is_shipped_name(str(run)):
        return registry.renderer_path(str(run))
    return resolve_checkpoint(run)


def load_renderer(run, device="cpu", query: str | None = None) -> PhysNeRF:
    """The renderer of a run folder's newest checkpoint, a checkpoint file or a shipped
    renderer's name."""
    file = renderer_file(run)
    ck = load_checkpoint(file, kind="renderer")

    def build(ck):
        mc = ck["model_config"] if not query else {**ck["model_config"], "query": query}
        model = PhysNeRF(PhysNeRFConfig.from_dict(mc))
        model.load_state_dict(ck["model"])
        return model

    model = build_checked(file, ck, build).to(device)
    model.eval()
    return model

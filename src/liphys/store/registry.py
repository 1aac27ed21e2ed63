"""The registry of shipped models (``liphys/pretrained/models.json``) and its files.

Each name gives a file of the ``liphys.pretrained`` folder, its sha256 (checked on every
load, so a damaged or swapped file is refused), the model's kind and particle radius, and
how it was made (the training command, the dataset's fingerprint, iterations, wall time
and its measured figures). ``ship`` and ``annotate`` are the maintainer's tools that
write it; ``store.loading`` builds the models.

Two formats:

* ``dlf``: DeepLagrangianFluids' published PyTorch weights, vendored unchanged under
  their licence (``pretrained/dlf/README.md``). Their parameter names map one to one onto
  ``CConvNet``: ``conv0_obstacle`` -> ``conv0_box``, ``dense0_fluid`` -> ``dense0``,
  ``convN``/``denseN`` -> ``convs.N-1``/``denses.N-1``, ``kernel`` -> ``weight``; the
  ``offset`` tensors are zero and dropped. ``dlf`` is the published model at its own
  radius (r = 0.025 m); ``dlf-r0.05`` is the same network at r = 0.05 m (every distance
  doubles: the neighbourhood is 0.225 m), the starting point of the ``small`` models.
* ``liphys``: a Stage A checkpoint stripped to the model and its metadata.
"""

from __future__ import annotations

import hashlib
import json
from dataclasses import dataclass, field
from importlib import resources
from pathlib import Path

import torch

from liphys.errors import ConfigError, DatasetError

DLF_CHANNELS = (32, 64, 64, 3)


@dataclass(frozen=True)
class ShippedModel:
    """One entry of ``models.json``."""

    name: str
    file: str
    sha256: str
    format: str
    kind: str
    particle_radius: float
    description: str
    info: dict = field(default_factory=dict)
    """Provenance: command, dataset fingerprint, iterations, wall time, Table 2 row."""

    @property
    def path(self) -> Path:
        return package_dir() / self.file


def package_dir() -> Path:
    """Where the shipped files and ``models.json`` live (the ``liphys.pretrained``
    package's folder, read as data: this module never imports it)."""
    return Path(str(resources.files("liphys"))) / "pretrained"


def _registry_file() -> Path:
    return package_dir() / "models.json"


def _registry() -> dict[str, ShippedModel]:
    raw = json.loads(_registry_file().read_text())
    out = {}
    for name, d in raw.items():
        d = dict(d)
        target = d.get("alias_of")
        if target is not None:
            # a name that stands for another entry's file and figures (issue 24: the best
            # Sys-ID and probabilistic models under the short names), with its own words
            if target not in raw or "alias_of" in raw[target]:
                raise DatasetError(
                    f"models.json: {name} is an alias of {target!r}, which is not a model "
                    "entry of its own; reinstall liphys"
                )
            words = d.get("description", "")
            d = {**raw[target], "alias_of": target, "description": words}
        known = {k: d.pop(k) for k in ("file", "sha256", "format", "kind", "particle_radius")}
        out[name] = ShippedModel(name, description=d.pop("description", ""), info=d, **known)
    return out


def alias_target(name: str) -> str:
    """The entry whose file and figures ``name`` stands for (``name`` itself unless it
    is an alias)."""
    return get_shipped(name).info.get("alias_of", name)


def shipped_models() -> dict[str, ShippedModel]:
    """Every shipped model, by name."""
    return _registry()


def models_markdown() -> str:
    """The shipped models' figures as one Markdown table, from the registry alone
    (``liphys models --markdown``; RESULTS carries it between ``MODELS_BEGIN`` and
    ``MODELS_END``, and a test checks the copy is current)."""

    def f(x, digits=2, unit=""):
        return "-" if x is None else f"{x:.{digits}f}{unit}"

    lines = [
        "| model | kind | r (m) | iterations, wall | Table 2: d_{t+1} / d̄ (mm), worst scene "
        "escaped | response set: error at true ν (mm) / ÷ neighbouring spread / response "
        "ratio | ν from perfect particles: within 1.3x, Spearman min / mean | renderer PSNR |",
        "|---|---|---:|---|---|---|---|---:|",
    ]
    for name, e in _registry().items():
        i = e.info
        it = i.get("iterations")
        wall = i.get("wall_s")
        trained = (
            "-" if it is None else f"{it}" + ("" if wall is None else f", {wall / 60:.0f} min")
        )
        t2 = i.get("table2")
        t2s = "-" if not t2 else (
            f"{f(t2.get('d1'))} / {f(t2.get('dbar'))}, {f(t2.get('worst_scene_escaped'))} %"
        )  # fmt: skip
        rs = i.get("response")
        rss = "-" if not rs else (
            f"{f(rs['error_mm'], 1)} / {f(rs.get('error_over_neighbour'))} / "
            f"{f(rs.get('response_ratio'))}"
        )  # fmt: skip
        ident = "-"
        if rs and rs.get("within_1.3x") is not None:
            ident = (
                f"{100 * rs['within_1.3x']:.0f} %, {f(rs.get('spearman_min'))} / "
                f"{f(rs.get('spearman_mean'))}"
            )
            if rs.get("identify_horizon"):  # multiple shooting (identify.SHOOTING_HORIZON)
                ident += f" (pieces of {rs['identify_horizon']}; one rollout: " + (
                    f"{100 * rs['one_rollout_within_1.3x']:.0f} %)"
                    if rs.get("one_rollout_within_1.3x") is not None else "-)"
                )  # fmt: skip
        psnr = f(i.get("psnr"), 1, " dB")
        shown = f"`{name}`" + (f" (= `{i['alias_of']}`)" if i.get("alias_of") else "")
        lines.append(
            f"| {shown} | {e.kind} | {e.particle_radius:g} | {trained} | {t2s} | {rss} | "
            f"{ident} | {psnr} |"
        )
    return "\n".join(lines) + "\n"


MODELS_BEGIN = "<!-- shipped models: liphys models --markdown -->"
MODELS_END = "<!-- end of shipped models -->"


def is_shipped_name(name) -> bool:
    return isinstance(name, str) and name in _registry()


def get_shipped(name: str) -> ShippedModel:
    reg = _registry()
    if name not in reg:
        raise ConfigError(
            f"{name!r} is neither a run folder, a checkpoint file nor a shipped model; "
            f"shipped models: {', '.join(reg)} (liphys models lists them)"
        )
    return reg[name]


def sha256_of(path: Path) -> str:
    h = hashlib.sha256()
    with open(path, "rb") as fh:
        for chunk in iter(lambda: fh.read(1 << 20), b""):
            h.update(chunk)
    return h.hexdigest()


def verified_path(entry: ShippedModel) -> Path:
    """The entry's file, after its checksum matched; a damaged file is refused."""
    p = entry.path
    if not p.is_file():
        raise DatasetError(f"shipped model {entry.name}: {p} is missing; reinstall liphys")
    got = sha256_of(p)
    if got != entry.sha256:
        raise DatasetError(
            f"shipped model {entry.name}: {p} is damaged or was replaced (sha256 {got[:16]}..., "
            f"expected {entry.sha256[:16]}...); reinstall liphys (pip install -e .) or restore "
            "the file from git"
        )
    return p


def dlf_state_dict(path: Path, extra_channels: int = 0) -> dict[str, torch.Tensor]:
    """DeepLagrangianFluids' weights renamed for ``CConvNet``; ``extra_channels`` more
    fluid input channels (latents, Sys-ID inputs) get zero weights, so a network that
    has them starts as the published one."""
    try:
        src = torch.load(path, map_location="cpu", weights_only=True)
    except Exception as e:  # noqa: BLE001 - say which file and why
        raise DatasetError(f"{path}: not DeepLagrangianFluids weights ({e})") from e
    if "model" in src and isinstance(src["model"], dict):
        src = src["model"]
    out = {}
    for k, v in src.items():
        if k == "gravity" or k.endswith(".offset"):
            continue
        layer, what = k.rsplit(".", 1)
        what = "weight" if what == "kernel" else what
        if layer == "conv0_obstacle":
            layer = "conv0_box"
        elif layer == "dense0_fluid":
            layer = "dense0"
        elif layer.startswith("conv") and layer != "conv0_fluid":
            layer = f"convs.{int(layer[4:]) - 1}"
        elif layer.startswith("dense"):
            layer = f"denses.{int(layer[5:]) - 1}"
        out[f"{layer}.{what}"] = v.float()
    if extra_channels:
        from liphys.models.cconv_net import remap_fluid_inputs

        n = out["dense0.weight"].shape[1]
        out = remap_fluid_inputs(out, [*range(n), *[None] * extra_channels])
    return out


def dlf_weights_path() -> Path:
    return verified_path(get_shipped("dlf"))


def dataset_fingerprint(split_file) -> dict:
    """What identifies a training set: its recipe hash (``dataset.json``), the split
    file's size and sha256."""
    p = Path(split_file)
    manifest = p.parent / "dataset.json"
    recipe = json.loads(manifest.read_text()).get("recipe_hash") if manifest.is_file() else None
    return {
        "recipe_hash": recipe,
        "file": p.name,
        "bytes": p.stat().st_size,
        "sha256": sha256_of(p),
    }


def training_seconds(run) -> float | None:
    """The seconds a run's iterations took, summed from its ``log.csv``."""
    import csv

    log = Path(run) / "log.csv"
    if not log.is_file():
        return None
    with open(log, newline="") as fh:
        return sum(float(r["seconds"]) for r in csv.DictReader(fh) if r.get("seconds"))


def _register(name: str, entry: dict, update: bool = False) -> ShippedModel:
    """Write ``entry`` as model ``name`` of ``models.json`` (or merge it into the entry
    there, with ``update``), atomically."""
    from liphys.data.files import write_json_atomic

    reg = json.loads(_registry_file().read_text())
    if update:
        reg[name].update(entry)
    else:
        reg[name] = entry
    write_json_atomic(_registry_file(), reg)
    return get_shipped(name)


def _write_shipped(name: str, payload: dict) -> tuple[Path, int]:
    """``payload`` as the package's ``NAME.pt``, refused (and removed) over 10 MiB."""
    from liphys.store.checkpoint import save_checkpoint

    target = package_dir() / f"{name}.pt"
    save_checkpoint(target, payload)
    size = target.stat().st_size
    if size > 10 * 2**20:
        target.unlink()
        raise ConfigError(
            f"{name}: {size / 2**20:.1f} MiB is over the 10 MiB a shipped file may be"
        )
    return target, size


def ship(run, name: str, command: str, wall_s: float | None = None, **info) -> ShippedModel:
    """Copy a run's newest checkpoint into the package as shipped model ``name``: the
    model's weights and config only (no optimiser), registered with its sha256 and
    provenance (``command``, the dataset's fingerprint, iterations, wall time and any
    ``info`` such as its Table 2 row). A maintainer's tool, not a user's."""
    from liphys.store.checkpoint import load_checkpoint, resolve_checkpoint

    ck = load_checkpoint(resolve_checkpoint(run), kind="simulator")
    keep = ("kind", "model_kind", "model_config", "train_config", "step", "model", "versions")
    payload = {k: ck[k] for k in keep if k in ck}
    payload["model"] = {k: v.detach().float().clone() for k, v in ck["model"].items()}
    target, size = _write_shipped(name, payload)
    tc = ck.get("train_config", {})
    mc = ck["model_config"]
    entry = {
        "file": target.name,
        "sha256": sha256_of(target),
        "format": "liphys",
        "kind": mc["kind"],
        "particle_radius": mc["particle_radius"],
        "description": info.pop("description", f"{mc['kind']} trained by liphys (Stage A)"),
        "command": command,
        "dataset": dataset_fingerprint(tc["data"][0]) if tc.get("data") else None,
        "iterations": int(ck["step"]),
        "wall_s": wall_s if wall_s is not None else training_seconds(run),
        "bytes": size,
        **info,
    }
    return _register(name, entry)


def renderer_path(name: str) -> Path:
    """The checked file of a shipped renderer."""
    entry = get_shipped(name)
    if entry.kind != "renderer":
        raise ConfigError(f"{name} is a shipped {entry.kind} simulator, not a renderer")
    return verified_path(entry)


def ship_renderer(run, name: str, command: str, **info) -> ShippedModel:
    """Copy a renderer run's newest checkpoint (weights and config only) into the
    package as shipped renderer ``name``, with its provenance (the command, the videos
    it was trained on, iterations, held-out PSNR). A maintainer's tool."""
    from liphys.store.checkpoint import load_checkpoint, resolve_checkpoint

    run = Path(run)
    ck = load_checkpoint(resolve_checkpoint(run), kind="renderer")
    payload = {k: ck[k] for k in ("kind", "model_kind", "model_config", "step") if k in ck}
    payload["model"] = {k: v.detach().float().clone() for k, v in ck["model"].items()}
    target, size = _write_shipped(name, payload)
    cfg, metrics = (
        json.loads((run / f).read_text()) if (run / f).is_file() else {}
        for f in ("config.json", "metrics.json")
    )
    entry = {
        "file": target.name,
        "sha256": sha256_of(target),
        "format": "liphys",
        "kind": "renderer",
        "particle_radius": ck["model_config"]["particle_radius"],
        "description": info.pop("description", "PhysNeRF pretrained by liphys"),
        "command": command,
        "videos": cfg.get("videos", []),
        "iterations": int(ck["step"]),
        "psnr": metrics.get("psnr"),
        "bytes": size,
        **info,
    }
    return _register(name, entry)


def annotate(name: str, **info) -> ShippedModel:
    """Add measured figures (``table2``, ``probe``) to a shipped model's entry (an
    alias's go to the entry it stands for); the file and its checksum stay as they are."""
    target = alias_target(name)
    _register(target, info, update=True)
    return get_shipped(name)


def alias(name: str, target: str, description: str) -> ShippedModel:
    """Register ``name`` as another name for shipped model ``target``: the same file and
    figures, its own description. A maintainer's tool."""
    if get_shipped(target).info.get("alias_of"):
        raise ConfigError(f"{target} is itself an alias; name the model it stands for")
    if name == target:
        raise ConfigError(f"{name} cannot be an alias of itself")
    current = json.loads(_registry_file().read_text()).get(name)
    if current is not None and "alias_of" not in current:
        raise ConfigError(
            f"{name} is a shipped model with its own file ({current.get('file')}); an alias "
            "would hide it: rename that model first, or pick another name for the alias"
        )
    return _register(name, {"alias_of": target, "description": description})


def table2_row(table2_json, source: str) -> dict:
    """A shipped model's Table 2 row from an evaluation's ``table2.json``: the first
    method whose source starts with ``source``, with its one-to-one error where the
    evaluation measured it (older files have none)."""
    d = json.loads(Path(table2_json).read_text())
    for m in d["methods"]:
        if m["source"].startswith(source):
            one = {"one": round(m["one_mm"], 1)} if "one_mm" in m else {}
            return {
                "scenes": d["settings"]["scenes"],
                "samples": m["samples"],
                "d1": round(m["d1_mm"], 3),
                "d2": round(m["d2_mm"], 3),
                "dbar": round(m["dbar_mm"], 2),
                "dbar_std": round(m["dbar_std_mm"], 2),
                "escaped": round(m["escaped_pct"], 2),
                "worst_scene_escaped": round(max(s["escaped_pct"] for s in m["per_scene"]), 2),
                "evaluation": str(table2_json),
                **one,
            }
    raise ConfigError(f"{table2_json}: no method from {source!r}")

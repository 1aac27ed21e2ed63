"""The fused CPU path of liphys.ops: a C++ (OpenMP) extension built with torch's
cpp_extension on first use (``make setup`` builds it once) and cached by torch.

If it cannot be built (no compiler, no ninja), ``available()`` is False and the ops fall
back to their plain torch paths, which compute the same numbers.

ContinuousConv's fused path is two autograd functions:

* ``Geometry``: positions and pairs to each pair's packed base cell, trilinear fractions
  ``[M, 3]`` and window ``[M]`` (20 bytes a pair). Its backward applies the analytic
  Jacobian of the mapping to the fractions' and window's gradients, giving both point
  sets' gradients. Layers on the same pairs share one.
* ``Contract``: features and weights through that geometry, in blocks of queries. Its
  backward recomputes what it needs block by block and returns only the gradients asked
  for (no ``grad_W`` for frozen weights, no geometry gradient without position
  gradients).
"""

from __future__ import annotations

import fcntl
import functools
import hashlib
import os
import platform
import sys
import warnings
from importlib import resources

import torch

CFLAGS = ["-O3", "-march=native", "-fno-math-errno", "-fno-trapping-math", "-fopenmp"]
"""Built for this CPU (``-march=native``): the build's name carries a digest of the CPU's
feature flags and of the Python environment (its prefix and torch version), so a cache
shared with another kind of CPU, or with another virtual environment, builds its own copy
instead of rebuilding the other's in turn."""


def _cpu_tag() -> str:
    try:
        with open("/proc/cpuinfo") as fh:
            flags = next((ln for ln in fh if ln.startswith(("flags", "Features"))), "")
    except OSError:
        flags = ""
    where = f"{platform.machine()}{flags}{sys.prefix}{torch.__version__}"
    return hashlib.sha256(where.encode()).hexdigest()[:10]


BATON = "lock"
"""The file torch's ``cpp_extension.load`` creates in the build folder while it checks or
builds an extension, and removes after. It is a plain file, not a lock the system drops:
a process killed inside ``load`` leaves it behind, and every later ``load`` of the same
extension waits for it forever."""


@functools.cache
def module():
    from torch.utils.cpp_extension import _get_build_directory, load

    name = f"liphys_kernels_{_cpu_tag()}"
    verbose = bool(os.environ.get("LIPHYS_VERBOSE_BUILD"))
    src = resources.files("liphys.ops") / "_kernels.cpp"
    build = _get_build_directory(name, verbose)
    # Every liphys process loads the kernels holding this flock, which the system drops
    # when its holder dies; so whoever holds it knows that a baton left in the folder
    # belongs to a process killed inside load, and removes it instead of waiting.
    with open(os.path.join(build, "liphys.flock"), "a") as held:
        fcntl.flock(held, fcntl.LOCK_EX)
        try:
            stale = os.path.join(build, BATON)
            if os.path.exists(stale):
                os.remove(stale)
            with resources.as_file(src) as path:
                return load(name=name, sources=[str(path)], extra_cflags=CFLAGS,
                            extra_ldflags=["-fopenmp"], verbose=verbose)  # fmt: skip
        finally:
            fcntl.flock(held, fcntl.LOCK_UN)


@functools.cache
def available() -> bool:
    """Whether the fused kernels are built (building them now if needed)."""
    if os.environ.get("LIPHYS_NO_FUSED"):
        return False
    try:
        module()
        return True
    except Exception as e:  # noqa: BLE001 - any build failure means "use the plain path"
        warnings.warn(
            f"liphys: fused kernels unavailable ({e}); using plain torch",
            RuntimeWarning,
            stacklevel=2,
        )
        return False


MAPPINGS = {"ball_to_cube_volume_preserving": 0, "ball_to_cube_radial": 1}

PRECISIONS = ("float32", "bfloat16")
_precision = {"rollout": os.environ.get("LIPHYS_ROLLOUT_PRECISION", "float32")}


def set_rollout_precision(name: str) -> None:
    """The GEMM precision of ContinuousConv's fused forward where no gradient is taken
    (rollouts): ``float32`` (the default) or ``bfloat16`` (inputs rounded to bfloat16,
    float32 sums; on CPUs with AVX512_BF16 and layers with C_out a multiple of 32, else
    float32). bfloat16 is faster and not the same numbers: a rollout drifts from the
    float32 one by a fraction of a millimetre over 20 frames (docs/studies/stage-a-speed.md).
    Every contraction with a gradient stays float32; those without one (rollouts, and
    training's pushforward steps) follow this, so set it for inference.
    ``LIPHYS_ROLLOUT_PRECISION`` sets it too."""
    _check_precision(name)
    _precision["rollout"] = name


def _check_precision(name: str) -> None:
    if name not in PRECISIONS:
        from liphys.errors import ConfigError

        raise ConfigError(
            f"unknown rollout precision {name!r} (set_rollout_precision or "
            f"LIPHYS_ROLLOUT_PRECISION): choose one of {', '.join(PRECISIONS)}"
        )


def gemm_bf16(want: bool) -> None:
    """Ask the kernels for the bfloat16 GEMM (or not) for the next contractions (builds
    without the switch, as benchmarks/ab_kernels.py loads, ignore it)."""
    mod = module()
    if hasattr(mod, "set_gemm_bf16"):
        mod.set_gemm_bf16(want)


def bf16_wanted(features: torch.Tensor) -> bool:
    """Whether a fused contraction of ``features`` takes the bfloat16 GEMM: asked for, no
    gradient, float32 on CPU."""
    _check_precision(_precision["rollout"])
    if _precision["rollout"] != "bfloat16" or torch.is_grad_enabled():
        return False
    return features.dtype == torch.float32 and features.device.type == "cpu"


class Geometry(torch.autograd.Function):
    """``(cell [M] int32, frac [M, 3], imp [M])`` of the pairs ``j, splits`` (sorted by
    query) between ``inp [N_in, 3]`` and ``out [N_out, 3]``; ``params`` =
    ``(kernel (kx, ky, kz), radius, mapping code, window, ignore_query_points)``."""

    @staticmethod
    def forward(ctx, inp, out, j, splits, params):
        inp, out = inp.contiguous(), out.contiguous()
        cell, frac, imp = module().pair_geometry(inp, out, j, splits, *params)
        ctx.save_for_backward(inp, out, j, splits)
        ctx.params = params
        ctx.mark_non_differentiable(cell)
        return cell, frac, imp

    @staticmethod
    def backward(ctx, _g_cell, g_frac, g_imp):
        inp, out, j, splits = ctx.saved_tensors
        if g_frac is None:
            g_frac = torch.zeros(j.shape[0], 3, dtype=inp.dtype)
        if g_imp is None:
            g_imp = torch.zeros(j.shape[0], dtype=inp.dtype)
        g_in, g_out = module().pair_geometry_backward(
            g_frac.contiguous(), g_imp.contiguous(), inp, out, j, splits, *ctx.params
        )
        return g_in, g_out, None, None, None


class Contract(torch.autograd.Function):
    """``[N_out, C_out]`` = per query, the sum over its pairs and their 8 corners of the
    corner weight times ``f[j] @ W[cell]``. ``weight [K^3 C_in, C_out]``; ``gather``
    picks the narrow-output form (same numbers, less pair work when C_out << C_in)."""

    @staticmethod
    def forward(ctx, f, weight, frac, imp, cell, j, splits, kernel, gather):
        f, weight = f.contiguous(), weight.contiguous()
        frac, imp = frac.contiguous(), imp.contiguous()
        ctx.save_for_backward(f, weight, cell, frac, imp, j, splits)
        ctx.kernel, ctx.gather = kernel, gather
        return module().cconv_forward(f, weight, cell, frac, imp, j, splits, kernel, gather)

    @staticmethod
    def backward(ctx, g):
        f, weight, cell, frac, imp, j, splits = ctx.saved_tensors
        need_f, need_w = ctx.needs_input_grad[0], ctx.needs_input_grad[1]
        need_geo = ctx.needs_input_grad[2] or ctx.needs_input_grad[3]
        gf, gw, gfrac, gimp = module().cconv_backward(
            g.contiguous(),
            f,
            weight,
            cell,
            frac,
            imp,
            j,
            splits,
            ctx.kernel,
            ctx.gather,
            need_f,
            need_w,
            need_geo,
        )
        return gf, gw, gfrac, gimp, None, None, None, None, None

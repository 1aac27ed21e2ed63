"""Neighbour search and continuous convolution: liphys's fused and plain paths against
Open3D (when ``open3d.ml.torch`` imports) and scipy's cKDTree, in the same run.

    .venv/bin/python benchmarks/bench_ops.py [--repeats 5] [--sizes 1000 8000 20000]

Points: a jittered lattice at the paper's density (particle radius 0.025 m, spacing
0.05 m); radius 4.5 particle radii (Open3D extent 0.225); kernel 4x4x4, window
(1 - r^2/R^2)^3, query points ignored, as DeepLagrangianFluids configures it. Times are
the best of ``--repeats`` runs and include the neighbour search; liphys's backward also
computes the gradient with respect to positions, which Open3D does not provide. Peak
memory: each configuration runs in its own process; each figure is the peak resident set
size during that measurement (reset before it) minus the resident size at its start.
"""

from __future__ import annotations

import argparse
import json
import multiprocessing as mp
import time

import numpy as np
import torch

R = 0.025
RADIUS = 4.5 * R


def lattice(n: int, seed: int = 0) -> torch.Tensor:
    side = int(round(n ** (1 / 3) + 0.5))
    ax = torch.arange(side, dtype=torch.float32) * 2 * R
    p = torch.stack(torch.meshgrid(ax, ax, ax, indexing="ij"), -1).reshape(-1, 3)[:n]
    g = torch.Generator().manual_seed(seed)
    return (p + (torch.rand(p.shape, generator=g) - 0.5) * 0.2 * R).contiguous()


def best_ms(fn, repeats: int) -> float:
    fn()
    times = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        fn()
        times.append(time.perf_counter() - t0)
    return 1e3 * min(times)


def _reset_peak() -> float:
    """Reset this process's peak RSS (Linux clear_refs 5); return the current RSS, MiB."""
    with open("/proc/self/clear_refs", "w") as fh:
        fh.write("5")
    return _status_mib("VmRSS")


def _status_mib(key: str) -> float:
    with open("/proc/self/status") as fh:
        for line in fh:
            if line.startswith(key + ":"):
                return int(line.split()[1]) / 1024
    raise KeyError(key)


def _conv_case(impl: str, n: int, c: int, repeats: int, out) -> None:
    torch.set_num_threads(2)
    p = lattice(n)
    f = torch.randn(n, c)
    if impl == "open3d":
        import open3d.ml.torch as ml3d

        conv = ml3d.layers.ContinuousConv(
            in_channels=c,
            filters=c,
            kernel_size=[4, 4, 4],
            align_corners=True,
            radius_search_ignore_query_points=True,
            window_function=lambda r2: torch.clamp((1 - r2) ** 3, 0, 1),
        )
        ext = torch.tensor(2 * RADIUS)

        def fwd(x, y):
            return conv(y, x, x, extents=ext)
    else:
        from liphys.ops import ContinuousConv

        conv = ContinuousConv(c, c, radius=RADIUS, ignore_query_points=True, backend=impl)

        def fwd(x, y):
            return conv(y, x, x)

    base = _reset_peak()
    with torch.no_grad():
        t_f = best_ms(lambda: fwd(p, f), repeats)
    x = p.clone().requires_grad_(impl != "open3d")
    y = f.clone().requires_grad_(True)
    peak_f = _status_mib("VmHWM") - base
    base = _reset_peak()
    t_fb = best_ms(lambda: fwd(x, y).sum().backward(), repeats)
    out.put({"fwd": t_f, "fwdbwd": t_fb, "peak_fwd": peak_f, "peak": _status_mib("VmHWM") - base})


def conv_case(impl, n, c, repeats):
    ctx = mp.get_context("spawn")
    q = ctx.Queue()
    proc = ctx.Process(target=_conv_case, args=(impl, n, c, repeats, q))
    proc.start()
    res = q.get()
    proc.join()
    return res


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--repeats", type=int, default=5)
    ap.add_argument("--sizes", type=int, nargs="+", default=[1000, 8000, 20000])
    ap.add_argument("--channels", type=int, nargs="+", default=[32, 64])
    args = ap.parse_args()
    torch.set_num_threads(2)
    from scipy.spatial import cKDTree

    from liphys.ops import _fused, radius_search

    try:
        import open3d.ml.torch as ml3d

        o3d_search = ml3d.layers.FixedRadiusSearch(return_distances=False)
    except Exception:  # noqa: BLE001 - any import failure means "not installed"
        o3d_search = None
    print(
        f"torch {torch.__version__}, 2 threads, fused kernels: {_fused.available()}, "
        f"open3d: {o3d_search is not None}"
    )

    print("\nRadius search (all pairs of the set with itself), ms")
    print(
        "| N | pairs | liphys fused | liphys grid (torch) | liphys kdtree | scipy cKDTree "
        "query_pairs | Open3D | fused / best other |"
    )
    print("|---:|---:|---:|---:|---:|---:|---:|---:|")
    for n in args.sizes:
        p = lattice(n)
        x = p.numpy().astype(np.float64)
        t = {
            b: best_ms(lambda b=b, p=p: radius_search(p, p, RADIUS, backend=b), args.repeats)
            for b in ("fused", "grid", "kdtree")
        }
        t["ckdtree"] = best_ms(
            lambda x=x: cKDTree(x).query_pairs(RADIUS, output_type="ndarray"), args.repeats
        )
        t["open3d"] = (
            best_ms(lambda p=p: o3d_search(p, p, RADIUS), args.repeats)
            if o3d_search is not None
            else float("nan")
        )
        others = [t[k] for k in ("ckdtree", "open3d") if not np.isnan(t[k])]
        pairs = len(radius_search(p, p, RADIUS))
        print(
            f"| {n:,} | {pairs:,} | {t['fused']:.1f} | {t['grid']:.1f} | {t['kdtree']:.1f} "
            f"| {t['ckdtree']:.1f} | {t['open3d']:.1f} | {t['fused'] / min(others):.2f} |"
        )

    # The arithmetic floor: what this CPU's matmul does on the contraction's GEMM shape,
    # blocks of 64 query rows of K^3 C_in against the [K^3 C_in, C_out] weights.
    floor = {}
    for c in args.channels:
        a, b = torch.randn(64, 64 * c), torch.randn(64 * c, c)
        ms = best_ms(lambda a=a, b=b: [a @ b for _ in range(50)], args.repeats) / 50
        floor[c] = 2 * 64 * 64 * c * c / ms / 1e6
    print(
        "\nmatmul floor (2 threads, [64, 64 C] x [64 C, C]): "
        + ", ".join(f"C={c}: {g:.0f} GFLOP/s" for c, g in floor.items())
    )
    impls = ["fused", "plain"] + (["open3d"] if o3d_search is not None else [])
    print("\nContinuousConv, C in = C out, ms (incl. neighbour search) and peak MiB")
    print(
        "| N | C | impl | forward | forward+backward | peak MiB fwd (no grad) "
        "| peak MiB fwd+bwd | fwd+bwd / Open3D | peak fwd+bwd / Open3D "
        "| contraction GFLOP/s fwd | fwd+bwd | fwd+bwd / matmul floor |"
    )
    print("|---:|---:|---|---:|---:|---:|---:|---:|---:|---:|---:|---:|")
    rows = []
    for n in args.sizes:
        for c in args.channels:
            res = {i: conv_case(i, n, c, args.repeats) for i in impls}
            for i in impls:
                r = res[i]
                o3d = res.get("open3d")
                ratio = r["fwdbwd"] / o3d["fwdbwd"] if o3d else float("nan")
                mem = r["peak"] / max(o3d["peak"], 1.0) if o3d else float("nan")
                flops = 2 * n * 64 * c * c  # one contraction; fwd+bwd does three
                fb = 3 * flops / r["fwdbwd"] / 1e6
                print(
                    f"| {n:,} | {c} | {i} | {r['fwd']:.1f} | {r['fwdbwd']:.1f} "
                    f"| {r['peak_fwd']:.0f} | {r['peak']:.0f} | {ratio:.2f} | {mem:.2f} "
                    f"| {flops / r['fwd'] / 1e6:.1f} | {fb:.1f} | {fb / floor[c]:.2f} |"
                )
                rows.append({"n": n, "c": c, "impl": i, **r})
    print("\n" + json.dumps(rows))


if __name__ == "__main__":
    main()

"""Benchmark the pose solvers on CPU (prints figures; not a test).

    .venv/bin/python benchmarks/bench_solver.py [--threads 2] [--ransac-batch 1 4]

1. weighted Procrustes, closed form (geosem.pose.procrustes) vs a batched-SVD Procrustes on the
   same inputs (B = 24, N = 1024), with their maximum disagreement;
2. RANSAC at the default protocol (geosem.train.config.EvalConfig: 20 rounds x 8192 matches,
   100 minimal sets per round, 4 refinements) on a 41 x 41 <-> 41 x 41 matching matrix, seconds
   per sample. FG^2's public RANSAC takes about 2.4 s per sample on 2 CPU threads.
"""

from __future__ import annotations

import argparse
import statistics
import time

import torch

from geosem.geometry import SE2, BEVGrid, SatelliteCanvas
from geosem.pose.procrustes import weighted_procrustes
from geosem.pose.ransac import ransac_pose
from geosem.train.config import EvalConfig


def svd_procrustes(g: torch.Tensor, s: torch.Tensor, c: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """Reference Kabsch/Umeyama solver (SVD + det), for timing and agreement only."""
    w = c / c.sum(-1, keepdim=True)
    g_bar, s_bar = torch.einsum("bn,bnk->bk", w, g), torch.einsum("bn,bnk->bk", w, s)
    H = torch.einsum("bn,bni,bnj->bij", w, g - g_bar[:, None], s - s_bar[:, None])
    U, _, Vh = torch.linalg.svd(H)
    V = Vh.transpose(-1, -2)
    d = torch.sign(torch.linalg.det(V @ U.transpose(-1, -2)))
    D = torch.diag_embed(torch.stack([torch.ones_like(d), d], -1))
    R = V @ D @ U.transpose(-1, -2)
    return R, s_bar - torch.einsum("bij,bj->bi", R, g_bar)


def timeit(fn, repeats: int) -> tuple[float, float]:
    """``(min, median)`` seconds of ``fn`` (the minimum is the least disturbed by other load)."""
    fn()
    times = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        fn()
        times.append(time.perf_counter() - t0)
    return min(times), statistics.median(times)


def bench_procrustes(b: int = 24, n: int = 1024, repeats: int = 200) -> None:
    gen = torch.Generator().manual_seed(0)
    T = SE2.from_yaw_t(torch.rand(b, generator=gen) * 360 - 180, torch.randn(b, 2, generator=gen) * 10)
    g = torch.randn(b, n, 2, generator=gen) * 20
    s = T.apply(g) + 0.5 * torch.randn(b, n, 2, generator=gen)
    c = torch.rand(b, n, generator=gen)
    t_cf = timeit(lambda: weighted_procrustes(g, s, c), repeats)
    t_svd = timeit(lambda: svd_procrustes(g, s, c), repeats)
    T_cf, _ = weighted_procrustes(g, s, c)
    R_svd, t_s = svd_procrustes(g, s, c)
    diff = max(float((T_cf.R - R_svd).abs().max()), float((T_cf.t - t_s).abs().max()))
    print(f"weighted Procrustes B={b} N={n} (min / median): closed form {t_cf[0] * 1e6:.0f} / "
          f"{t_cf[1] * 1e6:.0f} us, batched SVD {t_svd[0] * 1e6:.0f} / {t_svd[1] * 1e6:.0f} us "
          f"(SVD / closed form at min: x{t_svd[0] / t_cf[0]:.1f}; max |diff| {diff:.2e})")


def synthetic_P(b: int, n: int = 41, inlier_mass: float = 0.5, seed: int = 0):
    """A matching matrix peaked at the true satellite cell of each ground cell, plus clutter."""
    gen = torch.Generator().manual_seed(seed)
    grid = BEVGrid(n=n)
    canvas = SatelliteCanvas(630, 630, 0.113248 * 640 / 630)
    xy_grd = grid.cell_centres_m().reshape(1, -1, 2).expand(b, -1, -1)
    xy_sat = canvas.cell_centres_m(n).reshape(1, -1, 2).expand(b, -1, -1)
    T = SE2.from_yaw_t(torch.rand(b, generator=gen) * 360 - 180, torch.randn(b, 2, generator=gen) * 5)
    j = canvas.metres_to_cell(T.apply(xy_grd), n).round().clamp(0, n - 1).long()
    j = j[..., 0] * n + j[..., 1]
    P = torch.rand(b, n * n, n * n, generator=gen) ** 8 * (1 - inlier_mass) / (n * n)
    P.scatter_add_(1, j[:, None, :], torch.full((b, 1, n * n), inlier_mass))
    return P, xy_sat.contiguous(), xy_grd.contiguous(), T


def bench_ransac(batch_sizes: list[int]) -> None:
    e = EvalConfig()
    for b in batch_sizes:
        P, xy_sat, xy_grd, T = synthetic_P(b)
        gen = torch.Generator().manual_seed(0)

        def solve(P=P, xy_sat=xy_sat, xy_grd=xy_grd, gen=gen):
            return ransac_pose(P, xy_sat, xy_grd, rounds=e.ransac_rounds, matches=e.ransac_matches,
                               hypotheses=e.ransac_hypotheses, threshold_m=e.ransac_threshold_m,
                               refine_iters=e.ransac_refine_iters,
                               refine_threshold_m=e.ransac_refine_threshold_m, generator=gen)
        dt = timeit(solve, 3)
        T_hat, ok = solve()
        err = float((T_hat.t - T.t).norm(dim=-1).max())
        print(f"RANSAC default protocol, batch {b:2d}: {dt[0] / b:6.3f} s/sample at min, "
              f"{dt[1] / b:6.3f} at median ({dt[0]:6.2f} s/batch; "
              f"ok {int(ok.sum())}/{b}; max translation error {err:.2f} m)")


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--threads", type=int, default=2)
    ap.add_argument("--ransac-batch", type=int, nargs="+", default=[1, 4])
    args = ap.parse_args()
    torch.set_num_threads(args.threads)
    print(f"torch {torch.__version__}, {torch.get_num_threads()} CPU threads")
    bench_procrustes()
    bench_ransac(args.ransac_batch)


if __name__ == "__main__":
    main()

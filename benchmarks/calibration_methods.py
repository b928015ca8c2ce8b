"""How the calibration method was chosen: scene-level cross-validation on held-out synthetic scenes.

    python benchmarks/calibration_methods.py --model elfnet --cache out/calibration_pixels
    python benchmarks/calibration_methods.py --model psmnet --cache out/calibration_pixels

Collects (once, cached) the raw NIG of every output at the scored pixels of 32 scenes of seed 2101
and 16 of seed 2102 (ELFNet-lite: 250×370, disparities 1-44 px; PSMNet: 256×320, 1-64 px), keeps
4096 random pixels per scene, then for ``--splits`` random splits fits each candidate on 32 scenes
and scores the other 16 (pooled coverage error over the central intervals at 10-90, 95 %, coverage
of the 90 % interval, Student-t NLL where defined). Candidates:

* ``beta NLL`` / ``beta_alpha NLL``: β ↦ sβ (and α ↦ 1 + a(α − 1)), s and a minimising the NLL;
* ``beta MACE`` / ``beta_alpha MACE``: the same maps minimising the coverage error itself;
* ``conformal-90``: split-conformal scale of the normalised residual, exact for the 90 % interval;
* ``quantile recal.``: the shipped method (:func:`evidential_fusion.calibration.fit_quantile_recalibration`);
* ``symmetric recal.``: the same map fitted to the two-sided tail probability 2·min(u, 1 − u).

Motorcycle is never used here.
"""

from __future__ import annotations

import argparse
import math
import sys
from pathlib import Path

import numpy as np
import torch
from scipy import optimize

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from evidential_fusion import NIG  # noqa: E402
from evidential_fusion.calibration import fit_quantile_recalibration  # noqa: E402
from evidential_fusion.data import SyntheticSceneConfig, SyntheticStereoDataset  # noqa: E402
from evidential_fusion.engine.calibrate import collect_calibration_pixels  # noqa: E402
from evidential_fusion.metrics.calibration import DEFAULT_INTERVAL_LEVELS, standard_t_quantile  # noqa: E402

LEVELS = np.array(DEFAULT_INTERVAL_LEVELS)
SPLITS = {2101: 32, 2102: 16}


def collect(model_name: str, cache: Path) -> list[tuple[dict[str, torch.Tensor], torch.Tensor]]:
    """Per scene: ({output: (4, 4096) NIG fields}, (4096,) targets)."""
    path = cache / f"{model_name}_pixels.pt"
    if not path.exists():
        if model_name == "elfnet":
            from backbones.elfnet.pretrained import load_model

            model, config = load_model()[0], SyntheticSceneConfig(height=250, width=370, disparity_range=(1.0, 44.0))
        else:
            from backbones.psmnet import psmnet_composition

            model, config = psmnet_composition(calibrated=False), SyntheticSceneConfig(height=256, width=320)
        scenes = []
        for seed, count in SPLITS.items():
            pixels = collect_calibration_pixels(model, SyntheticStereoDataset(count, config, seed=seed),
                                                pixels_per_image=4096, device="cpu", seed=seed)
            for index in pixels.image.unique():
                keep = pixels.image == index
                scenes.append(({k: v.to_tensor(0)[:, keep] for k, v in pixels.nigs.items()}, pixels.target[keep]))
        cache.mkdir(parents=True, exist_ok=True)
        torch.save(scenes, path)
    return torch.load(path, weights_only=True)


def scaled(nig: NIG, log_s: float, log_a: float) -> NIG:
    return NIG(nig.delta, nig.gamma, 1 + math.exp(log_a) * (nig.alpha - 1), math.exp(log_s) * nig.beta,
               validate_values=False)  # a -> 0 may round alpha to 1


def coverage(nig: NIG, y: torch.Tensor) -> np.ndarray:
    p = nig.map(lambda f: f.double()).predictive()
    r = (y.double() - p.loc).abs() / p.scale
    return np.array([float((r <= standard_t_quantile((1 + level) / 2, p.dof)).double().mean()) for level in LEVELS])


def nll(nig: NIG, y: torch.Tensor) -> float:
    return float(-nig.map(lambda f: f.double()).predictive().log_prob(y.double()).mean())


def fit_nll(nig: NIG, y: torch.Tensor, two: bool) -> tuple[float, float]:
    x = torch.zeros(2, dtype=torch.float32, requires_grad=True)
    nig = nig.float()
    optimizer = torch.optim.LBFGS([x], max_iter=200, line_search_fn="strong_wolfe")

    def closure() -> torch.Tensor:
        optimizer.zero_grad()
        log_a = x[1] if two else x[1].detach() * 0
        fields = NIG(nig.delta, nig.gamma, 1 + log_a.exp() * (nig.alpha - 1), x[0].exp() * nig.beta,
                     validate_values=False)
        loss = -fields.predictive().log_prob(y.float()).mean()
        loss.backward()
        return loss

    optimizer.step(closure)
    x = x.detach()
    return float(x[0]), float(x[1]) if two else 0.0


def fit_mace(nig: NIG, y: torch.Tensor, two: bool) -> tuple[float, float]:
    def objective(x: np.ndarray) -> float:
        return float(np.abs(coverage(scaled(nig, x[0], x[1] if two else 0.0), y) - LEVELS).mean())

    first = optimize.minimize_scalar(lambda t: objective(np.array([t, 0.0])), bounds=(-5, 6), method="bounded")
    if not two:
        return float(first.x), 0.0
    start = [first.x, 0.0]
    simplex = [start, [first.x + 0.5, 0.0], [first.x, 0.7]]
    options = {"maxfev": 200, "initial_simplex": simplex}
    result = optimize.minimize(objective, start, method="Nelder-Mead", options=options)
    return float(result.x[0]), float(result.x[1])


def tails(nig: NIG, y: torch.Tensor) -> tuple[np.ndarray, np.ndarray]:
    p = nig.map(lambda f: f.double()).predictive()
    y = y.double()
    return p.cdf(y).numpy(), (2 * p.cdf(p.loc - (y - p.loc).abs())).numpy()


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--model", choices=("elfnet", "psmnet"), required=True)
    parser.add_argument("--cache", type=Path, default=Path("out/calibration_pixels"))
    parser.add_argument("--splits", type=int, default=8)
    parser.add_argument("--threads", type=int, default=2)
    args = parser.parse_args(argv)
    torch.set_num_threads(args.threads)
    scenes = collect(args.model, args.cache)
    rng = np.random.default_rng(1)
    results: dict[tuple[str, str], list[tuple[float, float, float]]] = {}
    for _ in range(args.splits):
        order = rng.permutation(len(scenes))
        for name in scenes[0][0]:
            def stack(ids: np.ndarray, name: str = name) -> tuple[NIG, torch.Tensor]:
                fields = torch.cat([scenes[i][0][name] for i in ids], 1)
                return NIG.from_tensor(fields, 0), torch.cat([scenes[i][1] for i in ids])

            (fit, fit_y), (test, test_y) = stack(order[:32]), stack(order[32:])
            candidates = {"raw": (0.0, 0.0), "beta NLL": fit_nll(fit, fit_y, False),
                          "beta_alpha NLL": fit_nll(fit, fit_y, True), "beta MACE": fit_mace(fit, fit_y, False),
                          "beta_alpha MACE": fit_mace(fit, fit_y, True)}
            p = fit.map(lambda f: f.double()).predictive()
            residual = (fit_y.double() - p.loc).abs() / (p.scale * standard_t_quantile(0.95, p.dof))
            candidates["conformal-90"] = (2 * math.log(float(torch.quantile(residual, 0.9))), 0.0)
            for method, (log_s, log_a) in candidates.items():
                nig = scaled(test, log_s, log_a)
                c = coverage(nig, test_y)
                results.setdefault((name, method), []).append((np.abs(c - LEVELS).mean(), c[8], nll(nig, test_y)))
            u_fit, tau_fit = tails(fit, fit_y)
            u_test, tau_test = tails(test, test_y)
            recal = fit_quantile_recalibration(torch.from_numpy(u_fit))(torch.from_numpy(u_test)).numpy()
            c = np.array([np.mean(np.abs(2 * recal - 1) <= level) for level in LEVELS])
            results.setdefault((name, "quantile recal."), []).append((np.abs(c - LEVELS).mean(), c[8], math.nan))
            tail = fit_quantile_recalibration(torch.from_numpy(tau_fit))(torch.from_numpy(tau_test)).numpy()
            c = np.array([np.mean(tail >= 1 - level) for level in LEVELS])
            results.setdefault((name, "symmetric recal."), []).append((np.abs(c - LEVELS).mean(), c[8], math.nan))
    print(f"{args.model}: {args.splits} splits, fit on 32 scenes, scored on the other 16 (4096 px each)\n")
    print("| output | method | coverage error (pts) mean [max] | 90 % holds (%) mean [min-max] | NLL | "
          "splits with error <= 5 and 85 <= Cov90 <= 95 |")
    print("|---|---|---|---|---|---|")
    for (name, method), values in results.items():
        a = np.array(values)
        ok = int(np.sum((a[:, 0] <= 0.05) & (a[:, 1] >= 0.85) & (a[:, 1] <= 0.95)))
        nll_text = "—" if np.isnan(a[:, 2]).all() else f"{np.nanmean(a[:, 2]):.3f}"
        print(f"| {name} | {method} | {100 * a[:, 0].mean():.2f} [{100 * a[:, 0].max():.2f}] | "
              f"{100 * a[:, 1].mean():.1f} [{100 * a[:, 1].min():.1f}-{100 * a[:, 1].max():.1f}] | {nll_text} | "
              f"{ok}/{args.splits} |")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())

"""How the calibration method was chosen: scene-level cross-validation on held-out synthetic scenes.

    python benchmarks/calibration_methods.py --model elfnet --cache out/calibration_pixels
    python benchmarks/calibration_methods.py --model psmnet --cache out/calibration_pixels
    python benchmarks/calibration_methods.py --model psmnet --cache out/calibration_pixels --shifted

Collects (once, cached) the raw NIG of every output at the scored pixels of 32 scenes of seed 2101
and 16 of seed 2102 (ELFNet-lite: 250×370, disparities 1-44 px; PSMNet: 256×320, 1-64 px), keeps
4096 random pixels per scene, then for ``--splits`` random splits fits each candidate on 32 scenes
and scores the other 16 (pooled coverage error over the central intervals at 10-90, 95 %, coverage
of the 90 % interval, Student-t NLL where defined). Candidates:

* ``beta NLL`` / ``beta_alpha NLL``: β ↦ sβ (and α ↦ 1 + a(α − 1)), s and a minimising the NLL;
* ``beta MACE`` / ``beta_alpha MACE``: the same maps minimising the coverage error itself;
* ``conformal-90``: split-conformal scale of the normalised residual, exact for the 90 % interval;
* ``quantile recal.``: :func:`evidential_fusion.calibration.fit_quantile_recalibration`, family
  ``"quantile"``;
* ``symmetric recal.``: the same, family ``"symmetric"`` (the map of the two-sided tail probability
  2·min(u, 1 − u): it cannot learn a shift).

``--shifted`` adds the question the in-domain splits cannot answer: does a map fitted at one operating
point transfer to scenes whose statistics (hence the network's bias) differ? It collects 16 scenes of
each of :data:`SHIFTED` (synthetic, seeds 2105-2107, used by nothing else) and scores the two
recalibration families fitted on every domain (all its scenes) on every other domain. For PSMNet the
domains are the fit domain (256×320, 1-64 px), the size PSMNet runs Motorcycle at in the report
(500×741; disparities scaled with the image, 64·√(500·741 / (256·320)) ≈ 136 px, from the image size
alone) and disparity ranges halved and doubled at 256×320.

The rule, fixed before these numbers were read: the family chosen is the one with the most cases
within the bounds (coverage error ≤ 5 pts, at most half the raw error, 85 ≤ Cov. 90 ≤ 95 %) over
the in-domain splits and the cross-domain pairs; a tie goes to the lower mean cross-domain coverage
error. Motorcycle is never used here.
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
from evidential_fusion.calibration import QuantileRecalibration, fit_quantile_recalibration  # noqa: E402
from evidential_fusion.data import SyntheticSceneConfig, SyntheticStereoDataset  # noqa: E402
from evidential_fusion.engine.calibrate import collect_calibration_pixels  # noqa: E402
from evidential_fusion.metrics.calibration import DEFAULT_INTERVAL_LEVELS, standard_t_quantile  # noqa: E402

LEVELS = np.array(DEFAULT_INTERVAL_LEVELS)
SPLITS = {2101: 32, 2102: 16}
FAMILIES = {"quantile recal.": "quantile", "symmetric recal.": "symmetric"}
#: model → its fit domain (size, disparity range) and the shifted test domains: name → (seed, size, range)
DOMAINS: dict[str, tuple[tuple[int, int], tuple[float, float]]] = {
    "elfnet": ((250, 370), (1.0, 44.0)), "psmnet": ((256, 320), (1.0, 64.0))}
SHIFTED: dict[str, dict[str, tuple[int, tuple[int, int], tuple[float, float]]]] = {
    "psmnet": {"500x741 d1-136 (demo size)": (2105, (500, 741), (1.0, 136.0)),
               "256x320 d1-32": (2106, (256, 320), (1.0, 32.0)),
               "256x320 d1-128": (2107, (256, 320), (1.0, 128.0))},
    "elfnet": {"250x370 d1-22": (2106, (250, 370), (1.0, 22.0)),
               "250x370 d1-88": (2107, (250, 370), (1.0, 88.0))},
}
Scenes = list[tuple[dict[str, torch.Tensor], torch.Tensor]]


def _model(model_name: str) -> torch.nn.Module:
    if model_name == "elfnet":
        from evidential_fusion_backbones.elfnet.pretrained import load_model

        return load_model()[0]
    from evidential_fusion_backbones.psmnet import psmnet_composition

    return psmnet_composition(calibrated=False)


def _scenes(model: torch.nn.Module, splits: dict[int, int], size: tuple[int, int],
            disparity: tuple[float, float]) -> Scenes:
    config = SyntheticSceneConfig(height=size[0], width=size[1], disparity_range=disparity)
    scenes = []
    for seed, count in splits.items():
        pixels = collect_calibration_pixels(model, SyntheticStereoDataset(count, config, seed=seed),
                                            pixels_per_image=4096, device="cpu", seed=seed)
        for index in pixels.image.unique():
            keep = pixels.image == index
            scenes.append(({k: v.to_tensor(0)[:, keep] for k, v in pixels.nigs.items()}, pixels.target[keep]))
    return scenes


def collect(model_name: str, cache: Path, shifted: bool = False) -> dict[str, Scenes]:
    """Domain name → per scene: ({output: (4, 4096) NIG fields}, (4096,) targets). The first domain is
    the fit domain (seeds :data:`SPLITS`); with ``shifted`` the domains of :data:`SHIFTED` follow."""
    size, disparity = DOMAINS[model_name]
    domains = {f"{size[0]}x{size[1]} d{disparity[0]:g}-{disparity[1]:g} (fit domain)":
               (cache / f"{model_name}_pixels.pt", SPLITS, size, disparity)}
    if shifted:
        for name, (seed, size, disparity) in SHIFTED[model_name].items():
            tag = f"{size[0]}x{size[1]}_d{disparity[0]:g}-{disparity[1]:g}_seed{seed}"
            domains[name] = (cache / f"{model_name}_pixels_{tag}.pt", {seed: 16}, size, disparity)
    model, out = None, {}
    for name, (path, splits, size, disparity) in domains.items():
        if not path.exists():
            model = model or _model(model_name)
            cache.mkdir(parents=True, exist_ok=True)
            torch.save(_scenes(model, splits, size, disparity), path)
        out[name] = torch.load(path, weights_only=True)
    return out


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
    """The (log s, log a) of :func:`scaled` that minimise the mean predictive NLL (scipy's L-BFGS-B on
    torch's gradient; log a stays 0 unless ``two``)."""
    nig, target = nig.float(), y.float()

    def loss_and_gradient(values: np.ndarray) -> tuple[float, np.ndarray]:
        x = torch.tensor(values, dtype=torch.float32, requires_grad=True)
        log_a = x[1] if two else x[1].detach() * 0
        fields = NIG(nig.delta, nig.gamma, 1 + log_a.exp() * (nig.alpha - 1), x[0].exp() * nig.beta,
                     validate_values=False)
        loss = -fields.predictive().log_prob(target).mean()
        loss.backward()
        return float(loss.detach()), x.grad.double().numpy()

    result = optimize.minimize(loss_and_gradient, np.zeros(2), jac=True, method="L-BFGS-B",
                               options={"maxiter": 200})
    return float(result.x[0]), float(result.x[1]) if two else 0.0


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


def recalibrated(fit: NIG, fit_y: torch.Tensor, test: NIG, test_y: torch.Tensor,
                 family: str) -> tuple[float, float, float]:
    """(coverage error, Cov. 90, NLL) on ``test`` of the map of ``family`` fitted on ``fit``."""
    r: QuantileRecalibration = fit_quantile_recalibration(pit(fit, fit_y), family=family)
    u = pit(test, test_y)
    calibrated = r(u)
    c = np.array([float(((2 * calibrated - 1).abs() <= level).double().mean()) for level in LEVELS])
    log_p = test.map(lambda f: f.double()).predictive().log_prob(test_y.double()) + r.log_slope(u)
    return float(np.abs(c - LEVELS).mean()), float(c[8]), float(-log_p.mean())


def pit(nig: NIG, y: torch.Tensor) -> torch.Tensor:
    return nig.map(lambda f: f.double()).predictive().cdf(y.double())


def stack(scenes: Scenes, ids: np.ndarray | range, name: str) -> tuple[NIG, torch.Tensor]:
    fields = torch.cat([scenes[i][0][name] for i in ids], 1)
    return NIG.from_tensor(fields, 0), torch.cat([scenes[i][1] for i in ids])


def within(error: float, cov90: float, raw_error: float) -> bool:
    """The must-show bounds: coverage error <= 5 pts and at most half the raw one, 85 <= Cov. 90 <= 95 %."""
    return error <= 0.05 and error <= raw_error / 2 and 0.85 <= cov90 <= 0.95


def cross_domain(domains: dict[str, Scenes], output: str) -> list[tuple[str, str, str, tuple[float, ...]]]:
    """Every recalibration family fitted on all scenes of one domain, scored on every other domain:
    (fit domain, test domain, method, (coverage error, Cov. 90, NLL, raw coverage error))."""
    rows = []
    for fit_name, fit_scenes in domains.items():
        fit, fit_y = stack(fit_scenes, range(len(fit_scenes)), output)
        for test_name, test_scenes in domains.items():
            if test_name == fit_name:
                continue
            test, test_y = stack(test_scenes, range(len(test_scenes)), output)
            raw = coverage(test, test_y)
            raw_error = float(np.abs(raw - LEVELS).mean())
            rows.append((fit_name, test_name, "raw", (raw_error, float(raw[8]), nll(test, test_y), raw_error)))
            for method, family in FAMILIES.items():
                rows.append((fit_name, test_name, method,
                             (*recalibrated(fit, fit_y, test, test_y, family), raw_error)))
    return rows


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--model", choices=("elfnet", "psmnet"), required=True)
    parser.add_argument("--cache", type=Path, default=Path("out/calibration_pixels"))
    parser.add_argument("--splits", type=int, default=8)
    parser.add_argument("--shifted", action="store_true", help="also the cross-domain transfer of SHIFTED")
    parser.add_argument("--threads", type=int, default=2)
    args = parser.parse_args(argv)
    torch.set_num_threads(args.threads)
    domains = collect(args.model, args.cache, args.shifted)
    scenes = next(iter(domains.values()))
    rng = np.random.default_rng(1)
    results: dict[tuple[str, str], list[tuple[float, float, float, float]]] = {}
    for _ in range(args.splits):
        order = rng.permutation(len(scenes))
        for name in scenes[0][0]:
            (fit, fit_y), (test, test_y) = stack(scenes, order[:32], name), stack(scenes, order[32:], name)
            candidates = {"raw": (0.0, 0.0), "beta NLL": fit_nll(fit, fit_y, False),
                          "beta_alpha NLL": fit_nll(fit, fit_y, True), "beta MACE": fit_mace(fit, fit_y, False),
                          "beta_alpha MACE": fit_mace(fit, fit_y, True)}
            p = fit.map(lambda f: f.double()).predictive()
            residual = (fit_y.double() - p.loc).abs() / (p.scale * standard_t_quantile(0.95, p.dof))
            candidates["conformal-90"] = (2 * math.log(float(torch.quantile(residual, 0.9))), 0.0)
            raw_error = float(np.abs(coverage(test, test_y) - LEVELS).mean())
            for method, (log_s, log_a) in candidates.items():
                nig = scaled(test, log_s, log_a)
                c = coverage(nig, test_y)
                results.setdefault((name, method), []).append((np.abs(c - LEVELS).mean(), c[8], nll(nig, test_y),
                                                               raw_error))
            for method, family in FAMILIES.items():
                results.setdefault((name, method), []).append((*recalibrated(fit, fit_y, test, test_y, family),
                                                               raw_error))
    print(f"{args.model}: {args.splits} splits, fit on 32 scenes, scored on the other 16 (4096 px each)\n")
    print("| output | method | coverage error (pts) mean [max] | 90 % holds (%) mean [min-max] | NLL | "
          "splits within the bounds |")
    print("|---|---|---|---|---|---|")
    for (name, method), values in results.items():
        a = np.array(values)
        ok = sum(within(*row[:2], row[3]) for row in a)
        print(f"| {name} | {method} | {100 * a[:, 0].mean():.2f} [{100 * a[:, 0].max():.2f}] | "
              f"{100 * a[:, 1].mean():.1f} [{100 * a[:, 1].min():.1f}-{100 * a[:, 1].max():.1f}] | "
              f"{a[:, 2].mean():.3f} | {ok}/{args.splits} |")
    if len(domains) > 1:
        output = next(iter(scenes[0][0]))
        rows = cross_domain(domains, output)
        print(f"\n{args.model}, output {output}: fitted on all scenes of one domain, scored on another "
              f"({', '.join(f'{n}: {len(v)} scenes' for n, v in domains.items())})\n")
        print("| fit on | scored on | method | coverage error (pts) | 90 % holds (%) | NLL | within the bounds |")
        print("|---|---|---|---|---|---|---|")
        for fit_name, test_name, method, (error, cov90, value, raw_error) in rows:
            ok = "—" if method == "raw" else ("yes" if within(error, cov90, raw_error) else "no")
            print(f"| {fit_name} | {test_name} | {method} | {100 * error:.2f} | {100 * cov90:.1f} | {value:.3f} | "
                  f"{ok} |")
        print("\nthe rule (in-domain splits + cross-domain pairs within the bounds; tie: mean cross-domain error):")
        for method in FAMILIES:
            split_ok = sum(within(*row[:2], row[3]) for row in results[(output, method)])
            cross = [values for _, _, m, values in rows if m == method]
            cross_ok = sum(within(error, cov90, raw_error) for error, cov90, _, raw_error in cross)
            mean_error = 100 * float(np.mean([error for error, *_ in cross]))
            print(f"  {method}: {split_ok}/{args.splits} splits + {cross_ok}/{len(cross)} cross-domain pairs, "
                  f"mean cross-domain coverage error {mean_error:.2f} pts")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())

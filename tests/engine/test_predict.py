"""Prediction on stereo pairs from files, folders and globs: every promised file with the model's exact
values, confidence filtering, batching, padding, and bad inputs that are all reported before anything
is written."""

from __future__ import annotations

import cv2
import numpy as np
import pytest
import torch
from torch import nn

from evidential_fusion import NIG, BranchOutput, EvidentialFusion
from evidential_fusion.contract import DEFAULT_CONTRACT
from evidential_fusion.data import read_kitti_disparity, read_pfm, read_rgb, write_rgb
from evidential_fusion.engine.predict import (
    PredictionInputError,
    StereoPairFiles,
    find_pairs,
    output_names,
    plan_batches,
    predict_files,
    resolve_device,
    write_files_atomically,
)


class PixelBranch(nn.Module):
    """Per-pixel NIG from the two images (so batching and padding cannot change a pixel's value)."""

    def __init__(self, min_input_size=(1, 1)) -> None:
        super().__init__()
        self.min_input_size = min_input_size
        self.seen_sizes: list[tuple[int, ...]] = []

    def forward(self, left, right, **_):
        self.seen_sizes.append(tuple(left.shape))
        brightness = left.mean(1)
        difference = (left - right).abs().mean(1)
        return BranchOutput(NIG(10.0 + 3.0 * brightness, 0.5 + torch.sigmoid(brightness), 1.5 + difference,
                                0.2 + difference))


def pixel_model(min_input_size=(1, 1)) -> EvidentialFusion:
    return EvidentialFusion({"a": PixelBranch(min_input_size), "b": PixelBranch(min_input_size)})


def direct_maps(model, left, right):
    with torch.no_grad():
        fused = model(DEFAULT_CONTRACT.preprocess(left[None]), DEFAULT_CONTRACT.preprocess(right[None])).fused
    return fused.delta[0].numpy(), fused.aleatoric[0].numpy(), fused.epistemic[0].numpy()


def random_image(height, width, seed):
    return np.random.default_rng(seed).integers(0, 256, (height, width, 3), dtype=np.uint8)


def write_random_pair(folder, seed):
    """Random 24×40 images written as ``folder``/l.png and r.png (seeds ``seed``, ``seed`` + 1); returns them."""
    left, right = random_image(24, 40, seed), random_image(24, 40, seed + 1)
    write_rgb(folder / "l.png", left)
    write_rgb(folder / "r.png", right)
    return left, right


@pytest.fixture
def motorcycle_files(motorcycle_png_pair):
    return motorcycle_png_pair


def test_motorcycle_pair_writes_every_promised_file_with_the_model_values(motorcycle_files, tmp_path):
    left_path, right_path, sample = motorcycle_files
    lines: list[str] = []
    report = predict_files(pixel_model(), left_path, right_path, tmp_path / "out", device="cpu", log=lines.append)
    out = tmp_path / "out"
    names = output_names("im0")
    assert sorted(p.name for p in out.iterdir()) == sorted(names.values())
    assert sorted(p.name for p in report.files["im0"]) == sorted(names.values())
    disparity, aleatoric, epistemic = direct_maps(pixel_model(), sample.left, sample.right)

    pfm, _ = read_pfm(out / names["disparity_pfm"])
    np.testing.assert_array_equal(pfm, disparity)
    png, valid = read_kitti_disparity(out / names["disparity_png16"])
    assert valid.all()
    assert np.abs(png - disparity).max() <= 0.5 / 256 + 1e-6
    for kind, values in (("aleatoric", aleatoric), ("epistemic", epistemic)):
        np.testing.assert_array_equal(np.load(out / names[f"{kind}_npy"]), values)
        np.testing.assert_array_equal(read_pfm(out / names[f"{kind}_pfm"])[0], values)
    for kind in ("disparity_color", "aleatoric_color", "epistemic_color"):
        assert read_rgb(out / names[kind]).shape == (500, 741, 3)
    assert any("im0: 500x741" in line for line in lines)
    assert "predicted 1 pair(s) on cpu" in lines[-1] and " s " in lines[-1]
    assert oct((out / names["disparity_pfm"]).stat().st_mode & 0o777) != oct(0o600)  # not private temp files


def test_confidence_filter_marks_uncertain_pixels_invalid(tmp_path):
    left, right = write_random_pair(tmp_path, 0)
    disparity, aleatoric, epistemic = direct_maps(pixel_model(), left, right)
    threshold = float(np.median(aleatoric + epistemic))
    predict_files(pixel_model(), tmp_path / "l.png", tmp_path / "r.png", tmp_path / "out", device="cpu",
                  max_uncertainty=threshold, log=None)
    names = output_names("l")
    rejected = (aleatoric + epistemic) > threshold
    assert 0 < rejected.sum() < rejected.size
    pfm, _ = read_pfm(tmp_path / "out" / names["disparity_pfm"])
    np.testing.assert_array_equal(np.isnan(pfm), rejected)
    np.testing.assert_array_equal(pfm[~rejected], disparity[~rejected])
    _, valid = read_kitti_disparity(tmp_path / "out" / names["disparity_png16"])
    np.testing.assert_array_equal(valid, ~rejected)
    colour = read_rgb(tmp_path / "out" / names["disparity_color"])
    assert (colour[rejected] == 0).all()
    # the uncertainty maps themselves are never filtered
    assert np.isfinite(np.load(tmp_path / "out" / names["aleatoric_npy"])).all()


def test_folders_globs_and_batches(tmp_path):
    for folder in ("left", "right"):
        (tmp_path / folder).mkdir()
    sizes = {"a": (24, 32), "b": (30, 32), "c": (24, 32)}
    for index, (name, (h, w)) in enumerate(sizes.items()):
        write_rgb(tmp_path / "left" / f"{name}.png", random_image(h, w, index))
        write_rgb(tmp_path / "right" / f"{name}.png", random_image(h, w, 10 + index))
        write_rgb(tmp_path / f"L_{name}.png", random_image(h, w, index))
        write_rgb(tmp_path / f"R_{name}.png", random_image(h, w, 10 + index))
    pairs = find_pairs(tmp_path / "left", tmp_path / "right")
    assert [p.name for p in pairs] == ["a", "b", "c"]
    globbed = find_pairs(str(tmp_path / "L_*.png"), str(tmp_path / "R_*.png"))
    assert [(p.left.name, p.right.name) for p in globbed] == [("L_a.png", "R_a.png"), ("L_b.png", "R_b.png"),
                                                              ("L_c.png", "R_c.png")]
    batches = plan_batches(pairs, {n: s for n, s in sizes.items()}, batch_size=2)
    assert [[p.name for p in b] for b in batches] == [["a", "c"], ["b"]]

    model = pixel_model()
    predict_files(model, tmp_path / "left", tmp_path / "right", tmp_path / "batched", batch_size=2, device="cpu",
                  log=None)
    assert [size[0] for size in model.a.seen_sizes] == [2, 1]
    predict_files(pixel_model(), tmp_path / "left", tmp_path / "right", tmp_path / "single", device="cpu", log=None)
    for name in sizes:
        for file_name in output_names(name).values():
            assert (tmp_path / "batched" / file_name).read_bytes() == (tmp_path / "single" / file_name).read_bytes()


def test_images_smaller_than_the_model_minimum_are_padded_and_cropped_back(tmp_path):
    left, right = random_image(20, 30, 3), random_image(20, 30, 4)
    write_rgb(tmp_path / "l.png", left)
    write_rgb(tmp_path / "r.png", right)
    model = pixel_model(min_input_size=(40, 48))
    predict_files(model, tmp_path / "l.png", tmp_path / "r.png", tmp_path / "out", device="cpu", log=None)
    assert model.a.seen_sizes == [(1, 3, 40, 48)]
    pfm, _ = read_pfm(tmp_path / "out" / "l_disp.pfm")
    np.testing.assert_array_equal(pfm, direct_maps(pixel_model(), left, right)[0])


def _must_not_build():
    raise AssertionError("the model must not be built when an input is bad")


@pytest.fixture
def bad_inputs(tmp_path):
    """A folder pair with one good pair, one of different sizes, one non-image and one unmatched file."""
    for folder in ("left", "right"):
        (tmp_path / folder).mkdir()
    write_rgb(tmp_path / "left" / "good.png", random_image(16, 16, 0))
    write_rgb(tmp_path / "right" / "good.png", random_image(16, 16, 1))
    write_rgb(tmp_path / "left" / "sizes.png", random_image(16, 16, 2))
    write_rgb(tmp_path / "right" / "sizes.png", random_image(16, 20, 3))
    (tmp_path / "left" / "text.png").write_text("not an image")
    write_rgb(tmp_path / "right" / "text.png", random_image(16, 16, 4))
    (tmp_path / "blocker").write_text("a file where the output folder should go")
    return tmp_path


def test_each_bad_input_gives_one_line_and_nothing_is_written(bad_inputs):
    root = bad_inputs
    before = sorted(p.relative_to(root) for p in root.rglob("*"))
    cases = {
        "missing": ((root / "nope.png", root / "left" / "good.png", root / "out"), ["left image not found"]),
        "sizes": ((root / "left" / "sizes.png", root / "right" / "sizes.png", root / "out"), ["16x16", "16x20"]),
        "non-image": ((root / "left" / "text.png", root / "right" / "text.png", root / "out"), ["cannot decode"]),
        "unwritable": ((root / "left" / "good.png", root / "right" / "good.png", root / "blocker" / "out"),
                       ["is a file"]),
    }
    for name, (arguments, fragments) in cases.items():
        with pytest.raises(PredictionInputError) as caught:
            predict_files(_must_not_build, *arguments, device="cpu", log=None)
        assert len(caught.value.problems) == 1, name
        line = caught.value.problems[0]
        assert "\n" not in line and all(f in line for f in fragments), (name, line)
    assert sorted(p.relative_to(root) for p in root.rglob("*")) == before


def test_all_problems_are_reported_together(bad_inputs):
    root = bad_inputs
    (root / "left" / "lonely.png").write_bytes((root / "left" / "good.png").read_bytes())
    with pytest.raises(PredictionInputError) as caught:
        predict_files(_must_not_build, root / "left", root / "right", root / "blocker" / "out", device="cpu",
                      uncertainty_kind="bogus", log=None)
    problems = caught.value.problems
    assert len(problems) == 5
    assert "uncertainty kind" in problems[0]
    assert "lonely.png" in problems[1] and "no right image" in problems[1]
    assert "16x20" in problems[2] and "text.png" in problems[3]
    assert "blocker" in problems[4]
    assert not (root / "blocker").is_dir()


def test_find_pairs_rejects_mismatched_globs_mixed_kinds_and_name_clashes(tmp_path):
    (tmp_path / "a").mkdir()
    (tmp_path / "b").mkdir()
    for name in ("x.png", "y.png"):
        write_rgb(tmp_path / "a" / name, random_image(8, 8, 0))
    write_rgb(tmp_path / "b" / "x.png", random_image(8, 8, 0))
    with pytest.raises(PredictionInputError, match="counts must agree"):
        find_pairs(str(tmp_path / "a" / "*.png"), str(tmp_path / "b" / "*.png"))
    with pytest.raises(PredictionInputError, match="matches no file"):
        find_pairs(str(tmp_path / "a" / "*.jpg"), str(tmp_path / "b" / "*.png"))
    with pytest.raises(PredictionInputError, match="both be files or both be folders"):
        find_pairs(tmp_path / "a", tmp_path / "b" / "x.png")
    write_rgb(tmp_path / "b" / "x.jpg", random_image(8, 8, 0))
    with pytest.raises(PredictionInputError, match="would both write outputs"):
        find_pairs(str(tmp_path / "b" / "x.*"), str(tmp_path / "a" / "*.png"))
    assert find_pairs(tmp_path / "a" / "x.png", tmp_path / "b" / "x.png") == [
        StereoPairFiles("x", tmp_path / "a" / "x.png", tmp_path / "b" / "x.png")]


def test_atomic_writes_leave_no_partial_file(tmp_path):
    (tmp_path / "blocker").write_text("a file where a folder should be")
    (tmp_path / "taken.bin").mkdir()
    for bad in (tmp_path / "blocker" / "second.bin", tmp_path / "taken.bin"):
        with pytest.raises(PredictionInputError, match=r"is a file, not a folder|a folder of that name exists"):
            write_files_atomically({tmp_path / "first.bin": b"1", bad: b"2"})
    assert sorted(p.name for p in tmp_path.iterdir()) == ["blocker", "taken.bin"]  # nothing else, no temporary
    (tmp_path / "taken.bin").rmdir()
    (tmp_path / "blocker").unlink()
    written = write_files_atomically({tmp_path / "new" / "deeper" / "file.bin": b"1"})  # folders are created
    assert written[0].read_bytes() == b"1"
    (tmp_path / "new" / "deeper" / "file.bin").unlink()
    (tmp_path / "new" / "deeper").rmdir()
    (tmp_path / "new").rmdir()
    target = tmp_path / "kept.bin"
    target.write_bytes(b"old")
    write_files_atomically({target: b"new"})
    assert target.read_bytes() == b"new" and [p.name for p in tmp_path.iterdir()] == ["kept.bin"]


def test_a_failure_midway_keeps_finished_pairs_whole_and_leaves_no_temporary_file(tmp_path):
    write_rgb(tmp_path / "L_1.png", random_image(16, 16, 0))
    write_rgb(tmp_path / "R_1.png", random_image(16, 16, 1))
    write_rgb(tmp_path / "L_2.png", random_image(20, 16, 2))
    write_rgb(tmp_path / "R_2.png", random_image(20, 16, 3))
    model = pixel_model()
    calls = {"n": 0}
    original = model.forward

    def failing_forward(left, right, **kwargs):
        calls["n"] += 1
        if calls["n"] == 2:
            raise RuntimeError("out of memory")
        return original(left, right, **kwargs)

    model.forward = failing_forward
    with pytest.raises(RuntimeError, match="out of memory"):
        predict_files(model, str(tmp_path / "L_*.png"), str(tmp_path / "R_*.png"), tmp_path / "out", device="cpu",
                      log=None)
    assert sorted(p.name for p in (tmp_path / "out").iterdir()) == sorted(output_names("L_1").values())


def test_device_resolution():
    assert resolve_device("cpu") == torch.device("cpu")
    assert resolve_device("auto").type in ("cpu", "cuda")
    with pytest.raises(ValueError, match="unknown device"):
        resolve_device("bogus")
    if not torch.cuda.is_available():
        with pytest.raises(ValueError, match="CUDA is not available"):
            resolve_device("cuda")


def test_a_truncated_image_with_an_intact_header_stops_the_run_before_any_write(tmp_path):
    for side, offset in (("L", 0), ("R", 1)):
        (tmp_path / side).mkdir()
        for name, seed in (("a", 0), ("b", 2)):
            write_rgb(tmp_path / side / f"{name}.png", random_image(16, 16, seed + offset))
    whole = (tmp_path / "L" / "b.png").read_bytes()
    (tmp_path / "L" / "b.png").write_bytes(whole[: len(whole) // 2])  # the header says 16x16, the pixels stop
    with pytest.raises(PredictionInputError) as caught:
        predict_files(pixel_model(), tmp_path / "L", tmp_path / "R", tmp_path / "out", device="cpu", log=None)
    assert len(caught.value.problems) == 1 and "b.png" in caught.value.problems[0]
    assert not (tmp_path / "out").exists()  # pair "a" was fine, but nothing is written


def test_legend_sidecar_states_every_encoding_and_round_trips_the_scales(tmp_path):
    import json

    from evidential_fusion.viz import colorize

    left, right = write_random_pair(tmp_path, 5)
    _, aleatoric, epistemic = direct_maps(pixel_model(), left, right)
    threshold = float(np.median(aleatoric + epistemic))
    out = tmp_path / "out"
    predict_files(pixel_model(), tmp_path / "l.png", tmp_path / "r.png", out, device="cpu", max_uncertainty=threshold,
                  interval=0.9, log=None)
    names = output_names("l", 0.9)
    legend = json.loads((out / names["legend"]).read_text())
    assert sorted(legend["files"]) == sorted(n for k, n in names.items() if k != "legend")  # every other file
    assert (legend["height"], legend["width"]) == (24, 40)
    pfm, _ = read_pfm(out / names["disparity_pfm"])
    assert legend["confidence_filter"] == {"uncertainty": "variance", "max_variance": threshold, "unit": "px^2",
                                           "filtered_pixels": int(np.isnan(pfm).sum())}
    # the 16-bit PNG: value / scale is the disparity (px), 0 marks the filtered pixels
    png16 = legend["files"][names["disparity_png16"]]
    code = cv2.imread(str(out / names["disparity_png16"]), cv2.IMREAD_UNCHANGED)
    assert png16["unit"] == "px" and code.dtype == np.uint16
    kept = ~np.isnan(pfm)
    np.testing.assert_array_equal(code[~kept], 0)
    assert np.abs(code[kept] / png16["scale"] - pfm[kept]).max() <= 0.5 / 256 + 1e-6
    # the colour pictures are the stated colour map over the stated range in px
    disparity = legend["files"][names["disparity_color"]]
    assert (disparity["unit"], disparity["colormap"], disparity["vmin"]) == ("px", "opencv magma", 0.0)
    assert disparity["vmax"] == float(pfm[kept].max())  # each map's largest kept disparity (no --max-disparity-color)
    np.testing.assert_array_equal(read_rgb(out / names["disparity_color"]),
                                  colorize(pfm, disparity["vmin"], disparity["vmax"], "magma", valid=kept))
    for kind in ("aleatoric", "epistemic"):
        entry = legend["files"][names[f"{kind}_color"]]
        std = np.sqrt(np.load(out / names[f"{kind}_npy"]).astype(np.float64))  # the npy holds the variance, px²
        assert entry["unit"] == "px" and entry["quantity"].startswith(f"{kind} standard deviation sqrt(")
        assert legend["files"][names[f"{kind}_npy"]]["unit"] == "px^2"
        assert entry["vmax"] >= np.percentile(std, 99)
        assert entry["clipped_above_vmax"] == bool((std > entry["vmax"]).any())
        np.testing.assert_array_equal(read_rgb(out / names[f"{kind}_color"]),
                                      colorize(std, entry["vmin"], entry["vmax"], entry["colormap"].split()[-1]))
    assert legend["files"][names["interval_low_pfm"]]["unit"] == "px"


def test_legend_states_a_given_disparity_colour_top(tmp_path):
    import json

    write_rgb(tmp_path / "l.png", random_image(16, 20, 7))
    write_rgb(tmp_path / "r.png", random_image(16, 20, 8))
    predict_files(pixel_model(), tmp_path / "l.png", tmp_path / "r.png", tmp_path / "out", device="cpu",
                  max_disparity=12.0, log=None)
    legend = json.loads((tmp_path / "out" / "l_legend.json").read_text())
    disparity = legend["files"]["l_disp_color.png"]
    pfm, _ = read_pfm(tmp_path / "out" / "l_disp.pfm")
    assert disparity["vmax"] == 12.0 and disparity["clipped_above_vmax"] == bool((pfm > 12.0).any())
    assert legend["confidence_filter"] is None


def test_processed_output_size_writes_the_maps_at_the_size_the_model_ran_at(tmp_path):
    """Issue 28, defect 5: ``output_size="processed"`` writes every map at the run size, disparities in its
    pixels (no resize back, no factor), and the legend states that size, the input's and the scale."""
    import json

    from evidential_fusion.engine.predict import read_resized

    for name, seed in (("l.png", 11), ("r.png", 12)):
        write_rgb(tmp_path / name, random_image(48, 80, seed))
    lines: list[str] = []
    predict_files(pixel_model(), tmp_path / "l.png", tmp_path / "r.png", tmp_path / "out", device="cpu", scale=0.5,
                  output_size="processed", interval=0.9, log=lines.append, progress=False)
    out, names = tmp_path / "out", output_names("l", 0.9)
    left, right = (read_resized([tmp_path / n], (48, 80), (24, 40))[0] for n in ("l.png", "r.png"))
    disparity, aleatoric, epistemic = direct_maps(pixel_model(), left, right)
    np.testing.assert_array_equal(read_pfm(out / names["disparity_pfm"])[0], disparity)
    np.testing.assert_array_equal(np.load(out / names["aleatoric_npy"]), aleatoric)
    np.testing.assert_array_equal(np.load(out / names["epistemic_npy"]), epistemic)
    assert read_pfm(out / names["interval_low_pfm"])[0].shape == (24, 40)
    for kind in ("disparity_color", "aleatoric_color", "epistemic_color"):
        assert read_rgb(out / names[kind]).shape == (24, 40, 3)
    assert read_kitti_disparity(out / names["disparity_png16"])[0].shape == (24, 40)
    legend = json.loads((out / names["legend"]).read_text())
    assert (legend["height"], legend["width"]) == (24, 40)
    assert legend["size"] == {"maps_at": "processed", "height": 24, "width": 40, "input_height": 48,
                              "input_width": 80, "scale": 0.5, "x_to_input": 2.0, "y_to_input": 2.0}
    assert "processed resolution 24x40" in legend["note"] and "px of that resolution" in legend["note"]
    assert any("l: 48x80 (maps at 24x40)" in line for line in lines)


def test_the_default_output_size_is_still_the_input_size(tmp_path):
    import json

    for name, seed in (("l.png", 13), ("r.png", 14)):
        write_rgb(tmp_path / name, random_image(48, 80, seed))
    predict_files(pixel_model(), tmp_path / "l.png", tmp_path / "r.png", tmp_path / "out", device="cpu", scale=0.5,
                  log=None, progress=False)
    assert np.load(tmp_path / "out" / "l_aleatoric.npy").shape == (48, 80)
    legend = json.loads((tmp_path / "out" / "l_legend.json").read_text())
    assert legend["size"]["maps_at"] == "input" and legend["size"]["scale"] == 0.5
    assert legend["note"] == "all maps at the input images' resolution; disparities and bounds in px, variances in px^2"
    with pytest.raises(PredictionInputError, match="output size must be one of input, processed"):
        predict_files(pixel_model(), tmp_path / "l.png", tmp_path / "r.png", tmp_path / "out2", device="cpu",
                      output_size="model", log=None)
    assert not (tmp_path / "out2").exists()

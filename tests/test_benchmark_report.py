"""benchmarks/README.md is the report rendered from the recorded results, and the rendering is right."""

from __future__ import annotations

import json
import os
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
if str(ROOT) not in sys.path:
    sys.path.insert(0, str(ROOT))

from benchmarks import report, results  # noqa: E402


def test_the_readme_is_the_report_of_the_recorded_results():
    assert report.README.read_text(encoding="utf-8") == report.render(), (
        "benchmarks/README.md differs from the report of benchmarks/results/: run `python benchmarks/report.py`")


def test_every_section_has_results_that_name_their_machine_and_commit():
    for section in report.SECTIONS:
        records = results.read_records(results.results_path(section.results))
        machines = [r for r in records if r.get("kind") == "machine"] or [
            {**r["machine"], "commit": r["commit"], "date": r["date"]} for r in records if "machine" in r]
        assert machines, f"{section.results}: no machine record"
        for machine in machines:
            assert machine["cpu"] and isinstance(machine["isa"], list) and machine["cores"] >= 1
            assert len(machine["commit"]) == 40 and machine["date"][:2] == "20"


def _measurement(**changes: object) -> dict[str, object]:
    row = {"kind": "measurement", "mode": "forward", "size": "128x256", "batch": 1, "dtype": "fp32",
           "checkpointing": "default", "median_s": 4.25, "times_s": [4.5, 4.25, 4.125], "cpu_s": 8.4,
           "peak_rss_gb": 0.512, "gflop": 272.6, "gflops": 64.14, "sgemm_fraction": 0.5, "bound_ratio": 2.0,
           "load_average": [1.5, 1.2, 1.0]}
    return {**row, **changes}


def test_the_speed_table_has_one_row_per_measurement_with_its_rounds():
    records = [{"kind": "machine", "cpu": "Some CPU", "isa": ["avx2"], "cores": 2, "torch_threads": 2,
                "torch": "2.13.0+cpu", "commit": "a" * 40, "date": "2026-12-22", "command": "python x.py"},
               {"kind": "sgemm", "gflops": 128.0}, _measurement(),
               _measurement(size="256x512", batch=4, median_s=20.0, times_s=[20.0]),
               {"kind": "skipped", "command": "--size 544x960", "error": "over 900 s"},
               {"kind": "sgemm", "gflops": 120.5, "when": "after"}]
    text = report.render_speed(records)
    assert "Some CPU (avx2; 2 cores)" in text and "`aaaaaaa`" in text and "128.0, 120.5 GFLOP/s" in text
    rows = [line for line in text.splitlines() if line.startswith("| ") and "configuration" not in line]
    assert rows[0].startswith("| forward 128×256 | 4.250 | 4.50, 4.25, 4.12 | 8.40 | 0.512 | 272.6 | 64.1 | 50.0 |")
    assert rows[1].startswith("| 4 × forward 256×512 | 20.000 | 20.00 |")
    assert "skipped: over 900 s" in rows[2] and len(rows) == 3


def test_a_section_without_results_says_how_to_record_them(tmp_path):
    text = report.render(tmp_path)
    for section in report.SECTIONS:
        assert f"Not recorded yet: run the script with `--record {section.results}`." in text


def test_check_fails_on_a_stale_readme(tmp_path, monkeypatch, capsys):
    monkeypatch.setattr(report, "README", tmp_path / "README.md")
    (tmp_path / "README.md").write_text("hand-edited\n")
    assert report.main(["--check"]) == 1
    assert "is stale" in capsys.readouterr().err
    assert report.main([]) == 0 and report.main(["--check"]) == 0


@pytest.mark.parametrize("name", ["", "../speed", "a/b", ".hidden"])
def test_a_record_name_is_a_plain_file_stem(name):
    with pytest.raises(ValueError, match="plain name"):
        results.results_path(name)


def test_records_are_replaced_whole_or_not_at_all(tmp_path, monkeypatch):
    path = results.write_records(tmp_path / "speed.jsonl", [{"kind": "old"}])
    assert results.read_records(path) == [{"kind": "old"}]

    def interrupted(source: str, destination: str) -> None:
        assert json.loads(Path(source).read_text()) == {"kind": "new"}  # the whole new file was written first
        raise KeyboardInterrupt

    monkeypatch.setattr(os, "replace", interrupted)
    with pytest.raises(KeyboardInterrupt):
        results.write_records(path, [{"kind": "new"}])
    monkeypatch.undo()
    assert results.read_records(path) == [{"kind": "old"}]
    assert [p.name for p in tmp_path.iterdir()] == ["speed.jsonl"]

"""`taskpref bench`: a small run writes bench.json and the plot; bad options exit with code 2.

No timing thresholds here: the machine is shared and noisy; only the shape of the output is checked.
"""

import json
import math

import pytest
from taskpref.services.core import Kind, Task
from taskpref.tools.bench import selection as bench
from taskpref.tools.cli import main

PNG_SIGNATURE = b"\x89PNG\r\n\x1a\n"
SMALL = ["--samples", "2000", "--repeats", "2", "--repeats-literal", "1", "--quiet"]


@pytest.mark.slow
def test_small_run_writes_json_and_plot(tmp_path, capsys):
    code = main(["bench", "--ks", "5,9", "--out", str(tmp_path), *SMALL])
    assert code == 0
    record = json.loads((tmp_path / "bench.json").read_text())
    for key in (
        "selection_ms.exact.5.median",
        "selection_ms.exact.9.median",
        "selection_ms.montecarlo.9.median",
        "selection_ms.literal.9.median",
    ):
        value = record[key]
        assert isinstance(value, float) and math.isfinite(value) and value > 0, key
    assert record["pool_size.9"] == 62
    assert record["pool_size.5"] == 24
    # Flat keys only, plus "meta"; the repeats are what was asked for.
    assert all(not isinstance(v, dict) for k, v in record.items() if k != "meta")
    assert len(record["selection_ms.exact.9.runs"]) == 2
    assert len(record["selection_ms.literal.9.runs"]) == 1
    e9 = [record[f"selection_ms.exact.9.{s}"] for s in ("min", "median", "p90")]
    assert e9 == sorted(e9)
    cpu = record["selection_ms.exact.9.cpu_median"]
    assert isinstance(cpu, float) and math.isfinite(cpu) and cpu > 0
    meta = record["meta"]
    assert meta["N"] == 2000 and meta["criterion"] == "entropy"
    assert meta["repeats"] == {"literal": 1, "montecarlo": 2, "exact": 2}
    for name in ("date", "python", "numpy", "scipy", "cpu_count"):
        assert meta[name]
    # No Monte-Carlo growth unless asked for.
    assert "selection_ms.montecarlo.5.median" not in record
    assert (tmp_path / "selection_growth.png").read_bytes()[:8] == PNG_SIGNATURE
    out = capsys.readouterr().out
    assert str(tmp_path / "bench.json") in out and str(tmp_path / "selection_growth.png") in out


@pytest.mark.slow
def test_table_and_engine_subset(tmp_path, capsys):
    """Without the literal engine there is no speed-up against it, and nothing breaks."""
    argv = ["bench", "--engines", "exact,montecarlo", "--ks", "5", "--montecarlo-growth",
            "--samples", "2000", "--repeats", "1", "--criterion", "mutual_information",
            "--out", str(tmp_path)]
    assert main(argv) == 0
    record = json.loads((tmp_path / "bench.json").read_text())
    assert not any(k.startswith("selection_ms.literal.") for k in record)
    assert record["selection_ms.montecarlo.5.median"] > 0
    assert record["selection_ms.exact.9.median"] > 0  # K = 9 is always timed
    assert record["meta"]["criterion"] == "mutual_information"
    out = capsys.readouterr().out
    assert "paper" in out and "4200" in out and "exact" in out


def test_pool_counts():
    pool = bench.bench_pool(Task.synthetic(9))
    assert len(pool) == 62
    assert bench.expected_pool(9, 3) == {Kind.PFQ: 3, Kind.FFQ: 24, Kind.PDQ: 7, Kind.FDQ: 28}


def test_model_sprinkle_is_seeded():
    _, a = bench.bench_model(9, 0)
    _, b = bench.bench_model(9, 0)
    assert (a.transitions == b.transitions).all() and (a.start == b.start).all()
    assert a.transitions.min() >= 1 and a.transitions.max() <= 4
    assert len(set(a.transitions[0])) > 1  # rows are not uniform


@pytest.mark.parametrize(
    ("argv", "option"),
    [
        (["--ks", "5,x"], "--ks"),
        (["--ks", "2"], "--ks"),
        (["--engines", "exact,quantum"], "--engines"),
        (["--samples", "1"], "--samples"),
        (["--repeats", "0"], "--repeats"),
    ],
)
def test_bad_options_exit_2(tmp_path, capsys, argv, option):
    assert main(["bench", *argv, "--out", str(tmp_path)]) == 2
    err = capsys.readouterr().err
    assert option in err
    assert len(err.strip().splitlines()) == 1
    assert not (tmp_path / "bench.json").exists()

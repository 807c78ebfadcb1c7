"""Tables across seeds: the 95 % interval against its closed form, and the table over run folders."""

import json
import math

import pytest

from bundlewarp.experiments.compare import seed_interval, seed_table


def test_interval_is_the_student_t_closed_form():
    mean, hw, k = seed_interval([1.0, 2.0, 3.0])
    assert (mean, k) == (2.0, 3) and abs(hw - 4.303 / math.sqrt(3)) < 1e-12
    assert seed_interval([5.0, float("nan")])[:1] == (5.0,) and math.isnan(seed_interval([5.0])[1])


def test_table_over_runs(tmp_path):
    dirs = []
    for seed, sr in enumerate((90.0, 100.0, 95.0)):
        d = tmp_path / f"run{seed}"
        d.mkdir()
        (d / "config.json").write_text(json.dumps({"scene": "grid", "seed": seed}))
        row = {k: {"mean": v, "std": 0.0, "n": 10} for k, v in
               (("SR", sr), ("CSR", 100.0), ("MMC", 0.1 * seed), ("ACM", 0.5), ("CS", 0.01))}
        (d / "metrics.json").write_text(json.dumps({"mcbf": row, **({"none": row} if seed else {})}))
        dirs.append(str(d))
    out = seed_table(dirs)
    assert "| mcbf | 95.0 ± 12.4 | 100.0 ± 0.0 | 0.100 ± 0.248 |" in out and out.rstrip().endswith("| 2 |")
    with pytest.raises(ValueError, match="metrics"):
        seed_table(dirs, ("XX",))
    with pytest.raises(ValueError, match="run_dirs"):
        seed_table([str(tmp_path)])

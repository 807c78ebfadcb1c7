"""The README's "Python quickstart" blocks, run exactly as written (one test per block), with what
each block promises checked on the names it leaves behind."""

import re
from pathlib import Path

import pytest
import torch

README = Path(__file__).resolve().parents[1] / "README.md"


def quickstart_blocks() -> list[str]:
    """The fenced ``python`` blocks under the README heading "## Python quickstart"."""
    text = README.read_text(encoding="utf-8")
    start = text.index("\n## Python quickstart\n")
    end = text.find("\n## ", start + 1)
    section = text[start:end if end >= 0 else len(text)]
    return re.findall(r"^```python\n(.*?)^```$", section, flags=re.S | re.M)


def check_scene_gradient(ns):
    assert torch.isfinite(ns["u"].grad).all() and ns["u"].grad.abs().sum() > 0
    assert ns["scene"].saturation == "smooth"


def check_training(ns):
    assert ns["result"].epochs == ns["config"].max_epochs and ns["result"].best_val < float("inf")
    assert ns["rollout"].shape == ns["z"].shape and torch.isfinite(ns["rollout"]).all()


def check_filter(ns):
    assert ns["closest"] >= 0.0  # the true state never entered the disc
    assert ns["info"].success.all()


def check_faults(ns):
    f, r = ns["faulted"], ns["readings"]
    late = r[:-5]  # Delay(0.1) at dt 0.02: five samples
    torch.testing.assert_close(f[5:, :, 0], late[:, :, 0] + 0.5)  # channel 0: biased, late
    assert (f[-1, :, 1:] == f[29, :, 1:]).all() and (f[28, :, 1:] < f[29, :, 1:]).all()  # IMU stuck from 0.6 s


CHECKS = [check_scene_gradient, check_training, check_filter, check_faults]


def test_quickstart_has_one_block_per_workflow():
    assert len(quickstart_blocks()) == len(CHECKS)


@pytest.mark.parametrize("index", range(len(CHECKS)), ids=[c.__name__[6:] for c in CHECKS])
def test_quickstart_block_runs_as_written(index):
    from bundlewarp.progress import is_quiet, set_quiet
    quiet = is_quiet()
    ns = {"__name__": "__quickstart__"}
    try:
        exec(compile(quickstart_blocks()[index], f"README.md quickstart block {index + 1}", "exec"), ns)
    finally:
        set_quiet(quiet)  # a block may silence Warp for the rest of this process
    CHECKS[index](ns)

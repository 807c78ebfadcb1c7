"""The traps a new user met in the Python API (issue 17), each closed: channel masks and block
names for ``which``, the fault lifecycle, NotImplementedErrors that say what to implement, shape
errors that name the argument, float filter bounds, the documented units and accepted values, and
the gradient at the control bounds (smooth saturation)."""

import pytest
import torch

from bundlewarp.sensors import (Bias, Delay, DriftingBias, Dropout, Failure, Fault, Gaussian, SensorArray,
                                SensorBlock, apply_faults)

FAULTS_WITH_WHICH = [
    lambda which: Gaussian(0.3, which=which),
    lambda which: Bias(0.5, which=which),
    lambda which: DriftingBias(2.0, which=which),
    lambda which: Failure(which=which, when=0.0, mode="max", value=7.0),
]


def _touched(fault, k=3, blocks=None):
    """Which channels a fault changed over a few steps of constant readings 1.0."""
    y = torch.ones(4, 2, k)
    out = apply_faults(y, [fault], dt=0.1, seed=0, blocks=blocks)
    return (out != y).any(dim=(0, 1))


# -- which: boolean masks, block names, indices ------------------------------------------------------
@pytest.mark.parametrize("make", FAULTS_WITH_WHICH)
def test_boolean_mask_selects_exactly_its_true_channels(make):
    assert _touched(make([True, False, False])).tolist() == [True, False, False]
    assert _touched(make(torch.tensor([False, True, True]))).tolist() == [False, True, True]


@pytest.mark.parametrize("make", FAULTS_WITH_WHICH)
def test_block_names_select_their_blocks(make):
    blocks = [SensorBlock("gps", 2), SensorBlock("baro", 1)]
    assert _touched(make("baro"), blocks=blocks).tolist() == [False, False, True]
    assert _touched(make(["gps"]), blocks=blocks).tolist() == [True, True, False]


@pytest.mark.parametrize("make", FAULTS_WITH_WHICH)
def test_indices_still_select_channels(make):
    assert _touched(make([2])).tolist() == [False, False, True]


@pytest.mark.parametrize("which, words", [([True, False], "bool mask of shape (2,)"), (["lidar"], "lidar"),
                                          ([0.5], "0.5"), ([5], "out of range")])
@pytest.mark.parametrize("make", FAULTS_WITH_WHICH)
def test_bad_which_is_rejected_naming_the_accepted_forms(make, which, words):
    with pytest.raises(ValueError, match=r"which: .*accepted: None, channel indices") as e:
        _touched(make(which))
    assert words in str(e.value)


def test_relative_failure_refuses_a_which_it_would_ignore():
    with pytest.raises(ValueError, match="which: .*relative=True"):
        Failure(which=[0], relative=True)


def test_per_channel_amplitude_of_the_wrong_length_is_rejected():
    with pytest.raises(ValueError, match=r"bias: shape \(2,\); accepted: a scalar or \[3\]"):
        apply_faults(torch.zeros(2, 1, 3), [Bias([0.1, 0.2])], dt=0.1)


# -- the fault lifecycle ---------------------------------------------------------------------------
@pytest.mark.parametrize("fault", [Gaussian(0.1), Bias(0.1), DriftingBias(0.1), Delay(0.2), Failure(), Dropout(0.5)])
def test_apply_before_reset_names_the_missing_step(fault):
    with pytest.raises(RuntimeError, match=r"call reset\(num_worlds, dim, dt, device, generator\) first"):
        fault.apply(torch.zeros(2, 3), 0.0)


@pytest.mark.parametrize("fault", [Bias(0.1, relative=True), Failure(when="random")])
def test_apply_before_calibrate_names_the_missing_step(fault):
    fault.reset(2, 3, 0.1, "cpu", torch.Generator().manual_seed(0))
    with pytest.raises(RuntimeError, match=r"call calibrate\(scale \[N, k\], duration\)"):
        fault.apply(torch.zeros(2, 3), 0.0)


def test_by_hand_lifecycle_matches_apply_faults():
    """reset -> calibrate -> apply per step, by hand, gives what apply_faults gives."""
    y = torch.randn(5, 2, 3, generator=torch.Generator().manual_seed(1))
    scale = torch.tensor([1.0, 2.0, 0.5])
    expected = apply_faults(y, [Gaussian(0.2, relative=True), Delay(0.1)], dt=0.05, seed=3, scale=scale)
    g = torch.Generator().manual_seed(3)
    faults = [Gaussian(0.2, relative=True), Delay(0.1)]
    for f in faults:
        f.reset(2, 3, 0.05, torch.device("cpu"), g)
        f.calibrate(scale.expand(2, 3), 0.25)
    out = []
    for t in range(5):
        yt = y[t]
        for f in faults:
            yt = f.apply(yt, t * 0.05)
        out.append(yt)
    torch.testing.assert_close(torch.stack(out), expected)
    assert not torch.equal(expected, y)


def test_relative_fault_on_own_readings_needs_a_scale():
    with pytest.raises(ValueError, match="scale: a relative fault needs"):
        apply_faults(torch.zeros(2, 1, 3), [Bias(0.1, relative=True)], dt=0.1)
    out = apply_faults(torch.zeros(2, 1, 3), [Bias(2.0, relative=True)], dt=0.1, scale=torch.tensor([1.0, 0.5, 0.0]))
    assert out[1, 0].tolist() == [2.0, 1.0, 0.0]


# -- NotImplementedError says what to implement ----------------------------------------------------
class _Half(SensorArray):
    """A subclass that forgot block_radius and block_radius_bound."""

    def h(self, x):
        return x


@pytest.mark.parametrize("method, words", [("block_radius", "block_radius(x [N, n]) -> [N, B]"),
                                           ("block_radius_bound", "block_radius_bound(y [N, k]) -> [N, B]")])
def test_sensor_subclass_missing_a_method_is_told_what_to_implement(method, words):
    s = _Half([SensorBlock("a", 2)])
    with pytest.raises(NotImplementedError, match=r"_Half must implement") as e:
        getattr(s, method)(torch.zeros(1, 2))
    assert words in str(e.value)


def test_fault_subclass_missing_apply_is_told_what_to_implement():
    class Silent(Fault):
        pass

    f = Silent()
    f.reset(1, 2, 0.1, "cpu", torch.Generator())
    with pytest.raises(NotImplementedError, match=r"Silent must implement apply\(y \[N, k\], t seconds\)"):
        f.apply(torch.zeros(1, 2), 0.0)

"""Data collection resumes mid-way: an interrupted collection continued from its checkpoint returns
exactly what an uninterrupted one returns; a damaged checkpoint is moved aside and collection starts
over; one from other arguments is refused."""

import os

import pytest
import torch

import bundlewarp.training.collect as collect
from bundlewarp.scenes import make
from bundlewarp.training.collect import collect_transitions
from point_scene import PointScene


class _Killed(Exception):
    pass


def _interrupt_after(monkeypatch, writes):
    """Make the checkpoint writer raise right after its ``writes``-th write (a Ctrl-C there)."""
    save = collect.write_torch_atomic
    calls = {"n": 0}

    def dying_save(path, obj):
        save(path, obj)
        calls["n"] += 1
        if calls["n"] == writes:
            raise _Killed

    monkeypatch.setattr(collect, "write_torch_atomic", dying_save)
    return save


@pytest.mark.parametrize("make_scene", [lambda: PointScene(5, seed=0),
                                        lambda: make("quadrotor", 3, "cpu", seed=0)],
                         ids=["point", "quadrotor"])
def test_interrupted_collection_resumes_to_the_same_data(tmp_path, monkeypatch, make_scene):
    kwargs = {"steps": 23, "seed": 4, "excitation": 0.5, "progress": False}
    reference = collect_transitions(make_scene(), **kwargs)
    ckpt = tmp_path / "data.partial.pt"
    save = _interrupt_after(monkeypatch, 2)
    with pytest.raises(_Killed):
        collect_transitions(make_scene(), **kwargs, checkpoint=ckpt, chunk=5)
    monkeypatch.setattr(collect, "write_torch_atomic", save)
    assert torch.load(ckpt)["t"] == 10  # two chunks of 5 steps were kept
    resumed = collect_transitions(make_scene(), **kwargs, checkpoint=ckpt, chunk=5)  # a fresh scene object
    assert resumed.keys() == reference.keys()
    for k in reference:
        assert torch.equal(resumed[k], reference[k]), k
    # the checkpoint of another collection is refused, naming the parameter
    with pytest.raises(ValueError, match="checkpoint"):
        collect_transitions(make_scene(), **{**kwargs, "seed": 5}, checkpoint=ckpt, chunk=5)


def test_a_damaged_checkpoint_is_named_moved_aside_and_collection_starts_over(tmp_path, capsys):
    kwargs = {"steps": 12, "seed": 1, "progress": False}
    reference = collect_transitions(PointScene(4, seed=0), **kwargs)
    ckpt = tmp_path / "data.partial.pt"
    ckpt.write_bytes(b"PK\x03\x04 truncated")
    again = collect_transitions(PointScene(4, seed=0), **kwargs, checkpoint=ckpt, chunk=100)
    err = capsys.readouterr().err
    assert str(ckpt) in err and "unreadable" in err and "recomputing" in err
    assert os.path.exists(str(ckpt) + ".corrupt")
    assert all(torch.equal(again[k], reference[k]) for k in reference)


def test_bad_chunk_is_named():
    with pytest.raises(ValueError, match="chunk"):
        collect_transitions(PointScene(2, seed=0), steps=5, seed=0, progress=False, chunk=0)

"""Argument types shared by the subcommands and benchmarks (``vfa.commands._args``)."""

import argparse

import pytest

from vfa.commands._args import key_value
from vfa.errors import InputError


def test_key_value_parses_json_values_and_keeps_other_text():
    assert key_value("smooth_vertices=null") == ("smooth_vertices", None)
    assert key_value("one_euro=[1.0, 500]") == ("one_euro", [1.0, 500])
    assert key_value(" augment =false") == ("augment", False)
    assert key_value("smooth_frames=1.5") == ("smooth_frames", 1.5)
    assert key_value("head=network") == ("head", "network")  # not JSON: the string
    assert key_value("note=a=b") == ("note", "a=b")  # the first '=' splits


def test_key_value_without_equals_is_an_argparse_error():
    with pytest.raises(argparse.ArgumentTypeError, match="expected KEY=VALUE, got 'lr'"):
        key_value("lr")
    p = argparse.ArgumentParser(prog="bench")
    p.add_argument("--rt", action="append", default=[], type=key_value)
    assert dict(p.parse_args(["--rt", "a=1", "--rt", "b=[2]"]).rt) == {"a": 1, "b": [2]}
    with pytest.raises(SystemExit):
        p.parse_args(["--rt", "nothing"])


def test_train_set_without_equals_names_the_option():
    from vfa.training.config import TrainConfig

    cfg = TrainConfig().apply_overrides(["lr=1e-3", "augment=false"])
    assert cfg.optim.lr == 1e-3
    with pytest.raises(InputError, match="--set expects key=value, got 'lr'"):
        TrainConfig().apply_overrides(["lr"])


def test_no_steady_flag_reaches_the_options():
    from vfa.cli import build_parser
    from vfa.commands.animate import options_from

    base = ["animate", "--avatar", "a.obj", "--driving", "b.mkv", "--out", "c"]
    assert options_from(build_parser().parse_args(base)).steady is True
    assert options_from(build_parser().parse_args(base + ["--no-steady"])).steady is False

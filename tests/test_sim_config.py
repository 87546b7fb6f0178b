"""Bad simulator and profile parameters raise InputError naming the field."""

from __future__ import annotations

import numpy as np
import pytest

from lfd_deburr.errors import InputError
from lfd_deburr.sim import SimConfig, make_profile, run_pass, sinusoidal, straight, trapezoidal
from lfd_deburr.sim.config import cutting_stiffness


@pytest.mark.parametrize(
    ("changes", "field"),
    [
        ({"stiffness": -290.0}, "stiffness"),
        ({"stiffness": 0.0}, "stiffness"),
        ({"k_c": -1.0}, "k_c"),
        ({"feed": 0.0}, "feed"),
        ({"dt": -0.004}, "dt"),
        ({"dt": float("nan")}, "dt"),
        ({"force_noise": -0.1}, "force_noise"),
        ({"roughness": -0.008}, "roughness"),
        ({"n_x": 2}, "n_x"),
        ({"n_x": 8.5}, "n_x"),
        ({"removal_parameter": 0.0}, "removal_parameter"),
        ({"angular_compliance": 0.5}, "angular_compliance"),
        ({"scan_line_spacing": 0.0}, "scan_line_spacing"),
        ({"stiffness": "stiff"}, "stiffness"),
    ],
)
def test_bad_config_names_the_field(changes, field):
    with pytest.raises(InputError) as info:
        SimConfig(**changes)
    assert info.value.field == field
    assert field in str(info.value)


def test_unknown_parameter_is_named():
    with pytest.raises(InputError) as info:
        SimConfig.from_dict({"stifness": 290.0})
    assert info.value.field == "stifness"


def test_dt_must_be_shorter_than_the_pass():
    cfg = SimConfig(dt=30.0, lead_in=0.0)  # 10 mm at 0.5 mm/s is 20 s
    with pytest.raises(InputError) as info:
        run_pass(straight(0.45, length=10.0), None, cfg)
    assert info.value.field == "dt"
    assert "shorter than one pass" in info.value.message


@pytest.mark.parametrize(
    ("build", "field"),
    [
        (lambda: straight(0.45, width=0.0), "width"),
        (lambda: straight(0.45, length=-40.0), "length"),
        (lambda: straight(-0.45), "depth"),
        (lambda: sinusoidal(0.4, amplitude=0.3), "amplitude"),
        (lambda: sinusoidal(0.4, period=0.0), "period"),
        (lambda: trapezoidal(0.45, rise_fraction=0.7), "rise_fraction"),
        (lambda: make_profile("wavy"), "profile"),
        (lambda: make_profile("straight", depht=0.4), "profile"),
        (lambda: make_profile("scallops", pass_span=40.0), "pass_span"),
        (lambda: cutting_stiffness(0.5, 0.0, 0.07), "width"),
    ],
)
def test_bad_profile_names_the_field(build, field):
    with pytest.raises(InputError) as info:
        build()
    assert info.value.field == field


def test_replace_revalidates_and_round_trips():
    cfg = SimConfig().replace(stiffness=250.0)
    assert cfg.stiffness == 250.0
    assert SimConfig.from_dict(cfg.to_dict()) == cfg
    with pytest.raises(InputError):
        cfg.replace(stiffness=-1.0)


def test_cycle_count_covers_lead_in_and_length():
    cfg = SimConfig()
    n = cfg.n_cycles(40.0)
    assert n == 20501  # (40 + 1) mm / (0.5 mm/s · 4 ms) + the cycle at t = 0
    y = -cfg.lead_in + cfg.feed * cfg.dt * np.arange(n)
    assert y[-1] == pytest.approx(40.0)

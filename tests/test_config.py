"""FitConfig in sections: one name per setting (section.key) on every override path."""

import dataclasses
import json
import warnings

import pytest

from lsdtorch import FitConfig
from lsdtorch.cli import _config_overrides, build_parser
from lsdtorch.exceptions import ConfigError
from lsdtorch.learn.config import RENAMED, SECTIONS, GridConfig, field_name


def _train_args(*sets: str):
    argv = ["train", "lasa:Angle", "--out", "p.pt", "--quiet"]
    for item in sets:
        argv += ["--set", item]
    return build_parser().parse_args(argv)


def test_every_setting_round_trips_through_the_command_line():
    """``--set section.key=text`` for every setting of every type reaches the config: the
    CLI's parsed overrides build the same FitConfig as the values given directly."""
    values = {
        "grid.eps": ("2.5", 2.5),
        "grid.search": ("adaptive", "adaptive"),
        "grid.subdivision": ("3", 3),
        "bases.spacing": ("0.2", 0.2),
        "energy.cap": ("inf", float("inf")),
        "energy.centers": ("none", None),
        "controller.alpha": ("0.3", 0.3),
        "controller.structure": ("full", "full"),
        "law.barrier_step": ("0.01", 0.01),
        "verification.starts": ("64", 64),
        "refinement.iterations": ("20", 20),
        "stability": ("false", False),
        "seed": ("7", 7),
    }
    args = _train_args(*(f"{k}={text}" for k, (text, _) in values.items()))
    with warnings.catch_warnings():
        warnings.simplefilter("error", DeprecationWarning)
        overrides = _config_overrides(args)
        config = FitConfig().with_overrides(overrides)
    expected = FitConfig().with_overrides({k: v for k, (_, v) in values.items()})
    assert config == dataclasses.replace(expected, verbose=False)
    assert config.grid.eps == 2.5 and config.refinement.iterations == 20
    assert config.energy.cap == float("inf") and config.energy.centers is None
    # the saved form reads back, through JSON as a report stores it
    assert FitConfig.from_dict(json.loads(json.dumps(config.to_dict()))) == config


def test_sections_are_frozen_and_checked_with_their_names():
    config = FitConfig()
    with pytest.raises(dataclasses.FrozenInstanceError):
        config.grid.eps = 1.0  # type: ignore[misc]
    with pytest.raises(dataclasses.FrozenInstanceError):
        config.seed = 3  # type: ignore[misc]
    with pytest.raises(ConfigError, match="grid.eps: expected a positive number"):
        FitConfig().with_overrides({"grid.eps": -1.0})
    with pytest.raises(ConfigError, match="controller.alpha: expected a number in"):
        FitConfig(controller={"alpha": 2.0})
    with pytest.raises(ConfigError, match="refinement.folds: expected 0"):
        FitConfig().with_overrides({"refinement": {"folds": 1}})
    with pytest.raises(ConfigError, match="grid: unknown field 'epsilon'"):
        FitConfig(grid={"epsilon": 1.0})
    with pytest.raises(ConfigError, match="grid: expected a GridConfig or a dict"):
        FitConfig(grid=3)  # type: ignore[arg-type]
    with pytest.raises(ConfigError, match="unknown FitConfig setting 'grid.epsilon'"):
        FitConfig().with_overrides({"grid.epsilon": 1.0})
    with pytest.raises(ConfigError, match="unknown field 'grid.bogus'"):
        _config_overrides(_train_args("grid.bogus=1"))


def test_a_section_given_whole_or_by_name_is_the_same_config():
    by_name = FitConfig().with_overrides({"grid.eps": 2.0, "grid.search": "grid"})
    assert FitConfig(grid=GridConfig(eps=2.0, search="grid")) == by_name
    assert FitConfig(grid={"eps": 2.0, "search": "grid"}) == by_name
    assert FitConfig(**{"grid.eps": 2.0, "grid.search": "grid"}) == by_name
    # a dict merges into the section; the other fields keep their values
    merged = by_name.with_overrides({"grid": {"padding": 0.3}})
    assert (merged.grid.eps, merged.grid.padding, merged.grid.search) == (2.0, 0.3, "grid")
    assert FitConfig().grid == GridConfig()


def test_every_old_name_maps_to_a_setting_with_the_same_default():
    """The table of renamed flat names is complete and points at real settings, and the
    default behind each old name is the default behind its new one (no behaviour change)."""
    settings = FitConfig.settings()
    for old, new in RENAMED.items():
        assert new in settings, (old, new)
        with pytest.warns(DeprecationWarning, match=f"'{old}' is now '{new}'"):
            assert field_name(old) == new
        section, key = new.split(".")
        with pytest.warns(DeprecationWarning):
            assert getattr(FitConfig(), old) == getattr(getattr(FitConfig(), section), key)
    assert set(SECTIONS) == {f.name for f in dataclasses.fields(FitConfig) if f.name in SECTIONS}
    covered = set(RENAMED.values())
    sectioned = {k for k in settings if "." in k}
    assert covered <= sectioned
    # every section setting had a flat name before, but those added since the sections
    assert sectioned - covered == {
        "energy.flow",
        "energy.flow_radius",
        "refinement.tolerance",
        "refinement.start_offset",
    }


def test_the_settings_command_lists_every_setting_with_its_default(capsys):
    """``lsdtorch settings`` is where a user finds a setting: every name --set takes, its
    default and a description from the docstrings (none empty, none cut mid-word)."""
    from lsdtorch.cli import main

    rows = FitConfig.describe()
    assert [r[0] for r in rows] == list(FitConfig.settings())
    assert all(what and not what.endswith(" ") for _, _, _, what in rows), [
        r[0] for r in rows if not r[3]
    ]
    by_name = {r[0]: r for r in rows}
    assert by_name["refinement.iterations"][2] is None and by_name["grid.eps"][2] is None
    assert by_name["energy.ridge"][3].startswith("Tikhonov weight on the QP variables")
    assert main(["settings"]) == 0
    out = capsys.readouterr().out
    assert all(name in out for name in FitConfig.settings())
    assert main(["settings", "refinement"]) == 0
    out = capsys.readouterr().out
    assert "refinement.iterations" in out and "grid.eps" not in out
    assert main(["settings", "nope"]) == 2
    assert "expected one of grid, bases" in capsys.readouterr().err

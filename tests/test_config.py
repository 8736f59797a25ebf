"""The YAML config layer: typed loading, overrides, clear errors, round trip."""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path
from typing import Literal, Optional

import pytest

from relight import config
from relight.errors import UserError


@dataclass
class Prior:
    weight: float = 1.0
    kind: Literal["l1", "l2"] = "l2"


@dataclass
class Run:
    steps: int = 100
    device: str = "auto"
    verbose: bool = False
    scales: tuple[float, ...] = (1.0, 0.5)
    seed: Optional[int] = None
    prior: Prior = field(default_factory=Prior)


def test_defaults_file_and_overrides(tmp_path):
    assert config.load(Run) == Run()
    path = tmp_path / "run.yaml"
    path.write_text("steps: 5\nprior:\n  weight: 2\nscales: [1, 0.25]\n")
    run = config.load(Run, path, ["prior.kind=l1", "seed=7", "verbose=true"])
    assert run == Run(steps=5, verbose=True, scales=(1.0, 0.25), seed=7, prior=Prior(2.0, "l1"))
    assert isinstance(run.prior.weight, float)
    config.save(run, tmp_path / "resolved.yaml")
    assert config.load(Run, tmp_path / "resolved.yaml") == run


@pytest.mark.parametrize(
    "overrides, message",
    [
        (["stpes=3"], "stpes: unknown config key"),
        (["prior.wieght=3"], "prior.wieght: unknown config key"),
        (["steps=3.5"], "steps: expected an integer"),
        (["verbose=1"], "verbose: expected true or false"),
        (["prior.kind=l3"], "prior.kind: expected one of"),
        (["steps.x=1"], "steps.x: unknown config key|steps: is a value"),
        (["prior=3"], "prior: expected a mapping"),
        (["steps"], "steps: an override must be KEY=VALUE"),
    ],
)
def test_bad_overrides_name_the_key(overrides, message):
    with pytest.raises(UserError, match=message):
        config.load(Run, None, overrides)


def test_bad_files_name_the_file(tmp_path):
    with pytest.raises(UserError, match="no such config file"):
        config.load(Run, tmp_path / "missing.yaml")
    bad = tmp_path / "bad.yaml"
    bad.write_text("steps: [1,\n")
    with pytest.raises(UserError, match="bad.yaml: cannot read config"):
        config.load(Run, bad)
    bad.write_text("- 1\n- 2\n")
    with pytest.raises(UserError, match="bad.yaml: a config must be a mapping"):
        config.load(Run, bad)
    bad.write_text("prior:\n  weight: heavy\n")
    with pytest.raises(UserError, match="bad.yaml: prior.weight: expected a number"):
        config.load(Run, bad)


def test_command_line_arguments():
    import argparse

    parser = argparse.ArgumentParser()
    config.add_config_arguments(parser)
    args = parser.parse_args(["--set", "steps=2", "prior.weight=0.5"])
    assert config.from_args(Run, args) == Run(steps=2, prior=Prior(weight=0.5))
    # repeated --set adds to the earlier ones (it used to keep only the last)
    args = parser.parse_args(["--set", "steps=3", "--set", "prior.weight=0.25", "seed=1"])
    assert config.from_args(Run, args) == Run(steps=3, seed=1, prior=Prior(weight=0.25))
    assert parser.parse_args([]).overrides == []


@dataclass
class Switch:
    visibility: Literal["auto", "off", "rays"] = "auto"
    answer: Literal["yes", "maybe"] = "maybe"


def test_yaml_booleans_spell_a_choice(tmp_path):
    # YAML 1.1 reads a bare `off` / `yes` as a boolean: a choice spelled that way is meant
    assert config.load(Switch, None, ["visibility=off", "answer=yes"]) == Switch("off", "yes")
    path = tmp_path / "s.yaml"
    path.write_text("visibility: off\n")
    assert config.load(Switch, path).visibility == "off"
    with pytest.raises(UserError, match="visibility: expected one of"):
        config.load(Switch, None, ["visibility=on"])  # no choice spells `on`


@dataclass
class Paths:
    mesh: Optional[Path] = None
    lights: list[Path] = field(default_factory=list)
    out: Path = Path("out")


def test_paths_read_strings_and_write_them_back(tmp_path):
    got = config.load(Paths, None, ["mesh=a/b c.obj", "lights=[x.hdr, ../y.json]"])
    assert got == Paths(Path("a/b c.obj"), [Path("x.hdr"), Path("../y.json")])
    assert all(isinstance(p, Path) for p in [got.mesh, *got.lights, got.out])
    assert config.to_dict(got) == {"mesh": "a/b c.obj", "lights": ["x.hdr", "../y.json"], "out": "out"}
    config.save(got, tmp_path / "paths.yaml")
    assert "!!python" not in (tmp_path / "paths.yaml").read_text()
    assert config.load(Paths, tmp_path / "paths.yaml") == got
    assert config.load(Paths, None, ["mesh=null"]).mesh is None
    for bad, message in ((["mesh=3"], "mesh: expected a path"), (["out=''"], "out: expected a path"),
                         (["lights=[a, 2]"], r"lights\[1\]: expected a path")):
        with pytest.raises(UserError, match=message):
            config.load(Paths, None, bad)


def test_flags_given_override_the_file_and_set_overrides_both(tmp_path):
    import argparse

    parser = argparse.ArgumentParser()
    parser.add_argument("--steps", type=int)
    parser.add_argument("--device")
    config.add_config_arguments(parser)
    path = tmp_path / "run.yaml"
    path.write_text("steps: 5\ndevice: cpu\nseed: 2\n")
    args = parser.parse_args(["--config", str(path), "--steps", "7"])
    assert config.from_args(Run, args, ["steps", "device"]) == Run(steps=7, device="cpu", seed=2)
    args = parser.parse_args(["--config", str(path), "--steps", "7", "--set", "steps=9"])
    assert config.from_args(Run, args, ["steps", "device"]).steps == 9
    with pytest.raises(UserError, match="run.yaml: steps: expected an integer"):
        path.write_text("steps: many\n")
        config.from_args(Run, parser.parse_args(["--config", str(path)]), ["steps"])


def test_a_flag_of_an_exclusive_group_resets_the_others_from_the_file(tmp_path):
    import argparse

    parser = argparse.ArgumentParser()
    parser.add_argument("--mesh")
    parser.add_argument("--lights", action="append")
    config.add_config_arguments(parser)
    path = tmp_path / "p.yaml"
    path.write_text("mesh: m.obj\nlights: [a.hdr]\n")
    args = parser.parse_args(["--config", str(path), "--lights", "b.hdr"])
    assert config.from_args(Paths, args, ["mesh", "lights"], [("mesh", "lights")]) == Paths(None, [Path("b.hdr")])
    args = parser.parse_args(["--config", str(path), "--lights", "b.hdr", "--set", "mesh=n.obj"])
    assert config.from_args(Paths, args, ["mesh", "lights"], [("mesh", "lights")]).mesh == Path("n.obj")

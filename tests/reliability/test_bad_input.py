"""Every command over the bad-input corpus of `relight.bench.reliability`: exit status 2, one
line naming the file or key, no exception past the CLI, nothing changed on disk (the case's
inputs, the other cases, the output it was given). One parametrised test per command."""

from __future__ import annotations

import pytest

from relight.bench import reliability as rel


def _cases(command: str):
    return [pytest.param(c, id=c.name, marks=[pytest.mark.slow] if c.slow else []) for c in rel.cases(command)]


def _check(kit, case):
    outcome = rel.run_case(case, kit, kit.root)
    assert outcome.clean, f"{case.id}: {outcome.problems}"
    assert outcome.lines[0].startswith(f"relight {case.command}") and "error:" in outcome.lines[0]


def test_every_command_has_cases():
    for command in rel.COMMANDS_COVERED:
        assert len(rel.cases(command)) >= 5, command


@pytest.mark.parametrize("case", _cases("fit-light"))
def test_fit_light(kit, case):
    _check(kit, case)


@pytest.mark.parametrize("case", _cases("render"))
def test_render(kit, case):
    _check(kit, case)


@pytest.mark.parametrize("case", _cases("reconstruct"))
def test_reconstruct(kit, case):
    _check(kit, case)


@pytest.mark.parametrize("case", _cases("intrinsic"))
def test_intrinsic(kit, case):
    _check(kit, case)


@pytest.mark.parametrize("case", _cases("train"))
def test_train(kit, case):
    _check(kit, case)


@pytest.mark.parametrize("case", _cases("relight"))
def test_relight(kit, case):
    _check(kit, case)


@pytest.mark.parametrize("case", _cases("export"))
def test_export(kit, case):
    _check(kit, case)


@pytest.mark.parametrize("case", _cases("play"))
def test_play(kit, case):
    _check(kit, case)


@pytest.mark.parametrize("case", _cases("footage"))
def test_footage(kit, case):
    _check(kit, case)


@pytest.mark.parametrize("case", _cases("bench"))
def test_bench(kit, case):
    _check(kit, case)


def test_the_judge_catches_what_it_should(kit):
    """The harness is not a test that cannot fail: a command that succeeds, one that raises,
    one that prints two lines and one that leaves a file are all judged not clean."""
    import relight.render.cli as render_cli
    from relight.errors import UserError

    def succeeds(kit, d):
        return ["--mesh", str(kit.mesh), "--cameras", str(kit.cameras), "--light", str(kit.light), "--out",
                str(d / "out"), "--quality", "draft"], "out"

    ok = rel.run_case(rel.Case("render", "valid", succeeds), kit, kit.root)
    assert ok.status == 0 and "exit status 0" in ok.problems[0] and any("out" in p for p in ok.left)

    def raising(args):
        raise ValueError("boom")

    def noisy(args):
        print("a stray line")
        raise UserError("x.obj: broken")

    def leaves(args):
        (kit.root / "left.txt").write_text("x")
        raise UserError("x.obj: broken")

    for run, problem in ((raising, "crash: ValueError"), (noisy, "2 lines"), (leaves, "changed on disk")):
        old = render_cli.run
        render_cli.run = run
        try:
            bad = rel.run_case(rel.Case("render", f"judge {problem}", succeeds), kit, kit.root)
        finally:
            render_cli.run = old
        assert not bad.clean and any(problem in p for p in bad.problems), bad.problems


def test_names_with_spaces_and_non_ascii_work(kit, tmp_path):
    """Valid inputs and outputs under names with spaces and non-ASCII letters are not bad input."""
    from relight.cli import main

    here = tmp_path / "été 2026 — données"
    sky = kit.copy("sky", here / "ciel n°1.exr")
    mesh = kit.copy("mesh", here / "maillage ü.obj")
    cameras = kit.copy("cameras", here / "caméras")
    assert main(["fit-light", str(sky), "--levels", "1", "--out", str(here / "sortie é" / "lumière.json")]) == 0
    assert main(["render", "--mesh", str(mesh), "--cameras", str(cameras), "--light", str(here / "sortie é" / "lumière.json"),
                 "--out", str(here / "rendus ñ"), "--quality", "draft"]) == 0
    assert sorted(p.name for p in (here / "rendus ñ").iterdir()) == ["config.yaml", "v00.exr", "v01.exr"]
    # the saved config names them too, and replays
    assert main(["render", "--config", str(here / "rendus ñ" / "config.yaml"), "--out", str(here / "encore ø")]) == 0
    assert (here / "encore ø" / "v01.exr").read_bytes() == (here / "rendus ñ" / "v01.exr").read_bytes()

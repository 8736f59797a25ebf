"""Faults: a full disk when an output is published (in-process, the atomic writer's publish
fails with ENOSPC), and real `kill -9` at a random moment of `fit-light`'s sequence mode and of
`reconstruct`, then the same command again: it completes, its outputs equal an uninterrupted
run's, and nothing half-written was ever visible under a final name. (`train` and `footage`
have their own kill tests in tests/inverse and tests/footage.)"""

from __future__ import annotations

import os

import pytest

from relight.bench import reliability as rel
from relight.cli import main


@pytest.mark.parametrize("fault", [pytest.param(f, id=f"{f.command}: {f.name}") for f in rel.FAULTS])
def test_disk_full_gives_the_clear_error_and_keeps_the_previous_outputs(kit, fault):
    outcome = rel.run_fault(fault, kit, kit.root)
    assert outcome.injected, "the fault was never reached"
    assert outcome.survived, outcome
    assert ".staging-" not in outcome.lines[-1], "the message names a staging copy, not the output"


def test_disk_full_really_fires(kit, tmp_path):
    """The injection is seen by the writer: the output never appears and no temporary stays."""
    out = tmp_path / "light.json"
    with rel.disk_full_after(1, tmp_path) as seen:
        assert main(["fit-light", str(kit.sky), "--levels", "1", "--out", str(out)]) == 2
    assert seen[0] == 1 and not out.exists() and not list(tmp_path.iterdir())


def _seed() -> int:
    return int.from_bytes(os.urandom(2), "little")


def test_fit_light_sequence_survives_kill_9(tmp_path):
    outcome = rel.kill_fit_light_sequence(tmp_path, _seed())
    assert outcome.killed, "the sequence finished before every kill"
    assert not outcome.published_early, "lights.jsonl appeared before the sequence was done"
    assert outcome.rerun_status == 0 and outcome.equal, outcome
    # the resumable state, and at most an atomic write's hidden temporary
    assert all(n == "lights.jsonl.partial" or n.startswith(".") for n in outcome.stale), outcome.stale


def test_reconstruct_survives_kill_9(kit, tmp_path):
    outcome = rel.kill_reconstruct(kit, tmp_path, _seed())
    assert outcome.killed, "reconstruct finished before every kill"
    assert not outcome.published_early, "the scene folder appeared before it was complete"
    assert all(name.startswith(".") for name in outcome.stale), outcome.stale  # hidden temporaries only
    assert outcome.rerun_status == 0 and outcome.equal, outcome


@pytest.mark.slow  # three fits of a sequence and a subprocess; the bench runs it too
def test_fit_light_sequence_under_a_real_file_size_limit(tmp_path):
    """A real write failure (RLIMIT_FSIZE: EFBIG, as a full disk fails an append) while a
    sequence is fitted: one clear line, exit 2, some frames kept and nothing published; a rerun
    without the limit resumes and equals an uninterrupted run."""
    outcome = rel.file_size_limit_fit_light_sequence(tmp_path)
    assert outcome.killed, f"the limited run was not one clear error (status {outcome.rerun_status})"
    assert not outcome.published_early
    assert outcome.rerun_status == 0 and outcome.equal, outcome


def test_a_failed_write_anywhere_is_one_line(monkeypatch, capsys):
    """A write outside the atomic writer (a log appended to) that meets a full disk: the CLI's
    last resort prints one line naming the file; an OSError that is not about writing stays a
    traceback (a bug to see)."""
    import errno

    def full(args):
        raise OSError(errno.ENOSPC, os.strerror(errno.ENOSPC), "run/metrics.jsonl")

    monkeypatch.setattr("relight.render.cli.run", full)
    assert main(["render", "--mesh", "m.obj", "--cameras", "c", "--light", "l.json", "--out", "o"]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert err == ["relight render: error: run/metrics.jsonl: No space left on device"]

    def refused(args):
        raise ConnectionRefusedError(errno.ECONNREFUSED, "Connection refused")

    monkeypatch.setattr("relight.render.cli.run", refused)
    with pytest.raises(ConnectionRefusedError):
        main(["render", "--mesh", "m.obj", "--cameras", "c", "--light", "l.json", "--out", "o"])

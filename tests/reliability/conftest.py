"""The valid inputs the bad-input corpus is made from (`relight.bench.reliability.Kit`), once
per session in a scratch folder."""

from __future__ import annotations

import pytest
import torch


@pytest.fixture(scope="session")
def kit(tmp_path_factory):
    from relight.bench.reliability import Kit

    torch.set_num_threads(1)
    return Kit(tmp_path_factory.mktemp("reliability"))

import pytest
import torch


@pytest.fixture(autouse=True, scope="session")
def one_thread():
    # 2 OpenMP threads on the 2 shared cores spin-wait under load: 30× slower measured here
    threads = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(threads)

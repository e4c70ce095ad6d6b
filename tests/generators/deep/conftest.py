"""Fixtures of the deep method's tests."""
import pytest


@pytest.fixture(scope="module", autouse=True)
def one_thread():
    """One torch thread: with other jobs on the 2 cores, more threads only spin."""
    torch = pytest.importorskip("torch")
    before = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(before)
